"""An ensemble's output frames on the device: what the host reads of every world at a frame, made by
launches over all the worlds and copied to the host once.

At an output frame (:func:`warpdem.runner.run_frames`) a world is read: its health check
(:meth:`Simulation.health <warpdem.simulation.Simulation.health>`, the overflow and porosity flags, the
fluid's statistics) and whatever the scene's ``on_frame`` reads (``Simulation.state()``,
``excess_pressure()``, ``contact_count()``, the fluid's fields, ``Simulation.read(array)``).  Alone,
each of those reads is a device-to-host copy.  In :func:`warpdem.ensemble.run_worlds` the step call that
ends at a frame says so (:func:`step_to_frame`), and once the batch has advanced every waiting world it
does, per device, for all the worlds at a frame (:class:`FrameGather`):

1. the device part of ``Simulation.health()`` for the worlds that check their health there (the
   neighbour list rebuilt where its flag asks for it, ``kernels/health.py``'s ``measure_state``, the peak
   overlap since the last frame kept and reset), made once per world and launched over (world,
   index) as :mod:`warpdem.wide` launches a step: one launch per operation for all the worlds of one
   structure;
2. one launch of :class:`~warpdem.capacity.SpanCopier` copying every world's frame arrays
   (:func:`frame_arrays`) into one buffer;
3. one device-to-host copy of that buffer.

Each world then holds a :class:`FrameCopy`, valid at its step count.  While its thread works on the
frame (:func:`reading`), :func:`host` answers from it: the frame's readers make no device read.  What
stays once per world is host Python: a FrameCopy object, the numpy views its readers take, and the
scene's own ``on_frame`` work on the host copies (the gather's address table and the wide launches are
made once per set of worlds and buffer layouts).  Outside a batch, or for an array the copy does not
hold, :func:`host` is ``a.numpy()``.  A frame's readers see the arrays as the gather left them (after the
health measure); a write through a Simulation method (``set_body_acceleration``, ...) drops the world's
copy, and a frame that writes a device array itself and reads it back within the frame reads the
gathered value.
"""

from __future__ import annotations

import functools
import logging
import threading
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import ops

log = logging.getLogger("warpdem")

_local = threading.local()


@dataclass(frozen=True)
class FrameRequest:
    """What a step call that ends at a frame asks of the batch: ``health`` (run the health measure;
    :func:`warpdem.runner.check_health` follows), ``full`` (copy every state array: a checkpoint follows)."""

    health: bool = True
    full: bool = False


class FrameCopy:
    """One world's host copy of a frame: ``data`` (the read-back of the device's gather) and ``spans``
    (id of a device array -> (the array, its first 32-bit word in ``data``, numpy dtype, shape)), valid while
    the simulation stays at ``step`` with ``layout`` (its layout version); ``health`` (the measure's
    overlap, finite and peak device arrays, whose copies it holds) until ``Simulation.health`` takes it."""

    def __init__(self, sim, data: np.ndarray, spans: dict, health) -> None:
        self.step, self.layout = sim.step_count, sim.layout_version
        self.data, self.spans, self.health = data, spans, health

    def valid(self, sim) -> bool:
        """Still ``sim``'s copy (a write through a Simulation method drops it), at its step and layout."""
        return sim.frame_copy is self and self.step == sim.step_count and self.layout == sim.layout_version

    def view(self, a: wp.array) -> np.ndarray | None:
        """The read-only host copy of ``a`` (None when the copy does not hold it)."""
        span = self.spans.get(id(a))
        if span is None or span[0] is not a:
            return None
        _a, first, dtype, shape = span
        v = self.data[first : first + a.capacity // 4].view(dtype).reshape(shape)
        v.flags.writeable = False
        return v


def host(a: wp.array) -> np.ndarray:
    """The host copy of the device array ``a``: from the frame copy of the world this thread is reading
    (:func:`reading`) when it holds ``a`` and is still valid (read-only), else ``a.numpy()``."""
    held = getattr(_local, "reading", None)
    if held is not None and held[1].valid(held[0]):
        v = held[1].view(a)
        if v is not None:
            return v
    return a.numpy()


def valid_copy(sim) -> FrameCopy | None:
    copy = getattr(sim, "frame_copy", None)
    return copy if copy is not None and copy.valid(sim) else None


@contextmanager
def reading(sim):
    """While the block runs, this thread's :func:`host` answers from ``sim``'s frame copy (while it is
    valid: until the simulation steps, rewinds or changes its buffers)."""
    copy = valid_copy(sim)
    before = getattr(_local, "reading", None)
    _local.reading = None if copy is None else (sim, copy)
    try:
        yield
    finally:
        _local.reading = before


def step_to_frame(sim, steps: int, request: FrameRequest | None = None) -> None:
    """``sim.step(steps)`` ending at an output frame (``steps`` may be 0: a frame before any step).  In a
    batch of :func:`warpdem.ensemble.run_worlds` the batch then makes the world's :class:`FrameCopy`
    (``request``: what it holds, default :class:`FrameRequest`); alone, ``sim.step(steps)``."""
    if sim.batch is None:
        sim.step(steps)
        return
    sim.batch.request(sim, int(steps), frame=request or FrameRequest())


def frame_arrays(sim, full: bool) -> dict[str, wp.array]:
    """The arrays a frame may read, by name: every state array (``State.arrays()``: the solvers' statistics
    and the low-porosity flag included) and the overflow flags; without ``full`` less those declared per
    slot (the neighbour indices, the contact histories' partners and springs: what only a checkpoint reads)."""
    from .model import declarations

    s = sim.state_data
    arrays = {**s.arrays(), "overflow": sim.overflow}
    if not full:
        slots = {f"{p}{k}" for p, r in s.records() for k, d in declarations(r).items() if d["shape"] == "slots"}
        arrays = {k: a for k, a in arrays.items() if k not in slots}
    return arrays


def health_program(sim, buffers: tuple, _first: int = 0, _count: int = 1) -> list:
    """The device part of ``Simulation.health()`` as data: the neighbour list rebuilt when its flag is
    set, the measure into ``buffers`` (overlap, finite), the peak overlap since the last frame copied
    into ``buffers[2]`` and reset."""
    from .dem import measure, update_neighbors

    m, s = sim.model, sim.state_data
    overlap, finite, peak = buffers
    return [
        *update_neighbors(m, s, sim.work),
        *measure(m, s, overlap, finite),
        ops.Copy(peak, s.particle_overlap),
        ops.Zero(s.particle_overlap),
    ]


def health(sim):
    """:meth:`warpdem.simulation.Simulation.health`: per particle, in the scene's order, its overlap now, the
    peak overlap since the last call, and whether x, v and omega are finite.  In an ensemble's frame from
    the world's frame copy (measured with every world's, once per copy); alone, or where the frame's
    neighbour-list rebuild overflowed (the list is then grown and the measure made again), measured here."""
    from types import SimpleNamespace

    from .capacity import grow
    from .dem import build_neighbors, measure
    from .precision import real

    m, s, ids = sim.model, sim.state_data, sim.memory.to_ids
    copy = valid_copy(sim)
    if copy is not None and copy.health is not None:
        held, copy.health = copy.health, None
        overlap, finite, peak = (copy.view(a) for a in held)
        need = copy.view(sim.overflow)
        if not (need[0] or need[2]):
            return SimpleNamespace(overlap=ids(overlap), peak=ids(peak), finite=ids(finite))
        grow(sim, int(need[0]), 0, int(need[2]))  # the frame's rebuilt list is incomplete
        ops.run(build_neighbors(m, s))
    else:
        peak = None
        if s.neighbors.rebuild_flag.numpy()[0]:
            ops.run(build_neighbors(m, s))
            need = s.overflow.numpy().copy()
            if need[0] or need[2]:  # the list would be incomplete: grow and rebuild
                grow(sim, int(need[0]), 0, int(need[2]))
                ops.run(build_neighbors(m, s))
    overlap = wp.empty(m.particle_count, dtype=real, device=m.device)
    finite = wp.empty(m.particle_count, dtype=int, device=m.device)
    ops.run(measure(m, s, overlap, finite))
    if peak is None:
        peak = s.particle_overlap.numpy().copy()
        ops.zero(s.particle_overlap)
    return SimpleNamespace(overlap=ids(overlap.numpy()), peak=ids(peak), finite=ids(finite.numpy()))


def _layout(a: wp.array) -> tuple:
    """(numpy dtype, shape) of ``a.numpy()``."""
    face = a.__cuda_array_interface__ if a.device.is_cuda else a.__array_interface__
    return np.dtype(face["typestr"]), tuple(face["shape"])


class FrameGather:
    """The frames of the worlds of one device (module docstring): the health measure launched wide, every
    world's frame arrays gathered by one copy launch and read back at once."""

    def __init__(self, device) -> None:
        from .capacity import SpanCopier

        self.device = wp.get_device(device)
        self.copier = SpanCopier(self.device)
        self._buffer: wp.array | None = None
        #: ("measure", (uid, layout version) of each world) -> [(worlds, WideSteps)] or None; ("gather", ...)
        #: -> the gather's plan (_gather_plan)
        self._plans: dict = {}
        self._health: dict = {}  # uid of a world -> its health measure's (overlap, finite, peak) device arrays
        #: device-to-host copies made (one per gather), for tests and benchmarks
        self.reads = 0

    def gather(self, sims: list, requests: list) -> None:
        """Set ``sim.frame_copy`` of each of ``sims`` (at a frame, ``requests`` their FrameRequests)."""
        self._measure([s for s, r in zip(sims, requests, strict=True) if r.health and s.model.particle_count])
        key = ("gather", *((s.uid, s.layout_version, r.health, r.full) for s, r in zip(sims, requests, strict=True)))
        plan = self._plans.get(key)
        if plan is None:
            if len(self._plans) > 16:
                self._plans.clear()
            plan = self._plans[key] = self._gather_plan(sims, requests)
        words, copy, spans, health = plan
        copy()
        data = self._buffer.numpy()
        self.reads += 1
        data = data[:words] if self.device.is_cuda else data[:words].copy()  # (on the CPU: a view of the buffer)
        for s, world_spans, world_health in zip(sims, spans, health, strict=True):
            s.frame_copy = FrameCopy(s, data, world_spans, world_health)

    def _gather_plan(self, sims: list, requests: list) -> tuple:
        """(words, the copy launch, per world its spans and health arrays) of a gather of ``sims``, made once
        per set of worlds and layouts: the device buffer sliced and the address table written here."""
        spans, health, pairs, words = [], [], [], 0
        for s, r in zip(sims, requests, strict=True):
            measured = r.health and s.model.particle_count
            arrays = list(frame_arrays(s, r.full).values()) + list(self._buffers(s) if measured else ())
            world = {}
            for a in arrays:
                if a.is_contiguous and a.capacity % 4 == 0:
                    words += words % 2  # 8-byte aligned: a float64 view of the host copy
                    world[id(a)] = (a, words, *_layout(a))
                    words += a.capacity // 4
            spans.append(world)
            health.append(self._buffers(s) if measured else None)
        if self._buffer is None or self._buffer.size < words:
            self._buffer = wp.empty(max(words, 1), dtype=wp.int32, device=self.device)
            self._plans = {k: v for k, v in self._plans.items() if k[0] != "gather"}  # sliced from the old buffer
        buf = self._buffer
        for world in spans:
            pairs += [(buf[w : w + a.capacity // 4], a) for a, w, _dtype, _shape in world.values()]
        return words, self.copier.prepare(pairs), spans, health

    def _buffers(self, sim) -> tuple:
        """(overlap, finite, peak) device arrays of ``sim``'s health measure, made once per world."""
        from .precision import real

        n = sim.model.particle_count
        held = self._health.get(sim.uid)
        if held is None or held[0].shape[0] != n:
            dev = self.device
            held = (wp.empty(n, dtype=real, device=dev), wp.empty(n, dtype=int, device=dev))
            held = self._health[sim.uid] = (*held, wp.empty(n, dtype=real, device=dev))
        return held

    def _measure(self, sims: list) -> None:
        """The health measure of ``sims``: one wide launch per operation per step structure."""
        if not sims:
            return
        from .ops import UnsupportedStep
        from .wide import batched_wide

        key = ("measure", *((s.uid, s.layout_version) for s in sims))
        if key not in self._plans:
            try:
                launches = [functools.partial(health_program, s, self._buffers(s)) for s in sims]
                parts = batched_wide(launches, 1, self.device)
                plans = [([sims[k] for k in members], plan) for members, plan in parts]
            except UnsupportedStep as exc:  # each world's measure launched by itself
                log.warning("the frames' health measure cannot be launched over the worlds (%s): world by world", exc)
                plans = None
            if len(self._plans) > 16:
                self._plans.clear()
            self._plans[key] = plans
        plans = self._plans[key]
        if plans is None:
            for s in sims:
                ops.run(health_program(s, self._buffers(s)))
            return
        for _worlds, plan in plans:
            plan.launch(0, 1)


def state(sim):
    """:meth:`warpdem.simulation.Simulation.state`: x (the position plus its compensated remainder), v,
    omega, force (N, 3), float64 host copies in the scene's order; time [s]; step."""
    from types import SimpleNamespace

    s, ids = sim.state_data, sim.memory.to_ids
    return SimpleNamespace(
        x=ids(host(s.particle_x).astype(np.float64) + host(s.particle_x_residual)),
        v=ids(host(s.particle_v).astype(np.float64)),
        omega=ids(host(s.particle_omega).astype(np.float64)),
        force=ids(host(s.particle_f).astype(np.float64)),
        time=sim.time,
        step=sim.step_count,
    )


def fields(sim):
    """:meth:`warpdem.simulation.Simulation.fields`: the fluid's cell fields, float64 host copies, by the
    glossary's names (docs/model.md): ``p_rel`` the pressure relative to the frame-hydrostatic one, ``p_ex``
    the excess pore pressure of the scene's model (the separate field under "paper", else ``p_rel``), both
    [Pa]; ``porosity`` [-]; ``velocity`` (nx, ny, nz, 3) [m/s], the interstitial velocity at the cell centres."""
    from types import SimpleNamespace

    from .errors import SimulationError

    if sim.fluid is None:
        raise SimulationError("fields: the scene has no fluid grid")
    f = sim.fluid
    return SimpleNamespace(
        p_rel=f.pressure(),
        p_ex=sim.excess_pressure(),
        porosity=f.porosity(),
        velocity=f.cell_velocity(),
    )


__all__ = [
    "FrameCopy",
    "FrameGather",
    "FrameRequest",
    "fields",
    "frame_arrays",
    "health",
    "host",
    "state",
    "reading",
    "step_to_frame",
]
