"""``warpdem run SCENE --replicas M [--sweep key=v1,v2,...]...``: a scene once per world, batched.

Worlds.  For every combination of the swept values (the Cartesian product, in the order the
``--sweep`` flags are given, the last fastest) there are M replicas; replica r has the scene's
``seed`` parameter + r (its own deposition, for the seed scenes).  World w = combination c, replica r
with w = c M + r.  Any scene parameter may be swept, and varies per world.  Worlds whose steps have
the same structure run in one launch of the persistent step kernel (for the seed scenes: amplitude,
frequency, phase, bulk_modulus, friction, dt, drag, open_top, the packing...); parameters that change
the structure (``pore_pressure``, ``fluid_substeps``, ``shaking``) make one launch per structure.

Each world runs the scene's own ``run`` (:func:`warpdem.ensemble.run_worlds`) in
``OUT/worlds/wNNNNN`` (its ``config.toml`` repeats it alone), with USD and figures for the worlds of
``--keep`` only (scenes whose ``run`` takes ``figures``).  A scene with a ``prepare(params, out,
device, quiet)`` step (the seed scenes: their deposition) has it run first, once per distinct
``prepare_key(params)``, batched the same way.

A world ends ``ok``, ``failed`` (its preparation failed -- e.g. a deposition that did not settle -- or its
run raised: the reason is recorded, the other worlds run to their end) or ``stopped`` (SIGINT/SIGTERM: its
checkpoint written, resumable).

Outputs in OUT: ``replicas.csv`` (one row per world: its seed, swept values, status, reason and every
number of its summary, nested keys joined by dots), ``summary.json`` (the failed and stopped worlds, and
per combination: count, mean, standard deviation, 10/50/90 % quantiles, min and max of each number over
its ``ok`` worlds), ``histograms.png`` (the scene's
``ENSEMBLE_METRICS``), ``history_band.png`` (the median and 10-90 % band of the scene's
``ENSEMBLE_HISTORY`` columns per combination), ``sweep_<key>.png`` (each metric against the swept
value, median and 10-90 % range), ``ensemble.toml`` (``warpdem run --resume OUT/ensemble.toml``
continues an interrupted ensemble: finished worlds are kept, the others resume from their checkpoints).
"""

from __future__ import annotations

import csv
import functools
import inspect
import io
import itertools
import json
import logging
import math
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np

from . import precision
from .dataset import record_worlds
from .errors import ConfigError
from .figures import pyplot, save_figure
from .runner import Interrupted
from .scene import (
    apply_overrides,
    atomic_write_text,
    coerce_param,
    params_to_toml,
    resolve_device,
    run_in_folder,
    write_json,
)

log = logging.getLogger("warpdem")

#: the file that describes an ensemble run (and resumes it)
ENSEMBLE_FILE = "ensemble.toml"
#: quantiles of summary.json
QUANTILES = (0.1, 0.5, 0.9)


def parse_sweeps(items: list[str], params) -> list[tuple[str, list]]:
    """``["key=v1,v2", ...]`` -> [(key, [typed values])]; every problem named."""
    import dataclasses
    import difflib

    fields = {f.name: f for f in dataclasses.fields(params)}
    out: list[tuple[str, list]] = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--sweep {item!r} must have the form key=v1,v2,...")
        key, text = (s.strip() for s in item.split("=", 1))
        name = key.replace("-", "_")
        if name not in fields:
            close = difflib.get_close_matches(name, list(fields), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"--sweep: unknown parameter '{key}' for this scene{hint}")
        if any(name == k for k, _ in out):
            raise ConfigError(f"--sweep {name} is given twice: list all its values in one flag")
        example = getattr(params, name)
        if isinstance(example, tuple):
            raise ConfigError(f"--sweep {name}: a parameter of several numbers cannot be swept")
        values = [v.strip() for v in text.split(",")]
        if not text or any(v == "" for v in values):
            raise ConfigError(f"--sweep {item!r}: every value must be non-empty (key=v1,v2,...)")
        typed = [coerce_param(name, v, example) for v in values]
        if len(set(map(repr, typed))) != len(typed):
            raise ConfigError(f"--sweep {item!r}: a value is repeated")
        out.append((name, typed))
    return out


def world_params(params, replicas: int, sweeps: list[tuple[str, list]]) -> list[tuple[object, dict, int]]:
    """[(params, swept values, replica)] per world (module docstring), each validated."""
    if isinstance(replicas, bool) or not isinstance(replicas, int) or replicas < 1:
        raise ConfigError(f"--replicas {replicas!r} must be an integer >= 1")
    has_seed = hasattr(params, "seed")
    if replicas > 1 and not has_seed:
        raise ConfigError(f"--replicas {replicas}: this scene has no 'seed' parameter, so its replicas would be equal")
    if replicas > 1 and any(k == "seed" for k, _ in sweeps):
        raise ConfigError("--sweep seed with --replicas > 1: the replicas already take seeds seed, seed + 1, ...")
    keys = [k for k, _ in sweeps]
    worlds = []
    for combo in itertools.product(*[v for _, v in sweeps]):
        swept = dict(zip(keys, combo, strict=True))
        for r in range(replicas):
            changes = dict(swept)
            if has_seed and "seed" not in swept:
                changes["seed"] = params.seed + r
            worlds.append((apply_overrides(params, changes), swept, r))
    return worlds


def parse_keep(text: str | None, count: int) -> set[int]:
    """``--keep i,j,...`` (default "0"): the worlds that write USD and figures."""
    text = "0" if text is None else text
    try:
        keep = {int(v) for v in text.split(",") if v.strip()}
    except ValueError:
        raise ConfigError(f"--keep {text!r} must be world numbers separated by commas (e.g. 0,5)") from None
    bad = sorted(k for k in keep if not 0 <= k < count)
    if bad:
        raise ConfigError(f"--keep {bad[0]}: worlds are numbered 0..{count - 1}")
    return keep


def flatten(summary: dict, prefix: str = "") -> dict[str, float]:
    """The numbers of a (nested) summary: {dotted key: value}; booleans as 0/1, lists and text left out."""
    out: dict[str, float] = {}
    for k, v in summary.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, bool):
            out[key] = float(v)
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[key] = float(v)
    return out


def statistics(values: list[float]) -> dict:
    """count, mean, std (n - 1), quantiles, min, max of the finite values (None where there are none)."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], np.float64)
    if a.size == 0:
        return {"count": 0}
    out = {"count": int(a.size), "mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0}
    for q in QUANTILES:
        out[f"q{round(100 * q):02d}"] = float(np.quantile(a, q))
    out.update(min=float(a.min()), max=float(a.max()))
    return out


def run_ensemble(
    module,
    name: str,
    params,
    out: Path,
    devices: list[str],
    replicas: int,
    sweep_items: list[str],
    keep_text: str | None,
    quiet: bool = False,
    resume: bool = False,
    engine=None,
) -> dict:
    """Run the ensemble (module docstring) and write its files; returns summary.json's contents (its
    ``failed`` counts the worlds that failed).  A parameter refused in a world raises ConfigError, a signal
    :class:`~warpdem.runner.Interrupted` (every world stopped at the same frame), after the files are
    written.  ``engine`` runs the worlds' jobs (:class:`InProcess` on ``devices`` by default;
    :class:`warpdem.cluster.DaskEngine`: on the workers of a Dask cluster)."""
    from .ensemble import split_worlds

    sweeps = parse_sweeps(sweep_items, params)
    worlds = world_params(params, replicas, sweeps)
    keep = parse_keep(keep_text, len(worlds))
    engine = engine or InProcess([resolve_device(d) for d in devices])
    placed = split_worlds(len(worlds), engine.devices)
    atomic_write_text(
        out / ENSEMBLE_FILE,
        params_to_toml(
            name,
            params,
            {
                **engine.record(),
                "precision": precision.PRECISION,
                "replicas": replicas,
                "sweep": list(sweep_items),
                "keep": ",".join(str(k) for k in sorted(keep)),
            },
        ),
    )
    log.info(
        "%d worlds (%d combination(s) x %d replicas) on %s",
        len(worlds),
        len(worlds) // replicas,
        replicas,
        engine.where(),
    )
    start = time.perf_counter()
    reporter = _Progress(quiet)
    # per world: what ended it before its run (its preparation failed, or a signal came during it)
    results = (
        _prepare(module, out, worlds, placed, reporter, engine) if hasattr(module, "prepare") else [None] * len(worlds)
    )
    todo = [w for w, r in enumerate(results) if r is None]
    figures = {w: w in keep for w in todo} if "figures" in inspect.signature(module.run).parameters else {}
    jobs = [
        functools.partial(
            run_world, module, name, worlds[w][0], out / "worlds" / f"w{w:05d}", figures.get(w), resume=resume
        )
        for w in todo
    ]
    record = functools.partial(record_worlds, out, worlds, scene=name, resume=resume, numbers=todo)
    done = engine.run(jobs, [placed[w] for w in todo], todo, reporter("finished"), wrap=record) if jobs else []
    for w, r in zip(todo, done, strict=True):
        results[w] = r
    wall = time.perf_counter() - start
    summary = _write_outputs(module, out, worlds, sweeps, results, wall)
    for w, r in enumerate(results):
        if isinstance(r, ConfigError):  # a parameter of that world (the others ran; replicas.csv says which)
            raise ConfigError(f"{_world_name(w, worlds)}: {r}")
    stops = [_stop_signal(r) for r in results if _stop_signal(r) is not None]
    if stops:
        log.warning(
            "ensemble stopped (%d world(s) stopped); resume with: warpdem run --resume %s",
            len(stops),
            out / ENSEMBLE_FILE,
        )
        raise Interrupted(stops[0])
    failed = [w for w, r in enumerate(results) if not isinstance(r, dict)]
    if failed:
        log.error(
            "%d of %d worlds failed (replicas.csv says why; the others ran to the end), the first: %s: %s",
            len(failed),
            len(worlds),
            _world_name(failed[0], worlds),
            _status(results[failed[0]])[1],
        )
    return summary


def _prepare(module, out: Path, worlds, placed, reporter, engine) -> list:
    """The scene's ``prepare`` (e.g. the depositions), once per distinct ``prepare_key`` and device,
    batched; per world: None (prepared), :class:`PreparationFailed`, or Interrupted (a signal came: the
    worlds stop before they start).  A parameter refused there is raised (no world has run)."""
    distinct: dict = {}
    for w, ((p, _swept, _r), dev) in enumerate(zip(worlds, placed, strict=True)):
        distinct.setdefault((module.prepare_key(p), dev), (p, []))[1].append(w)
    folders = [out / "prepare" / f"p{k:05d}" for k in range(len(distinct))]
    jobs = [
        functools.partial(module.prepare, p, f, quiet=True)
        for f, (p, _m) in zip(folders, distinct.values(), strict=True)
    ]
    log.info("preparing %d distinct packing(s)", len(jobs))
    prepared = engine.run(jobs, [dev for _key, dev in distinct], None, reporter("prepared"))
    for r in prepared:
        if isinstance(r, ConfigError):
            raise r
    stop = next((_stop_signal(r) for r in prepared if _stop_signal(r) is not None), None)
    results: list = [None] * len(worlds)
    for folder, (_p, members), r in zip(folders, distinct.values(), prepared, strict=True):
        if isinstance(r, BaseException) and _stop_signal(r) is None:
            outcome = PreparationFailed(folder, r)
        else:
            outcome = None if stop is None else Interrupted(stop)
        for w in members:
            results[w] = outcome
    return results


class PreparationFailed(Exception):  # noqa: N818 - the world's status, reported like its own failure
    """A world's preparation (its deposition) failed: the world was not run."""

    def __init__(self, folder: Path, cause: BaseException) -> None:
        super().__init__(f"preparation in prepare/{folder.name}: {type(cause).__name__}: {cause}")
        self.cause = cause


def _stop_signal(result) -> int | None:
    """The signal that stopped a world (its result an Interrupted or a KeyboardInterrupt), else None."""
    if isinstance(result, Interrupted):
        return result.signum
    return signal.SIGINT if isinstance(result, KeyboardInterrupt) else None


def _status(result) -> tuple[str, str]:
    """(status, reason) of a world's result: ("ok", ""), ("stopped", the signal: resumable) or
    ("failed", the error)."""
    if isinstance(result, dict):
        return "ok", ""
    signum = _stop_signal(result)
    if signum is not None:
        return "stopped", signal.Signals(signum).name
    said = str(result) if isinstance(result, PreparationFailed) else f"{type(result).__name__}: {result}"
    return "failed", said.replace("\n", " ")


def _world_name(w: int, worlds) -> str:
    p, swept, r = worlds[w]
    what = ", ".join(f"{k} = {v}" for k, v in swept.items()) or f"replica {r}"
    seed = f", seed {p.seed}" if hasattr(p, "seed") else ""
    return f"world {w} ({what}{seed})"


class _Progress:
    """Progress of the worlds: a bar (tqdm) of the worlds done, with world-steps/s, when stderr is a
    terminal; else a line every 2 s at most; nothing when ``quiet``."""

    def __init__(self, quiet: bool) -> None:
        self.quiet, self.last, self.start = quiet, 0.0, time.perf_counter()

    def __call__(self, what: str):
        bar = []

        def report(done: int, total: int, world_steps: int) -> None:
            now = time.perf_counter()
            rate = world_steps / max(now - self.start, 1e-9)
            if not self.quiet and sys.stderr.isatty():
                if not bar:
                    from tqdm import tqdm

                    columns = shutil.get_terminal_size(fallback=(100, 24)).columns  # a terminal that says 0
                    bar.append(tqdm(total=total, desc=f"worlds {what}", unit=" worlds", ncols=columns))
                bar[0].n = done
                bar[0].set_postfix_str(f"{rate:.3g} world-steps/s")
                if done == total:
                    bar[0].close()
                return
            if self.quiet or (now - self.last < 2.0 and done < total):
                return
            self.last = now
            log.info("worlds %s: %d / %d, %.3g world-steps/s", what, done, total, rate)

        return report


class InProcess:
    """The engine of :func:`run_ensemble` in this process: a job list runs as one
    :func:`~warpdem.ensemble.run_worlds` call, each job on the device it is placed on (``devices`` dealt
    out round robin: one batch per device)."""

    def __init__(self, devices: list[str]) -> None:
        self.devices = list(devices)

    def record(self) -> dict:
        """What ensemble.toml says of the engine."""
        return {"device": ",".join(self.devices)}

    def where(self) -> str:
        return ", ".join(self.devices)

    def run(self, jobs: list, placed: list, worlds: list[int] | None, progress, wrap=None) -> list:
        """Per job (``job(device=...)``, on its device of ``placed``): what it returned or the exception it
        raised; ``worlds``: the ensemble's world numbers of the jobs (None for the preparations);
        ``wrap(tasks) -> tasks``: what wraps the jobs' calls (one task of no arguments per job, returning
        its result), e.g. to record each world as it finishes; here the wrapped calls run the jobs."""
        from .ensemble import run_worlds

        tasks = [functools.partial(j, device=d) for j, d in zip(jobs, placed, strict=True)]
        return run_worlds(tasks if wrap is None else wrap(tasks), progress)


def run_world(module, name: str, p, folder: Path, figures: bool | None, *, resume: bool, device: str) -> dict:
    """World ``p``'s run in ``folder`` (a job of :func:`run_ensemble`); ``figures``: the scene's
    ``run(figures=...)`` (None: it takes none); ``resume``: a world whose summary.json is there is kept,
    one with a checkpoint.npz continues from it (without ``resume``, those of an earlier run in the
    folder are removed first, so that a later resume cannot take them for this run's)."""
    done = folder / "summary.json"
    ckpt = folder / "checkpoint.npz"
    if resume and done.exists():
        return json.loads(done.read_text())
    if not resume:
        done.unlink(missing_ok=True)
        ckpt.unlink(missing_ok=True)
    kwargs = {}
    if resume and ckpt.exists():
        kwargs["resume"] = ckpt
    if figures is not None:
        kwargs["figures"] = figures
    folder.mkdir(parents=True, exist_ok=True)
    return run_in_folder(module, name, p, folder, device, True, **kwargs)


def _write_outputs(module, out: Path, worlds, sweeps, results, wall: float) -> dict:
    keys = [k for k, _ in sweeps]
    rows = []
    for w, ((p, swept, r), res) in enumerate(zip(worlds, results, strict=True)):
        row = {"world": w, "replica": r, "seed": getattr(p, "seed", "")}
        row.update({k: swept[k] for k in keys})
        row["status"], row["reason"] = _status(res)
        if isinstance(res, dict):
            row.update(flatten(res))
        rows.append(row)
    fixed = ["world", "replica", "seed", *keys, "status", "reason"]
    numbers = sorted({c for row in rows for c in row if c not in fixed})
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=fixed + numbers, restval="")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write_text(out / "replicas.csv", text.getvalue())
    combos = []
    for combo in itertools.product(*[v for _, v in sweeps]):
        swept = dict(zip(keys, combo, strict=True))
        members = [row for row in rows if all(row[k] == v for k, v in swept.items())]
        ok = [row for row in members if row["status"] == "ok"]
        combos.append(
            {
                "sweep": swept,
                "worlds": len(members),
                "failed": sum(row["status"] == "failed" for row in members),
                "stopped": sum(row["status"] == "stopped" for row in members),
                "statistics": {c: statistics([row.get(c) for row in ok]) for c in numbers},
            }
        )
    steps = round(sum(row.get("steps", 0) or 0 for row in rows if row["status"] == "ok"))
    summary = {
        "worlds": len(rows),
        "replicas": 1 + max(row["replica"] for row in rows),
        "sweeps": {k: v for k, v in sweeps},
        "failed": sum(row["status"] == "failed" for row in rows),
        "stopped": sum(row["status"] == "stopped" for row in rows),
        "failures": [
            {"world": row["world"], "seed": row["seed"], "reason": row["reason"]}
            for row in rows
            if row["status"] == "failed"
        ],
        "wall_time_s": wall,
        "world_steps": steps,
        "world_steps_per_second": steps / wall if wall > 0 else None,
        "combinations": combos,
    }
    write_json(out / "summary.json", summary)
    try:
        plot(out, module, rows, sweeps)
    except Exception as exc:  # the numbers are written; a figure that cannot be drawn is reported
        log.warning("ensemble figures not drawn: %s", exc)
    return summary


def _metrics(module, rows) -> list[str]:
    names = list(getattr(module, "ENSEMBLE_METRICS", ()))
    have = {c for row in rows for c in row}
    return [m for m in names if m in have]


def plot(out: Path, module, rows: list[dict], sweeps) -> list[Path]:
    """histograms.png, history_band.png and sweep_<key>.png (module docstring)."""
    plt = pyplot()

    keys = [k for k, _ in sweeps]
    ok = [row for row in rows if row["status"] == "ok"]
    combos = [dict(zip(keys, c, strict=True)) for c in itertools.product(*[v for _, v in sweeps])]

    def label(swept: dict) -> str:
        return ", ".join(f"{k} = {v}" for k, v in swept.items()) or "all worlds"

    def members(swept: dict) -> list[dict]:
        return [row for row in ok if all(row[k] == v for k, v in swept.items())]

    paths = []
    metrics = _metrics(module, ok)

    def panels():
        cols = min(3, len(metrics))
        rows = -(-len(metrics) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), constrained_layout=True, squeeze=False)
        for ax in axes.flat[len(metrics) :]:
            ax.set_visible(False)
        return fig, axes.flat[: len(metrics)]

    def short(m: str) -> str:  # a dotted summary key on two lines
        head, _, tail = m.rpartition(".")
        return f"{head}\n{tail}" if head else m

    if metrics:
        fig, axes = panels()
        for ax, m in zip(axes, metrics, strict=True):
            for c, swept in enumerate(combos):
                vals = [row[m] for row in members(swept) if row.get(m) is not None and math.isfinite(row[m])]
                if vals:
                    ax.hist(vals, bins=min(30, max(5, len(vals) // 3)), alpha=0.5, color=f"C{c}", label=label(swept))
            ax.set(xlabel=short(m), ylabel="worlds")
        axes[0].legend(fontsize=6)
        paths.append(save_figure(fig, out / "histograms.png"))
    spec = getattr(module, "ENSEMBLE_HISTORY", None)
    if spec is not None:
        filename, columns = spec
        fig, axes = plt.subplots(len(columns), 1, figsize=(7, 2.6 * len(columns)), sharex=True, squeeze=False)
        drawn = False
        for c, swept in enumerate(combos):
            series = []
            for row in members(swept):
                path = out / "worlds" / f"w{row['world']:05d}" / filename
                if path.exists():
                    series.append(np.genfromtxt(path, delimiter=",", names=True))
            if not series:
                continue
            n = min(len(s) for s in series)
            t = np.atleast_1d(series[0]["time"])[:n]
            for ax, col in zip(axes[:, 0], columns, strict=True):
                v = np.stack([np.atleast_1d(s[col])[:n] for s in series])
                lo, med, hi = np.quantile(v, QUANTILES, axis=0)
                ax.fill_between(t, lo, hi, color=f"C{c}", alpha=0.25, lw=0)
                ax.plot(t, med, color=f"C{c}", lw=0.8, label=f"{label(swept)} ({len(series)} worlds)")
                ax.set(ylabel=col)
                drawn = True
        if drawn:
            axes[0, 0].set_title("median and 10-90 % band over the worlds")
            axes[0, 0].legend(fontsize=6)
            axes[-1, 0].set(xlabel="time [s]")
            fig.savefig(out / "history_band.png", dpi=120)
            paths.append(out / "history_band.png")
        plt.close(fig)
    for key, values in sweeps:
        if not metrics or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            continue  # a sweep over names: the histograms show it
        fig, axes = panels()
        for ax, m in zip(axes, metrics, strict=True):
            xs, med, lo, hi = [], [], [], []
            for v in values:
                vals = [row[m] for row in ok if row[key] == v and row.get(m) is not None and math.isfinite(row[m])]
                if vals:
                    q = np.quantile(vals, QUANTILES)
                    xs.append(v)
                    lo.append(q[1] - q[0])
                    med.append(q[1])
                    hi.append(q[2] - q[1])
            ax.errorbar(xs, med, yerr=[lo, hi], fmt="o-", capsize=3)
            ax.set(xlabel=key, ylabel=short(m))
        fig.suptitle("median, bars: 10-90 %")
        paths.append(save_figure(fig, out / f"sweep_{key}.png"))
    return paths


__all__ = ["ENSEMBLE_FILE", "flatten", "parse_keep", "parse_sweeps", "run_ensemble", "statistics", "world_params"]
