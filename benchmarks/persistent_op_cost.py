"""Fixed cost of one operation inside the persistent step kernel (``warpdem/persistent.py``).

A "step" of K launches of a one-thread kernel that reads and writes one global value (a load, a
store and the block barrier after it), replayed by the persistent kernel for many steps; the time
per operation is what any launch in the recorded step costs besides its own work.  A second toy
does the same with 96 threads, each reading another lane's value of the previous operation.

Then the latency of one dependent load inside the kernel: one thread follows a ring of indices
(each in its own 128-byte line) for H hops, and (time at H = 65 - time at H = 1) / 64 is the
cost of one hop, with the ring either untouched by the step (read-only data, cached near the SM)
or rewritten (same values) by 64 threads in the operation before, as a stage's output is.

    python benchmarks/persistent_op_cost.py --device cuda:0
"""

from __future__ import annotations

import argparse
import time

import warp as wp

from warpdem import ops
from warpdem.kernels.stage import stage
from warpdem.persistent import PersistentSteps


@stage(indices=0)
def bump(a: wp.array(dtype=float)):
    a[0] = a[0] + 1.0


@stage
def shift(i: int, a: wp.array(dtype=float), b: wp.array(dtype=float)):
    b[i] = a[(i + 1) % a.shape[0]] + 1.0


def seconds_per_step(plan: PersistentSteps, dev, steps: int) -> float:
    """Wall time of one step of ``plan``, compiled and warm, over a launch of ``steps`` steps."""
    plan.launch(0, 10)  # compiles
    wp.synchronize_device(dev)
    t0 = time.perf_counter()
    plan.launch(0, steps)
    wp.synchronize_device(dev)
    return (time.perf_counter() - t0) / steps


LINE = 32  # ints per 128-byte line
RING = 64  # lines of the ring


@stage(indices=0)
def chase(a: wp.array(dtype=int), hops: int, out: wp.array(dtype=int)):
    j = int(0)  # noqa: UP018 (a dynamic Warp variable: the loop reassigns it)
    for _ in range(hops):
        j = a[j]
    out[0] = j


@stage
def rewrite(i: int, a: wp.array(dtype=int)):
    a[i * LINE] = ((i + 1) % RING) * LINE


def hop_cost(dev, block_dim: int, steps: int, written: bool) -> float:
    """ns per dependent load of a ring of lines, read-only or rewritten by the operation before."""
    ring = wp.zeros(RING * LINE, dtype=int, device=dev)
    wp.launch(rewrite, dim=RING, inputs=[ring], device=dev)
    out = wp.zeros(1, dtype=int, device=dev)
    per_step = {}
    for hops in (1, RING + 1):

        def fn(first, count, hops=hops):
            step = [ops.Launch(rewrite, dim=RING, inputs=[ring], device=dev)] if written else []
            return (step + [ops.Launch(chase, dim=1, inputs=[ring, hops, out], device=dev)]) * count

        per_step[hops] = seconds_per_step(PersistentSteps(fn, 1, dev, block_dim), dev, steps)
    return (per_step[RING + 1] - per_step[1]) / RING * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--ops", type=int, default=20, help="launches per recorded step")
    ap.add_argument("--steps", type=int, default=2000, help="steps replayed per timing")
    ap.add_argument("--block-dim", type=int, default=128)
    args = ap.parse_args()
    wp.init()
    dev, k, n = args.device, args.ops, 96
    a, b = wp.zeros(n, dtype=float, device=dev), wp.zeros(n, dtype=float, device=dev)

    def one_thread(first, count):
        return [ops.Launch(bump, dim=1, inputs=[a], device=dev)] * (count * k)

    def many_threads(first, count):
        pair = [
            ops.Launch(shift, dim=n, inputs=[a, b], device=dev),
            ops.Launch(shift, dim=n, inputs=[b, a], device=dev),
        ]
        return pair * (count * k // 2)

    print(f"device: {dev} ({wp.get_device(dev).name}), block {args.block_dim}, {k} operations per step")
    for name, fn in (("1-thread operation", one_thread), (f"{n}-thread operation", many_threads)):
        per_op = seconds_per_step(PersistentSteps(fn, 1, dev, args.block_dim), dev, args.steps) / k
        print(f"{name:22s} {per_op * 1e9:8.1f} ns per operation")
    for written in (False, True):
        what = "rewritten by the operation before" if written else "read-only"
        print(f"dependent load, {what:34s} {hop_cost(dev, args.block_dim, args.steps, written):8.1f} ns per hop")


if __name__ == "__main__":
    main()
