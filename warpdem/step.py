"""One step of the model (docs/architecture.md, ../SEED.md): the stages in their order, each a launcher
``f(m, s, w)`` over the :class:`~warpdem.model.Model` (what the step reads and never writes), the
:class:`~warpdem.model.State` (what evolves) and the :class:`Work` (one step's scratch), as MuJoCo Warp's
``forward(m, d)`` and Newton's ``step(state_in, state_out, control, contacts, dt)`` read.

A stage returns the operations it makes, as data (:mod:`warpdem.ops`: launches, zeros, fills, copies,
and the device-side branch and loop, ``ops.If`` and ``ops.While``), so that the same program is run and
captured as a graph, walked by the persistent step kernel (warpdem/persistent.py) or launched over many
worlds at once (warpdem/wide.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from . import coupling, dem, fluid_step, pore_pressure


@dataclass(frozen=True)
class Option:
    """The step's settings (``m.opt``; MuJoCo's ``m.opt``).

    dt              the DEM step [s] (host; its device copy is ``State.clock.dt``, which the kernels read)
    fluid_substeps  N: the fluid advances once every N DEM steps, by N dt
    gravity         vec3 [m/s^2]
    """

    dt: float
    fluid_substeps: int
    gravity: object


@dataclass
class Work:
    """One step's scratch: written and read within a step, never carried to the next (``w``).

    contact_lanes  the contact stage's per-lane partial sums with several threads per particle (None: one)
    no_cell_force  the stand-in for the gate's per-cell contact-force sums on the steps that make none
    fluid          the fluid step's scratch and the coupling's sources (warpdem.fluid_step.FluidWork)
    coupling       the coupling's pads and table shift (warpdem.coupling.CouplingWork)
    """

    contact_lanes: object
    no_cell_force: object
    fluid: fluid_step.FluidWork | None = None
    coupling: coupling.CouplingWork | None = None


def build(
    scene, opt: Option, skin: float, neighbor_search: str, neighbor_slots: int, contact_slots: int, contact_lanes: int
):
    """The step's Model (``scene`` completed with ``opt`` and its fluid, coupling and pore-pressure parts),
    its State at t = 0 (the clock at rest, an empty neighbour list of ``neighbor_slots`` per particle, an
    empty contact history of ``contact_slots``), its Work, and the FluidSolver of the scene's fluid (None
    without one): (m, s, w, fluid)."""
    import dataclasses

    from .capacity import contact_lane_buffers
    from .model import Clock, ContactBuffers, ContactHistory

    n, dev = scene.particle_count, scene.device
    s = scene.state()
    s.clock = Clock.start(opt.dt, dev)
    s.neighbors = dem.start_neighbors(scene, skin, neighbor_search, neighbor_slots)
    s.contacts = ContactHistory(contact_slots, [ContactBuffers.empty(n, contact_slots, dev) for _ in range(2)])
    s.overflow = wp.zeros(3, dtype=int, device=dev)
    w = Work(
        contact_lanes=contact_lane_buffers(scene.particle_count, contact_lanes, s.contacts.capacity, scene.device),
        no_cell_force=dem.no_cell_force(scene.device),
    )
    if scene.fluid_setup is None:
        return scene.complete(opt), s, w, None
    from .coupling import CouplingConfig
    from .fluid import FluidConfig, FluidSolver
    from .precision import real

    grid, config, couple, pore = scene.fluid_setup
    pore_pressure.check_settings(pore, config, couple)
    config, couple = config or FluidConfig(), couple or CouplingConfig()
    if pore is not None:  # the model sets the continuity's storage and volume source
        config = dataclasses.replace(config, inverse_bulk_modulus=pore.storage)
        couple = dataclasses.replace(couple, volume_source=pore.volume_source)
    fluid = FluidSolver(grid, config, device=scene.device)
    fluid.set_dt(opt.dt * opt.fluid_substeps)
    fluid.clock = s.clock
    s.fluid = fluid.state
    s.cell_p_ex = wp.zeros(tuple(grid.shape), dtype=real, device=scene.device)  # the paper's p_ex; else zeros
    w.fluid = fluid.work
    parts = None
    if scene.particle_count:  # (makes s.coupling)
        parts, w.coupling = coupling.build(couple, fluid.model, scene, s, opt.dt * opt.fluid_substeps)
    return scene.complete(opt, fluid.model, parts, pore), s, w, fluid


def fluid_steps_after(m, k: int) -> bool:
    """True when the fluid advances after DEM step ``k`` (0-based): the last step of a fluid interval."""
    return m.fluid is not None and (k + 1) % m.opt.fluid_substeps == 0


def program(m, s, w, first: int, count: int) -> list:
    """Steps ``first .. first + count - 1`` as data: the operations their stages make, in order
    (warpdem/ops.py: Launch, Zero, Fill, Copy, If, While).  ``ops.run`` runs it (a captured graph holds
    that), and the persistent step kernel and the wide launches over worlds are made from it
    (warpdem/persistent.py, warpdem/wide.py)."""
    return [op for k in range(first, first + count) for op in step(m, s, w, k)]


def step(m, s, w, k: int) -> list:
    """DEM step number ``k`` (0-based) and, after the last of a fluid interval, the fluid step: its
    operations (graph-capturable).  The numbers are the stages of docs/architecture.md."""
    fluid_now = fluid_steps_after(m, k)
    coupled = m.coupling is not None
    out = []
    if m.particle_count:
        out += dem.update_neighbors(m, s, w)  # 1 neighbours (when the skin demands)
        out += dem.eval_contacts(m, s, w, k % 2, cell_forces=coupled and fluid_now)  # 2 contacts (+ the gate's sums)
        out += dem.integrate(m, s, w)  # 3 fluid forces + 4 leapfrog
    if fluid_now:
        if coupled:
            out += coupling.porosity(m, s, w)  # 5 porosity, gate, volume source, momentum exchange
            out += pore_pressure.generate(m, s, w)  # 5 the paper's p_ex = -K_w G d(eps)
        out += fluid_step.advance(m, s, w)  # 6 predictor + 7 HSMAC, over N dt
        if coupled:
            out += coupling.sample(m, s, w)  # u, du/dt, grad(p_rel + p_ex), eps at the beads for the next interval
    out += dem.tick(m, s, w)  # clock, a(t), the table
    return out


__all__ = ["Option", "Work", "build", "fluid_steps_after", "program", "step"]
