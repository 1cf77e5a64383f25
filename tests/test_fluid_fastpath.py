"""The fluid kernels (interior fast path plus one-axis ghosts, fused launches, integer maxima, the
two HSMAC sweeps) against an independent NumPy reference of the same discretisation
(tests/fluid_reference.py, float64: arrays padded by the boundary rules, stencils as shifted
slices), on grids with every boundary type (no-slip, free-slip, moving/inflow, pressure outlet,
periodic) and a random state.

Tolerances: one kernel pass (a prediction, a sweep) to 1e-5 of the field's largest value (float32
round-off of a few dozen operations), the residual to 1e-6 of the largest sum of its terms' magnitudes
(it is a difference of larger terms); three steps of two substeps each, whose
solves stop at the HSMAC tolerance and may then differ by one check, to 1e-3.
"""

from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp
from fluid_reference import FluidReference

from warpdem import ops
from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid, FluidSolver
from warpdem.fluid_step import hsmac_sweep, measure_residual, predict


def _msw(f):
    """The solver's Model, State and Work as the fluid stages take them (warpdem/fluid_step.py)."""
    return SimpleNamespace(fluid=f.model), SimpleNamespace(fluid=f.state), SimpleNamespace(fluid=f.work)


# ---------------------------------------------------------------------- scenes
#: every boundary type, on both sides of an axis, and a periodic pair; grids with interior faces
BOUNDARY_SETS = {
    "periodic_x": (
        (8, 9, 7),
        {
            "x-": "periodic",
            "x+": "periodic",
            "y-": FluidBoundary.moving((0.2, 0.3, -0.1)),
            "y+": FluidBoundary.outlet(5.0),
            "z-": "no_slip",
            "z+": "free_slip",
        },
    ),
    "periodic_y": (
        (7, 8, 9),
        {
            "x-": FluidBoundary.outlet(-2.0),
            "x+": FluidBoundary.moving((0.1, -0.2, 0.3)),
            "y-": "periodic",
            "y+": "periodic",
            "z-": "free_slip",
            "z+": FluidBoundary.moving((0.3, 0.1, 0.0)),
        },
    ),
    "slab_5x1x5": ((5, 1, 5), {"y-": "free_slip", "y+": "free_slip", "z+": FluidBoundary.outlet(1.0)}),
    # a wall sliding along the slab's one-cell axis: that axis is no longer inert (MacGrid.inert_axes)
    "slab_sliding": (
        (6, 1, 5),
        {"y-": "free_slip", "y+": "free_slip", "x-": FluidBoundary.moving((0.0, 0.2, 0.1)), "z+": "pressure"},
    ),
}
INERT_Y = {"periodic_x": False, "periodic_y": False, "slab_5x1x5": True, "slab_sliding": False}


def make_solver(device, case: str, sweep: str = "red_black", advection: str = "tvd", substeps: int = 1, seed: int = 0):
    """A solver with a random state: velocities, porosities (old != new), sources, pressure."""
    shape, bcs = BOUNDARY_SETS[case]
    grid = FluidGrid(shape, (0.1, 0.12, 0.09))
    cfg = FluidConfig(
        density=1.0,
        viscosity=0.02,
        advection=advection,
        sweep=sweep,
        boundaries=bcs,
        inverse_bulk_modulus=0.5,
        body_force=(0.3, -0.2, -1.0),
        velocity_scale=1.0,
        tolerance_rel=1e-4,
        max_iterations=60,
        check_interval=3,
        subcycling=substeps > 1,
        max_courant=0.07,  # dt = 2e-3 s fits (Courant ~0.06); twice that needs 2 substeps
    )
    f = FluidSolver(grid, cfg, device=device)
    f.set_dt(substeps * 2e-3)
    assert f.substeps == substeps
    rng = np.random.default_rng(seed)
    f.set_velocity(*[rng.uniform(-1.0, 1.0, s) for s in f.face_shapes])
    faces = [rng.uniform(0.3, 1.0, s) for s in f.face_shapes]
    f.set_porosity(cell=rng.uniform(0.3, 1.0, shape), faces=faces)
    for a in range(3):
        f.state.face_porosity_prev[a].assign(rng.uniform(0.3, 1.0, f.face_shapes[a]).astype(np.float32))
        f.work.face_source[a].assign(rng.uniform(-0.5, 0.5, f.face_shapes[a]).astype(np.float32))
    f.set_pressure(rng.uniform(-3.0, 3.0, shape))
    f.set_volume_source(rng.uniform(-0.2, 0.2, shape))
    return f


def assert_close(new, ref, scale, rtol) -> None:
    np.testing.assert_allclose(new, ref, rtol=0.0, atol=rtol * scale)


# ---------------------------------------------------------------------- tests
@pytest.mark.parametrize("case", list(BOUNDARY_SETS))
@pytest.mark.parametrize("advection", ["tvd", "upwind"])
@pytest.mark.parametrize("use_interior", [True, False])
def test_predictor_matches_reference(device, case, advection, use_interior):
    """u* of every free face, interior fast path plus listed ghost path (or the ghost path alone), equals the
    reference's; held faces are not written (poisoned with NaN beforehand); max |u| is the same value."""
    f = make_solver(device, case, advection=advection)
    assert f.mac_grid.inert_axes[1] == INERT_Y[case]
    f._setup_predictor_launches(use_interior)
    if not case.startswith("slab"):
        assert (f.predict_box is not None) == use_interior
    ref = FluidReference(f)
    for a in range(3):
        f.work.velocity_star[a].fill_(float("nan"))
    ops.run(predict(*_msw(f)))
    want, speed = ref.predict(ref.eps_prev)
    for a in range(3):
        got = f.work.velocity_star[a].numpy()
        free = ref.free(a)
        assert np.all(np.isfinite(got[free])) and np.all(np.isnan(got[~free]))
        assert_close(got[free], want[a][free], np.abs(want[a][free]).max(initial=0.0), 1e-5)
    np.testing.assert_array_equal(f.state.max_speed.numpy(), speed.astype(np.float32))  # a maximum of the same values
    assert speed.max() > 0.5


@pytest.mark.parametrize("case", list(BOUNDARY_SETS))
@pytest.mark.parametrize("sweep", ["red_black", "jacobi"])
def test_sweep_and_residual_match_reference(device, case, sweep):
    """One HSMAC sweep (fused Jacobi face pass, inlined red-black) and the residual maximum from a random state
    with p - p^n != 0 equal the reference's."""
    if sweep == "red_black" and case == "periodic_y":
        shape = BOUNDARY_SETS[case][0]
        assert shape[1] % 2 == 0
    f = make_solver(device, case, sweep)
    dp = np.random.default_rng(4).uniform(-0.1, 0.1, f.cell_shape).astype(np.float32)
    f.work.dp_step.assign(dp)
    ref = FluidReference(f)
    ref.dp_step = dp.astype(np.float64)
    ops.run(hsmac_sweep(*_msw(f)))
    ref.sweep()
    for a, b in zip(f.face_velocities(), ref.u, strict=True):
        assert_close(a, b, np.abs(b).max(), 1e-5)
    assert_close(f.work.dp_step.numpy(), ref.dp_step, np.abs(ref.dp_step).max(), 1e-5)
    ops.run(measure_residual(*_msw(f)))
    got = f.work.residual_scratch.numpy().view(np.float32).max()
    want = ref.residual()
    assert want > 0.0
    assert_close(got, want, ref.residual_terms(), 1e-6)


@pytest.mark.parametrize("case", list(BOUNDARY_SETS))
@pytest.mark.parametrize("sweep", ["red_black", "jacobi"])
def test_step_matches_reference(device, case, sweep):
    """Three fluid steps of two substeps each (the porosity change and the coupling source active), captured in a
    graph: velocities, pressure, previous porosities and sweep counts equal the reference's."""
    f = make_solver(device, case, sweep, substeps=2, seed=2)
    ref = FluidReference(f)
    with wp.ScopedCapture(device=device) as capture:
        f.step()
    for _ in range(3):
        wp.capture_launch(capture.graph)
        ref.step()
    for a, b in zip(f.face_velocities(), ref.u, strict=True):
        assert_close(a, b, np.abs(b).max(), 1e-3)
    assert_close(f.pressure(), ref.p, np.abs(ref.p).max(), 1e-3)
    for a, b in zip(f.state.face_porosity_prev, ref.eps_prev, strict=True):
        np.testing.assert_array_equal(a.numpy(), b.astype(np.float32))
    stats = f.stats()
    assert stats["solves"] == len(ref.iterations) == 6
    # a solve that ends at the tolerance may end one check (check_interval sweeps) apart
    assert abs(stats["total_iterations"] - sum(ref.iterations)) <= f.config.check_interval * 6
    assert stats["total_iterations"] > 0
