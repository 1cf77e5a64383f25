"""Fixed cost of one operation inside the persistent step kernel (``warpdem/persistent.py``).

A "step" of K launches of a one-thread kernel that reads and writes one global value (a load, a
store and the block barrier after it), replayed by the persistent kernel for many steps; the time
per operation is what any launch in the recorded step costs besides its own work.  A second toy
does the same with 96 threads, each reading another lane's value of the previous operation.

    python benchmarks/persistent_op_cost.py --device cuda:0
"""

from __future__ import annotations

import argparse
import time

import warp as wp

from warpdem.persistent import PersistentSteps


@wp.kernel
def bump(a: wp.array(dtype=float)):
    a[0] = a[0] + 1.0


@wp.kernel
def shift(a: wp.array(dtype=float), b: wp.array(dtype=float)):
    i = wp.tid()
    b[i] = a[(i + 1) % a.shape[0]] + 1.0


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

    def one_thread(count, first):
        for _ in range(count * k):
            wp.launch(bump, dim=1, inputs=[a], device=dev)

    def many_threads(count, first):
        for _ in range(count * k // 2):
            wp.launch(shift, dim=n, inputs=[a, b], device=dev)
            wp.launch(shift, dim=n, inputs=[b, a], device=dev)

    print(f"device: {dev} ({wp.get_device(dev).name}), block {args.block_dim}, {k} operations per step")
    for name, fn in (("1-thread operation", one_thread), (f"{n}-thread operation", many_threads)):
        plan = PersistentSteps(fn, 1, dev, args.block_dim)
        plan.launch(0, 10)  # compiles
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        plan.launch(0, args.steps)
        wp.synchronize_device(dev)
        per_op = (time.perf_counter() - t0) / (args.steps * k)
        print(f"{name:22s} {per_op * 1e9:8.1f} ns per operation")


if __name__ == "__main__":
    main()
