"""Ensemble throughput: world-steps per second against the number of worlds M (warpdem/ensemble.py).

For each M of ``--worlds`` the seed case's shaking (``--case slab``: 49 beads + the container's fixed
ones, 25 cells; ``3d``: 343 beads, 125 cells) is built M times from ``--packings`` distinct settled
packings (seeds 1..K, dealt out in turn: what a world costs does not depend on which packing it holds;
deposited once and cached by scenes/seed_shaking.py) with the amplitudes spread over 1-3 m/s^2, and
advanced as one :class:`warpdem.ensemble.Batch`: one launch of the persistent step kernel, one block
per world.  Timed: ``--steps`` steps after a warm-up stretch (the kernel compiled and loaded), no output
frames.  Also printed: the set-up (building M simulations, recording and writing the tables), the
world-steps/s of one world alone with the same kernel (``M = 1``), and the wall time the 1-s case of
all M worlds would take at the measured rate.

``--end-to-end``: for each M, the scene's own run (``run(figures=False)``: output frames every
``--frame-interval`` with the health check, the histories and per-cell records, checkpoints) of M worlds
in lockstep (:func:`warpdem.ensemble.run_worlds`) for ``--duration`` of shaking, after a warm-up run
that compiles its kernels: world-steps/s over the frame loop (the worlds' ``shaking_wall_time_s``)
against the kernel's rate above at the same M (each ``--kernel``: the batch of ``run_worlds``),
and per frame the wall time of the batched steps, of the
frames' gather (warpdem/frames.py: the health measure over the worlds, one copy launch, one read-back),
of the rest (each world's host Python: its health check and on_frame on the host copies), the share of
the loop's wall time that is not the batched steps, and the device-to-host copies (``wp.array.numpy``)
per frame.  Timed over frames 2 .. F - 1 of the F (the first and the last lockstep rounds build the
worlds, make the frames' launches and end the runs).

``--column``: the liquefaction column (1e4 beads, 8 x 8 x 24 cells, one world, captured graphs) as a
per-kernel profile: ``--column-steps`` steps launched one by one under Warp's timing (CUDA events per
kernel) from the scene's loose initial array (the raining deposit, not the settled one), kernels by
total time, and the steps/s of the captured graphs.

    python benchmarks/ensemble.py --device cpu --worlds 1 16 64
    python benchmarks/ensemble.py --device cuda:0 --worlds 1 16 64 256 1024 4096 --block-dim 64 128
    python benchmarks/ensemble.py --device cuda:0 --case 3d --worlds 1 16 64 --block-dim 128 256
    python benchmarks/ensemble.py --device cuda:0 --worlds --column
    python benchmarks/ensemble.py --device cpu --worlds 1 4 16 --end-to-end --duration 0.01
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time

import warp as wp

from warpdem import precision
from warpdem.ensemble import Batch
from warpdem.scene import select_precision


def seed_worlds(module, count: int, packings: list[dict], device: str, block_dim: int) -> list:
    from warpdem.scenes import seed_shaking

    sims = []
    for w in range(count):
        p = module.Params(block_dim=block_dim, step_kernel="persistent", amplitude=1.0 + 2.0 * w / max(count - 1, 1))
        sim, _ = seed_shaking.shaking_simulation(p, packings[w % len(packings)], device)
        sims.append(sim)
    return sims


def measure_worlds(args, module, packings, out: dict) -> list[dict]:
    rows = out["worlds"] = []
    for kernel, block_dim in [(k, b) for k in args.kernel for b in (args.block_dim if k == "persistent" else [0])]:
        for m in args.worlds:
            t0 = time.perf_counter()
            sims = seed_worlds(module, m, packings, args.device, block_dim or 256)
            batch = Batch(sims, kernel=kernel)
            build = time.perf_counter() - t0
            t0 = time.perf_counter()
            batch.step(args.warmup)  # records the worlds, writes the tables, compiles (cached) and loads
            wp.synchronize_device(args.device)
            setup = time.perf_counter() - t0
            t0 = time.perf_counter()
            batch.step(args.steps)
            wp.synchronize_device(args.device)
            wall = time.perf_counter() - t0
            rate = m * args.steps / wall
            row = {
                "worlds": m,
                "kernel": kernel,
                "block_dim": block_dim,
                "world_steps_per_s": rate,
                "us_per_step": 1e6 * wall / args.steps,
                "one_s_case_all_worlds_s": m * round(1.0 / sims[0].dt) / rate,
                "build_s": build,
                "first_steps_s": setup,
            }
            rows.append(row)
            print(
                f"{kernel:>10} {m:>6} {block_dim or '-':>5} {rate:>14,.0f} {row['us_per_step']:>10.1f} "
                f"{row['one_s_case_all_worlds_s']:>12.1f} {build:>8.1f} {setup:>8.1f}",
                flush=True,
            )
            if kernel == "wide" and m in args.wide_profile and wp.get_device(args.device).is_cuda:
                row["profile"] = profile_wide(batch, args)
            if args.json:  # after every row: a run cut short keeps what it measured
                with open(args.json, "w") as f:
                    json.dump(out, f, indent=2)
            del batch, sims
    return rows


def end_to_end(args, module, seeds: int, out: dict) -> list[dict]:
    """The ``--end-to-end`` rows (module docstring)."""
    import functools
    import tempfile
    from pathlib import Path

    from warpdem.ensemble import run_worlds

    kernel_rate = {(r["kernel"], r["worlds"]): r["world_steps_per_s"] for r in out.get("worlds", [])}
    spent = {"advance": 0.0, "read_frames": 0.0, "reads": 0}
    advance, read_frames, numpy = Batch.advance, Batch.read_frames, wp.array.numpy

    def timed(name, fn):
        def call(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0

        return call

    def counted(a):
        spent["reads"] += 1
        return numpy(a)

    def run(m: int, duration: float, tmp: Path, kernel: str) -> tuple[list, float, list]:
        """The M worlds' runs: their summaries, the wall time, and (time, spent) at every lockstep round."""
        tasks = []
        for w in range(m):
            p = module.Params(
                seed=1 + w % seeds,
                amplitude=1.0 + 2.0 * w / max(m - 1, 1),
                duration=duration,
                shake_frame_interval=args.frame_interval,
                step_kernel="persistent",
                block_dim=args.block_dim[0],
            )
            folder = tmp / f"m{m}" / f"w{w}"
            folder.mkdir(parents=True)
            tasks.append(functools.partial(module.run, p, folder, args.device, quiet=True, figures=False))
        marks = []
        t0 = time.perf_counter()
        results = run_worlds(tasks, lambda *_: marks.append((time.perf_counter(), dict(spent))), kernel)
        wall = time.perf_counter() - t0
        failed = [r for r in results if not isinstance(r, dict)]
        if failed:
            raise failed[0]
        return results, wall, marks

    rows = out["end_to_end"] = []
    print(f"{'kernel':>10} {'worlds':>6} {'frames':>6} {'kernel ws/s':>12} {'e2e ws/s':>10} {'e2e/kernel':>10} "
          f"{'steps ms/fr':>11} {'gather ms/fr':>12} {'rest ms/fr':>10} {'frames %':>8} {'reads/fr':>8} "
          f"{'wall [s]':>8}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for kernel, m in [(k, m) for k in args.kernel for m in args.worlds]:
            if m == args.worlds[0]:  # compiles the batch's and the frames' kernels
                run(2, 2 * args.frame_interval, Path(tmp) / f"warm-up-{kernel}", kernel)
            Batch.advance, Batch.read_frames = timed("advance", advance), timed("read_frames", read_frames)
            wp.array.numpy = counted
            spent.update(advance=0.0, read_frames=0.0, reads=0)
            try:
                results, wall, marks = run(m, args.duration, Path(tmp) / kernel, kernel)
            finally:
                Batch.advance, Batch.read_frames, wp.array.numpy = advance, read_frames, numpy
            # lockstep rounds (a mark at the end of each one's world work): 0 builds the worlds, 1 reads frame 0
            # and steps to frame 1 (the frames' launches made), round k >= 2 reads frame k - 1 and steps to frame
            # k, the last one reads the last frame and ends the runs (summaries, files): timed from mark 2 to
            # the last but one, frames 2 .. F - 1 of the F
            (t_a, a), (t_b, b) = marks[2], marks[-2]
            frames = len(marks) - 4
            steps = results[0]["steps"] // (len(marks) - 2) * frames
            loop = t_b - t_a
            rate = m * steps / loop
            row = {
                "kernel": kernel,
                "worlds": m,
                "frames": frames,
                "steps_per_frame": steps // frames,
                "kernel_world_steps_per_s": kernel_rate.get((kernel, m)),
                "end_to_end_world_steps_per_s": rate,
                "steps_ms_per_frame": 1e3 * (b["advance"] - a["advance"]) / frames,
                "gather_ms_per_frame": 1e3 * (b["read_frames"] - a["read_frames"]) / frames,
                "device_reads_per_frame": (b["reads"] - a["reads"]) / frames,
                "wall_s": wall,
            }
            row["rest_ms_per_frame"] = 1e3 * loop / frames - row["steps_ms_per_frame"] - row["gather_ms_per_frame"]
            row["frames_share"] = 1.0 - row["steps_ms_per_frame"] / (1e3 * loop / frames)  # of the loop's wall time
            rows.append(row)
            k = kernel_rate.get((kernel, m)) or float("nan")
            print(
                f"{kernel:>10} {m:>6} {frames:>6} {k:>12,.0f} {rate:>10,.0f} {rate / k:>10.2f} "
                f"{row['steps_ms_per_frame']:>11.1f} {row['gather_ms_per_frame']:>12.2f} "
                f"{row['rest_ms_per_frame']:>10.1f} "
                f"{100 * row['frames_share']:>8.1f} {row['device_reads_per_frame']:>8.1f} {wall:>8.1f}",
                flush=True,
            )
    return rows


def profile_wide(batch, args) -> list[dict]:
    """The wide launches' kernels by total time over ``--profile-steps`` steps (Warp's CUDA timing)."""
    (worlds, plan), *_ = batch.launches()
    rows = plan.profile(worlds[0].step_count, args.profile_steps)
    total = sum(ms for _name, ms, _n in rows)
    print(f"  wide, {len(worlds)} worlds: {total / args.profile_steps * 1e3:.1f} us of kernels per step")
    for name, ms, n in rows[:20]:
        print(f"  {name[:48]:>48} {ms:>9.2f} ms {100 * ms / total:>5.1f} % {n:>7} x {1e3 * ms / n:>8.2f} us")
    return [{"name": name, "ms": ms, "launches": n} for name, ms, n in rows]


def profile_column(args) -> dict:
    import warpdem as wd
    from warpdem.scenes import liquefaction_column as column

    p = column.Params()
    sim = wd.Simulation(
        column.build(p, args.device, p.pore_pressure).finalize(device=args.device),
        dt=p.dt,
        gravity=(0, 0, -p.gravity),
        fluid_substeps=p.fluid_substeps,
        step_kernel="graph",
    )
    sim.set_body_acceleration(wd.Sinusoid(amplitude=p.amplitude, frequency=p.frequency, direction=(-1, 0, 0)))
    sim.step(args.column_steps)  # graphs captured, buffers grown
    wp.synchronize_device(args.device)
    t0 = time.perf_counter()
    sim.step(args.column_steps)
    wp.synchronize_device(args.device)
    graph_rate = args.column_steps / (time.perf_counter() - t0)
    if not wp.get_device(args.device).is_cuda:  # CUDA events give the per-kernel profile
        print(f"column: {graph_rate:,.0f} steps/s with captured graphs")
        return {"steps_per_s_graph": graph_rate}
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    sim.launch_steps(args.column_steps, sim.step_count)  # the same launches, one by one
    wp.synchronize_device(args.device)
    results = wp.timing_end()
    total: dict[str, list] = {}
    for r in results:
        entry = total.setdefault(r.name, [0.0, 0])
        entry[0] += r.elapsed
        entry[1] += 1
    ranked = sorted(total.items(), key=lambda kv: -kv[1][0])
    kernel_ms = sum(v[0] for v in total.values())
    print(f"column: {graph_rate:,.0f} steps/s with captured graphs; per-kernel profile of {args.column_steps} steps:")
    print(f"{'kernel':>60} {'ms':>9} {'% kernels':>9} {'launches':>8} {'us/launch':>9}")
    for name, (ms, n) in ranked[:25]:
        print(f"{name[:60]:>60} {ms:>9.2f} {100 * ms / kernel_ms:>9.1f} {n:>8} {1e3 * ms / n:>9.2f}")
    return {
        "steps_per_s_graph": graph_rate,
        "kernel_ms_per_step": kernel_ms / args.column_steps,
        "kernels": [{"name": k, "ms": v[0], "launches": v[1]} for k, v in ranked],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default=None, choices=precision.CHOICES, help="build of the kernels")
    ap.add_argument("--case", choices=("slab", "3d"), default="slab")
    ap.add_argument("--worlds", type=int, nargs="*", default=[1, 16, 64], help="the values of M")
    ap.add_argument("--block-dim", type=int, nargs="+", default=[256], help="threads per world's block (persistent)")
    ap.add_argument(
        "--kernel",
        nargs="+",
        default=["persistent"],
        choices=("persistent", "wide"),
        help="how the batch is launched (warpdem.ensemble.Batch): a block per world, or launches over (world, index)",
    )
    ap.add_argument("--packings", type=int, default=4, help="distinct packings (seeds 1..K) dealt out to the worlds")
    ap.add_argument(
        "--packing-files",
        nargs="*",
        default=None,
        help="settled packings (.npz of scenes/deposit.py) to deal out instead",
    )
    ap.add_argument("--steps", type=int, default=2000, help="timed steps")
    ap.add_argument("--warmup", type=int, default=200, help="steps before the timing")
    ap.add_argument("--wide-profile", type=int, nargs="*", default=[], help="M of the wide rows to profile per kernel")
    ap.add_argument("--profile-steps", type=int, default=20, help="steps of a --wide-profile")
    ap.add_argument("--end-to-end", action="store_true", help="also the scene's run of M worlds with output frames")
    ap.add_argument("--duration", type=float, default=0.01, help="shaking time of an --end-to-end run [s]")
    ap.add_argument("--frame-interval", type=float, default=1e-3, help="output frames of an --end-to-end run [s]")
    ap.add_argument("--column", action="store_true", help="also profile the liquefaction column (one world)")
    ap.add_argument("--column-steps", type=int, default=200)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    select_precision(args.precision, command_line=True)
    logging.getLogger("warpdem").setLevel(logging.ERROR)  # M times the seed case's dt-above-Rayleigh warning
    wp.config.quiet = True
    wp.init()
    from warpdem.scenes import seed_shaking, seed_shaking_3d

    module = seed_shaking if args.case == "slab" else seed_shaking_3d
    out = {"device": args.device, "name": wp.get_device(args.device).name, "case": args.case}
    out["precision"] = precision.PRECISION
    print(f"device: {args.device} ({out['name']}), case {args.case}, {precision.PRECISION}", flush=True)
    if args.worlds:
        import tempfile
        from pathlib import Path

        import numpy as np

        packings = [dict(np.load(f)) for f in args.packing_files or []]
        with tempfile.TemporaryDirectory() as tmp:
            for seed in range(1, 0 if packings else args.packings + 1):
                p = dataclasses.replace(module.Params(), seed=seed)
                packings.append(seed_shaking.settled_packing(p, Path(tmp) / f"s{seed}", args.device, quiet=True)[0])
        print(f"{'kernel':>10} {'worlds':>6} {'block':>5} {'world-steps/s':>14} {'us/step':>10} {'1-s case [s]':>12} "
              f"{'build':>8} {'first':>8}")  # fmt: skip
        measure_worlds(args, module, packings, out)
        if args.end_to_end:  # (the worlds' runs take the cached packings of seeds 1..K)
            end_to_end(args, module, args.packings, out)
    if args.column:
        out["column"] = profile_column(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
