"""Does the persistent step kernel wait on its own instructions?  A toy for the instruction cache.

The persistent kernel calls each recorded launch's stage function at its own place (the compiler
inlines it there), so a step of ~25 operations is one long stretch of code (the seed slab's kernel
is 470 kB of sm_90 code) that runs once per step, mostly without loops.  If that code does not stay
in the SM's instruction caches, every step fetches it again from L2.

The toy: a step of K one-thread operations, each ``STORES`` independent multiply-and-store pairs
(~0.1 kB of code per pair, no chain of dependent loads).
- "distinct": K different kernels, each inlined once: K times the code, run once per step;
- "one, inlined": one kernel launched K times, each launch inlined (the same amount of code).
If both cost the same per operation, a big step does not wait on fetching its distinct code.  (A
third variant, the function compiled once and called K times, was measured with a switch that the
persistent kernel no longer has: docs/notes/results.md.)

    python benchmarks/persistent_icache.py --device cuda:0
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
from pathlib import Path

import warp as wp
from persistent_op_cost import seconds_per_step

from warpdem import ops
from warpdem.persistent import PersistentSteps

STORES = 96


def make_kernels(count: int, folder: Path):
    lines = ["import warp as wp", "from warpdem.kernels.stage import stage", ""]
    for k in range(count):
        lines += ["@stage(indices=0)", f"def big_{k}(v: float, out: wp.array(dtype=float)):"]
        lines += [f"    out[{s}] = v * {1.0 + 1e-3 * (k * STORES + s)!r}" for s in range(STORES)]
        lines.append("")
    path = folder / "persistent_icache_kernels.py"
    path.write_text("\n".join(lines) + "\n")
    spec = importlib.util.spec_from_file_location("persistent_icache_kernels", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return [getattr(module, f"big_{k}") for k in range(count)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--ops", type=int, default=64, help="operations per step")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--block-dim", type=int, default=128)
    args = ap.parse_args()
    wp.init()
    dev, k = args.device, args.ops
    with tempfile.TemporaryDirectory() as tmp:
        kernels = make_kernels(k, Path(tmp))
        out = wp.zeros(STORES, dtype=float, device=dev)
        print(f"device: {dev} ({wp.get_device(dev).name}), block {args.block_dim}, {k} operations per step")
        variants = (
            ("distinct", kernels),
            ("one, inlined", [kernels[0]] * k),
        )
        for name, ks in variants:

            def fn(first, count, ks=ks):
                return [ops.Launch(kernel, dim=1, inputs=[1.5, out], device=dev) for _ in range(count) for kernel in ks]

            plan = PersistentSteps(fn, 1, dev, args.block_dim)
            per_op = seconds_per_step(plan, dev, args.steps) / k
            print(f"{name:14s} {per_op * 1e9:8.1f} ns per operation")


if __name__ == "__main__":
    main()
