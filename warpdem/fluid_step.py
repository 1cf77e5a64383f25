"""The fluid step's launchers and the tables they take: the predictor (stage 6, kernels/fluid_advection.py)
and the HSMAC iteration (stage 7, kernels/hsmac.py), launched through :mod:`warpdem.ops`.

``solver`` is a :class:`warpdem.fluid.FluidSolver` (settings, set-up tables, one step's scratch),
``state`` the :class:`warpdem.model.FluidState` it advances; the kernels take flat views of the arrays
(``solver.flat_view``), the face fields as one argument each (``solver.face_field``).
"""

import numpy as np
import warp as wp

from . import ops
from .kernels.fluid_advection import predict_interior, predict_listed
from .kernels.fluid_bc import GHOST_REACH, GhostMaps, MacGrid, build_ghost_maps
from .kernels.hsmac import (
    hsmac_begin,
    hsmac_cell_jacobi,
    hsmac_cell_red_black,
    hsmac_check,
    hsmac_face_jacobi,
    hsmac_finish,
    hsmac_residual,
)
from .precision import real, vec3


# ---------------------------------------------------------------------- set-up tables
def make_ghost_maps(grid: MacGrid, device) -> GhostMaps:
    """The :class:`GhostMaps` of ``grid`` (built on ``device``, once)."""
    maps = GhostMaps()
    maps.span = max(grid.shape[0], grid.shape[1], grid.shape[2]) + 2 * int(GHOST_REACH) + 1
    maps.face_coord = wp.zeros(9 * maps.span, dtype=int, device=device)
    maps.face_scale = wp.zeros(9 * maps.span, dtype=real, device=device)
    maps.face_offset = wp.zeros(9 * maps.span, dtype=real, device=device)
    maps.cell_coord = wp.zeros(3 * maps.span, dtype=int, device=device)
    maps.cell_scale = wp.zeros(3 * maps.span, dtype=real, device=device)
    maps.cell_offset = wp.zeros(3 * maps.span, dtype=real, device=device)
    ops.launch(build_ghost_maps, dim=9 * maps.span, inputs=[grid, maps], device=device)
    return maps


def _is_free(kind_lo: str, kind_hi: str, n: int) -> np.ndarray:
    """Mask over the n + 1 face coordinates along their own axis: True where the face is free."""
    free = np.ones(n + 1, bool)
    free[0] = kind_lo in ("pressure", "periodic")
    free[n] = kind_hi in ("pressure", "periodic")
    return free


def free_boundary_faces(shape, kinds, use_interior: bool) -> np.ndarray:
    """(count, 4) int32 rows (component, i, j, k) of the free faces the listed (ghost) kernel takes.

    ``kinds``: the six boundary kind names ("no_slip", ..., "periodic") in face order 2 axis + side.
    With ``use_interior`` the faces whose stencil is inside (``stencil_inside`` of kernels/fluid_advection.py)
    are left to the interior kernel; otherwise every free face is listed.
    """
    rows = []
    for a in range(3):
        fshape = [shape[b] + (1 if b == a else 0) for b in range(3)]
        grids = np.meshgrid(*[np.arange(s) for s in fshape], indexing="ij")
        free = _is_free(kinds[2 * a], kinds[2 * a + 1], shape[a])[grids[a]]
        if use_interior:
            inside = np.ones(fshape, bool)
            for b in range(3):
                top = shape[b] - (2 if b == a else 3)
                inside &= (grids[b] >= 2) & (grids[b] <= top)
            free &= ~inside
        sel = np.nonzero(free)
        rows.append(np.stack([np.full(len(sel[0]), a), *sel], axis=1))
    return np.concatenate(rows).astype(np.int32)


def interior_face_count(shape) -> int:
    """Number of faces (all components) whose predictor stencil is inside the arrays."""
    total = 0
    for a in range(3):
        count = 1
        for b in range(3):
            top = shape[b] - (2 if b == a else 3)
            count *= max(top - 1, 0)
        total += count
    return total


# ---------------------------------------------------------------------- 6 predictor
def predict(solver, state, eps_old) -> None:
    """Launch the predictor of every free face of ``state`` into ``solver.velocity_star`` (held faces
    untouched).

    ``solver`` is a :class:`warpdem.fluid.FluidSolver`, ``state`` a :class:`warpdem.model.FluidState`;
    ``eps_old`` the (u, v, w) face porosities at the start of the step.
    """
    s, faces = solver, solver.face_field
    common = [
        s.config.viscosity,
        s.config.density,
        vec3(*s.config.body_force),
        s.dt,
        faces(state.face_velocity),
        faces(eps_old),
        faces(state.face_porosity),
        faces(s.face_source),
        s.flat_view(state.cell_p_rel),
        s.max_speed,
    ]
    outputs = [faces(s.velocity_star), s.max_speed_bits]
    if s.predict_box is not None:
        box = s.predict_box
        ops.launch(
            predict_interior,
            dim=(3 * box[0], box[1], box[2]),
            inputs=[s.mac_grid, s.ghost_maps, box[0], s.scheme_id, *common],
            outputs=outputs,
            device=s.device,
        )
    if s.predict_faces.shape[0] > 0:
        ops.launch(
            predict_listed,
            dim=s.predict_faces.shape[0],
            inputs=[s.mac_grid, s.ghost_maps, s.predict_faces, s.scheme_id, *common],
            outputs=outputs,
            device=s.device,
        )


# ---------------------------------------------------------------------- 7 HSMAC
def _cells(solver) -> int:
    nx, ny, nz = solver.cell_shape
    return nx * ny * nz


def _nodes(solver) -> int:
    nx, ny, nz = solver.cell_shape
    return (nx + 1) * (ny + 1) * (nz + 1)


def _sweep(solver, state) -> None:
    """One HSMAC sweep over every cell (2 launches: red then black, or the Jacobi cell and face passes)."""
    s, c, dev, flat = solver, solver.config, solver.device, solver.flat_view
    vel, eps = s.face_field(state.face_velocity), s.face_field(state.face_porosity)
    if s.red_black:
        nx, ny, nz = s.cell_shape
        for color in (0, 1):
            ops.launch(
                hsmac_cell_red_black,
                dim=((nx + 1) // 2) * ny * nz,
                inputs=[
                    s.mac_grid,
                    color,
                    s.relaxation,
                    c.density,
                    c.inverse_bulk_modulus,
                    s.dt,
                    eps,
                    flat(s.cell_source),
                ],
                outputs=[vel, flat(s.dp_step)],
                device=dev,
            )
        return
    ops.launch(
        hsmac_cell_jacobi,
        dim=_cells(s),
        inputs=[s.mac_grid, s.relaxation, c.density, c.inverse_bulk_modulus, s.dt, vel, eps, flat(s.cell_source)],
        outputs=[flat(s.dp_step), flat(s.dp_sweep)],
        device=dev,
    )
    ops.launch(
        hsmac_face_jacobi,
        dim=_nodes(s),
        inputs=[s.mac_grid, s.ghost_maps, c.density, s.dt, flat(s.dp_sweep)],
        outputs=[vel],
        device=dev,
    )


def _check(solver, sweeps: int) -> None:
    s = solver
    ops.launch(
        hsmac_check,
        dim=1,
        inputs=[s.tolerance, s.config.max_iterations, sweeps, s.residual_slots],
        outputs=[s.residual_scratch, s.solver_stats, s.solver_residuals, s.hsmac_condition],
        device=s.device,
    )


def measure_residual(solver, state) -> None:
    """max_c |R_c| / eps_c of ``state`` into ``solver.residual_scratch`` (float bits, per slot)."""
    s, c, flat = solver, solver.config, solver.flat_view
    ops.launch(
        hsmac_residual,
        dim=_cells(s),
        inputs=[
            s.mac_grid,
            s.residual_slots,
            c.density,
            c.inverse_bulk_modulus,
            s.dt,
            s.face_field(state.face_velocity),
            s.face_field(state.face_porosity),
            flat(s.cell_source),
            flat(s.dp_step),
        ],
        outputs=[s.residual_scratch],
        device=s.device,
    )


def _block(solver, state) -> None:
    for _ in range(solver.config.check_interval):
        _sweep(solver, state)
    measure_residual(solver, state)
    _check(solver, solver.config.check_interval)


def hsmac_solve(solver, state, commit_porosity: bool = False) -> None:
    """Take u* (``solver.velocity_star``) into ``state`` and sweep until max_c |R_c| / eps_c <= tolerance or
    max_iterations (checked every k sweeps on the device); then p += p - p^n and, with
    ``commit_porosity``, face_porosity_prev = face_porosity."""
    s, c, flat, faces = solver, solver.config, solver.flat_view, solver.face_field
    ops.launch(
        hsmac_begin,
        dim=_nodes(s),
        inputs=[s.mac_grid, s.residual_slots, c.density, c.inverse_bulk_modulus, s.dt, faces(s.velocity_star)]
        + [faces(state.face_porosity), flat(s.cell_source)],
        outputs=[faces(state.face_velocity), flat(s.dp_step), s.residual_scratch, s.solver_stats],
        device=s.device,
    )
    _check(s, 0)
    ops.capture_while(s.hsmac_condition, lambda: _block(s, state))
    ops.launch(
        hsmac_finish,
        dim=_nodes(s),
        inputs=[s.mac_grid, int(commit_porosity), flat(s.dp_step), faces(state.face_porosity)],
        outputs=[flat(state.cell_p_rel), faces(state.face_porosity_prev)],
        device=s.device,
    )


def hsmac_sweep(solver, state) -> None:
    """One sweep on its own (benchmarks)."""
    _sweep(solver, state)
