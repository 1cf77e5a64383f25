"""``warpdem run SCENE --replicas M [--sweep ...] --cluster ADDRESS``: an ensemble on the workers of a Dask
cluster (``dask.distributed``: ``pip install -e ".[cluster]"``).

ADDRESS is

* ``tcp://HOST:PORT`` (or ``tls://``): the scheduler of a running cluster;
* ``local:N``: a ``distributed.LocalCluster`` of N worker processes on this host, one thread each;
* ``slurm:FILE.toml`` or ``pbs:FILE.toml``: a ``dask_jobqueue.SLURMCluster`` / ``PBSCluster``
  (``pip install -e ".[jobqueue]"``) started for the run: FILE's ``[cluster]`` table holds the cluster's
  keyword arguments, its ``jobs`` the number of batch jobs to start (:func:`read_jobqueue_file`).

The unit of work is a batch of worlds on one device.  The ensemble's jobs (the preparations, then the
worlds: :func:`warpdem.replicas.run_ensemble`) are dealt out round robin to one task per GPU of each
worker (a worker without a GPU: one task per worker process), and a task runs its worlds with
:func:`warpdem.ensemble.run_worlds` on its device -- one batched launch per step structure, as in one
process -- writing into the ensemble's world folders (a file system every worker and the client see).
A world's result is therefore the one-process ensemble's bit for bit on the CPU (``tests/test_cluster.py``).

Fault tolerance is Dask's plus the checkpoints: the task of a worker that dies is run again by Dask on
another worker (or the restarted one), and that run resumes each of its worlds from its last
``checkpoint.npz`` (written every 20 output frames) and keeps the worlds that had finished; a task whose
workers die ``distributed.scheduler.allowed-failures`` + 1 times (4 by default) fails its worlds with
``KilledWorker``.  Results come back to the client as tasks finish (``distributed.as_completed``), and
the outputs (replicas.csv, summary.json, the figures) are written there by the one-process code.
``OUT/cluster.json`` says which task, worker and device ran each world, and where its last run started
(from the beginning, from the checkpoint at some step, or kept because it had finished).

Ctrl-C (or SIGTERM) of the client stops every running world at its next output frame, its checkpoint
written (a :class:`distributed.Event` that the tasks watch: :func:`warpdem.runner.stop_worlds`), as in
one process; ``warpdem run --resume OUT/ensemble.toml`` continues them (on the cluster it records, or the
one ``--cluster`` names).  A second Ctrl-C cancels the tasks at once: their worlds keep their last
periodic checkpoint, and on a scheduler of your own (``tcp://``) a running task, which Dask cannot
stop, runs on to its end (resume once it has).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import logging
import pickle
import queue
import re
import signal
import threading
import time
import uuid
from pathlib import Path

from .errors import ConfigError, SimulationError
from .runner import Interrupted, handling_signals

log = logging.getLogger("warpdem")

#: the forms of ``--cluster`` (said in every refusal)
FORMS = "tcp://HOST:PORT, local:N, slurm:FILE.toml or pbs:FILE.toml"
#: dask_jobqueue's cluster class of each ``KIND:FILE.toml``
JOBQUEUE = {"slurm": "SLURMCluster", "pbs": "PBSCluster"}
#: a task that raises (not a world: their errors are results) is run again this many times
RETRIES = 2
#: seconds between a task's progress reports to the client
PROGRESS_EVERY = 1.0
#: seconds a task's watch of the client's stop event waits at a time (it returns when the event is set)
STOP_WAIT = 1.0
#: the file of the run's tasks, workers and devices (module docstring)
CLUSTER_FILE = "cluster.json"


def import_distributed():
    """``distributed``, or a ConfigError saying which extra to install."""
    try:
        import distributed
    except ImportError:
        raise ConfigError(
            '--cluster needs dask.distributed, an optional dependency: pip install -e ".[cluster]"'
        ) from None
    return distributed


def parse_address(text: str) -> tuple[str, object]:
    """``--cluster`` -> ("scheduler", address) | ("local", N) | ("slurm"/"pbs", (file, its contents))."""
    text = text.strip()
    if re.fullmatch(r"(tcp|tls)://[^\s:/]+:\d+", text):
        return "scheduler", text
    kind, sep, rest = text.partition(":")
    if sep and kind == "local":
        if not rest.isdigit() or int(rest) < 1:
            raise ConfigError(f"--cluster {text!r}: local:N needs a number of worker processes N >= 1")
        return "local", int(rest)
    if sep and kind in JOBQUEUE:
        return kind, (rest, read_jobqueue_file(rest, text))
    raise ConfigError(f"--cluster {text!r} must be one of {FORMS}")


def read_jobqueue_file(path: str, flag: str) -> dict:
    """A ``slurm:``/``pbs:`` file: ``jobs`` (int >= 1: the batch jobs to start) and the table ``[cluster]``
    (dask_jobqueue's keyword arguments: ``cores``, ``memory``, ``queue``, ``walltime``,
    ``job_extra_directives``, ``worker_extra_args``, ``job_script_prologue``, ...)."""
    from .scene import read_toml

    if not Path(path).is_file():
        raise ConfigError(f"--cluster {flag!r}: no such file {path!r}")
    try:
        table = read_toml(path)
    except ConfigError as exc:  # malformed or unreadable: the flag that named it, then read_toml's line
        raise ConfigError(f"--cluster {flag!r}: {exc}") from None
    unknown = sorted(set(table) - {"jobs", "cluster"})
    if unknown:
        raise ConfigError(f"--cluster {flag!r}: {path}: unknown key {unknown[0]!r} (it takes 'jobs' and [cluster])")
    jobs = table.get("jobs")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--cluster {flag!r}: {path}: jobs = {jobs!r} must be an integer >= 1")
    if not isinstance(table.get("cluster", {}), dict):
        raise ConfigError(f"--cluster {flag!r}: {path}: 'cluster' must be a table of keyword arguments")
    return {"jobs": jobs, "cluster": dict(table.get("cluster", {}))}


def cluster_engine(address: str | None, device: str | None, resume: Path | None):
    """The engine of ``--cluster ADDRESS`` (``device``: ``--device``, refused beside it), a context manager;
    without ``--cluster``, the cluster that the resumed ensemble.toml records, else None (in this process)."""
    if address is None and resume is not None and resume.exists():
        from .scene import read_toml

        address = read_toml(resume).get("cluster") or None
    elif address is not None and device:
        raise ConfigError(
            "--device with --cluster: each task runs on a GPU of its worker, or its CPU where it has none"
        )
    return contextlib.nullcontext() if address is None else DaskEngine(address)


class DaskEngine:
    """The engine of :func:`warpdem.replicas.run_ensemble` on a Dask cluster (module docstring); a context
    manager: the cluster (``local:``, ``slurm:``, ``pbs:``) and the client live from ``__enter__`` to
    ``__exit__``."""

    #: placement on the client: none (a task takes its worker's device), so one preparation per packing
    devices = [None]

    def __init__(self, address: str) -> None:
        self.address = address
        self.kind, self.spec = parse_address(address)
        import_distributed()  # refused before anything runs
        if self.kind in JOBQUEUE:
            try:
                import dask_jobqueue  # noqa: F401
            except ImportError:
                raise ConfigError(
                    f'--cluster {address!r} needs dask-jobqueue, an optional dependency: pip install -e ".[jobqueue]"'
                ) from None
        self.client = self.cluster = None
        self.tasks: dict = {}  # world -> where it ran (cluster.json)

    # ------------------------------------------------------------------ the cluster
    def __enter__(self) -> DaskEngine:
        distributed = import_distributed()
        logging.getLogger("distributed").setLevel(logging.WARNING)  # its INFO lines would drown warpdem's
        if self.kind == "local":
            with _ignoring_sigint():  # the workers ignore a terminal's Ctrl-C: the client stops them
                self.cluster = distributed.LocalCluster(
                    n_workers=self.spec, threads_per_worker=1, processes=True, dashboard_address=None
                )
            expected = self.spec
        elif self.kind in JOBQUEUE:
            import dask_jobqueue

            path, table = self.spec
            try:
                self.cluster = getattr(dask_jobqueue, JOBQUEUE[self.kind])(**table["cluster"])
            except TypeError as exc:
                raise ConfigError(f"--cluster {self.address!r}: {path}: [cluster]: {exc}") from None
            self.cluster.scale(jobs=table["jobs"])
            expected = table["jobs"] * int(table["cluster"].get("processes", 1) or 1)
        else:
            expected = 1
        try:
            self.client = distributed.Client(self.cluster or self.address, timeout="30s")
        except OSError as exc:
            self.__exit__(None, None, None)
            raise ConfigError(f"--cluster {self.address!r}: cannot reach the scheduler ({exc})") from None
        if len(self.client.scheduler_info()["workers"]) < expected:
            log.info("waiting for %d Dask worker(s) of %s", expected, self.address)
        self.client.wait_for_workers(expected)
        return self

    def __exit__(self, *exc) -> None:
        for part in (self.client, self.cluster):
            if part is not None:
                part.close()
        self.client = self.cluster = None

    def record(self) -> dict:
        """What ensemble.toml says of the engine (a resume without --cluster runs on the same cluster)."""
        return {"device": "", "cluster": self.address}

    def where(self) -> str:
        workers = self.client.scheduler_info()["workers"]
        return f"the Dask cluster {self.address} ({len(workers)} worker(s))"

    def slots(self) -> tuple[int, dict | None]:
        """(tasks at a time: the GPUs of every worker, 1 for a worker without any; the resources a task
        asks for: {"GPU": 1} when every worker declares GPU resources, else None)."""
        devices = self.client.run(worker_devices)
        workers = self.client.scheduler_info()["workers"]
        resources = None
        if workers and all("GPU" in w.get("resources", {}) for w in workers.values()):
            resources = {"GPU": 1}
        return sum(len(d) for d in devices.values()), resources

    # ------------------------------------------------------------------ the jobs
    def run(self, jobs: list, placed: list, worlds: list[int] | None, progress, wrap=None) -> list:
        """Per job (as :meth:`warpdem.replicas.InProcess.run`): the jobs dealt out round robin to one task
        per slot (:meth:`slots`), gathered as the tasks finish.  ``wrap``'s tasks run on the client, each
        when its job's result has come back (its task returns that result), every one by the end."""
        distributed = import_distributed()
        from . import precision

        slots, resources = self.slots()
        count = min(slots, len(jobs))
        token = uuid.uuid4().hex[:12]
        phase = "prepare" if worlds is None else "worlds"  # (task keys: warpdem-PHASE-K-TOKEN)
        topic = f"warpdem-{token}"
        parts = [list(range(k, len(jobs), count)) for k in range(count)]
        futures = {
            self.client.submit(
                run_task,
                [jobs[j] for j in part],
                worlds is not None,
                precision.PRECISION,
                f"{topic}-{phase}-{k}",
                topic,
                key=f"warpdem-{phase}-{k}-{token}",
                pure=False,
                retries=RETRIES,
                resources=resources,
            ): k
            for k, part in enumerate(parts)
        }
        log.info("%d %s in %d Dask task(s)", len(jobs), "preparations" if worlds is None else "worlds", count)
        results: list = [None] * len(jobs)
        report = _Report(len(jobs), progress)
        pending = set(futures)
        wrapped = None if wrap is None else wrap([functools.partial(results.__getitem__, j) for j in range(len(jobs))])
        unwrapped = set(range(len(jobs)))

        def arrived(js) -> None:  # the wrapped tasks of jobs whose results are in
            for j in sorted(unwrapped.intersection(js)) if wrapped is not None else ():
                unwrapped.discard(j)
                results[j] = wrapped[j]()

        def gather() -> None:  # the tasks' results as they finish
            for future in distributed.as_completed(list(pending)):
                k = futures[future]
                try:
                    out = future.result()
                except Exception as exc:  # the task itself failed (e.g. KilledWorker): its jobs fail
                    out = {"results": [exc] * len(parts[k]), "started": [None] * len(parts[k])}
                for j, r, s in zip(parts[k], out["results"], out["started"], strict=True):
                    results[j] = r
                    if worlds is not None:
                        self.tasks[worlds[j]] = {"task": k, **{x: out.get(x) for x in ("worker", "device")}, "start": s}
                pending.discard(future)
                report.finished(k, len(parts[k]))
                arrived(parts[k])

        self.client.subscribe_topic(topic, report.event)
        try:
            with _signals_to_keyboard() as received:
                try:
                    gather()
                except KeyboardInterrupt:
                    name = signal.Signals(received[0] if received else signal.SIGINT).name
                    log.warning("%s: the worlds stop at their next frame (once more: cancel the tasks now)", name)
                    distributed.Event(f"{topic}-stop", client=self.client).set()
                    try:
                        gather()
                    except KeyboardInterrupt:
                        self._cancel(list(pending), parts, jobs, worlds, results, report, received[-1])
        finally:
            self.client.unsubscribe_topic(topic)
        arrived(range(len(jobs)))
        if worlds is not None:
            self._write_record(jobs)
        return results

    def _cancel(self, pending: list, parts, jobs, worlds, results: list, report, signum: int) -> None:
        """Cancel the ``pending`` tasks: the jobs that they reported finished keep their results, the
        others are stopped (their worlds keep their last periodic checkpoint)."""
        log.warning("%s: the cluster's tasks are cancelled", signal.Signals(signum).name)
        self.client.cancel(pending, force=True)
        for k, part in enumerate(parts):
            for i in report.finished_jobs.get(k, ()):
                results[part[i]] = results[part[i]] or _finished_result(jobs[part[i]], worlds is not None)
        results[:] = [Interrupted(signum) if r is None else r for r in results]

    def _write_record(self, jobs: list) -> None:
        from .scene import write_json

        out = _job_folder(jobs[0]).parent.parent
        record = {"cluster": self.address, "worlds": {f"w{w:05d}": self.tasks[w] for w in sorted(self.tasks)}}
        write_json(out / CLUSTER_FILE, record)


class _Report:
    """The whole ensemble's progress from the tasks' reports (client side; the reports arrive on the
    client's event-loop thread, the finished tasks on the main thread)."""

    def __init__(self, total: int, progress) -> None:
        self.total, self.progress = total, progress
        self.lock = threading.Lock()
        self.tasks: dict[int, tuple[int, int]] = {}  # task -> (worlds finished, world-steps)
        self.finished_jobs: dict[int, list[int]] = {}  # task -> its jobs that have returned
        self.ended: dict[int, int] = {}

    def event(self, event) -> None:
        _time, message = event
        with self.lock:
            if message["task"] not in self.ended:
                self.tasks[message["task"]] = (message["done"], message["steps"])
                self.finished_jobs[message["task"]] = message["finished"]
            self._show()

    def finished(self, task: int, worlds: int) -> None:
        with self.lock:
            self.ended[task] = worlds
            self.tasks[task] = (worlds, self.tasks.get(task, (0, 0))[1])
            self._show()

    def _show(self) -> None:
        if self.progress is not None:
            done = sum(d for d, _ in self.tasks.values())
            self.progress(done, self.total, sum(s for _, s in self.tasks.values()))


def _finished_result(job, world_job: bool):
    """What a job that a cancelled task reported finished returned: a world's summary.json (None: a
    preparation's, or a world whose summary is not there: it runs again)."""
    summary = _job_folder(job) / "summary.json"
    return json.loads(summary.read_text()) if world_job and summary.exists() else None


@contextlib.contextmanager
def _ignoring_sigint():
    """SIGINT ignored meanwhile (in the main thread): what processes started meanwhile inherit."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        yield
    finally:
        if main:
            signal.signal(signal.SIGINT, old)


def _signals_to_keyboard():
    """SIGTERM raises KeyboardInterrupt in the client's main thread, as SIGINT does; yields the signals."""

    @contextlib.contextmanager
    def scope():
        received: list[int] = []

        def handler(signum, _frame):
            received.append(signum)
            raise KeyboardInterrupt

        with handling_signals(handler):
            yield received

    return scope()


# ---------------------------------------------------------------------------- on the workers
_pool: queue.Queue | None = None
_pool_lock = threading.Lock()


def worker_devices() -> list[str]:
    """This process's devices for tasks: its CUDA devices, else the CPU."""
    import warp as wp

    import warpdem  # noqa: F401 - the build ($WARPDEM_PRECISION) and Warp's settings first

    wp.init()
    return [f"cuda:{k}" for k in range(wp.get_cuda_device_count())] or ["cpu"]


def _device_pool() -> queue.Queue:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = queue.Queue()
            for d in worker_devices():
                _pool.put(d)
        return _pool


def _job_folder(job) -> Path:
    """The folder a job writes into (a world's or a preparation's)."""
    bound = inspect.signature(job.func).bind_partial(*job.args, **job.keywords).arguments
    return Path(bound.get("folder", bound.get("out")))


def _start_of(job, rerun: bool) -> str:
    """Where a world job's run starts: "new", "kept" (finished before) or "checkpoint at step N"."""
    import numpy as np

    folder = _job_folder(job)
    resume = rerun or job.keywords.get("resume", False)
    if resume and (folder / "summary.json").exists():
        return "kept"
    ckpt = folder / "checkpoint.npz"
    if resume and ckpt.exists():
        with np.load(ckpt) as data:
            return f"checkpoint at step {int(data['meta_steps'])}"
    return "new"


def run_task(jobs: list, world_jobs: bool, build: str, name: str, topic: str) -> dict:
    """One Dask task: ``jobs`` in lockstep (:func:`warpdem.ensemble.run_worlds`) on a device of this
    worker.  The run after a lost worker (the task's :class:`distributed.Event` ``name`` is set by the
    first) resumes the world jobs from their checkpoints and keeps those that had finished.  Returns
    {"results": per job, "started": per job (world jobs: :func:`_start_of`), "worker", "device"}."""
    import distributed

    from . import precision
    from .ensemble import run_worlds

    if build != precision.PRECISION:
        refused = ConfigError(
            f"the worker imported the {precision.PRECISION} build, the client the {build} one: start the "
            f"workers with WARPDEM_PRECISION={build}"
        )
        return {"results": [refused] * len(jobs), "started": [None] * len(jobs)}
    attempted = distributed.Event(name)
    rerun = attempted.is_set()
    attempted.set()
    worker = distributed.get_worker()
    pool = _device_pool()
    device = pool.get()
    ended = threading.Event()
    threading.Thread(target=_watch, args=(distributed.Event(f"{topic}-stop"), ended), daemon=True).start()
    try:
        started = [_start_of(j, rerun) if world_jobs else None for j in jobs]
        extra = {"resume": True} if rerun and world_jobs else {}
        finished: list[int] = []  # the jobs that have returned, in order
        calls = [functools.partial(_noting, j, i, finished, device=device, **extra) for i, j in enumerate(jobs)]
        task = int(name.rsplit("-", 1)[1])
        last = [0.0, 0]  # time and finished jobs of the last report

        def progress(done: int, total: int, world_steps: int) -> None:
            now = time.monotonic()
            if now - last[0] >= PROGRESS_EVERY or len(finished) != last[1]:
                last[:] = now, len(finished)
                message = {"task": task, "done": done, "steps": world_steps, "finished": list(finished)}
                worker.log_event(topic, message)

        results = run_worlds(calls, progress=progress)
    finally:
        ended.set()
        pool.put(device)
    return {"results": [portable(r) for r in results], "started": started, "worker": worker.address, "device": device}


def _watch(stop, ended: threading.Event) -> None:
    """Until ``ended``: once the client sets the distributed.Event ``stop`` (a signal reached it), the
    task's worlds stop at their next frame, as the signal would stop them in one process."""
    from .runner import stop_worlds

    while not ended.is_set():
        try:
            stopped = stop.wait(timeout=STOP_WAIT)  # True as soon as the client sets it
        except Exception:  # the connection closes: the cluster ends (the task has ended, or ends with it)
            return
        if stopped:
            while not stop_worlds(signal.SIGINT) and not ended.wait(0.05):
                pass
            return


def _noting(job, index: int, finished: list[int], **kwargs):
    """``job(**kwargs)``, noting ``index`` in ``finished`` when it returns."""
    result = job(**kwargs)
    finished.append(index)
    return result


def portable(result):
    """A job's result as it can travel to the client: itself, or an exception that cannot be pickled as
    the nearest warpdem error (its class's name kept in the message)."""
    if not isinstance(result, BaseException):
        return result
    if isinstance(result, Interrupted):
        return _Stopped(result.signum)
    try:
        pickle.loads(pickle.dumps(result))
        return result
    except Exception:
        said = f"{type(result).__name__}: {result}"
        base = next((c for c in (ConfigError, SimulationError) if isinstance(result, c)), RuntimeError)
        return base(said)


class _Stopped(Interrupted):
    """An :class:`~warpdem.runner.Interrupted` that pickles (its signal number travels)."""

    def __reduce__(self):
        return (_Stopped, (self.signum,))


__all__ = ["CLUSTER_FILE", "DaskEngine", "cluster_engine", "import_distributed", "parse_address", "run_task"]
