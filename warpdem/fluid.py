"""The fluid engine: porosity-weighted Navier--Stokes on a 3-D MAC grid with HSMAC pressure coupling.

Model (docs/model.md, "Fluid"), for the interstitial velocity
u, face porosity eps, superficial velocity eps u and the pressure p *relative
to the frame-hydrostatic pressure* rho_f (g + a(t)) . (x - x_ref):

    d(eps u)/dt + div(eps u u) = -(eps/rho_f) grad p + viscous terms (seed pattern)
                                 + eps f + S                              (momentum, per face)
    (1/K) dp/dt + div(eps u) = s                                          (continuity, per cell)

f is an explicit body force [m/s^2] (``FluidConfig.body_force``; zero by
default: gravity and the frame acceleration are absorbed in the hydrostatic
reference and never enter), S the coupling source per face [m/s^2], s the
volume source per cell [1/s], 1/K the storage compressibility [1/Pa].

The pressure term is the gradient form -(eps_f/rho_f) grad p on each face (eps_f the face
porosity), i.e. the seed's -(1/rho_f) grad(eps p) with its p grad(eps) part counted in the
interphase force.  With the same face weighting on the explicit body force, a fluid at rest is
an exact discrete equilibrium for any porosity field; solving for the total pressure would put
the hydrostatic part into p grad(eps) and drive spurious currents wherever eps varies.

One fluid step (:meth:`FluidSolver.step`) = explicit predictor
(:mod:`warpdem.kernels.fluid_advection`) + HSMAC sweeps until continuity holds
(:mod:`warpdem.kernels.hsmac`), launches only, graph-capturable.  Boundary
conditions and ghost cells: :mod:`warpdem.kernels.fluid_bc`.

Array layout (device arrays, the build's real type, shapes with n = (nx, ny, nz) cells):
    face_velocity u (nx+1, ny, nz), v (nx, ny+1, nz), w (nx, ny, nz+1)    [m/s]
    cell_p_rel, cell_porosity, cell_source  (nx, ny, nz)                      [Pa], [-], [1/s]
Index (i, j, k) of the u faces is the face at x = x0 + i dx between cells i-1
and i, at the cell centres y = y0 + (j + 1/2) dy, z = z0 + (k + 1/2) dz.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from types import SimpleNamespace

import numpy as np
import warp as wp

from . import fluid_config, ops
from .errors import ConfigError, SimulationError, check_vec3
from .fluid_config import (  # noqa: F401 - re-exported
    ADVECTION_SCHEMES,
    BOUNDARY_KINDS,
    FACE_NAMES,
    SWEEP_ORDERS,
    FluidBoundary,
    FluidConfig,
    FluidGrid,
    FluidTimeStep,
    stable_time_step,
    time_step_report,
    velocity_scale,
)
from .fluid_step import (
    FluidModel,
    FluidWork,
    advance,
    free_boundary_faces,
    interior_face_count,
    make_ghost_maps,
)
from .frames import host
from .kernels.fluid_advection import INTERIOR_LAUNCH_FRACTION
from .kernels.fluid_bc import BC_FREE_SLIP, BC_PERIODIC, BC_PRESSURE, BC_VELOCITY, MacGrid, mat33i, mat63, vec6, vec6i
from .kernels.hsmac import (
    RES_LAST,
    RES_WORST,
    RESIDUAL_SLOT_STRIDE,
    RESIDUAL_SLOTS,
    STAT_LAST_ITERATIONS,
    STAT_MAX_ITERATIONS,
    STAT_NONFINITE,
    STAT_NOT_CONVERGED,
    STAT_SOLVES,
    STAT_TOTAL_ITERATIONS,
)
from .model import FluidState
from .precision import np_real, real, vec3

log = logging.getLogger("warpdem")

_BC_ID = {
    "no_slip": int(BC_VELOCITY),
    "velocity": int(BC_VELOCITY),
    "free_slip": int(BC_FREE_SLIP),
    "pressure": int(BC_PRESSURE),
    "periodic": int(BC_PERIODIC),
}


# ---------------------------------------------------------------------- solver
class FluidSolver:
    """Sets up and advances the fluid of a :class:`FluidGrid`: its :class:`~warpdem.fluid_step.FluidModel`
    (:attr:`model`, the grid's tables and settings), :class:`~warpdem.model.FluidState` (:attr:`state`,
    what evolves, the HSMAC statistics included) and :class:`~warpdem.fluid_step.FluidWork` (:attr:`work`,
    one step's scratch and the coupling's sources).  :meth:`step` runs the fluid stages of the step
    (warpdem/fluid_step.py: launches only, graph-capturable); the host set-up and read-back methods act
    on :attr:`state`.  A Simulation's step runs the same stages on its own Model, State and Work, whose
    fluid parts are these.
    """

    def __init__(self, grid: FluidGrid, config: FluidConfig | None = None, device=None, dt: float | None = None):
        if not isinstance(grid, FluidGrid):
            raise ConfigError(f"grid must be a warpdem.fluid.FluidGrid, got {type(grid).__name__}")
        config = FluidConfig() if config is None else config
        if not isinstance(config, FluidConfig):
            raise ConfigError(f"config must be a warpdem.fluid.FluidConfig, got {type(config).__name__}")
        self.grid, self.config = grid, config
        self.device = wp.get_device(device)
        self._bcs = [config.boundary(name) for name in FACE_NAMES]
        self._validate()

        nx, ny, nz = grid.shape
        dev = self.device
        #: the fluid's evolving arrays (a Simulation's State holds this record as ``State.fluid``)
        self.state = FluidState.start((nx, ny, nz), dev)
        shapes = tuple(tuple(a.shape) for a in self.state.face_velocity)
        mac = MacGrid()
        mac.shape = wp.vec3i(*grid.shape)
        mac.spacing = vec3(*grid.spacing)
        mac.inv_spacing = vec3(*[1.0 / h for h in grid.spacing])
        mac.bc_type = vec6i(*[_BC_ID[b.kind] for b in self._bcs])
        mac.bc_velocity = mat63(*[c for b in self._bcs for c in b.velocity])
        mac.bc_pressure = vec6(*[b.pressure for b in self._bcs])
        mac.face_strides = mat33i(*[st for s in shapes for st in (s[1] * s[2], s[2], 1)])
        mac.cell_strides = wp.vec3i(ny * nz, nz, 1)
        mac.inert_axes = wp.vec3i(*[int(self.inert_axis(a)) for a in range(3)])
        #: U [m/s]: FluidConfig.velocity_scale, or the largest prescribed boundary speed
        self.velocity_scale = velocity_scale(config)
        spacing = [h for h, n in zip(grid.spacing, grid.shape, strict=True) if n > 1] or list(grid.spacing)
        #: the length h of the relative tolerance [m]
        self.tolerance_length = min(spacing)
        tolerance = max(config.tolerance_abs, config.tolerance_rel * self.velocity_scale / self.tolerance_length)
        if tolerance <= 0.0:
            raise ConfigError(
                "HSMAC tolerance is 0: set FluidConfig.tolerance_abs > 0, or a velocity scale "
                f"(FluidConfig.velocity_scale = {config.velocity_scale!r}, no moving boundary) with tolerance_rel > 0"
            )
        self.model = FluidModel(
            grid=grid,
            config=config,
            device=dev,
            cell_shape=(nx, ny, nz),
            face_shapes=shapes,
            mac_grid=mac,
            #: one-axis ghost tables of the boundary paths (kernels/fluid_bc.py)
            ghost_maps=make_ghost_maps(mac, dev),
            predict_box=None,
            predict_faces=None,
            scheme_id=ADVECTION_SCHEMES[config.advection],
            red_black=config.sweep == "red_black",
            relaxation=config.relaxation if config.relaxation is not None else self.auto_relaxation(None),
            tolerance=tolerance,
            residual_slots=min(int(RESIDUAL_SLOTS), max(1, -(-grid.cell_count // 32))),
            substeps=0,
            dt=wp.zeros(1, dtype=real, device=dev),
            body_force=vec3(*config.body_force),
        )
        self._setup_predictor_launches()
        self.work = FluidWork.start(self.model, int(RESIDUAL_SLOTS) * int(RESIDUAL_SLOT_STRIDE))
        self.time_step: FluidTimeStep | None = None
        #: the clock whose frame acceleration total_pressure() adds (a Simulation sets its own)
        self.clock = None
        self.set_velocity()
        if dt is not None:
            self.set_dt(dt)

    # the model's settings, read from the solver too
    cell_shape = property(lambda self: self.model.cell_shape, doc="(nx, ny, nz)")
    face_shapes = property(lambda self: self.model.face_shapes, doc="the u, v, w face shapes")
    mac_grid = property(lambda self: self.model.mac_grid, doc="kernels.fluid_bc.MacGrid of the grid")
    relaxation = property(lambda self: self.model.relaxation, doc="HSMAC relaxation factor omega in use")
    tolerance = property(lambda self: self.model.tolerance, doc="HSMAC stops when max_c |R_c| / eps_c <= it [1/s]")
    substeps = property(lambda self: self.model.substeps, doc="substeps per fluid step (0 before set_dt)")
    predict_box = property(lambda self: self.model.predict_box, doc="the predictor's interior box, or None")

    def inert_axis(self, axis: int) -> bool:
        """True for an axis of one cell between free-slip walls along which no boundary moves (MacGrid.inert_axes)."""
        lo, hi = self._bcs[2 * axis], self._bcs[2 * axis + 1]
        sliding = any(b.kind == "velocity" and b.velocity[axis] != 0.0 for b in self._bcs)
        return self.grid.shape[axis] == 1 and lo.kind == hi.kind == "free_slip" and not sliding

    def _setup_predictor_launches(self, use_interior: bool | None = None) -> None:
        """Split the free faces between the interior fast path and the listed ghost path.

        ``use_interior`` None: the interior launch where at least INTERIOR_LAUNCH_FRACTION of the
        free faces are interior (never on the tiny grids, where one launch does all).
        """
        shape = self.grid.shape
        kinds = [b.kind for b in self._bcs]
        interior = interior_face_count(shape)
        if use_interior is None:
            free = len(free_boundary_faces(shape, kinds, False))
            use_interior = interior > 0 and interior >= INTERIOR_LAUNCH_FRACTION * free
        use_interior = bool(use_interior and interior > 0)
        faces = free_boundary_faces(shape, kinds, use_interior)
        self.model = dataclasses.replace(
            self.model,
            predict_box=tuple(n - 3 for n in shape) if use_interior else None,
            predict_faces=wp.array(faces.reshape(-1, 4), dtype=wp.vec4i, device=self.device),
        )

    def _validate(self) -> None:
        g, c = self.grid, self.config
        for axis in range(3):
            n = g.shape[axis]
            if self._bcs[2 * axis].kind == "periodic" and self.config.sweep == "red_black" and n > 1 and n % 2:
                raise ConfigError(
                    f"FluidGrid.shape[{axis}] = {n}: a periodic axis needs an even cell count (or 1) "
                    "for sweep='red_black'"
                )
            for side in (0, 1):
                bc = self._bcs[2 * axis + side]
                if bc.kind == "free_slip" and bc.velocity[axis] != 0.0:
                    raise ConfigError(f"{FACE_NAMES[2 * axis + side]}: a free-slip wall has no normal velocity")
        closed = all(b.kind != "pressure" for b in self._bcs) and c.inverse_bulk_modulus == 0.0
        if closed:
            net = 0.0
            scale = 0.0
            for axis in range(3):
                area = g.face_area(axis) * g.cell_count / g.shape[axis]
                for side, sign in ((0, -1.0), (1, 1.0)):
                    bc = self._bcs[2 * axis + side]
                    if bc.kind == "velocity":
                        net += sign * bc.velocity[axis] * area
                        scale += abs(bc.velocity[axis]) * area
            if abs(net) > 1e-9 * max(scale, 1e-300):
                raise ConfigError(
                    f"the domain is closed and incompressible but the prescribed boundary velocities give a net "
                    f"outflow of {net:.6g} m^3/s: add a pressure outlet, storage (inverse_bulk_modulus > 0), "
                    "or balance the inflow"
                )

    # ------------------------------------------------------------------ time step
    def time_step_report(self, dt: float, substeps: int = 1) -> FluidTimeStep:
        """Courant and diffusion numbers of fluid step ``dt`` [s] split into ``substeps``."""
        return time_step_report(self.grid, self.config, dt, substeps)

    def auto_relaxation(self, dt: float | None) -> float:
        """The default omega: 0.8 for Jacobi; for red--black Young's SOR optimum 2 / (1 + sqrt(1 - mu^2)).

        mu estimates the spectral radius of the Jacobi iteration of the HSMAC system
        (eps = 1): mu = sum_a w_a cos(pi / n_a) / sum_a w_a * F / (F + S), over the axes
        whose faces the pressure moves, w_a = 1/dx_a^2, F = (dt/rho_f) sum_a 2 w_a the
        flow part and S = (1/K)/dt the storage part of the diagonal (dt None: S = 0).
        For the Poisson problem on N cells it is the classic 2 / (1 + sin(pi/N)); a
        dominant storage term (stiff pore water) brings it down to 1.  Capped at 1.95.
        """
        if self.config.sweep == "jacobi":
            return 0.8
        g, c = self.grid, self.config
        axes = [
            a for a in range(3) if g.shape[a] > 1 or "pressure" in (self._bcs[2 * a].kind, self._bcs[2 * a + 1].kind)
        ]
        if not axes:
            return 1.0
        weights = [1.0 / g.spacing[a] ** 2 for a in axes]
        cosines = [math.cos(math.pi / g.shape[a]) if g.shape[a] > 1 else 0.0 for a in axes]
        mu = sum(w * cos for w, cos in zip(weights, cosines, strict=True)) / sum(weights)
        if dt is not None and c.inverse_bulk_modulus > 0.0:
            flow = dt / c.density * 2.0 * sum(weights)
            mu *= flow / (flow + c.inverse_bulk_modulus / dt)
        return min(2.0 / (1.0 + math.sqrt(max(1.0 - mu * mu, 0.0))), 1.95)

    def set_dt(self, dt: float) -> FluidTimeStep:
        """Set the fluid step [s] (host float -> the device array ``dt``); checks the explicit limits.

        Raises :class:`ConfigError` naming the limit when ``dt`` breaks it, unless
        ``FluidConfig.subcycling``: then the step is split into the fewest equal
        substeps that respect both limits.  Call before capturing graphs of :meth:`step`
        (the substep count and the automatic relaxation are baked into the launches).
        """
        report = self.time_step_report(dt)
        dt_stable = min(report.dt_courant, report.dt_diffusion)
        substeps = 1
        if report.dt > dt_stable:
            if not self.config.subcycling:
                which = (
                    f"Courant number {report.courant:.4g} > FluidConfig.max_courant = {report.max_courant:g} "
                    f"(U = {report.velocity_scale:g} m/s)"
                    if report.courant > report.max_courant
                    else f"diffusion number 2 nu dt sum 1/dx^2 = {report.diffusion:.4g} > "
                    f"FluidConfig.max_diffusion = {report.max_diffusion:g}"
                )
                raise ConfigError(
                    f"fluid time step dt = {report.dt:.6g} s: {which}; use dt <= {dt_stable:.6g} s "
                    "or FluidConfig(subcycling=True)"
                )
            substeps = int(math.ceil(report.dt / dt_stable * (1.0 + 1e-12)))
            report = self.time_step_report(dt, substeps)
        self.time_step = report
        self.model.dt.assign(np.array([report.dt_sub], np_real))
        relaxation = self.auto_relaxation(report.dt_sub) if self.config.relaxation is None else self.relaxation
        self.model = dataclasses.replace(self.model, substeps=substeps, relaxation=relaxation)
        log.info("%s", report)
        return report

    # ------------------------------------------------------------------ the step
    def step(self, state: FluidState | None = None, clock=None) -> None:
        """One fluid step of ``state`` (default: :attr:`state`), predictor + HSMAC per substep
        (:func:`warpdem.fluid_step.advance`): launches only, graph-capturable.

        ``clock`` (the Simulation's) is only remembered for :meth:`total_pressure`:
        gravity and the frame acceleration never enter the relative-pressure equations.
        """
        if self.substeps < 1:
            raise SimulationError("FluidSolver.set_dt must be called before step()")
        self.clock = clock
        m, w = SimpleNamespace(fluid=self.model), SimpleNamespace(fluid=self.work)
        ops.run(advance(m, SimpleNamespace(fluid=self.state if state is None else state), w))

    # ------------------------------------------------------------------ host set-up
    def _impose_boundary_velocity(self, arrays: list[np.ndarray]) -> None:
        for axis, arr in enumerate(arrays):
            n = self.grid.shape[axis]
            view = np.moveaxis(arr, axis, 0)
            for side, f in ((0, 0), (1, n)):
                bc = self._bcs[2 * axis + side]
                if bc.kind == "periodic":
                    view[n] = view[0]
                elif bc.kind != "pressure":
                    view[f] = bc.velocity[axis]

    def set_velocity(self, u=None, v=None, w=None) -> None:
        """Set the face velocities (host values broadcast to the face shapes; None = 0) [m/s].

        Prescribed boundary faces are then set to their boundary value and periodic
        copies to their twins.
        """
        arrays = []
        for axis, value in enumerate((u, v, w)):
            shape = self.face_shapes[axis]
            a = np.zeros(shape) if value is None else np.broadcast_to(np.asarray(value, np.float64), shape).copy()
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"set_velocity: component {'uvw'[axis]} has non-finite values")
            arrays.append(a)
        self._impose_boundary_velocity(arrays)
        for dst, a in zip(self.state.face_velocity, arrays, strict=True):
            dst.assign(a.astype(np_real))

    def set_pressure(self, p) -> None:
        """Set the relative pressure [Pa] (broadcast to (nx, ny, nz))."""
        a = np.broadcast_to(np.asarray(p, np.float64), self.cell_shape)
        if not np.all(np.isfinite(a)):
            raise ConfigError("set_pressure: non-finite values")
        self.state.cell_p_rel.assign(a.astype(np_real))

    def set_volume_source(self, s) -> None:
        """Set the per-cell volume source s [1/s] (broadcast to (nx, ny, nz))."""
        a = np.broadcast_to(np.asarray(s, np.float64), self.cell_shape)
        if not np.all(np.isfinite(a)):
            raise ConfigError("set_volume_source: non-finite values")
        self.work.cell_source.assign(a.astype(np_real))

    def set_porosity(self, cell=None, faces=None) -> None:
        """Set porosities in (0, 1] on the host: ``cell`` (nx, ny, nz) and/or ``faces`` (eps_u, eps_v, eps_w).

        Faces not given are the mean of their two cells (the one interior cell on a
        non-periodic boundary).  The previous-step copies are set equal, so this
        makes no porosity change d(eps)/dt.
        """
        cell = (
            np.ones(self.cell_shape) if cell is None else np.broadcast_to(np.asarray(cell, np.float64), self.cell_shape)
        )
        self._check_porosity("cell", cell)
        if faces is None:
            faces = [self._faces_from_cells(cell, axis) for axis in range(3)]
        faces = [np.broadcast_to(np.asarray(f, np.float64), s) for f, s in zip(faces, self.face_shapes, strict=True)]
        for axis, f in enumerate(faces):
            self._check_porosity(f"face {'uvw'[axis]}", f)
        self.state.cell_porosity.assign(cell.astype(np_real))
        for axis in range(3):
            self.state.face_porosity[axis].assign(faces[axis].astype(np_real))
            self.state.face_porosity_prev[axis].assign(faces[axis].astype(np_real))

    @staticmethod
    def _check_porosity(name: str, a: np.ndarray) -> None:
        if not np.all(np.isfinite(a)) or a.min() <= 0.0 or a.max() > 1.0:
            raise ConfigError(f"set_porosity: {name} porosity must lie in (0, 1], got [{a.min():.4g}, {a.max():.4g}]")

    def _faces_from_cells(self, cell: np.ndarray, axis: int) -> np.ndarray:
        c = np.moveaxis(cell, axis, 0)
        if self._bcs[2 * axis].kind == "periodic":
            inner = 0.5 * (c + np.roll(c, 1, axis=0))
            f = np.concatenate([inner, inner[:1]], axis=0)
        else:
            f = np.concatenate([c[:1], 0.5 * (c[1:] + c[:-1]), c[-1:]], axis=0)
        return np.moveaxis(f, 0, axis)

    # ------------------------------------------------------------------ host read-back
    def face_velocities(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Host copies (float64) of the interstitial face velocities u, v, w [m/s] (face shapes)."""
        return tuple(host(a).astype(np.float64) for a in self.state.face_velocity)

    def cell_velocity(self) -> np.ndarray:
        """(nx, ny, nz, 3) interstitial velocity at cell centres (mean of the two faces) [m/s]."""
        u, v, w = self.face_velocities()
        return np.stack([0.5 * (u[1:] + u[:-1]), 0.5 * (v[:, 1:] + v[:, :-1]), 0.5 * (w[:, :, 1:] + w[:, :, :-1])], -1)

    def pressure(self) -> np.ndarray:
        """(nx, ny, nz) pressure relative to the frame-hydrostatic pressure [Pa] (p_ex)."""
        return host(self.state.cell_p_rel).astype(np.float64)

    def porosity(self) -> np.ndarray:
        """(nx, ny, nz) cell porosity [-]."""
        return host(self.state.cell_porosity).astype(np.float64)

    def hydrostatic_reference(self) -> np.ndarray:
        """x_ref [m]: FluidConfig.hydrostatic_reference, or the centre of the top (z+) face."""
        if self.config.hydrostatic_reference is not None:
            return np.asarray(self.config.hydrostatic_reference, np.float64)
        g = self.grid
        return np.array([g.origin[0] + 0.5 * g.size[0], g.origin[1] + 0.5 * g.size[1], g.origin[2] + g.size[2]])

    def total_pressure(self, gravity=(0.0, 0.0, -9.81), body_acceleration=None) -> np.ndarray:
        """(nx, ny, nz) total pressure p + rho_f (g + a) . (x - x_ref) [Pa].

        gravity [m/s^2]; body_acceleration a [m/s^2] of the frame (as in
        ``Simulation.set_body_acceleration``), None: read from the clock of the last
        :meth:`step` (zero without one).
        """
        g = np.asarray(check_vec3("gravity", gravity), np.float64)
        if body_acceleration is None:
            clock = self.clock
            a = host(clock.body_acceleration)[0].astype(np.float64) if clock is not None else np.zeros(3)
        else:
            a = np.asarray(check_vec3("body_acceleration", body_acceleration), np.float64)
        x = self.grid.cell_centers() - self.hydrostatic_reference()
        return self.pressure() + self.config.density * (x @ (g + a))

    def divergence(self) -> np.ndarray:
        """(nx, ny, nz) D(eps u) = sum_a d(eps_a u_a)/dx_a per cell [1/s] (host, float64)."""
        div = np.zeros(self.cell_shape)
        for axis, (vel, eps) in enumerate(zip(self.state.face_velocity, self.state.face_porosity, strict=True)):
            q = host(vel).astype(np.float64) * host(eps).astype(np.float64)
            div += np.diff(q, axis=axis) / self.grid.spacing[axis]
        return div

    def boundary_flux(self) -> float:
        """Net outward volume flux through the six domain faces, sum of eps u . n A [m^3/s] (host)."""
        total = 0.0
        for axis, (vel, eps) in enumerate(zip(self.state.face_velocity, self.state.face_porosity, strict=True)):
            q = np.moveaxis(host(vel).astype(np.float64) * host(eps).astype(np.float64), axis, 0)
            total += (q[-1].sum() - q[0].sum()) * self.grid.face_area(axis)
        return float(total)

    def cell_centers(self) -> np.ndarray:
        """(nx, ny, nz, 3) cell centres [m]."""
        return self.grid.cell_centers()

    # ------------------------------------------------------------------ solver statistics
    def last_iterations(self) -> int:
        """HSMAC sweeps of the last solve."""
        return int(host(self.state.solver_stats)[STAT_LAST_ITERATIONS])

    def last_residual(self) -> float:
        """Final residual max_c |R_c| / eps_c of the last solve [1/s]."""
        return float(host(self.state.solver_residuals)[RES_LAST])

    def stats(self) -> dict:
        """HSMAC and stability statistics since the last :meth:`reset_stats` (host read-back)."""
        st = host(self.state.solver_stats)
        res = host(self.state.solver_residuals)
        speed = host(self.state.max_speed).astype(np.float64)
        solves = int(st[STAT_SOLVES])
        return {
            "iterations": int(st[STAT_LAST_ITERATIONS]),
            "residual": float(res[RES_LAST]),
            "tolerance": self.tolerance,
            "solves": solves,
            "total_iterations": int(st[STAT_TOTAL_ITERATIONS]),
            "mean_iterations": float(st[STAT_TOTAL_ITERATIONS]) / solves if solves else 0.0,
            "max_iterations": int(st[STAT_MAX_ITERATIONS]),
            "not_converged": int(st[STAT_NOT_CONVERGED]),
            "nonfinite": int(st[STAT_NONFINITE]),
            "worst_residual": float(res[RES_WORST]),
            "max_speed": tuple(speed.tolist()),
            "courant": self.observed_courant(speed),
        }

    def observed_courant(self, max_speed=None) -> float:
        """dt_sub sum_a max|u_a| / dx_a over the axes with > 1 cell, from the speeds the predictor saw."""
        speed = host(self.state.max_speed).astype(np.float64) if max_speed is None else np.asarray(max_speed)
        dt_sub = self.time_step.dt_sub if self.time_step is not None else 0.0
        g = self.grid
        return float(dt_sub * sum(speed[a] / g.spacing[a] for a in range(3) if g.shape[a] > 1))

    def reset_stats(self) -> None:
        for a in (self.state.solver_stats, self.state.solver_residuals, self.state.max_speed):
            ops.zero(a)

    def check(self, sim=None) -> dict:
        """Read the device-side flags (host sync); returns :meth:`stats`.

        ``sim`` (the owning Simulation, as passed by the frame loop's health check) is not needed.

        Raises :class:`SimulationError` when a solve produced non-finite values or
        the Courant number seen on the device exceeds ``FluidConfig.max_courant``;
        logs a warning when some solve stopped at ``max_iterations`` unconverged.
        """
        s = self.stats()
        if s["nonfinite"]:
            raise SimulationError(f"fluid: {s['nonfinite']} HSMAC solve(s) produced non-finite values")
        if s["courant"] > self.config.max_courant:
            dt_sub = self.time_step.dt_sub
            raise SimulationError(
                f"fluid: observed Courant number {s['courant']:.4g} > FluidConfig.max_courant = "
                f"{self.config.max_courant:g} (max |u| = {max(s['max_speed']):.4g} m/s, dt_sub = {dt_sub:.4g} s); "
                "reduce dt or raise FluidConfig.velocity_scale with subcycling=True"
            )
        if s["not_converged"]:
            log.warning(
                "fluid: %d of %d HSMAC solves stopped at max_iterations = %d (worst residual %.3g > tolerance %.3g)",
                s["not_converged"],
                s["solves"],
                self.config.max_iterations,
                s["worst_residual"],
                self.tolerance,
            )
        return s


__all__ = ["FluidSolver", *fluid_config.__all__]  # the configuration re-exported: warpdem.fluid.FluidGrid, ...
