"""Ensembles: many independent worlds (packings, parameter variants) advanced together.

A world is an ordinary :class:`~warpdem.simulation.Simulation`; worlds share no array, so nothing of
one (contacts, fluid, coupling) can reach another.  What they share is the launch: worlds whose steps
have the same structure -- the same operations in the same order, with sizes, pointers and values of
their own -- run as one launch of the persistent step kernel (:mod:`warpdem.persistent`), world w in
thread block w.  On CUDA the blocks run side by side; on the CPU one launch runs them one after
another.  With ``Batch(kernel="wide")`` every operation of the step is instead one launch over
(world, index) for all the worlds (:mod:`warpdem.wide`); ``kernel="auto"`` (the default) takes that
way for the worlds of one CUDA device from :data:`WIDE_FROM_WORLDS` on (:func:`batch_kernel`, chosen
by measurement).  Either way a world's kernel code is the one
it runs alone, so its result is the same bit for bit (on the CPU).

Two ways in:

* :class:`Batch` -- the Python API: ``Batch(sims).step(n)`` advances every simulation by ``n`` steps.
* :func:`run_worlds` -- any code written for one simulation (a scene's ``run``) runs once per world,
  each in a thread of its own.  Only one thread runs at a time, in world order; a thread's
  ``Simulation.step`` call waits until every unfinished world is waiting in one, and the batch then
  advances all of them in one launch per step structure.  A step call that ends at an output frame
  (:func:`warpdem.runner.run_frames`) has the batch make the frame of every world there at once: the
  health measure launched over the worlds, every world's frame arrays gathered and read back in one
  copy per device, the world's readers answering from that copy (:mod:`warpdem.frames`).  Everything
  else a world does (building, deposition, its frame's host work, files) stays what the one-world code does.

Worlds in one launch must use the persistent step kernel; a world whose ``step_kernel = "auto"``
chose captured graphs takes the persistent kernel in a batch of several worlds (on the CPU the two
are the same bit for bit, ``warpdem/persistent.py``).  A world with ``step_kernel = "graph"`` is
advanced by itself, in the same call.

Several GPUs: :func:`split_worlds` deals the worlds out to devices (one batch per device, round
robin); a scene run with ``--replicas`` uses every device of the ``--device`` list it is given.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

from .errors import ConfigError, SimulationError
from .runner import set_current_batch

log = logging.getLogger("warpdem")

_local = threading.local()

#: Batch(kernel=...): how the worlds of one step structure are launched ("auto": :func:`batch_kernel`)
BATCH_KERNELS = ("auto", "persistent", "wide")
#: "auto" launches the worlds of a CUDA device wide from this many on, below it with the persistent kernel:
#: measured on an H100 (the seed slab, float64, docs/performance.md), world-steps/s persistent against wide:
#: 8.5e5 / 4.7e5 at M = 64, 2.25e6 / 1.43e6 at 256, 2.60e6 / 2.53e6 at 1 024, 1.96e6 / 3.34e6 at 4 096
WIDE_FROM_WORLDS = 2048


def batch_kernel(kernel: str, worlds: int, device) -> str:
    """The way ``worlds`` worlds of one ``device`` are launched for ``Batch(kernel=kernel)``: "auto" is
    "wide" on CUDA from :data:`WIDE_FROM_WORLDS` worlds on, else "persistent" (on the CPU the persistent
    kernel is the faster at every M: docs/performance.md)."""
    if kernel != "auto":
        return kernel
    import warp as wp

    return "wide" if wp.get_device(device).is_cuda and worlds >= WIDE_FROM_WORLDS else "persistent"


class Batch:
    """Advances simulations together: one launch of the persistent step kernel for the worlds of each
    step structure (and phase of their step pattern); the overflow check, buffer growth and repetition
    of :meth:`Simulation.step` world by world.

    sims    the worlds (Simulations built from models of their own; on several devices, each device's
            worlds are launched before any is waited for)
    kernel  how the worlds of one step structure are launched (:data:`BATCH_KERNELS`): "persistent"
            (one launch of the persistent step kernel per stretch of steps, a thread block per world:
            warpdem/persistent.py), "wide" (every operation of the step one launch over (world, index)
            for all worlds, replayed as captured graphs: warpdem/wide.py) or "auto" (default:
            :func:`batch_kernel`, by the device and the number of worlds)
    """

    def __init__(self, sims: Sequence = (), kernel: str = "auto") -> None:
        if kernel not in BATCH_KERNELS:
            raise ConfigError(f"kernel = {kernel!r} must be one of {BATCH_KERNELS}")
        self.sims = list(sims)
        self.kernel = kernel
        self._gathers: dict = {}  # device -> capacity.FlagGather (the snapshots' copies, the flags' read-back)
        self._frames: dict = {}  # device -> frames.FrameGather (the output frames' measure, copies, read-back)
        self._plans: dict = {}  # ((uid, layout version) of each world) -> [(worlds, PersistentSteps | WideSteps)]
        self.lockstep = None
        for s in self.sims:
            s.batch = None  # stepped through step() of this object, not through its own requests

    @classmethod
    def from_builders(cls, builders: Sequence, device=None, kernel: str = "auto", **simulation_kwargs) -> Batch:
        """A batch of one world per :class:`~warpdem.model.SceneBuilder` (each finalized on ``device``),
        every Simulation made with ``simulation_kwargs`` (``dt``, ``gravity``, ...), launched as ``kernel``
        says (:data:`BATCH_KERNELS`)."""
        from .simulation import Simulation

        return cls([Simulation(b.finalize(device), **simulation_kwargs) for b in builders], kernel=kernel)

    def step(self, steps: int = 1) -> None:
        """Advance every simulation of the batch by ``steps`` steps."""
        steps = int(steps)
        if steps < 0:
            raise ConfigError(f"steps = {steps} must be >= 0")
        if steps:
            self.advance(self.sims, steps)

    # ------------------------------------------------------------------ one call for many worlds
    def advance(self, sims: list, steps: int) -> None:
        """Run ``steps`` steps of each of ``sims``, as :meth:`Simulation.step` does for one: snapshot,
        steps, overflow check; the worlds whose buffers overflowed go back to their snapshot with
        larger buffers and run the call again (the others are done).  The snapshots of a device's
        worlds are one launch, and their overflow flags one read-back."""
        by_device: dict = {}
        for s in sims:
            by_device.setdefault(str(s.device), []).extend(s.begin_call(copy=False))
        for device, pairs in by_device.items():
            self._gather(device).copier.copy(pairs)
        pending = list(sims)
        for _attempt in range(8):
            self._run(pending, steps)
            needs = self._overflows(pending)
            pending = [s for s, need in zip(pending, needs, strict=True) if s.repeat_after_overflow(need)]
            if not pending:
                return
        raise WorldsFailed(pending, pending[0].overflow_error())

    def _gather(self, device: str):
        gather = self._gathers.get(device)
        if gather is None:
            from .capacity import FlagGather

            gather = self._gathers[device] = FlagGather(device)
        return gather

    def _overflows(self, sims: list) -> list:
        """Each world's overflow flags (host copies), read back once per device."""
        by_device: dict = {}
        for k, s in enumerate(sims):
            by_device.setdefault(str(s.device), []).append(k)
        needs: list = [None] * len(sims)
        for device, members in by_device.items():
            flags = self._gather(device).read([sims[k].overflow for k in members])
            for k, row in zip(members, flags, strict=True):
                needs[k] = row
        return needs

    def _run(self, sims: list, steps: int) -> None:
        alone = [s for s in sims if not self._batchable(s, len(sims))]
        for s in alone:
            s.run_launches(steps)
        groups: dict = {}
        for s in sims:
            if s not in alone:
                key = (str(s.device), s.step_period, s.block_dim, s.step_count % s.step_period)
                groups.setdefault(key, []).append(s)
        for group in groups.values():
            if len(group) == 1:
                group[0].run_launches(steps)
                continue
            plans = self._plans_for(group)
            done = 0
            chunk_size = min(s.graph_steps for s in group)
            while done < steps:
                chunk = min(steps - done, chunk_size)
                phase = group[0].step_count % group[0].step_period
                for _worlds, plan in plans:
                    plan.launch(phase, chunk)
                for s in group:
                    s.advance_step_count(chunk)
                done += chunk

    @staticmethod
    def _batchable(sim, count: int) -> bool:
        if count < 2 or sim.model.particle_count == 0 and sim.fluid is None:
            return False
        if sim.step_kernel == "graph" and sim.requested_step_kernel == "auto":
            sim.step_kernel = "persistent"  # in a batch of several worlds, "auto" takes the batched kernel
        return sim.step_kernel == "persistent"

    def launches(self) -> list:
        """[(worlds, PersistentSteps or WideSteps)] of every step structure the batch has launched."""
        return [part for plans in self._plans.values() for part in plans]

    def _plans_for(self, group: list) -> list:
        """[(worlds, PersistentSteps or WideSteps)]: one launch per step structure among ``group``."""
        from .persistent import UnsupportedStep, batched_steps
        from .wide import batched_wide

        key = tuple((s.uid, s.layout_version) for s in group)
        plans = self._plans.get(key)
        if plans is None:
            first = group[0]
            launches = [s.program for s in group]
            way = batch_kernel(self.kernel, len(group), first.device)
            try:
                if way == "wide":
                    try:
                        parts = batched_wide(launches, first.step_period, first.device)
                    except UnsupportedStep as exc:
                        if self.kernel != "auto":
                            raise
                        log.warning("the worlds cannot be launched wide (%s): the persistent kernel instead", exc)
                        way = "persistent"
                if way == "persistent":
                    parts = batched_steps(launches, first.step_period, first.device, first.block_dim)
            except UnsupportedStep as exc:
                raise SimulationError(f"these worlds cannot be batched: {exc}") from None
            plans = [([group[k] for k in members], plan) for members, plan in parts]
            if len(parts) > 1:
                log.info("%d worlds in %d launches (one per step structure)", len(group), len(parts))
            if len(self._plans) > 64:
                self._plans.clear()
            self._plans[key] = plans
        return plans

    # ------------------------------------------------------------------ lockstep (run_worlds)
    def request(self, sim, steps: int, frame=None) -> None:
        """``sim.step(steps)`` from a world's thread: wait until the batch has advanced it (and, with
        ``frame`` a :class:`warpdem.frames.FrameRequest`, made its frame copy: :meth:`read_frames`)."""
        if self.lockstep is None:
            raise SimulationError("Simulation.step of a batched world outside run_worlds")
        self.lockstep.wait_for_step(sim, steps, frame)

    def read_frames(self, sims: list, requests: list) -> None:
        """The frame copies of ``sims`` (``requests``: their :class:`warpdem.frames.FrameRequest`), per
        device one health measure over the worlds, one gather launch and one read-back (warpdem/frames.py)."""
        from .frames import FrameGather

        by_device: dict = {}
        for s, r in zip(sims, requests, strict=True):
            members, asked = by_device.setdefault(str(s.device), ([], []))
            members.append(s)
            asked.append(r)
        for device, (members, asked) in by_device.items():
            gather = self._frames.get(device)
            if gather is None:
                gather = self._frames[device] = FrameGather(device)
            gather.gather(members, asked)


class WorldsFailed(SimulationError):  # noqa: N818 - a SimulationError, as one world's would be
    """Some worlds of a :meth:`Batch.advance` call failed (``sims``, e.g. buffers that kept overflowing);
    the call's other worlds have advanced."""

    def __init__(self, sims: Sequence, error: Exception) -> None:
        super().__init__(str(error))
        self.sims = list(sims)


class _OncePerMessage(logging.Filter):
    """While worlds run: a message logged from a world thread shows once, not once per world."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        if not threading.current_thread().name.startswith("world-"):
            return True
        text = record.getMessage()
        if text in self.seen:
            return False
        self.seen.add(text)
        return True


class _Lockstep:
    """The turns of :func:`run_worlds`: one world thread runs at a time; the main thread advances the
    waiting worlds together once every unfinished world waits in a step call.  A turn is handed over
    by an event per world (``go``) and one back to the main thread (``back``): a turn wakes one thread,
    so a round of M turns costs O(M), not O(M^2) wake-ups of every waiting thread."""

    def __init__(self, count: int) -> None:
        self.go = [threading.Event() for _ in range(count)]  # world w may run
        self.back = threading.Event()  # the running world waits in a step call, or has finished
        self.state = ["ready"] * count  # ready | waiting | done
        self.requests: dict[int, tuple] = {}  # world -> (sim, steps, frames.FrameRequest or None)
        self.failure: list = [None] * count  # an exception from advance() for that world

    def world(self) -> int:
        return _local.world

    def wait_for_turn(self, w: int) -> None:
        self.go[w].wait()
        self.go[w].clear()

    def wait_for_step(self, sim, steps: int, frame=None) -> None:
        w = self.world()
        self.requests[w] = (sim, steps, frame)
        self.state[w] = "waiting"
        self.back.set()
        self.wait_for_turn(w)
        if self.failure[w] is not None:
            exc, self.failure[w] = self.failure[w], None
            raise exc

    def finish(self, w: int) -> None:
        self.state[w] = "done"
        self.back.set()

    def give_turn(self, w: int) -> None:
        """Let world ``w`` run until it waits in a step call or finishes."""
        self.back.clear()
        self.go[w].set()
        self.back.wait()


def run_worlds(
    tasks: Sequence[Callable[[], object]],
    progress: Callable[[int, int, int], None] | None = None,
    kernel: str = "auto",
) -> list:
    """Run ``tasks`` (one per world; each builds and runs its own simulations) in lockstep, their
    steps batched (module docstring) by a :class:`Batch` of ``kernel``.  Returns, per world, what its
    task returned or the exception it raised (an exception ends that world only; :class:`KeyboardInterrupt` and
    :class:`warpdem.runner.Interrupted` end every world at its next output frame, each having written
    its checkpoint).  ``progress(finished worlds, worlds, world-steps so far)`` is called after every
    batched call."""
    batch = Batch(kernel=kernel)
    lock = _Lockstep(len(tasks))
    batch.lockstep = lock
    results: list = [None] * len(tasks)

    def body(w: int, task) -> None:
        set_current_batch(batch)
        _local.world = w
        lock.wait_for_turn(w)
        try:
            results[w] = task()
        except BaseException as exc:  # reported per world to the caller
            results[w] = exc
        finally:
            lock.finish(w)

    threads = [threading.Thread(target=body, args=(w, t), daemon=True, name=f"world-{w}") for w, t in enumerate(tasks)]
    once = _OncePerMessage()
    log.addFilter(once)
    try:
        _lockstep_loop(tasks, threads, lock, batch, progress)
    finally:
        log.removeFilter(once)
    return results


def _lockstep_loop(tasks, threads, lock: _Lockstep, batch: Batch, progress) -> None:
    """The main thread's part of :func:`run_worlds`."""
    from .runner import shared_signals

    with shared_signals() as (received, seen):
        for t in threads:
            t.start()
        world_steps = 0
        while True:
            if received and not seen:  # a signal: every world sees it at the end of this round's frame
                seen.extend(received)
            for w in range(len(tasks)):  # every ready world runs until it waits or finishes, in world order
                if lock.state[w] == "ready":
                    lock.give_turn(w)
            if progress is not None:
                progress(sum(s == "done" for s in lock.state), len(tasks), world_steps)
            waiting = [w for w, s in enumerate(lock.state) if s == "waiting"]
            if not waiting:
                break
            by_steps: dict[int, list[int]] = {}
            for w in waiting:
                lock.requests[w][0].frame_copy = None
                if lock.requests[w][1]:  # (0 steps: a frame before any step)
                    by_steps.setdefault(lock.requests[w][1], []).append(w)
            for steps, worlds in by_steps.items():
                world_steps += steps * len(worlds)
                _advance(batch, lock, worlds, steps)
            _read_frames(batch, lock, waiting)
            for w in waiting:
                lock.state[w] = "ready"
    for t in threads:
        t.join()


def _advance(batch: Batch, lock: _Lockstep, worlds: list[int], steps: int) -> None:
    """``batch.advance`` of the waiting ``worlds``; an exception goes to the worlds that caused it, the
    others go on.  The worlds that :class:`WorldsFailed` names (buffers that kept overflowing) fail;
    any other exception of the batched call is traced by running each world again alone from the start
    of the call (:meth:`Simulation.rewind`): the worlds that fail alone fail, the others have advanced.
    A world that cannot go back to the call's start (its buffers grew in the call) fails with the
    batch's exception."""
    sims = [lock.requests[w][0] for w in worlds]
    before = [(s.step_count, s.layout_version) for s in sims]
    try:
        batch.advance(sims, steps)
    except WorldsFailed as exc:
        for w, s in zip(worlds, sims, strict=True):
            if any(s is f for f in exc.sims):
                lock.failure[w] = exc
    except Exception as exc:
        if len(sims) == 1:
            lock.failure[worlds[0]] = exc
            return
        log.warning("a batched call of %d worlds failed (%s): each is run again alone", len(sims), exc)
        for w, s, (count, layout) in zip(worlds, sims, before, strict=True):
            if s.rewind_point() != count or s.layout_version != layout:  # not back to this call's start
                lock.failure[w] = exc
                continue
            s.rewind()
            try:
                batch.advance([s], steps)
            except Exception as alone:  # this world's own failure
                lock.failure[w] = alone


def _read_frames(batch: Batch, lock: _Lockstep, waiting: list[int]) -> None:
    """The frame copies of the waiting worlds whose step call ends at a frame (and did not fail); an
    exception goes to those worlds."""
    worlds = [w for w in waiting if lock.requests[w][2] is not None and lock.failure[w] is None]
    if not worlds:
        return
    try:
        batch.read_frames([lock.requests[w][0] for w in worlds], [lock.requests[w][2] for w in worlds])
    except Exception as exc:
        for w in worlds:
            lock.failure[w] = exc


def split_worlds(count: int, devices: Sequence[str]) -> list[str]:
    """The device of each of ``count`` worlds: ``devices`` dealt out round robin (one batch per device)."""
    if not devices:
        raise ConfigError("split_worlds needs at least one device")
    return [devices[w % len(devices)] for w in range(count)]


__all__ = ["Batch", "WorldsFailed", "run_worlds", "split_worlds"]
