# ruff: noqa: UP018  (the reference kernels keep their Warp-typed literals verbatim)
"""Fast paths of the fluid kernels against the generic boundary-ghost code they replaced.

The reference below is the previous implementation, verbatim but for the ``ref_`` prefix: every
face value through :func:`ghost_face` (a loop over the three axes), the axis a run-time value,
three predictor launches and three copies, float ``atomic_max``.  On a grid with every boundary
type (no-slip, free-slip, moving/inflow, pressure outlet, periodic) the new kernels -- interior
fast path plus one-axis ghosts, fused launches, integer maxima -- must give the same numbers: bit
for bit on the CPU (same operations in the same order; Warp fuses no multiply-adds there), to
float32 round-off on CUDA (where the compiler contracts multiply-adds differently per kernel).
"""

import numpy as np
import pytest
import warp as wp

from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid, FluidSolver
from warpdem.kernels.fluid_advection import SCHEME_TVD, predict
from warpdem.kernels.fluid_bc import (
    BC_PERIODIC,
    MacGrid,
    cell_increment,
    cell_pressure,
    component,
    face_flux,
    face_is_free,
    face_pressure_weight,
    face_velocity,
    ghost_face,
    unit,
)
from warpdem.kernels.hsmac import (
    NONFINITE_RESIDUAL,
    RES_LAST,
    RES_WORST,
    STAT_LAST_ITERATIONS,
    STAT_MAX_ITERATIONS,
    STAT_NONFINITE,
    STAT_NOT_CONVERGED,
    STAT_SOLVES,
    STAT_TOTAL_ITERATIONS,
    hsmac_sweep,
    measure_residual,
)

wp.set_module_options({"enable_backward": False})


# ---------------------------------------------------------------------- reference (previous) kernels
@wp.func
def ref_limited_face_value(center: float, upwind: float, downwind: float, scheme: int):
    """Transported value at a flux face from the upwind-side stencil (upwind or van Leer TVD)."""
    if scheme == SCHEME_TVD:
        a = center - upwind
        b = downwind - center
        if a * b > 0.0:
            return center + a * b / (a + b)
    return center


@wp.func
def ref_upwind_flux(q: float, u_lo2: float, u_lo: float, u_hi: float, u_hi2: float, scheme: int):
    """q u_f through the side between faces lo and hi, u_f reconstructed from the upwind side."""
    if q >= 0.0:
        return q * ref_limited_face_value(u_lo, u_lo2, u_hi, scheme)
    return q * ref_limited_face_value(u_hi, u_hi2, u_lo, scheme)


@wp.func
def ref_face_state(
    grid: MacGrid,
    u: wp.array3d(dtype=float),
    v: wp.array3d(dtype=float),
    w: wp.array3d(dtype=float),
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    comp: int,
    idx: wp.vec3i,
):
    """(u, q = eps u) of component ``comp`` at face ``idx``, ghosts resolved once for both."""
    m, scale, offset = ghost_face(grid, comp, idx)
    vel = scale * component(u, v, w, comp, m) + offset
    return vel, component(eps_u, eps_v, eps_w, comp, m) * vel


@wp.func
def ref_momentum_rhs(
    grid: MacGrid,
    u: wp.array3d(dtype=float),
    v: wp.array3d(dtype=float),
    w: wp.array3d(dtype=float),
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    a: int,
    idx: wp.vec3i,
    scheme: int,
    viscosity: float,
):
    """- sum_b d/dx_b (q_b u_a) + nu sum_b d/dx_b (d q_b/dx_a + d q_a/dx_b) at a-face ``idx`` [m/s^2].

    Per direction b the stencil is gathered once: u_a, q_a at idx + m e_b (m = -2..2) and, for
    b != a, the transverse q_b on the four b-faces around the two b-edges of the face, which
    serve both the advecting velocity of the edge fluxes and the shear stress.
    """
    ea = unit(a)
    inv_a = grid.inv_spacing[a]
    u0, q0 = ref_face_state(grid, u, v, w, eps_u, eps_v, eps_w, a, idx)
    rhs = float(0.0)
    for b in range(3):
        eb = unit(b)
        inv_b = grid.inv_spacing[b]
        u_m2 = face_velocity(grid, u, v, w, a, idx - eb - eb)
        u_m1, q_m1 = ref_face_state(grid, u, v, w, eps_u, eps_v, eps_w, a, idx - eb)
        u_p1, q_p1 = ref_face_state(grid, u, v, w, eps_u, eps_v, eps_w, a, idx + eb)
        u_p2 = face_velocity(grid, u, v, w, a, idx + eb + eb)
        q_hi = float(0.0)
        q_lo = float(0.0)
        stress = float(0.0)
        if b == a:
            # advecting velocity at the cell centres on either side; normal stress 2 nu d/dx (d q_a/dx)
            q_hi = 0.5 * (q0 + q_p1)
            q_lo = 0.5 * (q_m1 + q0)
            stress = 2.0 * (q_p1 - 2.0 * q0 + q_m1) * inv_a * inv_a
        else:
            # q_b on the b-faces at the edges (hi: idx + e_b side, lo: idx side), cells idx - e_a and idx
            b_hi_l = face_flux(grid, u, v, w, eps_u, eps_v, eps_w, b, idx + eb - ea)
            b_hi_r = face_flux(grid, u, v, w, eps_u, eps_v, eps_w, b, idx + eb)
            b_lo_l = face_flux(grid, u, v, w, eps_u, eps_v, eps_w, b, idx - ea)
            b_lo_r = face_flux(grid, u, v, w, eps_u, eps_v, eps_w, b, idx)
            q_hi = 0.5 * (b_hi_l + b_hi_r)
            q_lo = 0.5 * (b_lo_l + b_lo_r)
            tau_hi = (b_hi_r - b_hi_l) * inv_a + (q_p1 - q0) * inv_b
            tau_lo = (b_lo_r - b_lo_l) * inv_a + (q0 - q_m1) * inv_b
            stress = (tau_hi - tau_lo) * inv_b
        f_hi = ref_upwind_flux(q_hi, u_m1, u0, u_p1, u_p2, scheme)
        f_lo = ref_upwind_flux(q_lo, u_m2, u_m1, u0, u_p1, scheme)
        rhs += viscosity * stress - (f_hi - f_lo) * inv_b
    return rhs


@wp.kernel
def ref_predict_face_velocity(
    # Model:
    grid: MacGrid,
    axis: int,
    scheme: int,
    viscosity: float,
    density: float,
    body_force: float,
    dt_in: wp.array(dtype=float),
    # State in:
    u_in: wp.array3d(dtype=float),
    v_in: wp.array3d(dtype=float),
    w_in: wp.array3d(dtype=float),
    eps_u_old: wp.array3d(dtype=float),
    eps_v_old: wp.array3d(dtype=float),
    eps_w_old: wp.array3d(dtype=float),
    eps_new: wp.array3d(dtype=float),
    source_in: wp.array3d(dtype=float),
    p_in: wp.array3d(dtype=float),
    # Out:
    velocity_out: wp.array3d(dtype=float),
    max_speed_out: wp.array(dtype=float),
):
    """u_a* on every face of component ``axis`` (module docstring); held faces are copied."""
    i, j, k = wp.tid()
    idx = wp.vec3i(i, j, k)
    u0 = component(u_in, v_in, w_in, axis, idx)
    if not face_is_free(grid, axis, idx):
        velocity_out[i, j, k] = u0
        return
    speed = wp.abs(u0)
    if speed > max_speed_out[axis]:
        wp.atomic_max(max_speed_out, axis, speed)
    dt = dt_in[0]
    rhs = ref_momentum_rhs(grid, u_in, v_in, w_in, eps_u_old, eps_v_old, eps_w_old, axis, idx, scheme, viscosity)
    # pressure gradient (relative pressure) and body force, with the new face porosity
    eps1 = eps_new[i, j, k]
    ea = unit(axis)
    dpdx = (cell_pressure(grid, p_in, idx) - cell_pressure(grid, p_in, idx - ea)) * grid.inv_spacing[axis]
    q0 = component(eps_u_old, eps_v_old, eps_w_old, axis, idx) * u0
    q1 = q0 + dt * (rhs + eps1 * (body_force - dpdx / density) + source_in[i, j, k])
    u1 = float(0.0)
    if eps1 > 1.0e-6:
        u1 = q1 / eps1
    velocity_out[i, j, k] = u1


@wp.func
def ref_continuity_residual(
    grid: MacGrid,
    inv_bulk: float,
    dt: float,
    u: wp.array3d(dtype=float),
    v: wp.array3d(dtype=float),
    w: wp.array3d(dtype=float),
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    cell_source: wp.array3d(dtype=float),
    dp_step: wp.array3d(dtype=float),
    idx: wp.vec3i,
):
    """R_c = (1/K) (p - p^n)/dt + D(eps u) - s  [1/s] of cell ``idx``."""
    div = float(0.0)
    for a in range(3):
        hi = idx + unit(a)
        flux_hi = component(eps_u, eps_v, eps_w, a, hi) * component(u, v, w, a, hi)
        flux_lo = component(eps_u, eps_v, eps_w, a, idx) * component(u, v, w, a, idx)
        div += (flux_hi - flux_lo) * grid.inv_spacing[a]
    return inv_bulk * dp_step[idx[0], idx[1], idx[2]] / dt + div - cell_source[idx[0], idx[1], idx[2]]


@wp.func
def ref_continuity_diagonal(
    grid: MacGrid,
    inv_bulk: float,
    density: float,
    dt: float,
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    idx: wp.vec3i,
):
    """(dR/dp [1/(Pa s)], eps_c the pressure-weighted mean porosity of the free faces) of cell ``idx``."""
    flow = float(0.0)
    flow_open = float(0.0)
    for a in range(3):
        hi = idx + unit(a)
        c = dt / density * grid.inv_spacing[a] * grid.inv_spacing[a]
        w_lo = face_pressure_weight(grid, a, idx[a])
        w_hi = face_pressure_weight(grid, a, idx[a] + 1)
        flow += c * (w_lo * component(eps_u, eps_v, eps_w, a, idx) + w_hi * component(eps_u, eps_v, eps_w, a, hi))
        flow_open += c * (w_lo + w_hi)
    eps_mean = float(1.0)
    if flow_open > 0.0:
        eps_mean = flow / flow_open
    return inv_bulk / dt + flow, eps_mean


@wp.func
def ref_pressure_correction(residual: float, diagonal: float, relaxation: float):
    """dp = -omega R / (dR/dp), zero for a cell that no pressure can change."""
    if diagonal > 0.0:
        return -relaxation * residual / diagonal
    return 0.0


@wp.func
def ref_add_to_component(
    u: wp.array3d(dtype=float),
    v: wp.array3d(dtype=float),
    w: wp.array3d(dtype=float),
    comp: int,
    m: wp.vec3i,
    value: float,
):
    """component(comp)[m] += value (a plain read--modify--write: callers guarantee exclusive faces)."""
    if comp == 0:
        u[m[0], m[1], m[2]] = u[m[0], m[1], m[2]] + value
    elif comp == 1:
        v[m[0], m[1], m[2]] = v[m[0], m[1], m[2]] + value
    else:
        w[m[0], m[1], m[2]] = w[m[0], m[1], m[2]] + value


@wp.kernel
def ref_hsmac_begin(
    # Out:
    dp_step_out: wp.array3d(dtype=float),
    residual_out: wp.array(dtype=float),
    stats_out: wp.array(dtype=int),
):
    """Start a solve: p - p^n = 0 in every cell, residual accumulator and sweep count reset."""
    i, j, k = wp.tid()
    dp_step_out[i, j, k] = 0.0
    if i == 0 and j == 0 and k == 0:
        residual_out[0] = 0.0
        stats_out[STAT_LAST_ITERATIONS] = 0


@wp.kernel
def ref_hsmac_cell_jacobi(
    # Model:
    grid: MacGrid,
    relaxation: float,
    density: float,
    inv_bulk: float,
    dt_in: wp.array(dtype=float),
    # State in:
    u_in: wp.array3d(dtype=float),
    v_in: wp.array3d(dtype=float),
    w_in: wp.array3d(dtype=float),
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    cell_source: wp.array3d(dtype=float),
    # Out:
    dp_step: wp.array3d(dtype=float),
    dp_out: wp.array3d(dtype=float),
):
    """Jacobi pass 1: dp_c = -omega R_c / (dR_c/dp_c) of every cell from the same velocities."""
    i, j, k = wp.tid()
    idx = wp.vec3i(i, j, k)
    dt = dt_in[0]
    r = ref_continuity_residual(grid, inv_bulk, dt, u_in, v_in, w_in, eps_u, eps_v, eps_w, cell_source, dp_step, idx)
    diagonal, eps_mean = ref_continuity_diagonal(grid, inv_bulk, density, dt, eps_u, eps_v, eps_w, idx)
    dp = ref_pressure_correction(r, diagonal, relaxation)
    dp_step[i, j, k] = dp_step[i, j, k] + dp
    dp_out[i, j, k] = dp


@wp.kernel
def ref_hsmac_face_jacobi(
    # Model:
    grid: MacGrid,
    axis: int,
    density: float,
    dt_in: wp.array(dtype=float),
    # State in:
    dp_in: wp.array3d(dtype=float),
    # Out:
    velocity: wp.array3d(dtype=float),
):
    """Jacobi pass 2: u += dt (dp_lo - dp_hi) / (rho_f dx_a) on every free face of component ``axis``."""
    i, j, k = wp.tid()
    idx = wp.vec3i(i, j, k)
    if face_pressure_weight(grid, axis, idx[axis]) == 0.0:
        return
    dp_lo = cell_increment(grid, dp_in, idx - unit(axis))
    dp_hi = cell_increment(grid, dp_in, idx)
    velocity[i, j, k] = velocity[i, j, k] + dt_in[0] / density * grid.inv_spacing[axis] * (dp_lo - dp_hi)


@wp.kernel
def ref_hsmac_cell_red_black(
    # Model:
    grid: MacGrid,
    color: int,
    relaxation: float,
    density: float,
    inv_bulk: float,
    dt_in: wp.array(dtype=float),
    # State in:
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    cell_source: wp.array3d(dtype=float),
    # Out:
    u: wp.array3d(dtype=float),
    v: wp.array3d(dtype=float),
    w: wp.array3d(dtype=float),
    dp_step: wp.array3d(dtype=float),
):
    """One colour of a red--black sweep: cells with (i + j + k) % 2 == color correct p and their faces.

    Launched over (ceil(n_x / 2), n_y, n_z); thread (h, j, k) takes i = 2 h + (j + k + color) % 2.
    """
    h, j, k = wp.tid()
    i = 2 * h + (j + k + color) % 2
    if i >= grid.shape[0]:
        return
    idx = wp.vec3i(i, j, k)
    dt = dt_in[0]
    r = ref_continuity_residual(grid, inv_bulk, dt, u, v, w, eps_u, eps_v, eps_w, cell_source, dp_step, idx)
    diagonal, eps_mean = ref_continuity_diagonal(grid, inv_bulk, density, dt, eps_u, eps_v, eps_w, idx)
    dp = ref_pressure_correction(r, diagonal, relaxation)
    dp_step[i, j, k] = dp_step[i, j, k] + dp
    for a in range(3):
        n = grid.shape[a]
        du = dt / density * grid.inv_spacing[a] * dp
        lo = idx
        hi = idx + unit(a)
        w_lo = face_pressure_weight(grid, a, lo[a])
        w_hi = face_pressure_weight(grid, a, hi[a])
        if w_lo > 0.0:
            ref_add_to_component(u, v, w, a, lo, -w_lo * du)
            if lo[a] == 0 and grid.bc_type[2 * a] == BC_PERIODIC:
                twin = wp.vec3i(lo[0], lo[1], lo[2])
                twin[a] = n
                ref_add_to_component(u, v, w, a, twin, -w_lo * du)
        if w_hi > 0.0:
            ref_add_to_component(u, v, w, a, hi, w_hi * du)
            if hi[a] == n and grid.bc_type[2 * a + 1] == BC_PERIODIC:
                twin = wp.vec3i(hi[0], hi[1], hi[2])
                twin[a] = 0
                ref_add_to_component(u, v, w, a, twin, w_hi * du)


@wp.kernel
def ref_hsmac_residual(
    # Model:
    grid: MacGrid,
    density: float,
    inv_bulk: float,
    dt_in: wp.array(dtype=float),
    # State in:
    u_in: wp.array3d(dtype=float),
    v_in: wp.array3d(dtype=float),
    w_in: wp.array3d(dtype=float),
    eps_u: wp.array3d(dtype=float),
    eps_v: wp.array3d(dtype=float),
    eps_w: wp.array3d(dtype=float),
    cell_source: wp.array3d(dtype=float),
    dp_step: wp.array3d(dtype=float),
    # Out:
    residual_out: wp.array(dtype=float),
):
    """residual = max_c |R_c| / eps_c (non-finite values count as NONFINITE_RESIDUAL)."""
    i, j, k = wp.tid()
    idx = wp.vec3i(i, j, k)
    dt = dt_in[0]
    r = ref_continuity_residual(grid, inv_bulk, dt, u_in, v_in, w_in, eps_u, eps_v, eps_w, cell_source, dp_step, idx)
    diagonal, eps_mean = ref_continuity_diagonal(grid, inv_bulk, density, dt, eps_u, eps_v, eps_w, idx)
    value = wp.abs(r) / wp.max(eps_mean, 1.0e-6)
    if not wp.isfinite(value):
        value = NONFINITE_RESIDUAL
    value = wp.min(value, NONFINITE_RESIDUAL)
    if value > residual_out[0]:
        wp.atomic_max(residual_out, 0, value)


@wp.kernel
def ref_hsmac_check(
    # Model:
    tolerance: float,
    max_iterations: int,
    sweeps: int,
    # Out:
    residual: wp.array(dtype=float),
    stats_out: wp.array(dtype=int),
    residuals_out: wp.array(dtype=float),
    condition_out: wp.array(dtype=int),
):
    """After ``sweeps`` more sweeps: go on (condition 1) unless converged, out of sweeps or non-finite."""
    iterations = stats_out[STAT_LAST_ITERATIONS] + sweeps
    stats_out[STAT_LAST_ITERATIONS] = iterations
    r = residual[0]
    residual[0] = 0.0
    residuals_out[RES_LAST] = r
    go = int(1)
    if r <= tolerance:
        go = 0
    elif r >= NONFINITE_RESIDUAL:
        go = 0
        stats_out[STAT_NONFINITE] = stats_out[STAT_NONFINITE] + 1
    elif iterations >= max_iterations:
        go = 0
        stats_out[STAT_NOT_CONVERGED] = stats_out[STAT_NOT_CONVERGED] + 1
    if go == 0:
        stats_out[STAT_SOLVES] = stats_out[STAT_SOLVES] + 1
        stats_out[STAT_TOTAL_ITERATIONS] = stats_out[STAT_TOTAL_ITERATIONS] + iterations
        stats_out[STAT_MAX_ITERATIONS] = wp.max(stats_out[STAT_MAX_ITERATIONS], iterations)
        residuals_out[RES_WORST] = wp.max(residuals_out[RES_WORST], r)
    condition_out[0] = go


@wp.kernel
def ref_hsmac_finish(
    # State in:
    dp_step: wp.array3d(dtype=float),
    # Out:
    p_out: wp.array3d(dtype=float),
):
    """p^{n+1} = p^n + (accumulated increment of the solve)."""
    i, j, k = wp.tid()
    p_out[i, j, k] = p_out[i, j, k] + dp_step[i, j, k]


# ---------------------------------------------------------------------- reference launch sequence
def ref_predict(f: FluidSolver, eps_old, out) -> None:
    c = f.config
    for axis in range(3):
        wp.launch(
            ref_predict_face_velocity,
            dim=out[axis].shape,
            inputs=[f.mac_grid, axis, f.scheme_id, c.viscosity, c.density, c.body_force[axis], f.dt]
            + [*f.face_velocity, *eps_old, f.face_porosity[axis], f.face_source[axis], f.cell_p],
            outputs=[out[axis], f.max_speed],
            device=f.device,
        )


def ref_sweep(f: FluidSolver) -> None:
    c, vel, eps = f.config, f.face_velocity, f.face_porosity
    if f.red_black:
        nx, ny, nz = f.cell_shape
        for color in (0, 1):
            wp.launch(
                ref_hsmac_cell_red_black,
                dim=((nx + 1) // 2, ny, nz),
                inputs=[f.mac_grid, color, f.relaxation, c.density, c.inverse_bulk_modulus, f.dt, *eps, f.cell_source],
                outputs=[*vel, f.dp_step],
                device=f.device,
            )
        return
    wp.launch(
        ref_hsmac_cell_jacobi,
        dim=f.cell_shape,
        inputs=[f.mac_grid, f.relaxation, c.density, c.inverse_bulk_modulus, f.dt, *vel, *eps, f.cell_source],
        outputs=[f.dp_step, f.dp_sweep],
        device=f.device,
    )
    for axis in range(3):
        wp.launch(
            ref_hsmac_face_jacobi,
            dim=vel[axis].shape,
            inputs=[f.mac_grid, axis, c.density, f.dt, f.dp_sweep],
            outputs=[vel[axis]],
            device=f.device,
        )


def ref_residual(f: FluidSolver, scratch) -> None:
    c = f.config
    wp.launch(
        ref_hsmac_residual,
        dim=f.cell_shape,
        inputs=[f.mac_grid, c.density, c.inverse_bulk_modulus, f.dt, *f.face_velocity, *f.face_porosity]
        + [f.cell_source, f.dp_step],
        outputs=[scratch],
        device=f.device,
    )


def ref_measure(f: FluidSolver, scratch, sweeps: int) -> None:
    ref_residual(f, scratch)
    wp.launch(
        ref_hsmac_check,
        dim=1,
        inputs=[f.tolerance, f.config.max_iterations, sweeps],
        outputs=[scratch, f.solver_stats, f.solver_residuals, f.hsmac_condition],
        device=f.device,
    )


def ref_block(f: FluidSolver, scratch) -> None:
    for _ in range(f.config.check_interval):
        ref_sweep(f)
    ref_measure(f, scratch, f.config.check_interval)


def ref_step(f: FluidSolver, scratch) -> None:
    """FluidSolver.step as it was: 3 predictor launches, 3 copies, begin, measure, sweeps, finish, 3 copies."""
    for sub in range(f.substeps):
        eps_old = f.face_porosity_prev if sub == 0 else f.face_porosity
        ref_predict(f, eps_old, f.velocity_star)
        for axis in range(3):
            wp.copy(f.face_velocity[axis], f.velocity_star[axis])
        wp.launch(ref_hsmac_begin, dim=f.cell_shape, outputs=[f.dp_step, scratch, f.solver_stats], device=f.device)
        ref_measure(f, scratch, 0)
        wp.capture_while(f.hsmac_condition, lambda: ref_block(f, scratch))
        wp.launch(ref_hsmac_finish, dim=f.cell_shape, inputs=[f.dp_step], outputs=[f.cell_p], device=f.device)
    for axis in range(3):
        wp.copy(f.face_porosity_prev[axis], f.face_porosity[axis])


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
        f.face_porosity_prev[a].assign(rng.uniform(0.3, 1.0, f.face_shapes[a]).astype(np.float32))
        f.face_source[a].assign(rng.uniform(-0.5, 0.5, f.face_shapes[a]).astype(np.float32))
    f.set_pressure(rng.uniform(-3.0, 3.0, shape))
    f.set_volume_source(rng.uniform(-0.2, 0.2, shape))
    return f


def assert_same(device, new, ref, scale=1.0, rtol=1e-5) -> None:
    """Bitwise on the CPU; on CUDA to ``rtol`` and ``rtol / 10`` of ``scale`` (float32 round-off of one kernel
    pass: 1e-5; after whole solves, whose sweep counts may then differ by a check, the HSMAC tolerance: 1e-3)."""
    if wp.get_device(device).is_cpu:
        np.testing.assert_array_equal(new, ref)
    else:
        np.testing.assert_allclose(new, ref, rtol=rtol, atol=0.1 * rtol * scale)


def free_mask(f: FluidSolver, axis: int) -> np.ndarray:
    n = f.grid.shape[axis]
    mask = np.ones(n + 1, bool)
    for side, pos in ((0, 0), (1, n)):
        mask[pos] = f.config.boundary(("x-", "x+", "y-", "y+", "z-", "z+")[2 * axis + side]).kind in (
            "pressure",
            "periodic",
        )
    shape = [1, 1, 1]
    shape[axis] = n + 1
    return np.broadcast_to(mask.reshape(shape), f.face_shapes[axis])


# ---------------------------------------------------------------------- tests
@pytest.mark.parametrize("case", list(BOUNDARY_SETS))
@pytest.mark.parametrize("advection", ["tvd", "upwind"])
@pytest.mark.parametrize("use_interior", [True, False])
def test_predictor_matches_generic(device, case, advection, use_interior):
    """u* of every free face, interior fast path plus listed ghost path (or the ghost path alone), equals the
    generic predictor; held faces are not written (poisoned with NaN beforehand); max |u| is the same."""
    f = make_solver(device, case, advection=advection)
    assert f.mac_grid.inert_axes[1] == INERT_Y[case]
    f._setup_predictor_launches(use_interior)
    if not case.startswith("slab"):
        assert (f.predict_box is not None) == use_interior
    for a in range(3):
        f.velocity_star[a].fill_(float("nan"))
    predict(f, f.face_porosity_prev)
    new = [a.numpy().copy() for a in f.velocity_star]
    speed = f.max_speed.numpy().copy()
    f.max_speed.zero_()
    ref_out = [wp.empty_like(a) for a in f.velocity_star]
    ref_predict(f, f.face_porosity_prev, ref_out)
    for a in range(3):
        mask = free_mask(f, a)
        assert np.all(np.isfinite(new[a][mask])) and np.all(np.isnan(new[a][~mask]))
        assert_same(device, new[a][mask], ref_out[a].numpy()[mask], np.abs(ref_out[a].numpy()).max())
    assert_same(device, speed, f.max_speed.numpy())
    assert speed.max() > 0.5


@pytest.mark.parametrize("case", list(BOUNDARY_SETS))
@pytest.mark.parametrize("sweep", ["red_black", "jacobi"])
def test_sweep_and_residual_match_generic(device, case, sweep):
    """One HSMAC sweep (fused Jacobi face pass, inlined red-black) and the residual maximum from a random state
    with p - p^n != 0 equal the generic kernels."""
    if sweep == "red_black" and case == "periodic_y":
        shape = BOUNDARY_SETS[case][0]
        assert shape[1] % 2 == 0
    new, ref = make_solver(device, case, sweep), make_solver(device, case, sweep)
    rng = np.random.default_rng(4)
    dp = rng.uniform(-0.1, 0.1, new.cell_shape).astype(np.float32)
    for f in (new, ref):
        f.dp_step.assign(dp)
    hsmac_sweep(new)
    ref_sweep(ref)
    for a, b in zip(new.face_velocities(), ref.face_velocities(), strict=True):
        assert_same(device, a, b)
    assert_same(device, new.dp_step.numpy(), ref.dp_step.numpy(), np.abs(dp).max())
    scratch = wp.zeros(1, dtype=float, device=device)
    ref_residual(ref, scratch)
    measure_residual(new)
    assert_same(device, new.residual_scratch.numpy().view(np.float32).max(keepdims=True), scratch.numpy())
    assert scratch.numpy()[0] > 0.0


@pytest.mark.parametrize("case", list(BOUNDARY_SETS))
@pytest.mark.parametrize("sweep", ["red_black", "jacobi"])
def test_step_matches_generic(device, case, sweep):
    """Three fluid steps of two substeps each (the porosity change and the coupling source active), captured in a
    graph: velocities, pressure, previous porosities, sweep counts and residual statistics equal the old sequence."""
    new = make_solver(device, case, sweep, substeps=2, seed=2)
    ref = make_solver(device, case, sweep, substeps=2, seed=2)
    assert new.substeps == 2
    scratch = wp.zeros(1, dtype=float, device=device)
    with wp.ScopedCapture(device=device) as capture_new:
        new.step()
    with wp.ScopedCapture(device=device) as capture_ref:
        ref_step(ref, scratch)
    for _ in range(3):
        wp.capture_launch(capture_new.graph)
        wp.capture_launch(capture_ref.graph)
    for a, b in zip(new.face_velocities(), ref.face_velocities(), strict=True):
        assert_same(device, a, b, np.abs(b).max(), rtol=1e-3)
    assert_same(device, new.pressure(), ref.pressure(), np.abs(ref.pressure()).max(), rtol=1e-3)
    for a, b in zip(new.face_porosity_prev, ref.face_porosity_prev, strict=True):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    if wp.get_device(device).is_cpu:
        np.testing.assert_array_equal(new.solver_stats.numpy(), ref.solver_stats.numpy())
        np.testing.assert_array_equal(new.solver_residuals.numpy(), ref.solver_residuals.numpy())
    assert_same(device, new.max_speed.numpy(), ref.max_speed.numpy())
    stats = new.stats()
    assert stats["solves"] == 6 and stats["total_iterations"] > 0
