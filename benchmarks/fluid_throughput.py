"""Fluid throughput: predictor cell-updates per second and HSMAC sweeps per second on an n^3 grid.

A 3-D lid-driven box (n x n x n cells, no-slip walls, lid z+ sliding in x) with a random,
divergent velocity field, so that every face does the full predictor stencil (TVD advection,
stress, pressure) and every sweep changes every cell.  Each measured kernel sequence is captured
once in a graph (``wp.ScopedCapture``) and replayed, so launch overhead is not measured.

* predictor: the predictor launches (interior fast path and listed boundary faces, all three
  components) and the copies of u* into the state (one fluid predictor pass); cell-updates/s =
  n^3 / time.
* HSMAC sweep: one red--black sweep (2 launches) and one Jacobi sweep (cell pass + one pass over the
  faces of all components); sweeps/s and cell-updates/s.
* bytes per pass: the DRAM traffic if every array element a kernel touches moved exactly once per
  kernel (counted for float32, doubled for the float64 build; cache lines fully used), so
  ``bytes / bandwidth`` is the memory floor of the pass and ``achieved GB/s = bytes / time`` says
  how close a pass comes to it:

    predictor   u, v, w and their old face porosities read (24 B/cell), new face porosities and
                coupling sources read (24), pressure read (4), u*, v*, w* written (12); then the
                copies u* -> u (24): 88 B/cell (until 2026-12-13 the count was per component
                kernel, 3 x 48 = 144 B/cell: each kernel re-read u, v, w and the porosities)
    red--black  per colour: face velocities read and written (24), face porosities read (12),
                source read and p - p^n read and written (12): 2 x 48 = 96 B/cell per sweep
    Jacobi      cell pass: velocities, porosities, source, p - p^n, dp (12 + 12 + 4 + 8 + 4 = 40);
                face pass: dp read, velocities read and written (4 + 24 = 28): 68 B/cell per sweep
                (76 with the former three face passes, each re-reading dp)

* tiny grids (``--tiny``): the project's reference case, 5 x 1 x 5 and 5 x 5 x 5 cells of 10 mm
  (closed box of water, free-slip front and back of the slab, storage 1/K = 1/2.04e9 Pa, dt = 1e-6 s,
  convergence checked every 2 sweeps), where launch and per-thread overhead dominate: time per
  whole fluid step (FluidSolver.step, replayed graph of 50 steps), once converging naturally under a
  random volume source and once with a fixed 10 sweeps per solve (tolerance unreachable).

* kernel resources (``--ptxas 90``): registers, stack frame and spills of every fluid kernel for
  sm_90, with no GPU: Warp's NVRTC compiles the modules to PTX, the CUDA toolkit's ``ptxas -v``
  reports (the first thing to read when a kernel is far from its floor; METHOD.md).

Usage:
    python benchmarks/fluid_throughput.py --device cpu                      # 16^3, 32^3
    python benchmarks/fluid_throughput.py --device cpu --tiny               # 5x1x5, 5x5x5 steps
    python benchmarks/fluid_throughput.py --ptxas 90                        # sm_90 resource report
    python benchmarks/fluid_throughput.py --device cuda:0 --sizes 64 128 192 256 --bandwidth 3350
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import warp as wp

from warpdem import ops, precision
from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid, FluidSolver, stable_time_step
from warpdem.fluid_step import hsmac_sweep, predict
from warpdem.scene import select_precision

BYTES_PER_CELL = {"predictor": 88, "red_black": 96, "jacobi": 68}


def make_solver(n: int, device: str, sweep: str) -> FluidSolver:
    h = 1.0 / n
    grid = FluidGrid((n, n, n), (h, h, h))
    cfg = FluidConfig(density=1.0, viscosity=1e-3, sweep=sweep, boundaries={"z+": FluidBoundary.moving((1.0, 0, 0))})
    solver = FluidSolver(grid, cfg, device=device, dt=0.5 * stable_time_step(grid, cfg))
    rng = np.random.default_rng(0)
    solver.set_velocity(*[rng.uniform(-0.5, 0.5, shape) for shape in solver.face_shapes])
    solver.set_pressure(rng.uniform(-0.1, 0.1, grid.shape))
    return solver


def stage_args(solver: FluidSolver) -> tuple:
    """(m, s, w) of the fluid's stages (warpdem.fluid_step) for a standalone solver."""
    return SimpleNamespace(fluid=solver.model), SimpleNamespace(fluid=solver.state), SimpleNamespace(fluid=solver.work)


def predictor_pass(solver: FluidSolver) -> None:
    """The predictor into u* and u* into the state (held faces of the lid box are 0 in both)."""
    ops.run(predict(*stage_args(solver)))
    for axis in range(3):
        wp.copy(solver.state.face_velocity[axis], solver.work.velocity_star[axis])


def time_per_call(device: str, fn, reps: int, replays: int, trials: int = 7) -> float:
    """Seconds per call of ``fn``: ``reps`` calls captured in one graph, replayed ``replays`` times;
    the median of ``trials`` such timings (the CPU machine is shared: single timings are noisy)."""
    with wp.ScopedCapture(device=device) as capture:
        for _ in range(reps):
            fn()
    wp.capture_launch(capture.graph)  # warm up
    wp.synchronize_device(device)
    times = []
    for _ in range(trials):
        t0 = time.perf_counter()
        for _ in range(replays):
            wp.capture_launch(capture.graph)
        wp.synchronize_device(device)
        times.append((time.perf_counter() - t0) / (reps * replays))
    return float(np.median(times))


TINY_SHAPES = ((5, 1, 5), (5, 5, 5))


def make_tiny_solver(shape, device: str, sweep: str, fixed_sweeps: int | None) -> FluidSolver:
    """The reference case's fluid: 10 mm cells, closed, storage, dt = 1e-6 s, random volume source."""
    h = 0.01
    grid = FluidGrid(shape, (h, h, h))
    bcs = {"y-": FluidBoundary.free_slip(), "y+": FluidBoundary.free_slip()} if shape[1] == 1 else {}
    limits = {"tolerance_abs": 1e-30, "tolerance_rel": 0.0, "max_iterations": fixed_sweeps} if fixed_sweeps else {}
    cfg = FluidConfig(
        density=1000.0,
        viscosity=1e-6,
        velocity_scale=0.1,
        sweep=sweep,
        boundaries=bcs,
        inverse_bulk_modulus=1.0 / 2.04e9,
        check_interval=2,
        **limits,
    )
    solver = FluidSolver(grid, cfg, device=device, dt=1e-6)
    rng = np.random.default_rng(1)
    solver.set_velocity(*[rng.uniform(-0.01, 0.01, s) for s in solver.face_shapes])
    s = rng.uniform(-1e-2, 1e-2, grid.shape)
    solver.set_volume_source(s - s.mean())
    return solver


def bench_tiny(shape, device: str, cuda: bool) -> dict:
    steps, replays = 50, (40 if cuda else 10)
    row = {"shape": list(shape)}
    for sweep in ("red_black", "jacobi"):
        for fixed in (None, 10):
            solver = make_tiny_solver(shape, device, sweep, fixed)
            t = time_per_call(device, solver.step, steps, replays)
            st = solver.stats()
            key = f"{sweep}_{'fixed10' if fixed else 'converged'}"
            row[key] = {"seconds_per_step": t, "mean_sweeps": st["mean_iterations"]}
    return row


def bench(n: int, device: str, bandwidth: float, cuda: bool) -> dict:
    cells = n**3
    reps, replays = (20, 10) if cuda else (2, 3)
    row = {"n": n, "cells": cells}
    solver = make_solver(n, device, "red_black")
    t = time_per_call(device, lambda: predictor_pass(solver), reps, replays)
    row["predictor"] = {"seconds": t, "cell_updates_per_s": cells / t}
    t = time_per_call(device, lambda: ops.run(hsmac_sweep(*stage_args(solver))), reps * 5, replays)
    row["red_black"] = {"seconds": t, "sweeps_per_s": 1.0 / t, "cell_updates_per_s": cells / t}
    del solver
    solver = make_solver(n, device, "jacobi")
    t = time_per_call(device, lambda: ops.run(hsmac_sweep(*stage_args(solver))), reps * 5, replays)
    row["jacobi"] = {"seconds": t, "sweeps_per_s": 1.0 / t, "cell_updates_per_s": cells / t}
    for key, per_cell in BYTES_PER_CELL.items():
        moved = per_cell * cells * wp.types.type_size_in_bytes(precision.real) / 4  # the table counts float32
        row[key]["bytes"] = moved
        row[key]["achieved_GB_s"] = moved / row[key]["seconds"] / 1e9
        if bandwidth:
            row[key]["floor_seconds"] = moved / (bandwidth * 1e9)
            row[key]["fraction_of_floor"] = row[key]["floor_seconds"] / row[key]["seconds"]
    return row


def run_tiny(device: str, cuda: bool, json_path: str | None) -> None:
    print(f"device: {device} ({wp.get_device(device).name}), warp {wp.__version__}, {precision.PRECISION}")
    print("us per fluid step (mean sweeps per solve):")
    print(f"{'grid':>7} | {'red-black conv':>16} {'rb 10 sweeps':>13} | {'jacobi conv':>16} {'jac 10 sweeps':>13}")
    rows = []
    for shape in TINY_SHAPES:
        r = bench_tiny(shape, device, cuda)
        cols = []
        for sweep in ("red_black", "jacobi"):
            conv, fixed = r[f"{sweep}_converged"], r[f"{sweep}_fixed10"]
            cols.append(
                f"{1e6 * conv['seconds_per_step']:>8.1f} ({conv['mean_sweeps']:>5.2f}) "
                f"{1e6 * fixed['seconds_per_step']:>13.1f}"
            )
        print(f"{'x'.join(map(str, shape)):>7} | " + " | ".join(cols))
        rows.append(r)
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"device": wp.get_device(device).name, "warp": wp.__version__, "tiny": rows}, fh, indent=2)


def run_ptxas(ptxas: str, module, arch: int, folder: Path, cubin: Path | None = None) -> str:
    """Compiles a Warp module to PTX with Warp's NVRTC (no GPU needed) and assembles it with the CUDA
    toolkit's ``ptxas -v`` for sm_<arch>, into ``cubin`` if given; returns ptxas's report (stderr)."""
    paths = wp.compile_aot_module(module, arch=arch, module_dir=folder, use_ptx=True)
    ptx = Path(paths[0])
    text = ptx.read_bytes().rstrip(b"\0").decode()
    for _ in range(2):
        ptx.write_text(text)
        out = str(cubin) if cubin is not None else "/dev/null"
        run = subprocess.run([ptxas, f"-arch=sm_{arch}", "-v", str(ptx), "-o", out], capture_output=True)
        err = run.stderr.decode()
        old = re.search(r"current version is '([0-9.]+)'", err)
        if run.returncode == 0 or old is None:
            break
        # Warp's NVRTC may be newer than the toolkit's ptxas: declare the ISA version ptxas knows
        text = re.sub(r"^\.version [0-9.]+", f".version {old.group(1)}", text, flags=re.M)
    if run.returncode != 0:
        raise RuntimeError(f"ptxas failed on {ptx}:\n{err}")
    return err


def resources(report: str) -> dict[str, dict]:
    """{entry function: registers, stack frame, spill stores and loads [bytes]} from a ``ptxas -v`` report."""
    out, name, frame = {}, None, ["0", "0", "0"]
    for line in report.splitlines():
        entry = re.search(r"Compiling entry function '(\w+)'", line)
        if entry:
            name, frame = entry.group(1), ["0", "0", "0"]
        elif name and "stack frame" in line:
            frame = re.findall(r"(\d+) bytes", line)[:3]
        elif name and "Used" in line:
            regs = int(re.search(r"Used (\d+) registers", line).group(1))
            stack, spill_st, spill_ld = (int(v) for v in frame)
            out[name] = {"registers": regs, "stack": stack, "spill_st": spill_st, "spill_ld": spill_ld}
            name = None
    return out


def ptxas_report(arch: int) -> None:
    """Registers, stack frame and spills of the fluid kernels for sm_<arch> (needs ``ptxas``, no GPU)."""
    from warpdem.kernels import fluid_advection, hsmac

    ptxas = shutil.which("ptxas")
    if ptxas is None:
        print("ptxas not found (CUDA toolkit): no resource report")
        return
    print(f"sm_{arch} resources (ptxas -v), warp {wp.__version__}, {precision.PRECISION}")
    print(f"{'kernel':>24} {'registers':>9} {'stack B':>8} {'spill st B':>10} {'spill ld B':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        for module in (fluid_advection, hsmac):
            for entry, r in resources(run_ptxas(ptxas, module, arch, Path(tmp))).items():
                kernel = re.fullmatch(r"(\w+?)_[0-9a-f]+_cuda_kernel_forward", entry)
                if kernel:
                    name = kernel.group(1)
                    print(f"{name:>24} {r['registers']:>9} {r['stack']:>8} {r['spill_st']:>10} {r['spill_ld']:>10}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default=None, choices=precision.CHOICES, help="build of the kernels (float32)")
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="n of n^3 (default: cpu 16 32; cuda 64 128 256)")
    ap.add_argument("--bandwidth", type=float, default=0.0, help="peak memory bandwidth [GB/s] for the floor")
    ap.add_argument("--ptxas", type=int, default=0, metavar="ARCH", help="resource report for sm_ARCH (e.g. 90)")
    ap.add_argument("--tiny", action="store_true", help="time whole fluid steps on the 5x1x5 and 5x5x5 grids")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    select_precision(args.precision, command_line=True)
    wp.init()
    cuda = wp.get_device(args.device).is_cuda
    if args.ptxas:
        ptxas_report(args.ptxas)
        return
    if args.tiny:
        run_tiny(args.device, cuda, args.json)
        return
    sizes = args.sizes or ([64, 128, 256] if cuda else [16, 32])
    name = wp.get_device(args.device).name
    print(f"device: {args.device} ({name}), warp {wp.__version__}, {precision.PRECISION}")
    head = (
        f"{'n^3':>6} {'predictor cell-upd/s':>21} {'GB/s':>7} | {'red-black sweeps/s':>18} {'cell-upd/s':>11} "
        f"{'GB/s':>7} | {'jacobi sweeps/s':>15} {'cell-upd/s':>11} {'GB/s':>7}"
    )
    if args.bandwidth:
        head += f" | {'floor ms: pred, rb, jac':>24} {'% of floor':>18}"
    print(head)
    rows = []
    for n in sizes:
        r = bench(n, args.device, args.bandwidth, cuda)
        line = (
            f"{n:>6} {r['predictor']['cell_updates_per_s']:>21.3e} {r['predictor']['achieved_GB_s']:>7.1f} | "
            f"{r['red_black']['sweeps_per_s']:>18.1f} {r['red_black']['cell_updates_per_s']:>11.3e} "
            f"{r['red_black']['achieved_GB_s']:>7.1f} | {r['jacobi']['sweeps_per_s']:>15.1f} "
            f"{r['jacobi']['cell_updates_per_s']:>11.3e} {r['jacobi']['achieved_GB_s']:>7.1f}"
        )
        if args.bandwidth:
            floors = ", ".join(f"{1e3 * r[k]['floor_seconds']:.3f}" for k in BYTES_PER_CELL)
            frac = ", ".join(f"{100 * r[k]['fraction_of_floor']:.0f}" for k in BYTES_PER_CELL)
            line += f" | {floors:>24} {frac:>18}"
        print(line)
        rows.append(r)
    print("bytes per cell (ideal DRAM traffic): " + ", ".join(f"{k} {v}" for k, v in BYTES_PER_CELL.items()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": name, "warp": wp.__version__, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
