"""Ensembles on a Dask cluster (warpdem/cluster.py) against the one-process batch, on this host's CPU.

The worlds: the deposition scene (``--particles`` beads, frames of 1 ms, never settling, so each world
runs ``--duration`` s of 1e-6-s steps), ``--worlds`` replicas, run by
:func:`warpdem.replicas.run_ensemble` (the code of ``warpdem run deposit --replicas M``) in three ways:
in this process (one batch), and on ``local:1`` and ``local:2`` (a LocalCluster of 1 or 2 worker
processes: one task per worker, its worlds one batch).  Printed per way: world-steps/s of the whole
ensemble (the ensemble's own ``summary.json``: from its start to its results written, cluster start-up
excluded, printed apart) and its wall time.

The fixed cost of a task: the same ensemble of one world running one 1-ms frame, in this process and
on ``local:1``, twice on the same cluster: the first task pays the worker's imports and the loading of
the (cached) kernels, the second only the submission, the transfer of the jobs and results and the
per-world files; the difference to the in-process run is the overhead of one task.

    python benchmarks/cluster.py                      # 8 worlds x 0.05 s, 12 beads
    python benchmarks/cluster.py --worlds 16 --duration 0.1 --json cluster.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import tempfile
import time
from pathlib import Path

from warpdem.cluster import DaskEngine
from warpdem.replicas import InProcess, run_ensemble
from warpdem.scenes import deposit


def ensemble(engine, out: Path, worlds: int, particles: int, duration: float) -> dict:
    params = deposit.Params(particle_count=particles, frame_interval=0.001, settle_speed=1e-9, max_duration=duration)
    out.mkdir(parents=True)
    return run_ensemble(deposit, "deposit", params, out, ["cpu"], worlds, [], "", quiet=True, engine=engine)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", type=int, default=8)
    ap.add_argument("--particles", type=int, default=12)
    ap.add_argument("--duration", type=float, default=0.05, help="simulated time of each world [s]")
    ap.add_argument("--json", default=None, help="write the figures to this file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ensemble(InProcess(["cpu"]), root / "warm", 1, args.particles, 0.001)  # kernels compiled and cached
        print(f"{'engine':>12} {'world-steps/s':>14} {'wall [s]':>9} {'cluster start [s]':>18}")
        for name in ("in process", "local:1", "local:2"):
            t0 = time.perf_counter()
            engine = InProcess(["cpu"]) if name == "in process" else DaskEngine(name)
            with contextlib.nullcontext() if name == "in process" else engine:
                start = time.perf_counter() - t0
                s = ensemble(engine, root / name.replace(":", ""), args.worlds, args.particles, args.duration)
            rows[name] = {"world_steps_per_s": s["world_steps_per_second"], "wall_s": s["wall_time_s"]}
            rows[name]["cluster_start_s"] = start if name != "in process" else 0.0
            print(f"{name:>12} {s['world_steps_per_second']:>14,.0f} {s['wall_time_s']:>9.2f} {start:>18.2f}")
        one = {}
        for k in range(3):
            one[f"in process {k}"] = ensemble(InProcess(["cpu"]), root / f"one-ip{k}", 1, args.particles, 0.001)
        with DaskEngine("local:1") as engine:
            for k in range(3):
                one[f"local:1 task {k}"] = ensemble(engine, root / f"one-l1-{k}", 1, args.particles, 0.001)
        base = min(one[f"in process {k}"]["wall_time_s"] for k in range(3))
        print(f"one world, one frame: in process {base:.3f} s (best of 3)")
        for k in range(3):
            wall = one[f"local:1 task {k}"]["wall_time_s"]
            print(f"  local:1, task {k} on the same worker: {wall:.3f} s (overhead {wall - base:+.3f} s)")
        rows["one_frame"] = {k: v["wall_time_s"] for k, v in one.items()}
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
