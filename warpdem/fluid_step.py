"""The fluid step's launchers, over (Model, State, Work) as every stage of the step (warpdem/step.py): the
predictor (stage 6, kernels/fluid_advection.py) and the HSMAC iteration (stage 7, kernels/hsmac.py),
launched through :mod:`warpdem.ops`; and the fluid's parts of the three, :class:`FluidModel` (the grid's
tables and settings, made once) and :class:`FluidWork` (one step's scratch).  ``m.fluid``,
``s.fluid`` (a :class:`warpdem.model.FluidState`) and ``w.fluid`` are what a launcher reads; the kernels
take flat views of the arrays and the face fields as one argument each (:func:`flat`, :func:`faces`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from . import ops
from .kernels.fluid_advection import predict_interior, predict_listed
from .kernels.fluid_bc import GHOST_REACH, FaceField, GhostMaps, MacGrid, build_ghost_maps
from .kernels.hsmac import (
    hsmac_begin,
    hsmac_cell_jacobi,
    hsmac_cell_red_black,
    hsmac_check,
    hsmac_face_jacobi,
    hsmac_finish,
    hsmac_residual,
)
from .precision import real


@dataclass(frozen=True)
class FluidModel:
    """What the fluid step reads and never writes (made by :class:`warpdem.fluid.FluidSolver`; a new one
    replaces it when the step changes, :meth:`FluidSolver.set_dt`).

    grid, config       the FluidGrid and FluidConfig
    cell_shape         (nx, ny, nz); face_shapes: the u, v, w face shapes
    mac_grid           kernels.fluid_bc.MacGrid (shape, spacing, boundaries, strides)
    ghost_maps         kernels.fluid_bc.GhostMaps, the boundary paths' one-axis tables
    predict_box        (nx - 3, ny - 3, nz - 3) box of the predictor's interior launch, or None
    predict_faces      (count,) vec4i, the free faces of the listed (ghost) launch
    scheme_id          the advection scheme (kernels.fluid_advection.SCHEME_*); red_black: the sweep order
    relaxation         HSMAC omega; tolerance [1/s]; residual_slots (kernels.hsmac.RESIDUAL_SLOTS at most)
    substeps           fluid substeps per fluid step (0 before set_dt); dt: (1,) real, the substep [s]
    body_force         vec3 [m/s^2] (FluidConfig.body_force)
    """

    grid: object
    config: object
    device: object
    cell_shape: tuple
    face_shapes: tuple
    mac_grid: MacGrid
    ghost_maps: GhostMaps
    predict_box: tuple | None
    predict_faces: wp.array
    scheme_id: int
    red_black: bool
    relaxation: float
    tolerance: float
    residual_slots: int
    substeps: int
    dt: wp.array
    body_force: object

    @property
    def cells(self) -> int:
        nx, ny, nz = self.cell_shape
        return nx * ny * nz

    @property
    def nodes(self) -> int:
        nx, ny, nz = self.cell_shape
        return (nx + 1) * (ny + 1) * (nz + 1)


@dataclass
class FluidWork:
    """The fluid step's scratch and inputs from the coupling (the build's real type; ``[a]``: u, v, w faces).

    face_source[a]     coupling momentum source S per face [m/s^2] (written by the coupling's stage 5)
    cell_source        volume source s per cell [1/s] (likewise)
    velocity_star[a]   the predictor's u*; dp_step, dp_sweep: the HSMAC pressure increments
    residual_scratch   int32 bit patterns of the running residual maximum, one per slot (0 between uses)
    hsmac_condition    (1,) int, 1 while HSMAC sweeps on (the device-side loop's condition)
    views              the flat views and face-field structs of the arrays (:func:`flat`, :func:`faces`)
    """

    face_source: list
    cell_source: wp.array
    velocity_star: list
    dp_step: wp.array
    dp_sweep: wp.array
    residual_scratch: wp.array
    hsmac_condition: wp.array
    views: dict

    @classmethod
    def start(cls, model: FluidModel, residual_words: int) -> FluidWork:
        dev = model.device

        def zeros(shape):
            return wp.zeros(shape, dtype=real, device=dev)

        return cls(
            face_source=[zeros(s) for s in model.face_shapes],
            cell_source=zeros(model.cell_shape),
            velocity_star=[zeros(s) for s in model.face_shapes],
            dp_step=zeros(model.cell_shape),
            dp_sweep=zeros(model.cell_shape) if not model.red_black else zeros((1, 1, 1)),
            residual_scratch=wp.zeros(residual_words, dtype=wp.int32, device=dev),
            hsmac_condition=wp.zeros(1, dtype=int, device=dev),
            views={},
        )


def flat(w, arrays):
    """1-D views (same memory) of a field array or of a list of them, as the hot kernels take them (made
    once per array, kept in ``w.fluid.views``)."""
    if not isinstance(arrays, wp.array):
        return [flat(w, a) for a in arrays]
    views = w.fluid.views
    entry = views.get(id(arrays))
    if entry is None or entry[0] is not arrays:
        entry = views[id(arrays)] = (arrays, arrays.flatten())
    return entry[1]


def faces(w, arrays) -> FaceField:
    """The :class:`~warpdem.kernels.fluid_bc.FaceField` of three face arrays (the u-, v- and w-faces, flat
    views), made once per triple: a kernel's face-field argument, the same object at every launch."""
    u, v, x = flat(w, list(arrays))
    return ops.struct(w.fluid.views, FaceField, u=u, v=v, w=x)


def _speed_bits(w, max_speed: wp.array) -> wp.array:
    """The same memory as ``max_speed`` as int32 bit patterns: the predictor's integer atomic maximum
    (speeds >= 0)."""
    key = ("bits", id(max_speed))
    entry = w.fluid.views.get(key)
    if entry is None or entry[0] is not max_speed:
        entry = w.fluid.views[key] = (max_speed, max_speed.view(wp.int32))
    return entry[1]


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


# ---------------------------------------------------------------------- 6-7 one fluid step
def advance(m, s, w) -> list:
    """Stages 6 and 7 over the fluid interval: predictor + HSMAC, once per substep (at the end of the last,
    face_porosity_prev = face_porosity)."""
    out = []
    for sub in range(m.fluid.substeps):
        out += predict(m, s, w, sub)  # 6 predictor: u* of every free face
        out += hsmac(m, s, w, commit_porosity=sub == m.fluid.substeps - 1)  # 7 HSMAC
    return out


# ---------------------------------------------------------------------- 6 predictor
def predict(m, s, w, sub: int = 0) -> list:
    """The predictor of every free face of ``s.fluid`` into ``w.fluid.velocity_star`` (held faces
    untouched); substep ``sub`` (the first starts from the porosities of the last fluid step's end)."""
    out = []
    fm, fs, fw = m.fluid, s.fluid, w.fluid
    eps_old = fs.face_porosity_prev if sub == 0 else fs.face_porosity
    common = [
        fm.config.viscosity,
        fm.config.density,
        fm.body_force,
        fm.dt,
        faces(w, fs.face_velocity),
        faces(w, eps_old),
        faces(w, fs.face_porosity),
        faces(w, fw.face_source),
        flat(w, fs.cell_p_rel),
        fs.max_speed,
    ]
    outputs = [faces(w, fw.velocity_star), _speed_bits(w, fs.max_speed)]
    if fm.predict_box is not None:
        box = fm.predict_box
        out.append(
            ops.Launch(
                predict_interior,
                dim=(3 * box[0], box[1], box[2]),
                inputs=[fm.mac_grid, fm.ghost_maps, box[0], fm.scheme_id, *common],
                outputs=outputs,
                device=fm.device,
            )
        )
    if fm.predict_faces.shape[0] > 0:
        out.append(
            ops.Launch(
                predict_listed,
                dim=fm.predict_faces.shape[0],
                inputs=[fm.mac_grid, fm.ghost_maps, fm.predict_faces, fm.scheme_id, *common],
                outputs=outputs,
                device=fm.device,
            )
        )
    return out


# ---------------------------------------------------------------------- 7 HSMAC
def hsmac_sweep(m, s, w) -> list:
    """One HSMAC sweep over every cell (2 launches: red then black, or the Jacobi cell and face passes)."""
    fm, c, fw = m.fluid, m.fluid.config, w.fluid
    vel, eps = faces(w, s.fluid.face_velocity), faces(w, s.fluid.face_porosity)
    if fm.red_black:
        nx, ny, nz = fm.cell_shape
        return [
            ops.Launch(
                hsmac_cell_red_black,
                dim=((nx + 1) // 2) * ny * nz,
                inputs=[
                    fm.mac_grid,
                    color,
                    fm.relaxation,
                    c.density,
                    c.inverse_bulk_modulus,
                    fm.dt,
                    eps,
                    flat(w, fw.cell_source),
                ],
                outputs=[vel, flat(w, fw.dp_step)],
                device=fm.device,
            )
            for color in (0, 1)
        ]
    return [
        ops.Launch(
            hsmac_cell_jacobi,
            dim=fm.cells,
            inputs=[fm.mac_grid, fm.relaxation, c.density, c.inverse_bulk_modulus, fm.dt, vel, eps]
            + [flat(w, fw.cell_source)],
            outputs=[flat(w, fw.dp_step), flat(w, fw.dp_sweep)],
            device=fm.device,
        ),
        ops.Launch(
            hsmac_face_jacobi,
            dim=fm.nodes,
            inputs=[fm.mac_grid, fm.ghost_maps, c.density, fm.dt, flat(w, fw.dp_sweep)],
            outputs=[vel],
            device=fm.device,
        ),
    ]


def _check(m, s, w, sweeps: int) -> list:
    fm = m.fluid
    return [
        ops.Launch(
            hsmac_check,
            dim=1,
            inputs=[fm.tolerance, fm.config.max_iterations, sweeps, fm.residual_slots],
            outputs=[w.fluid.residual_scratch, s.fluid.solver_stats, s.fluid.solver_residuals, w.fluid.hsmac_condition],
            device=fm.device,
        ),
    ]


def _continuity(m) -> list:
    """What the residual of the continuity equation reads first: grid, residual slots, rho, 1/K, dt."""
    fm = m.fluid
    return [fm.mac_grid, fm.residual_slots, fm.config.density, fm.config.inverse_bulk_modulus, fm.dt]


def measure_residual(m, s, w) -> list:
    """max_c |R_c| / eps_c of ``s.fluid`` into ``w.fluid.residual_scratch`` (float bits, per slot)."""
    fw = w.fluid
    velocity, porosity = faces(w, s.fluid.face_velocity), faces(w, s.fluid.face_porosity)
    return [
        ops.Launch(
            hsmac_residual,
            dim=m.fluid.cells,
            inputs=[*_continuity(m), velocity, porosity, flat(w, fw.cell_source), flat(w, fw.dp_step)],
            outputs=[fw.residual_scratch],
            device=m.fluid.device,
        ),
    ]


def _block(m, s, w) -> list:
    k = m.fluid.config.check_interval
    return [*(op for _ in range(k) for op in hsmac_sweep(m, s, w)), *measure_residual(m, s, w), *_check(m, s, w, k)]


def hsmac(m, s, w, commit_porosity: bool = False) -> list:
    """Take u* (``w.fluid.velocity_star``) into ``s.fluid`` and sweep until max_c |R_c| / eps_c <= tolerance
    or max_iterations (checked every k sweeps on the device); then p += p - p^n and, with
    ``commit_porosity``, face_porosity_prev = face_porosity."""
    fm, fs, fw = m.fluid, s.fluid, w.fluid
    begin = ops.Launch(
        hsmac_begin,
        dim=fm.nodes,
        inputs=[*_continuity(m), faces(w, fw.velocity_star), faces(w, fs.face_porosity), flat(w, fw.cell_source)],
        outputs=[faces(w, fs.face_velocity), flat(w, fw.dp_step), fw.residual_scratch, fs.solver_stats],
        device=fm.device,
    )
    return [
        begin,
        *_check(m, s, w, 0),
        ops.While(fw.hsmac_condition, _block(m, s, w)),
        ops.Launch(
            hsmac_finish,
            dim=fm.nodes,
            inputs=[fm.mac_grid, int(commit_porosity), flat(w, fw.dp_step), faces(w, fs.face_porosity)],
            outputs=[flat(w, fs.cell_p_rel), faces(w, fs.face_porosity_prev)],
            device=fm.device,
        ),
    ]
