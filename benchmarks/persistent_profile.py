"""Where the persistent step kernel spends a step: cycles per operation, stamped inside the kernel.

``benchmarks/seed_stages.py`` replays each stage alone; this one times every operation of the
whole step in place (``PersistentSteps(profile_steps=...)``: after each barrier, lane 0 stores the
SM's cycle counter).  Cycles are turned into µs with the clock rate of the same launch (cycles
between the first and last stamps over the launch's wall time).  On the CPU the counter is the
processor's time-stamp counter and the kernel runs with one lane.

    python benchmarks/persistent_profile.py --device cuda:0
    python benchmarks/persistent_profile.py --device cpu --steps 300
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import warp as wp
from seed_common import add_case_arguments, running_case, start

from warpdem import precision
from warpdem.persistent import PersistentSteps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_case_arguments(ap)
    ap.add_argument("--substeps", type=int, default=1, help="fluid sub-cycling N")
    ap.add_argument("--block-dim", type=int, default=256)
    ap.add_argument("--contact-lanes", type=int, default=1, help="threads per particle in the contact stage")
    ap.add_argument("--steps", type=int, default=2000, help="steps of the profiled launch")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    module = start(args)
    dev = args.device
    p = module.Params(
        fluid_substeps=args.substeps,
        step_kernel="persistent",
        block_dim=args.block_dim,
        contact_lanes=args.contact_lanes,
    )
    sim = running_case(p, dev)
    plan = PersistentSteps(sim.program, sim.step_period, sim.device, args.block_dim, profile_steps=args.steps)
    phase = sim.step_count % sim.step_period
    plan.launch(phase, 2)  # compiles
    wp.synchronize_device(dev)
    phase = (phase + 2) % sim.step_period
    t0 = time.perf_counter()
    plan.launch(phase, args.steps)
    wp.synchronize_device(dev)
    wall = time.perf_counter() - t0
    rows = plan.profile(args.steps)
    stamps = plan.prof.numpy().reshape(args.steps, -1)
    span = int(stamps[-1].max() - stamps[0, 0])
    hz = span / wall
    per_step = sum(c * n for _, c, n in rows) / args.steps
    print(
        f"device: {dev} ({wp.get_device(dev).name}), case {args.case}, {precision.PRECISION}, N = {args.substeps}, "
        f"block {args.block_dim}, contact lanes {sim.contact_lanes}, {args.steps} steps"
    )
    print(
        f"wall {1e6 * wall / args.steps:.2f} us/step; clock {hz / 1e9:.3f} GHz; "
        f"stamped {per_step:.0f} cycles/step = {1e6 * per_step / hz:.2f} us"
    )
    print(f"{'site':>4} {'operation (ends here)':36s} {'steps':>6} {'cycles':>9} {'us/step':>8} {'%':>5}")
    out = []
    for k, (label, cycles, n) in enumerate(rows):
        if not n:
            continue
        share = cycles * n / args.steps  # per step of the launch, for operations not in every step
        print(f"{k:>4} {label:36s} {n:>6} {cycles:>9.0f} {1e6 * share / hz:>8.3f} {100 * share / per_step:>5.1f}")
        out.append({"site": k, "label": label, "steps": n, "cycles": cycles, "us_per_step": 1e6 * share / hz})
    if args.json:
        Path(args.json).write_text(
            json.dumps({"device": wp.get_device(dev).name, "hz": hz, "wall_s": wall, "rows": out}, indent=2)
        )


if __name__ == "__main__":
    main()
