"""The output loop shared by every scene: frames, progress, health checks, clean interruption.

The device runs ``steps_per_frame`` steps (replayed graphs) between frames; the host
touches the state only at frames: it reads back, checks health, calls the scene's
frame callback (USD, histories) and prints progress.  SIGINT and SIGTERM are caught:
the current frame is finished, the callbacks of the last frame run, and
:class:`Interrupted` is raised so the caller can write a checkpoint and exit.
"""

from __future__ import annotations

import logging
import math
import os
import secrets
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ConfigError, SimulationError
from .frames import FrameRequest, reading, step_to_frame

log = logging.getLogger("warpdem")

#: a run stops when some overlap exceeds this fraction of the smaller radius
MAX_OVERLAP_FRACTION = 0.05


_identity = threading.local()


def set_run_identity(identity: dict | None) -> None:
    """What this thread's run is (the scene, its parameters): stored in its checkpoints, and matched
    by a resume (:meth:`warpdem.simulation.Simulation.load_checkpoint`)."""
    _identity.value = identity


def run_identity() -> dict | None:
    return getattr(_identity, "value", None)


def set_first_write(write: Callable[[], None] | None) -> None:
    """What this thread's run writes first, once every check that can refuse it has passed (its
    config.toml: :func:`warpdem.scene.run_in_folder`); done by the first :func:`run_frames` to start, or by
    :func:`first_write`.  A run refused before that writes nothing."""
    _identity.first_write = write


def first_write() -> None:
    """Do (once) the write of :func:`set_first_write`, if it is still to be done."""
    write = getattr(_identity, "first_write", None)
    _identity.first_write = None
    if write is not None:
        write()


def set_current_batch(batch) -> None:
    """The batch (warpdem.ensemble.Batch) that this thread's new simulations hand their steps to."""
    _identity.batch = batch


def current_batch():
    """The batch of :func:`set_current_batch` for this thread (warpdem.ensemble.run_worlds), else None."""
    return getattr(_identity, "batch", None)


class Interrupted(Exception):  # noqa: N818 - it is a control-flow signal, not an error
    """SIGINT/SIGTERM arrived; the loop stopped cleanly after a whole frame."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


#: the flags of :func:`shared_signals` while it is active: what world threads' catch_signals() return
_shared_received: list[int] | None = None


@contextmanager
def handling_signals(handler):
    """``handler`` for SIGINT and SIGTERM while the block runs, the earlier handlers restored after it (in
    a thread other than the main one, where Python takes no signal handler, nothing changes)."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for s in old:
            signal.signal(s, handler)
    except ValueError:  # not the main thread: no signal handling
        old = {}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def catch_signals():
    """Turn SIGINT/SIGTERM into a flag checked between frames (restored afterwards).  In a thread of
    :func:`warpdem.ensemble.run_worlds` (signals reach the main thread only) the flag is the one the
    main thread's :func:`shared_signals` sets, so every world stops at its next frame."""
    if threading.current_thread() is not threading.main_thread() and _shared_received is not None:
        yield _shared_received
        return
    received: list[int] = []

    def handler(signum, _frame):
        if received:  # a second Ctrl-C: stop right away
            raise KeyboardInterrupt
        received.append(signum)
        log.warning("%s received: finishing the current frame, then stopping", signal.Signals(signum).name)

    with handling_signals(handler):
        yield received


@contextmanager
def shared_signals():
    """:func:`catch_signals` in the main thread, for the threads that run worlds: yields (received, seen),
    ``received`` filled by the handler, ``seen`` what the worlds' catch_signals() return; the caller
    copies the one into the other between rounds, so that every world stops at the same frame."""
    global _shared_received
    seen: list[int] = []
    with catch_signals() as received:
        _shared_received = seen
        try:
            yield received, seen
        finally:
            _shared_received = None


def stop_worlds(signum: int) -> bool:
    """Stop the worlds of the :func:`warpdem.ensemble.run_worlds` running in this process at their next
    frame, as the signal ``signum`` would (for a thread that no signal reaches: a Dask task,
    warpdem/cluster.py); False when none runs."""
    seen = _shared_received
    if seen is None:
        return False
    if not seen:
        seen.append(signum)
    return True


@dataclass
class RunStats:
    """What a run's time loop did: steps, output frames and wall time [s], over the whole run (the parts
    before a resume included: they are kept in its checkpoints)."""

    steps: int = 0
    frames: int = 0
    wall_time: float = 0.0

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.wall_time if self.wall_time > 0 else math.nan


def check_health(sim, max_overlap: float = MAX_OVERLAP_FRACTION) -> None:
    """Stop with a clear message on a non-finite particle state or an overlap above ``max_overlap``
    (now, or at any contact evaluation since the last frame)."""
    m = sim.model
    if m.particle_count:
        h = sim.health()
        if not h.finite.all():
            i = int(np.argmin(h.finite))
            s = sim.state()
            raise SimulationError(
                f"non-finite state at step {sim.step_count} (t = {sim.time:.6g} s): particle {i}, "
                f"x = {s.x[i].tolist()}, v = {s.v[i].tolist()}, omega = {s.omega[i].tolist()}"
            )
        worst = np.maximum(h.overlap, h.peak)
        i = int(np.argmax(worst))
        if worst[i] > max_overlap:
            raise SimulationError(
                f"overlap of {worst[i]:.3g} x radius (limit {max_overlap}) at particle {i} by step "
                f"{sim.step_count} (t = {sim.time:.6g} s): reduce dt or check the scene"
            )
    if sim.coupling is not None:
        from .coupling import check

        check(sim.model, sim.state_data)
    if sim.fluid is not None:
        sim.fluid.check(sim)


class _Progress:
    """A progress bar (tqdm) of simulated time with steps/s and ETA when stderr is a terminal; plain
    log lines every 2 s of wall time when it is not (a file, a pipe, CI); nothing when ``quiet``."""

    def __init__(self, t0: float, until: float, total_steps: int, quiet: bool) -> None:
        self.until, self.total, self.quiet = until, total_steps, quiet
        self.start = self.last = time.perf_counter()
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(
                total=total_steps,
                unit=" steps",
                unit_scale=True,
                ncols=shutil.get_terminal_size(fallback=(100, 24)).columns,  # a terminal that says 0 columns
                bar_format="{l_bar}{bar}| {postfix} {rate_fmt}, ETA {remaining}",
                desc=f"t / {until:.4g} s",
            )
            self.bar.set_postfix_str(f"t = {t0:.4f} s", refresh=False)

    def update(self, t: float, done: int, steps: int) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"t = {t:.4f} s", refresh=False)
            self.bar.update(steps)
            return
        now = time.perf_counter()
        if not self.quiet and (now - self.last > 2.0 or done == self.total):
            sps = done / max(now - self.start, 1e-12)
            eta = (self.total - done) / sps if sps > 0 else math.nan
            log.info("t = %.4f / %.4f s, %.0f steps/s, ETA %.0f s", t, self.until, sps, eta)
            self.last = now

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class History:
    """Time histories sampled at output frames: named columns of floats.

    Stored in checkpoints (so a resumed run continues them) and written as CSV.
    """

    def __init__(self, columns: list[str]) -> None:
        self.columns = list(columns)
        self.rows: list[list[float]] = []

    def add(self, **values: float) -> None:
        missing = set(self.columns) - set(values)
        if missing:
            raise KeyError(f"history row lacks {sorted(missing)}")
        self.rows.append([float(values[c]) for c in self.columns])

    def array(self) -> np.ndarray:
        return np.asarray(self.rows, dtype=np.float64).reshape(-1, len(self.columns))

    def column(self, name: str) -> np.ndarray:
        return self.array()[:, self.columns.index(name)]

    def restore(self, data: np.ndarray) -> None:
        self.rows = [list(map(float, r)) for r in np.asarray(data).reshape(-1, len(self.columns))]

    def write_csv(self, path) -> None:
        from .files import atomic_write_text

        lines = [",".join(self.columns)] + [",".join(f"{v:.9g}" for v in r) for r in self.rows]
        atomic_write_text(path, "\n".join(lines) + "\n")


class FrameRecord:
    """Fields sampled at output frames: named series (one array per frame, the same shape each
    time) and named snapshots (one array each, taken at chosen frames).

    Kept with the checkpoint of :func:`run_frames` (so a resumed run continues them instead of starting
    its files from the frame it resumed at): the snapshots in the checkpoint, the series in append-only
    pieces beside it (:func:`read_record`), so that a checkpoint does not grow with the run."""

    def __init__(self, series: list[str]) -> None:
        self.series: dict[str, list[np.ndarray]] = {name: [] for name in series}
        self.snapshots: dict[str, np.ndarray] = {}

    def add(self, **values) -> None:
        if set(values) != set(self.series):
            raise KeyError(f"frame record row has {sorted(values)}, expected {sorted(self.series)}")
        for name, value in values.items():
            self.series[name].append(np.array(value, copy=True))

    def snap(self, name: str, value) -> None:
        self.snapshots[name] = np.array(value, copy=True)

    def rows(self) -> int:
        """The frames recorded so far."""
        return len(next(iter(self.series.values()), []))

    def stacked(self, name: str) -> np.ndarray:
        """The series ``name`` as one array, frames first."""
        rows = self.series[name]
        return np.stack(rows) if rows else np.zeros(0)

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as flat named arrays (the checkpoint's form)."""
        out = {f"series_{name}": self.stacked(name) for name in self.series}
        out.update({f"snap_{name}": v for name, v in self.snapshots.items()})
        return out

    def restore(self, data: dict[str, np.ndarray]) -> None:
        """Take back what :meth:`arrays` gave (other keys are ignored)."""
        for name in self.series:
            a = np.asarray(data.get(f"series_{name}", np.zeros(0)))
            self.series[name] = [] if a.size == 0 else [np.array(r) for r in a]
        self.snapshots = {k[len("snap_") :]: np.asarray(v) for k, v in data.items() if k.startswith("snap_")}


#: the kind and format of a record piece (:func:`run_frames`), a file beside its checkpoint
RECORD_PIECE, RECORD_PIECE_FORMAT = "record piece", 1


def record_piece_path(checkpoint, first: int) -> Path:
    """The record piece of ``checkpoint`` that starts at frame row ``first``, in the folder
    ``<checkpoint stem>.record`` beside it."""
    c = Path(checkpoint)
    return c.with_name(f"{c.stem}.record") / f"{first:08d}.npz"


def _write_record_piece(checkpoint, record: FrameRecord, first: int, token: str) -> int:
    """Rows ``first ..`` of ``record``'s series as a piece beside ``checkpoint``; returns the rows written."""
    from .files import save_checked_npz

    rows = record.rows()
    if rows > first:
        record_piece_path(checkpoint, first).parent.mkdir(exist_ok=True)
        series = {f"series_{n}": np.stack(v[first:rows]) for n, v in record.series.items()}
        meta = {"first": np.array(first, np.int64), "rows": np.array(rows, np.int64), "token": np.array(token)}
        save_checked_npz(record_piece_path(checkpoint, first), RECORD_PIECE, RECORD_PIECE_FORMAT, **meta, **series)
    return rows


def _read_record_pieces(checkpoint, rows: int, token: str) -> dict[str, np.ndarray]:
    """The series of the first ``rows`` frame rows, from the pieces of ``checkpoint`` (run ``token``)."""
    from .files import CorruptFile, load_checked_npz

    parts: dict[str, list] = {}
    first = 0
    while first < rows:
        path = record_piece_path(checkpoint, first)
        data = load_checked_npz(path, RECORD_PIECE, RECORD_PIECE_FORMAT)
        if str(data["token"]) != token or int(data["first"]) != first or int(data["rows"]) <= first:
            raise CorruptFile(f"record piece {path} does not belong to the checkpoint {checkpoint}")
        end = min(int(data["rows"]), rows)
        for k, v in data.items():
            if k.startswith("series_"):
                parts.setdefault(k, []).append(v[: end - first])
        first = end
    return {k: np.concatenate(v) for k, v in parts.items()}


def read_record(checkpoint) -> dict[str, np.ndarray]:
    """The :class:`FrameRecord` of a :func:`run_frames` checkpoint as :meth:`FrameRecord.arrays` gives it
    (``series_<name>`` frames first, ``snap_<name>``): its snapshots and the pieces beside it."""
    from .checkpoint import CHECKPOINT_FORMAT
    from .files import load_checked_npz

    data = load_checked_npz(checkpoint, "checkpoint", CHECKPOINT_FORMAT)
    out = {k[len("extra_record_") :]: v for k, v in data.items() if k.startswith("extra_record_snap_")}
    if "extra_record_rows" in data:
        out.update(_read_record_pieces(checkpoint, int(data["extra_record_rows"]), str(data["extra_record_token"])))
    return out


_ADVISED: list = []


def advise_small_scene(sim) -> None:
    """Once per process: a scene small enough that one CUDA thread block steps it (the persistent step
    kernel) runs alone no faster on a GPU than on one CPU core (docs/performance.md); say so, and that
    a GPU pays off with many worlds at once."""
    import warp as wp

    if _ADVISED or sim.batch is not None or sim.step_kernel != "persistent" or not wp.get_device(sim.device).is_cuda:
        return
    _ADVISED.append(True)
    cells = 0 if sim.fluid is None else int(np.prod(sim.fluid.grid.shape))
    log.warning(
        "this scene (%d particles, %d fluid cells) runs faster on the CPU (--device cpu) than alone on a GPU "
        "(the seed slab: 43 s of shaking on 2 CPU cores, 104 s on an H200; docs/performance.md): a GPU pays "
        "off with many worlds at once (--replicas M)",
        sim.model.particle_count,
        cells,
    )


def check_frame_interval(name: str, frame_interval: float, dt: float) -> None:
    """A frame every round(frame_interval / dt) steps (:func:`run_frames`): ``frame_interval`` must be > 0
    and more than half the time step (scenes check it with their parameters, before anything is written)."""
    if not frame_interval > 0.0:
        raise ConfigError(f"{name} = {frame_interval!r} s must be > 0")
    if round(frame_interval / dt) < 1:
        raise ConfigError(f"{name} = {frame_interval!r} s must be more than half the time step dt = {dt!r} s")


def run_frames(
    sim,
    until: float,
    frame_interval: float,
    on_frame: Callable[[object, int], None] | None = None,
    quiet: bool = False,
    stop_when: Callable[[object], bool] | None = None,
    history: History | None = None,
    record: FrameRecord | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int = 20,
    resume: str | os.PathLike | None = None,
    on_start: Callable[[], None] | None = None,
) -> RunStats:
    """Advance ``sim`` to time ``until`` [s], calling ``on_frame(sim, k)`` every ``frame_interval`` [s]
    (more than half a time step: a frame every round(frame_interval / dt) steps).

    Frame 0 is written before the first step of a new run.  ``stop_when(sim)`` is evaluated at frames
    and ends the run early when it returns True.  With ``checkpoint`` (a path), the whole state --
    the simulation, ``history`` and the frame counter -- is saved every ``checkpoint_every`` frames
    and at the end, with ``record`` (a :class:`FrameRecord` the caller fills at its frames) if given;
    ``resume`` (a path written that way) continues a run from its checkpoint, history and record
    included.  Once every check that can refuse the run (the checkpoint, the frame interval) has passed,
    before the first frame, the run's first write is done (:func:`first_write`) and ``on_start()`` called.
    On SIGINT/SIGTERM the current frame is finished, the checkpoint written, and :class:`Interrupted`
    raised.  Returns the :class:`RunStats` of the whole run, a resumed run's included.
    """
    check_frame_interval("frame_interval", frame_interval, sim.dt)
    frame = 0
    stats = RunStats()  # the whole run's, the part before a resume included
    token, written = secrets.token_hex(8), 0  # the run's record pieces: whose, and the rows they hold
    if resume is not None:
        extra = sim.load_checkpoint(resume, identity=run_identity())
        frame = int(extra.get("frame", 0))
        stats = RunStats(int(extra.get("stats_steps", 0)), frame, float(extra.get("stats_wall_time", 0.0)))
        if history is not None and "history" in extra:
            history.restore(extra["history"])
        if record is not None:
            data = {k[len("record_") :]: v for k, v in extra.items() if k.startswith("record_")}
            if "record_rows" in extra:  # the series in pieces beside the checkpoint
                token = str(extra["record_token"])
                data.update(_read_record_pieces(resume, int(extra["record_rows"]), token))
                if checkpoint is not None and Path(checkpoint).resolve() == Path(resume).resolve():
                    written = int(extra["record_rows"])  # (else the new checkpoint gets pieces of its own)
            record.restore(data)
        log.info("resumed from %s at t = %.6g s (frame %d)", resume, sim.time, frame)
    steps_per_frame = round(frame_interval / sim.dt)
    total_steps = max(0, round((until - sim.time) / sim.dt))
    frames = math.ceil(total_steps / steps_per_frame)
    advise_small_scene(sim)

    def save():
        nonlocal written
        if checkpoint is not None:
            extra = {"frame": np.array(frame), "stats_steps": np.array(stats.steps, np.int64)}
            extra["stats_wall_time"] = np.array(stats.wall_time)
            if history is not None:
                extra["history"] = history.array()
            if record is not None:  # the new rows first, as a piece; the checkpoint then counts them
                if written == 0:
                    for old in record_piece_path(checkpoint, 0).parent.glob("*.npz"):
                        old.unlink()  # another run's pieces
                written = _write_record_piece(checkpoint, record, written, token)
                extra.update({"record_rows": np.array(written, np.int64), "record_token": np.array(token)})
                extra.update({f"record_snap_{k}": v for k, v in record.snapshots.items()})
            sim.save_checkpoint(checkpoint, extra, identity=run_identity())

    first_write()
    if on_start is not None:
        on_start()
    if on_frame is not None and resume is None:
        step_to_frame(sim, 0, FrameRequest(health=False))  # (in an ensemble: the frame copy of every world)
        with reading(sim):
            on_frame(sim, frame)
    start, before = time.perf_counter(), RunStats(stats.steps, stats.frames, stats.wall_time)
    progress = _Progress(sim.time, until, total_steps, quiet)
    try:
        with catch_signals() as received:
            done = 0
            for _ in range(frames):
                n = min(steps_per_frame, total_steps - done)
                # in an ensemble the frame's reads come from one copy of every world's arrays (warpdem/frames.py);
                # all the state where a checkpoint follows
                full = checkpoint is not None and ((frame + 1) % checkpoint_every == 0 or done + n == total_steps)
                step_to_frame(sim, n, FrameRequest(health=True, full=full))
                done += n
                with reading(sim):
                    try:
                        check_health(sim)
                    except SimulationError:
                        sim.rewind()  # keep the last good state in the checkpoint
                        save()
                        if checkpoint is not None:
                            log.error("checkpoint of the last good state (t = %.6g s): %s", sim.time, checkpoint)
                        raise
                    frame += 1
                    if on_frame is not None:
                        on_frame(sim, frame)
                    now = time.perf_counter()
                    stats.steps, stats.frames = before.steps + done, frame
                    stats.wall_time = before.wall_time + now - start
                    progress.update(sim.time, done, n)
                    if received:
                        progress.close()
                        save()
                        if checkpoint is not None:
                            log.warning(
                                "stopped at t = %.6g s; checkpoint %s; resume with: warpdem run --resume %s",
                                sim.time,
                                checkpoint,
                                checkpoint,
                            )
                        raise Interrupted(received[0])
                    if checkpoint is not None and frame % checkpoint_every == 0:
                        save()
                    if stop_when is not None and stop_when(sim):
                        break
    finally:
        progress.close()
    with reading(sim):
        save()
    return stats


def run_scene_frames(
    sim,
    until: float,
    frame_interval: float,
    out: str | os.PathLike,
    history: History,
    *,
    on_frame: Callable[[object, int], None] | None = None,
    quiet: bool = False,
    stop_when: Callable[[object], bool] | None = None,
    record: FrameRecord | None = None,
    resume: str | os.PathLike | None = None,
    usd=None,
    write_outputs: Callable[[History], None] | None = None,
) -> RunStats:
    """:func:`run_frames` for a scene writing into the folder ``out``: the checkpoint is
    ``out/checkpoint.npz``, and however the run ends (finished, an error, Ctrl-C or SIGTERM) the USD
    writer ``usd`` (if any) is closed and the outputs written: ``write_outputs(history)``, by default the
    history as ``out/history.csv``.  A run refused before its first frame (a checkpoint of another run)
    writes nothing: the folder's files stay as they were."""
    out = Path(out)
    started: list[bool] = []
    try:
        return run_frames(
            sim,
            until,
            frame_interval,
            on_frame=on_frame,
            quiet=quiet,
            stop_when=stop_when,
            history=history,
            record=record,
            checkpoint=out / "checkpoint.npz",
            resume=resume,
            on_start=lambda: started.append(True),
        )
    finally:
        if started:
            if usd is not None:
                usd.close()
            if write_outputs is None:
                history.write_csv(out / "history.csv")
            else:
                write_outputs(history)
