"""The DEM stages' launchers: each launches its kernels through :mod:`warpdem.ops` (what the persistent
kernel records).

Stage 1, neighbours (:func:`update_neighbors`, kernels/neighbors.py); stage 2, contacts
(:func:`eval_contacts`, kernels/contact.py); stages 3 + 4, fluid forces and integration
(:func:`integrate`, kernels/integrate.py); the clock (:func:`tick`): each takes (Model, State, Work) as
every stage of the step does (warpdem/step.py).  And the frames' health check (:func:`measure`,
kernels/health.py), which is not part of the step.
"""

from types import SimpleNamespace

import numpy as np
import warp as wp

from . import ops
from .kernels.contact import (
    ContactModel,
    HistorySlots,
    NeighborSlots,
    ParticleMotion,
    eval_contact_lanes,
    merge_contact_lanes,
)
from .kernels.contact import eval_contacts as eval_contacts_kernel
from .kernels.coupling import FluidAtParticles, FluidForceLaw
from .kernels.health import measure_state
from .kernels.integrate import StepClock, advance_clock, integrate_particles
from .kernels.neighbors import CellSlots, bin_particles, build_neighbor_list, clear_cells
from .model import CellList, NeighborList
from .precision import vec3

#: Simulation(neighbor_search="auto") builds the list from all pairs up to this many particles
ALL_PAIRS_MAX = 2048
#: initial particles per cell of the cell list (grown on overflow)
CELL_CAPACITY = 16
#: the integrator's FluidForceLaw without a fluid
NO_FLUID_FORCES = dict(
    coupled=0,
    drag_law=0,
    density=1.0,
    viscosity=0.0,
    added_mass_coefficient=0.0,
    buoyancy=0,
    particle_fluid=0,
    drag_exchange=0,
)


# ---------------------------------------------------------------------- 1 neighbours
NEIGHBOR_SEARCHES = ("auto", "all_pairs", "cell_list")


def start_neighbors(model, skin: float, search: str, capacity: int) -> NeighborList:
    """An empty Verlet list of ``model``'s particles, to be built at the first step: ``search`` "all_pairs",
    "cell_list" (hash cells of edge 2 r_max + skin) or "auto" (all pairs up to ALL_PAIRS_MAX particles),
    ``capacity`` neighbour slots per particle."""
    from .errors import ConfigError

    n, dev = model.particle_count, model.device
    if search not in NEIGHBOR_SEARCHES:
        raise ConfigError(f"neighbor_search = {search!r} must be one of {NEIGHBOR_SEARCHES}")
    all_pairs = search == "all_pairs" or (search == "auto" and n <= ALL_PAIRS_MAX)
    dim = int(min(128, max(8, round(n ** (1.0 / 3.0)))))
    cells = dim**3 if not all_pairs else 1
    return NeighborList(
        all_pairs=all_pairs,
        cell_size=2.0 * model.radius_max + skin if n else 1.0,
        skin=skin,
        capacity=capacity,
        count=wp.zeros(n, dtype=int, device=dev),
        indices=wp.zeros(n * capacity, dtype=int, device=dev),
        x_ref=wp.zeros(n, dtype=vec3, device=dev),
        rebuild_flag=wp.ones(1, dtype=int, device=dev),
        cells=CellList(
            dim,
            CELL_CAPACITY,
            wp.zeros(cells, dtype=int, device=dev),
            wp.zeros(cells * CELL_CAPACITY, dtype=int, device=dev),
        ),
    )


def build_neighbors(model, state) -> list:
    """The rebuild of ``state.neighbors`` (from all pairs, or binning into the cell list and then the list:
    ``neighbors.all_pairs``).  Kernels only: it runs inside a conditional graph node."""
    neighbors, overflow = state.neighbors, state.overflow
    cells = neighbors.cells
    binning = []
    if not neighbors.all_pairs:
        binning = [
            ops.Launch(clear_cells, dim=cells.count.shape[0], outputs=[cells.count], device=model.device),
            ops.Launch(
                bin_particles,
                dim=model.particle_count,
                inputs=[state.particle_x],
                outputs=[_cells(state), overflow],
                device=model.device,
            ),
        ]
    return binning + [
        ops.Launch(
            build_neighbor_list,
            dim=model.particle_count,
            inputs=[
                int(neighbors.all_pairs),
                model.particle_count,
                model.particle_radius,
                model.particle_fixed,
                neighbors.skin,
                neighbors.capacity,
                _cells(state),
                state.particle_x,
            ],
            outputs=[neighbors.count, neighbors.indices, neighbors.x_ref, neighbors.rebuild_flag, overflow],
            device=model.device,
        )
    ]


def _cells(state) -> CellSlots:
    n, c = state.neighbors, state.neighbors.cells
    return ops.struct(
        state.arguments,
        CellSlots,
        inv_cell=1.0 / n.cell_size,
        dim=c.dim,
        capacity=c.capacity,
        count=c.count,
        particles=c.particles,
    )


def update_neighbors(m, s, w) -> list:
    """Stage 1: rebuild the neighbour list on the device when the displacement check asked for it."""
    return [ops.If(s.neighbors.rebuild_flag, on_true=build_neighbors(m, s))]


# ---------------------------------------------------------------------- 2 contacts
def contact_model(model, state) -> ContactModel:
    """The :class:`ContactModel` of ``model`` (the contact and health kernels' model argument)."""
    return ops.struct(state.arguments, ContactModel, model)


def _motion(state) -> ParticleMotion:
    x, res, v, w = state.particle_x, state.particle_x_residual, state.particle_v, state.particle_omega
    return ops.struct(state.arguments, ParticleMotion, x=x, x_residual=res, v=v, omega=w)


def step_clock(state) -> StepClock:
    """The :class:`StepClock` of ``state.clock`` (the integrator's, the clock's and the table's kernels)."""
    return ops.struct(state.arguments, StepClock, state.clock)


def force_law_struct(m, s) -> FluidForceLaw:
    """The :class:`FluidForceLaw` of ``m.coupling`` (none without one): the integrator's, the fluid sample's
    and the drag-rate sampling's argument."""
    law = m.coupling.force_law if m.coupling is not None else NO_FLUID_FORCES
    return ops.struct(s.arguments, FluidForceLaw, **law)


def fluid_at_particles(state) -> FluidAtParticles:
    """The :class:`FluidAtParticles` of ``state`` (written by the coupling's sampling, read by the integrator)."""
    return ops.struct(
        state.arguments,
        FluidAtParticles,
        velocity=state.particle_fluid_velocity,
        acceleration=state.particle_fluid_acceleration,
        pressure_force=state.particle_pressure_force,
        porosity=state.particle_porosity,
        drag_rate=state.particle_fluid_drag_rate,
    )


def _neighbors(state) -> NeighborSlots:
    n = state.neighbors
    return ops.struct(state.arguments, NeighborSlots, count=n.count, indices=n.indices)


def _history(state, buffers) -> HistorySlots:
    return ops.struct(state.arguments, HistorySlots, count=buffers.count, partner=buffers.partner, xi=buffers.xi)


def no_cell_force(device) -> SimpleNamespace:
    """The stand-in for the per-cell contact-force sums when none are wanted (``Work.no_cell_force``)."""
    return SimpleNamespace(
        origin=vec3(0.0),
        inv_spacing=vec3(1.0),
        shape=wp.vec3i(1, 1, 1),
        sum=wp.zeros((1, 1, 1), dtype=wp.float64, device=device),
    )


def eval_contacts(m, s, w, parity: int, cell_forces: bool = False) -> list:
    """Stage 2: the launch of the kernel ``eval_contacts`` (or, with ``w.contact_lanes`` set, of
    ``eval_contact_lanes`` and ``merge_contact_lanes``; kernels/contact.py); ``parity`` selects the history
    buffer to read.

    With ``cell_forces`` (the last step of a fluid interval, with a coupling), ``s.coupling.cell_force`` is
    zeroed and each contact's normal force added to the cell of its contact point (the pore-pressure gate).
    """
    contacts = s.contacts
    src, dst = contacts.buffers[parity], contacts.buffers[1 - parity]
    cleared = []
    if cell_forces:
        mc = m.coupling
        origin, inv_spacing, shape, cell_sum = mc.origin, mc.inv_spacing, mc.cell_shape, s.coupling.cell_force
        cleared = [ops.Zero(cell_sum)]
    else:
        blank = w.no_cell_force
        origin, inv_spacing, shape, cell_sum = blank.origin, blank.inv_spacing, blank.shape, blank.sum
    common = [
        contact_model(m, s),
        s.clock.dt,
        _motion(s),
        _neighbors(s),
        s.neighbors.capacity,
        _history(s, src),
        contacts.capacity,
        int(cell_forces),
        origin,
        inv_spacing,
        shape,
    ]
    results = [_history(s, dst), s.particle_f, s.particle_torque, s.particle_overlap]
    lanes = w.contact_lanes
    if lanes is None:
        return cleared + [
            ops.Launch(
                eval_contacts_kernel,
                dim=m.particle_count,
                inputs=common,
                outputs=[cell_sum, *results, s.overflow],
                device=m.device,
            )
        ]
    return cleared + [
        ops.Launch(
            eval_contact_lanes,
            dim=m.particle_count * lanes.lanes,
            inputs=[*common, s.particle_overlap],
            outputs=[cell_sum, lanes.partner, lanes.xi, lanes.sums],
            device=m.device,
        ),
        ops.Launch(
            merge_contact_lanes,
            dim=m.particle_count,
            inputs=[m.particle_count, contacts.capacity, lanes.partner, lanes.xi, lanes.sums],
            outputs=[*results, s.overflow],
            device=m.device,
        ),
    ]


# ---------------------------------------------------------------------- 3 + 4 fluid forces, integration; the clock
def integrate(m, s, w) -> list:
    """Stages 3 + 4: the leapfrog update of every particle, with the fluid forces of ``m.coupling`` (if
    any) from the fluid the particles sampled after the last fluid step."""
    neighbors = s.neighbors
    return [
        ops.Launch(
            integrate_particles,
            dim=m.particle_count,
            inputs=[
                m.particle_inv_mass,
                m.particle_inv_inertia,
                m.particle_fixed,
                m.particle_prescribed_velocity,
                m.particle_radius,
                m.opt.gravity,
                0.5 * neighbors.skin,
                force_law_struct(m, s),
                step_clock(s),
                s.particle_f,
                s.particle_torque,
                neighbors.x_ref,
                fluid_at_particles(s),
            ],
            outputs=[_motion(s), s.particle_exchange_impulse, neighbors.rebuild_flag],
            device=m.device,
        )
    ]


def tick(m, s, w) -> list:
    """The clock: the one-thread update of ``s.clock`` at the end of a step (time, a(t), the table)."""
    return [ops.Launch(advance_clock, dim=1, outputs=[step_clock(s)], device=m.device)]


# ---------------------------------------------------------------------- the frames' health check
def measure(model, state, overlap_out, finite_out) -> list:
    """Per particle: its largest overlap (a fraction of the smaller radius) into ``overlap_out``, 1 into
    ``finite_out`` where x, v and omega are finite."""
    return [
        ops.Launch(
            measure_state,
            dim=model.particle_count,
            inputs=[contact_model(model, state), _motion(state), _neighbors(state), state.neighbors.capacity],
            outputs=[overlap_out, finite_out],
            device=model.device,
        )
    ]


def check_initial_overlap(sim, limit: float) -> None:
    """Evaluate ``sim``'s contacts once (no time advance; the buffers grown until they fit) and refuse a start
    with overlaps above ``limit`` x the smaller radius; the contact forces become the gate's first reference."""
    from .capacity import grow
    from .errors import ConfigError

    m, s = sim.model, sim.state_data
    ops.run(build_neighbors(m, s) + eval_contacts(m, s, sim.work, 0, cell_forces=m.coupling is not None))
    need = s.overflow.numpy().copy()
    if need.any():
        grow(sim, *need.tolist())
        return check_initial_overlap(sim, limit)
    if m.coupling is not None:
        ops.copy(s.coupling.cell_force_prev, s.coupling.cell_force)
    overlap = s.particle_overlap.numpy().copy()  # numpy() is a view on the CPU
    ops.zero(s.particle_overlap)
    ops.zero(s.contacts.buffers[1].count)
    ops.fill(s.neighbors.rebuild_flag, 1)
    i = int(np.argmax(overlap))
    if overlap[i] > limit:
        raise ConfigError(
            f"particle {i} initially overlaps a neighbour or wall by {overlap[i]:.3g} x the smaller radius "
            f"(max_initial_overlap = {limit}): separate the particles or raise the limit"
        )
    return None
