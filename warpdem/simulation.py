"""The :class:`Simulation`: the façade of a run over its Model, State and Work (warpdem/step.py), which runs many
steps as captured graphs or persistent-kernel launches and repeats a call whose buffers overflowed."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import warp as wp

from . import capacity, checkpoint, frames, motion, ops, order
from . import coupling as couple
from . import pore_pressure as pore
from .dem import check_initial_overlap
from .errors import ConfigError, SimulationError, check_int_range, check_positive, check_positive_int, check_vec3
from .frames import host
from .model import Model
from .motion import Sinusoid
from .persistent import STEP_KERNELS, check_step_kernel, choose_step_kernel, launch_stretch
from .precision import vec3
from .step import Option, build, program
from .timestep import TimeStepReport, reference_speed_of, report_time_step, time_step_report

_UIDS = itertools.count()


class Simulation:
    """Advances a :class:`~warpdem.model.Model` in time (docs/architecture.md, "Simulation options").

    model              the scene (``SceneBuilder.finalize``); ``self.model`` is its completed, frozen copy
    dt                 DEM time step [s], > 0 (compared with the Rayleigh and Hertz steps: a warning)
    gravity            [m/s^2]
    skin               Verlet skin [m], default 0.2 x the smallest radius
    neighbor_capacity, contact_capacity  initial slots per particle (grown on overflow)
    reference_speed    impact speed [m/s] of the reported Hertz contact time (default: timestep.reference_speed_of)
    graph_steps        steps per captured graph or persistent launch (default 200)
    fluid_substeps     N: the fluid advances once every N DEM steps, by N dt
    max_initial_overlap  largest initial overlap / smaller radius accepted (default 0.01)
    neighbor_search    "auto" (all pairs up to dem.ALL_PAIRS_MAX particles, else the cell list), "all_pairs",
                       "cell_list": the same list either way
    reorder_interval   steps between sorts of the particle arrays by grid cell (warpdem/order.py); 0: never
    step_kernel        "graph", "persistent" (one thread block runs a stretch of steps: warpdem/persistent.py)
                       or "auto" (persistent.choose_step_kernel)
    block_dim          threads of the persistent kernel's block, 1..1024
    run_steps          how many steps the caller means to run (0: not said): a hint for "auto" on the CPU
    contact_lanes      threads per particle in the contact stage, 1..64 (default 1; docs/notes/step.md)
    """

    def __init__(
        self,
        model: Model,
        dt: float,
        gravity=(0.0, 0.0, -9.81),
        skin: float | None = None,
        neighbor_capacity: int = 32,
        contact_capacity: int = 16,
        reference_speed: float | None = None,
        graph_steps: int = 200,
        fluid_substeps: int = 1,
        max_initial_overlap: float = 0.01,
        neighbor_search: str = "auto",
        reorder_interval: int = 0,
        step_kernel: str = "auto",
        block_dim: int = 256,
        contact_lanes: int = 1,
        run_steps: int = 0,
    ) -> None:
        if not isinstance(model, Model):
            raise ConfigError(f"model must be a warpdem.Model (SceneBuilder.finalize()), got {type(model).__name__}")
        n, dev = model.particle_count, model.device
        self.device = dev  # (the step's Model, State, Work and fluid below: warpdem/step.py)
        dt, substeps = check_positive("dt", dt, "s"), check_positive_int("fluid_substeps", fluid_substeps)
        opt = Option(dt=dt, fluid_substeps=substeps, gravity=vec3(*check_vec3("gravity", gravity)))
        self.graph_steps = check_positive_int("graph_steps", graph_steps)
        self.block_dim = check_step_kernel(step_kernel, block_dim)
        self.requested_step_kernel = step_kernel
        check_int_range("run_steps", run_steps, 0, None, "steps; 0: not said")
        self.contact_lanes = check_int_range("contact_lanes", contact_lanes, 1, 64, "threads per particle")
        self.reorder_interval = check_int_range("reorder_interval", reorder_interval, 0, None, "steps; 0: never")
        self.max_initial_overlap = max_initial_overlap
        skin = 0.2 * model.radius_min if skin is None else check_positive("skin", skin, "m")
        neighbor_slots = check_positive_int("neighbor_capacity", neighbor_capacity)
        contact_slots = check_positive_int("contact_capacity", contact_capacity)
        #: the step's Model (frozen; a reordering replaces it), State, Work and the host side of its fluid
        self.model, self.state_data, self.work, self.fluid = build(
            model, opt, skin, neighbor_search, neighbor_slots, contact_slots, self.contact_lanes
        )
        #: steps after which the pattern of launches repeats (contact-buffer parity, fluid interval)
        self.step_period = math.lcm(2, substeps)
        cells = 0 if self.fluid is None else int(np.prod(self.fluid.grid.shape))
        self.step_kernel = choose_step_kernel(step_kernel, dev, n, cells, self.block_dim, run_steps)

        self._steps = 0
        self.snapshots = capacity.Snapshots(dev)  # the overflow snapshot of the last call (warpdem/capacity.py)
        self.memory = order.MemoryOrder(n)  # the particles' memory order (warpdem/order.py)
        self._graphs: dict = {}  # (chunk, phase) -> captured graph; "persistent" -> PersistentSteps
        #: counts the changes of the device arrays a recorded launch points to (a batch's kernels are rebuilt)
        self.layout_version = 0
        #: a number no other Simulation of this process has (a batch's kernels are cached by it, not by id())
        self.uid = next(_UIDS)
        from .runner import current_batch

        #: the warpdem.ensemble batch this simulation's step() calls go to (None: it steps alone)
        self.batch = current_batch()
        #: this world's host copy of its last output frame in a batch (warpdem/frames.py), else None
        self.frame_copy = None
        reference_speed = reference_speed_of(model, gravity) if reference_speed is None else reference_speed
        self.time_step: TimeStepReport = time_step_report(model, dt, reference_speed)
        report_time_step(self.time_step)
        if self.coupling is not None:
            couple.reset(self.model, self.state_data, self.work)
        if n:
            check_initial_overlap(self, max_initial_overlap)

    # ------------------------------------------------------------------ the steps
    def program(self, first: int, count: int) -> list:
        """Steps ``first .. first + count - 1`` as data (warpdem/step.py ``program``): what a captured graph
        holds, and what the persistent kernel and a batch of worlds are made from."""
        return program(self.model, self.state_data, self.work, first, count)

    def launch_steps(self, count: int, first: int) -> None:
        """Run steps ``first .. first + count - 1`` (:meth:`program`) launch by launch."""
        ops.run(self.program(first, count))

    def run_launches(self, count: int) -> None:
        """Run ``count`` steps in stretches of ``graph_steps``: a captured graph each, or a launch of the
        persistent kernel."""
        if self.model.particle_count == 0 and self.fluid is None:
            raise SimulationError("the scene has neither particles nor a fluid grid")
        while count > 0:
            chunk, phase = min(count, self.graph_steps), self._steps % self.step_period
            if self.step_kernel == "persistent":
                if not launch_stretch(self, self._graphs, phase, chunk):
                    self.step_kernel = "graph"
                    continue
            else:
                graph = self._graphs.get((chunk, phase))
                if graph is None:
                    with wp.ScopedCapture(device=self.device) as capture:
                        self.launch_steps(chunk, phase)
                    graph = self._graphs[(chunk, phase)] = capture.graph
                wp.capture_launch(graph)
            self._steps += chunk
            count -= chunk

    def step(self, steps: int = 1) -> None:
        """Advance ``steps`` DEM steps.

        The host synchronises once, at the end, to check the device's overflow flags; if a neighbour or contact
        buffer overflowed, the buffers grow and the whole call is repeated from the state it started from, so
        no contact is ever lost.  A simulation built inside :func:`warpdem.ensemble.run_worlds` hands the call
        to its batch, which advances every world waiting there in one launch, with the same repetition world
        by world.
        """
        steps = int(steps)
        if steps < 0:
            raise ConfigError(f"steps = {steps} must be >= 0")
        if steps == 0:
            return
        if self.batch is not None:
            self.batch.request(self, steps)
            return
        self.begin_call()
        for _attempt in range(8):
            self.run_launches(steps)
            if not self.repeat_after_overflow():
                return
        raise self.overflow_error()

    def begin_call(self, copy: bool = True) -> list:
        """What a :meth:`step` call does before its steps: the due reordering, the snapshot to repeat from.
        With ``copy`` False the snapshot's copies are returned as (dst, src) pairs instead of made: a batch
        makes those of all its worlds in one launch (warpdem/ensemble.py)."""
        if self.reorder_interval and self._steps - self.memory.last_reorder >= self.reorder_interval:
            self.reorder()
        pairs = self.snapshots.take(self)
        if copy:
            self.snapshots.copier.copy(pairs)
            return []
        return pairs

    def repeat_after_overflow(self, need: np.ndarray | None = None) -> bool:
        """After a call's steps: False if no buffer overflowed; else back to the call's snapshot with the
        buffers enlarged, True (the call's steps are to be run again).  ``need``: the overflow flags already
        read back (a batch reads all its worlds' at once), else read here."""
        need = self.overflow.numpy().copy() if need is None else need
        if not need.any():
            return False
        self.snapshots.restore(self)
        capacity.grow(self, *need.tolist())
        return True

    @staticmethod
    def overflow_error() -> SimulationError:
        return SimulationError("neighbour, contact or cell buffers kept overflowing after 8 enlargements")

    def layout_changed(self) -> None:
        """The device arrays a recorded launch points to changed (buffers grown, a new Model): the captured
        graphs and the launch arguments are made again."""
        self.state_data.arguments.clear()
        self._graphs.clear()
        self.layout_version += 1

    def reorder(self) -> None:
        """Sort the particle arrays by the Morton code of their hash cell (warpdem/order.py)."""
        order.reorder(self)

    def rewind_point(self) -> int | None:
        """The step count :meth:`rewind` goes back to (None: nothing to rewind to)."""
        return None if self.snapshots.last is None else self.snapshots.last[0]

    def rewind(self) -> None:
        """Go back to the state at the start of the last :meth:`step` call (the last good frame)."""
        if self.snapshots.last is None:
            raise SimulationError("nothing to rewind to: no step() call since the start or the last reorder")
        self.snapshots.restore(self)

    # ------------------------------------------------------------------ state transfer and checkpoints
    def particle_state(self) -> dict[str, np.ndarray]:
        """The particles' state with their contact history (host copies, the scene's order), for
        :meth:`load_particle_state` of another simulation of the same particles (warpdem/checkpoint.py)."""
        return checkpoint.particle_state(self)

    def load_particle_state(self, data: dict[str, np.ndarray]) -> None:
        """Start from another simulation's :meth:`particle_state` (same particles, same order), before a step."""
        checkpoint.load_particle_state(self, data)

    def save_checkpoint(self, path, extra: dict[str, np.ndarray] | None = None, identity: dict | None = None) -> None:
        """Every state array, the step count and capacities to ``path`` (warpdem/checkpoint.py), with the
        caller's ``extra`` arrays and the ``identity`` a resume must match; resumed, bit for bit on the CPU."""
        checkpoint.save(self, path, extra, identity)

    def load_checkpoint(self, path, identity: dict | None = None) -> dict[str, np.ndarray]:
        """Restore a :meth:`save_checkpoint` file into this (identically built) simulation; returns ``extra``.
        A damaged file or one of another run (``identity``, build, particle count, dt) is refused, saying why."""
        return checkpoint.load(self, path, identity)

    def set_body_acceleration(self, acceleration) -> None:
        """Frame acceleration on every free particle: a :class:`Sinusoid` or a constant vector [m/s^2]."""
        motion.set_body_acceleration(self, acceleration)

    def set_table_motion(self, acceleration: Sinusoid) -> None:
        """Move the fixed particles with a table of acceleration ``acceleration``, before the first step."""
        motion.set_table_motion(self, acceleration)

    # ------------------------------------------------------------------ read-back
    overflow = property(lambda self: self.state_data.overflow, doc="State.overflow: slots a step needed")
    clock = property(lambda self: self.state_data.clock, doc="State.clock (model.Clock)")
    neighbors = property(lambda self: self.state_data.neighbors, doc="State.neighbors (model.NeighborList)")
    contacts = property(lambda self: self.state_data.contacts, doc="State.contacts (model.ContactHistory)")
    coupling = property(lambda self: self.model.coupling, doc="Model.coupling (coupling.CouplingModel) or None")
    pore_pressure = property(lambda self: self.model.pore_pressure, doc="Model.pore_pressure or None")
    step_count = property(lambda self: self._steps, doc="steps taken")
    time = property(lambda self: self._steps * self.dt, doc="simulated time [s] (step count x dt)")
    dt = property(lambda self: self.model.opt.dt, doc="the DEM step [s] (Model.opt)")
    gravity = property(lambda self: self.model.opt.gravity, doc="gravity, vec3 [m/s^2] (Model.opt)")
    fluid_substeps = property(lambda self: self.model.opt.fluid_substeps, doc="DEM steps per fluid step (Model.opt)")

    def set_step_count(self, steps: int) -> None:
        """The step count of a restored state (a snapshot, a checkpoint)."""
        self._steps = int(steps)

    def advance_step_count(self, steps: int) -> None:
        """Count ``steps`` steps that a batch launch ran for this simulation (warpdem/ensemble.py)."""
        self._steps += int(steps)

    def excess_pressure(self) -> np.ndarray:
        """(nx, ny, nz) excess pore water pressure p_ex [Pa] of the scene's pore-pressure model (host copy)."""
        if self.fluid is None:
            raise SimulationError("excess_pressure: the scene has no fluid grid")
        return pore.excess_pressure(self.model, self.state_data)

    def state(self) -> SimpleNamespace:
        """Host copies (float64): x (position + compensated remainder), v, omega (N, 3) [m, m/s, rad/s];
        force (N, 3) [N] of the last contact evaluation; time [s]; step (warpdem/frames.py)."""
        return frames.state(self)

    def fields(self) -> SimpleNamespace:
        """The fluid's cell fields (host copies, float64; docs/model.md's glossary): p_rel, p_ex [Pa], porosity
        [-], velocity (nx, ny, nz, 3) [m/s] at the cell centres (warpdem/frames.py)."""
        return frames.fields(self)

    def contact_count(self) -> np.ndarray:
        """Number of contacts of each particle after the last step (host copy)."""
        return self.memory.to_ids(host(self.contacts.buffers[self._steps % 2].count))

    def read(self, array: wp.array) -> np.ndarray:
        """The host copy of one of this simulation's device arrays, for an output frame: in an ensemble from
        the frame's copy of every world (read-only; warpdem/frames.py), else ``array.numpy()``."""
        return host(array)

    def health(self) -> SimpleNamespace:
        """Per-particle health (host copies, for output frames): overlap now / the smaller radius, peak since
        the last call, finite (1 where x, v and omega are finite); warpdem/frames.py."""
        return frames.health(self)


__all__ = ["STEP_KERNELS", "Simulation", "Sinusoid", "check_step_kernel"]
