"""Host side of the particle--fluid coupling: configuration, buffers and the two coupling stages.

Stage 3 (every DEM step, inside the integrator, warpdem/dem.py): drag, pressure-gradient force with
buoyancy and added mass, from the fluid state that :func:`sample` took at the end of the last fluid
step (the state of the current fluid interval).  Stage 5 (every fluid step, :func:`porosity`): porosity
of cells and faces from the sphere--cell overlaps, the continuity's volume source -d(eps)/dt, the
contact-force gate, and the momentum the particles gave the fluid over the interval.  Every stage takes
(Model, State, Work) (warpdem/step.py); the coupling's parts of them are :class:`CouplingModel`
(``m.coupling``), :class:`~warpdem.model.CouplingState` (``s.coupling``) and :class:`CouplingWork`
(``w.coupling``).  Equations and sources: kernels/coupling.py, kernels/porosity.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from . import ops
from .dem import fluid_at_particles, force_law_struct, step_clock
from .errors import ConfigError, SimulationError, check_nonnegative, check_open_range
from .fluid_step import faces, flat
from .frames import host
from .kernels.coupling import (
    DRAG_DI_FELICE,
    DRAG_ERGUN_WEN_YU,
    DRAG_EXCHANGE_EXPLICIT,
    DRAG_EXCHANGE_IMPLICIT,
    DRAG_NONE,
    PARTICLE_FLUID_CENTRE,
    PARTICLE_FLUID_VOLUME,
    SOURCE_FULL,
    SOURCE_GATED,
    SOURCE_NONE,
    PadMaps,
    build_pad_maps,
    face_porosity_from_cells,
    fold_exchange,
    gather_drag_rate,
    pad_drag_rate,
    pad_fields,
    porosity_from_solid,
    sample_fluid,
    scatter_drag_rate,
    scatter_exchange,
    vec5,
    vec5i,
)
from .kernels.integrate import table_shift
from .kernels.porosity import SELECT_ALL, SELECT_MOVING, SELECT_STATIC, accumulate_solid_volume
from .model import CouplingState
from .precision import real, vec3

DRAG_LAWS = {"ergun_wen_yu": DRAG_ERGUN_WEN_YU, "di_felice": DRAG_DI_FELICE, "none": DRAG_NONE}
VOLUME_SOURCES = ("full", "gated", "none")
PARTICLE_FLUID = {"centre": PARTICLE_FLUID_CENTRE, "volume": PARTICLE_FLUID_VOLUME}
DRAG_EXCHANGE = {"explicit": DRAG_EXCHANGE_EXPLICIT, "implicit": DRAG_EXCHANGE_IMPLICIT}


@dataclass(frozen=True)
class CouplingConfig:
    """How particles and fluid exchange momentum and volume.

    drag                    "ergun_wen_yu" (default: Ergun for eps <= 0.8, Wen--Yu above), "di_felice", "none"
    added_mass_coefficient  C_M [-] of the added mass on the relative acceleration (0.5 for a sphere), >= 0
    porosity_floor          smallest porosity the fluid sees [-], in (0, 1); a cell below it is an error
    volume_source           "full": continuity carries -d(eps)/dt in every cell (particles displace fluid;
                            with storage 1/K_w this is the pure porosity rule, "gate off");
                            "gated": only in cells whose contact-force sum rose since the last fluid
                            step (the seed's excess-pore-pressure gate, "gate on");
                            "none": the seed's plain div(eps u) = 0
    pressure_force          apply -V_p grad p (buoyancy and the dynamic/excess pressure) to particles
    pressure_gradient_force with pressure_force: include the gradient of the pressure relative to the
                            frame-hydrostatic one (dynamic and excess, p_ex); false keeps buoyancy alone
                            (a diagnostic: what the p_ex field's push on the particles does; not the seed)
    particle_fluid          how a particle reads the fluid's porosity eps [-] and interstitial velocity u_f
                            [m/s] (drag, added mass; kernels/coupling.py):
                            "centre" (default): eps interpolated trilinearly from the cell centres, u_f from
                            the faces' interstitial velocities;
                            "volume": eps the mean porosity of the cells the particle's volume lies in,
                            weighted by the fraction of its volume in each, u_f the superficial velocity
                            eps u interpolated from the faces divided by that eps (exact at a sharp
                            porosity edge on a face: docs/model.md, "The bed's edge")
    drag_exchange           the fluid's side of the drag (kernels/coupling.py; docs/model.md, "The implicit
                            drag exchange"):
                            "explicit" (default): each particle relaxes toward the fluid velocity sampled at
                            the last fluid step, and the fluid takes the particles' impulse at its next step;
                            stable while beta N dt / (eps rho_f) < 2 (N dt the fluid interval);
                            "implicit": the velocity a particle relaxes toward also takes the fluid's
                            response to the impulse the particles have given it over the interval (the
                            backward-Euler step of the two-phase drag): stable for any beta N dt, the fluid
                            still receiving exactly what the particles received; where walls and continuity
                            hold the water back it weakens the drag by up to 1 / (1 + beta N dt / (eps rho_f))
                            (docs/model.md), so it is for steps the explicit exchange cannot run
    """

    drag: str = "ergun_wen_yu"
    added_mass_coefficient: float = 0.5
    porosity_floor: float = 0.1
    volume_source: str = "full"
    pressure_force: bool = True
    pressure_gradient_force: bool = True
    particle_fluid: str = "centre"
    drag_exchange: str = "explicit"

    def __post_init__(self) -> None:
        if self.drag not in DRAG_LAWS:
            raise ConfigError(f"CouplingConfig.drag = {self.drag!r} must be one of {sorted(DRAG_LAWS)}")
        check_nonnegative("CouplingConfig.added_mass_coefficient", self.added_mass_coefficient)
        check_open_range("CouplingConfig.porosity_floor", self.porosity_floor, 0.0, 1.0)
        for name in ("pressure_force", "pressure_gradient_force"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigError(f"CouplingConfig.{name} = {getattr(self, name)!r} must be True or False")
        if self.volume_source not in VOLUME_SOURCES:
            raise ConfigError(f"CouplingConfig.volume_source = {self.volume_source!r} must be one of {VOLUME_SOURCES}")
        if self.particle_fluid not in PARTICLE_FLUID:
            raise ConfigError(
                f"CouplingConfig.particle_fluid = {self.particle_fluid!r} must be one of {tuple(PARTICLE_FLUID)}"
            )
        if self.drag_exchange not in DRAG_EXCHANGE:
            raise ConfigError(
                f"CouplingConfig.drag_exchange = {self.drag_exchange!r} must be one of {tuple(DRAG_EXCHANGE)}"
            )


@dataclass(frozen=True)
class CouplingModel:
    """What the coupling stages read and never write (``m.coupling`` of a Simulation's Model; made by
    :func:`build`).

    config                the CouplingConfig; force_law: the fields of the kernels' FluidForceLaw
    grid                  the fluid's FluidGrid; origin (vec3) [m], inv_spacing (vec3) [1/m], cell_shape
                          (vec3i), cell_volume [m^3] (also where the contact stage adds each contact's
                          normal force: the gate's per-cell sums)
    periodic              (3,) flags: the axes whose solid volume wraps round (periodic fluid boundaries)
    interval_dt           (1,) real, the fluid interval N dt [s]
    pad_maps              kernels.coupling.PadMaps, the gather tables of the pads; pad_total, face_pad_total
                          their entries (all; the faces')
    fixed_particles_move  True once a table moves the fixed particles (Simulation.set_table_motion): their
                          solid volume is recomputed every fluid step and the volume the table carries is
                          told from the rest
    """

    config: CouplingConfig
    force_law: dict
    grid: object
    origin: object
    inv_spacing: object
    cell_shape: object
    cell_volume: float
    periodic: tuple
    interval_dt: wp.array
    pad_maps: PadMaps
    pad_total: int
    face_pad_total: int
    fixed_particles_move: bool = False


@dataclass
class CouplingWork:
    """The coupling stages' scratch (``w.coupling``).

    cell_carried                  float64 (nx, ny, nz) [m^3], while the table moves: the last fluid step's
                                  solids carried rigidly by the table to where it is now (the water the
                                  table's motion displaces is a volume source whatever the gate, the gate
                                  sorts the rest: kernels.coupling.porosity_from_solid)
    table_shift                   (1,) vec3d [m]: the table's displacement over the last fluid interval
    velocity_pad, pressure_gradient_pad, porosity_pad, source_pad: the fields with a ghost layer, for the
                                  particle interpolation; the exchanged momentum on the same pads before it
                                  is folded onto the faces
    drag_rate_face, drag_rate_pad  with CouplingConfig.drag_exchange "implicit": the fluid's drag rate on
                                  the faces and on their pads (None otherwise)
    """

    cell_carried: wp.array
    table_shift: wp.array
    velocity_pad: list
    pressure_gradient_pad: list
    porosity_pad: wp.array
    source_pad: list
    drag_rate_face: list | None = None
    drag_rate_pad: list | None = None


def force_law(config: CouplingConfig, fluid_config) -> dict:
    """The fields of the ``FluidForceLaw`` of the integrator and the fluid sample (kernels/coupling.py):
    drag law, rho_f, nu, C_M, buoyancy, the particles' reading of the fluid."""
    return dict(
        coupled=1,
        drag_law=DRAG_LAWS[config.drag],
        density=fluid_config.density,
        viscosity=fluid_config.viscosity,
        added_mass_coefficient=config.added_mass_coefficient,
        buoyancy=int(config.pressure_force),
        particle_fluid=PARTICLE_FLUID[config.particle_fluid],
        drag_exchange=DRAG_EXCHANGE[config.drag_exchange],
    )


def build(config: CouplingConfig, fluid, model, state, interval_dt: float) -> tuple[CouplingModel, CouplingWork]:
    """The coupling's Model part and Work of a scene ``model`` with the fluid ``fluid`` (a FluidModel), and
    its evolving arrays ``state.coupling`` (:class:`~warpdem.model.CouplingState`)."""
    if not isinstance(config, CouplingConfig):
        raise ConfigError(f"coupling must be a warpdem.CouplingConfig, got {type(config).__name__}")
    dev, grid = model.device, fluid.grid
    shape = tuple(grid.shape)
    _check_grid_covers_particles(grid, model)
    state.coupling = CouplingState.start(shape, dev)
    inert = [bool(fluid.mac_grid.inert_axes[a]) for a in range(3)]  # a single pad layer along these (pad_dims)

    def pad_shape(staggered_axis: int) -> tuple[int, ...]:
        dims = [n + 2 + (a == staggered_axis) for a, n in enumerate(shape)]
        return tuple(1 if inert[a] else d for a, d in enumerate(dims))

    pads = [pad_shape(a) for a in range(3)]
    maps = PadMaps()
    starts = np.cumsum([*[int(np.prod(sh)) for sh in pads], int(np.prod(pad_shape(-1)))])
    maps.start = wp.vec4i(*[int(v) for v in starts])
    total = int(starts[-1])
    maps.index = wp.zeros(total, dtype=vec5i, device=dev)
    maps.weight = wp.zeros(total, dtype=vec5, device=dev)
    ops.launch(build_pad_maps, dim=total, inputs=[fluid.mac_grid, maps], device=dev)
    m = CouplingModel(
        config=config,
        force_law=force_law(config, fluid.config),
        grid=grid,
        origin=vec3(*grid.origin),
        inv_spacing=vec3(*[1.0 / h for h in grid.spacing]),
        cell_shape=wp.vec3i(*grid.shape),
        cell_volume=float(np.prod(grid.spacing)),
        periodic=tuple(int(fluid.config.boundary(f"{a}-").kind == "periodic") for a in "xyz"),
        interval_dt=wp.array([interval_dt], dtype=real, device=dev),
        pad_maps=maps,
        pad_total=total,
        face_pad_total=int(starts[2]),
    )
    w = CouplingWork(
        cell_carried=wp.zeros(shape, dtype=wp.float64, device=dev),
        table_shift=wp.zeros(1, dtype=wp.vec3d, device=dev),
        velocity_pad=[wp.zeros(sh, dtype=real, device=dev) for sh in pads],
        pressure_gradient_pad=[wp.zeros(sh, dtype=real, device=dev) for sh in pads],
        porosity_pad=wp.zeros(pad_shape(-1), dtype=real, device=dev),
        source_pad=[wp.zeros(sh, dtype=real, device=dev) for sh in pads],
    )
    if config.drag_exchange == "implicit":  # the fluid's drag rate on the faces and their pads
        w.drag_rate_face = [wp.zeros(a.shape, dtype=real, device=dev) for a in state.fluid.face_velocity]
        w.drag_rate_pad = [wp.zeros(sh, dtype=real, device=dev) for sh in pads]
    return m, w


def _check_grid_covers_particles(grid, model) -> None:
    x = model.host.x0[model.host.fixed == 0]
    if not len(x):
        return
    lo = np.asarray(grid.origin)
    hi = lo + np.asarray(grid.spacing) * np.asarray(grid.shape)
    outside = np.any((x < lo) | (x > hi), axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        raise ConfigError(
            f"free particle at {x[i].tolist()} m lies outside the fluid grid {lo.tolist()} .. {hi.tolist()} m: "
            "enlarge FluidGrid or move the particles"
        )


# ---------------------------------------------------------------------- a new start
def reset(m, s, w) -> None:
    """Porosity, fluid samples and no source from the particles' current positions (a new start), run now."""
    out = []
    c, f = s.coupling, s.fluid
    if not m.coupling.fixed_particles_move:  # (else _solid_volume recomputes it)
        out += _static_volume(m, s)
    out += _solid_volume(m, s)
    out.append(ops.Copy(c.cell_solid_prev, c.cell_solid))
    if m.coupling.fixed_particles_move:
        out.append(ops.Copy(c.table_travel_prev, s.clock.table_travel))
    out += _porosity_from_solid(m, s, w, carried=c.cell_solid)
    for a in range(3):
        out.append(ops.Copy(f.face_porosity_prev[a], f.face_porosity[a]))
    out.append(ops.Zero(w.fluid.cell_source))
    out += sample(m, s, w, first=True)
    ops.run(out)
    check(m, s)  # a start denser than the porosity floor is refused at once


# ---------------------------------------------------------------------- stage 5
def porosity(m, s, w) -> list:
    """Stage 5: porosity, gate and volume source at the new positions (the solid volume and contact-force
    sums of this step then become the "last" ones); the interval's momentum exchange onto the faces."""
    out = []
    mc, fluid = m.coupling, m.fluid
    if mc.fixed_particles_move:
        out += _carried_volume(m, s, w)
    out += _solid_volume(m, s)
    carried = w.coupling.cell_carried if mc.fixed_particles_move else s.coupling.cell_solid
    out += _porosity_from_solid(m, s, w, carried)  # (and the faces' momentum sources cleared)
    return out + [
        ops.Launch(
            scatter_exchange,
            dim=m.particle_count,
            inputs=[fluid.mac_grid, mc.origin, fluid.config.density, mc.interval_dt, s.particle_x],
            outputs=[s.particle_exchange_impulse, faces(w, w.coupling.source_pad)],
            device=m.device,
        ),
        ops.Launch(
            fold_exchange,
            dim=mc.face_pad_total,
            inputs=[mc.pad_maps],
            outputs=[faces(w, w.coupling.source_pad), faces(w, w.fluid.face_source)],
            device=m.device,
        ),
    ]


def _porosity_from_solid(m, s, w, carried) -> list:
    """Porosity of cells and faces, gate and volume source from ``cell_solid`` and ``carried`` (the last
    step's solids carried by the table: ``cell_carried``, or ``cell_solid`` while no table moves); the solid
    volume and contact-force sums become the "last" ones; the faces' momentum sources are cleared."""
    mc, c, fs = m.coupling, s.coupling, s.fluid
    mode = {"full": SOURCE_FULL, "gated": SOURCE_GATED, "none": SOURCE_NONE}[mc.config.volume_source]
    nx, ny, nz = mc.grid.shape
    return [
        ops.Launch(
            porosity_from_solid,
            dim=tuple(mc.grid.shape),
            inputs=[
                wp.float64(mc.cell_volume),
                mc.config.porosity_floor,
                mc.interval_dt,
                mode,
                c.cell_solid,
                carried,
                c.cell_force,
            ],
            outputs=[
                c.cell_solid_prev,
                c.cell_force_prev,
                c.cell_gate,
                fs.cell_porosity,
                w.fluid.cell_source,
                c.cell_delta_porosity,
                c.low_porosity,
            ],
            device=m.device,
        ),
        ops.Launch(
            face_porosity_from_cells,
            dim=(nx + 1) * (ny + 1) * (nz + 1),
            inputs=[m.fluid.mac_grid, flat(w, fs.cell_porosity)],
            outputs=[faces(w, fs.face_porosity), faces(w, w.fluid.face_source)],
            device=m.device,
        ),
    ]


def _carried_volume(m, s, w) -> list:
    """cell_carried: the fixed particles' volume at the last fluid step (``cell_solid_static``, which
    ``_solid_volume`` updates after this) plus the free particles moved back by the table's displacement
    over the interval."""
    shift = ops.Launch(
        table_shift,
        dim=1,
        inputs=[step_clock(s)],
        outputs=[s.coupling.table_travel_prev, w.coupling.table_shift],
        device=m.device,
    )
    return [shift, *_moving_volume(m, s, w.coupling.cell_carried, shift=w.coupling.table_shift)]


def _static_volume(m, s) -> list:
    mc = m.coupling
    return solid_volume(mc.grid, m, s, s.coupling.cell_solid_static, periodic=mc.periodic, select=SELECT_STATIC)


def _moving_volume(m, s, cell_out, shift=None) -> list:
    """``cell_out``: the fixed particles' volume (``cell_solid_static``) plus the other particles' (at x - shift)."""
    mc = m.coupling
    base = s.coupling.cell_solid_static
    return solid_volume(mc.grid, m, s, cell_out, periodic=mc.periodic, select=SELECT_MOVING, base=base, shift=shift)


def _solid_volume(m, s) -> list:
    """cell_solid at the current positions: the fixed particles' base (recomputed first while the table
    moves them) plus the other particles."""
    out = []
    if m.coupling.fixed_particles_move:
        out += _static_volume(m, s)
    out += _moving_volume(m, s, s.coupling.cell_solid)
    return out


# ---------------------------------------------------------------------- after the fluid step
def pad(m, s, w) -> list:
    """The fields the particles sample, with their ghost layer (kernels/coupling.py: pad_fields)."""
    mc, fs, wc = m.coupling, s.fluid, w.coupling
    return [
        ops.Launch(
            pad_fields,
            dim=mc.pad_total,
            inputs=[
                m.fluid.mac_grid,
                mc.pad_maps,
                force_law_struct(m, s),
                faces(w, fs.face_velocity),
                faces(w, fs.face_porosity),
                flat(w, fs.cell_p_rel),
                flat(w, s.cell_p_ex),  # zeros in the models that generate no separate p_ex
                flat(w, fs.cell_porosity),
            ],
            outputs=[faces(w, wc.velocity_pad), faces(w, wc.pressure_gradient_pad), flat(w, wc.porosity_pad)],
            device=m.device,
        ),
    ]


def sample(m, s, w, first: bool = False) -> list:
    """After a fluid step: the fluid velocity, acceleration, porosity and pressure force at each particle
    (what the particles feel over the next interval)."""
    mc, wc = m.coupling, w.coupling
    out = pad(m, s, w)
    out.append(
        ops.Launch(
            sample_fluid,
            dim=m.particle_count,
            inputs=[
                m.fluid.mac_grid,
                mc.origin,
                m.particle_radius,
                force_law_struct(m, s),
                mc.interval_dt,
                int(first),
                int(mc.config.pressure_force and mc.config.pressure_gradient_force),
                s.particle_x,
                faces(w, wc.velocity_pad),
                faces(w, wc.pressure_gradient_pad),
                flat(w, wc.porosity_pad),
            ],
            outputs=[fluid_at_particles(s)],
            device=m.device,
        )
    )
    if mc.config.drag_exchange == "implicit":
        out += sample_drag_rate(m, s, w)
    return out


def sample_drag_rate(m, s, w) -> list:
    """The fluid's drag rate lambda at each particle (kernels/coupling.py: scatter_drag_rate, pad_drag_rate,
    gather_drag_rate), from the sample just taken; the exchange pads are left empty."""
    out = []
    mc, wc = m.coupling, w.coupling
    law = force_law_struct(m, s)
    for a in wc.drag_rate_face:
        out.append(ops.Zero(a))
    return out + [
        ops.Launch(
            scatter_drag_rate,
            dim=m.particle_count,
            inputs=[
                m.fluid.mac_grid,
                mc.origin,
                m.particle_radius,
                law,
                s.particle_x,
                s.particle_v,
                fluid_at_particles(s),
            ],
            outputs=[faces(w, wc.source_pad)],
            device=m.device,
        ),
        ops.Launch(
            fold_exchange,
            dim=mc.face_pad_total,
            inputs=[mc.pad_maps],
            outputs=[faces(w, wc.source_pad), faces(w, wc.drag_rate_face)],
            device=m.device,
        ),
        ops.Launch(
            pad_drag_rate,
            dim=mc.face_pad_total,
            inputs=[m.fluid.mac_grid, mc.pad_maps, faces(w, wc.drag_rate_face), faces(w, s.fluid.face_porosity)],
            outputs=[faces(w, wc.drag_rate_pad)],
            device=m.device,
        ),
        ops.Launch(
            gather_drag_rate,
            dim=m.particle_count,
            inputs=[m.fluid.mac_grid, mc.origin, s.particle_x, faces(w, wc.drag_rate_pad)],
            outputs=[fluid_at_particles(s)],
            device=m.device,
        ),
    ]


# ---------------------------------------------------------------------- host checks and output
def check(m, s) -> None:
    """Raise when some cell's porosity fell below the floor since the last check (frames only)."""
    count = int(host(s.coupling.low_porosity)[0])
    if count:
        mc = m.coupling
        eps = 1.0 - host(s.coupling.cell_solid) / mc.cell_volume
        i = np.unravel_index(int(np.argmin(eps)), eps.shape)
        ops.zero(s.coupling.low_porosity)
        raise SimulationError(
            f"porosity {eps[i]:.4g} in cell {tuple(int(v) for v in i)} is below "
            f"CouplingConfig.porosity_floor = {mc.config.porosity_floor}: the packing is denser than "
            "spheres can be (overlaps) or the cells are smaller than the particles"
        )


def compute_solid_volume(
    grid, model, state, cell_solid, weight=None, periodic=(0, 0, 0), select=SELECT_ALL, base=None, shift=None
) -> None:
    """:func:`solid_volume`, run now."""
    ops.run(solid_volume(grid, model, state, cell_solid, weight, periodic, select, base, shift))


def solid_volume(
    grid, model, state, cell_solid, weight=None, periodic=(0, 0, 0), select=SELECT_ALL, base=None, shift=None
) -> list:
    """Set ``cell_solid`` (float64 [m^3], shape of the grid) to zero, or to a copy of ``base``, and add
    the share of every particle of ``select`` (SELECT_*); with ``weight`` (one float per particle)
    each share is multiplied by the particle's weight; ``periodic`` (3 flags) marks the axes whose
    volume wraps round instead of folding into the boundary cells; with ``shift`` (a device array of
    one ``wp.vec3d`` [m]) every particle counts as if it sat at x - shift."""
    out = []
    if base is None:
        out.append(ops.Zero(cell_solid))
    else:
        out.append(ops.Copy(cell_solid, base))
    return out + [
        ops.Launch(
            accumulate_solid_volume,
            dim=model.particle_count,
            inputs=[
                wp.vec3d(*grid.origin),
                wp.vec3d(*grid.spacing),
                wp.vec3d(*[1.0 / h for h in grid.spacing]),
                wp.vec3i(*grid.shape),
                wp.vec3i(*[int(v) for v in periodic]),
                model.particle_radius,
                model.particle_fixed,
                model.particle_prescribed_velocity,
                int(weight is not None),
                int(select),
                int(shift is not None),
                state.particle_x,
                state.particle_x_residual,
                model.particle_radius if weight is None else weight,
                shift,  # (None: a null array, never read)
            ],
            outputs=[cell_solid],
            device=model.device,
        ),
    ]
