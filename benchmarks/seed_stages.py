"""Per-stage cost of one step of the seed's case, slab or 3-D (the tables of docs/notes/step.md).

Each stage's launches are captured ``--repeat`` times into one graph and replayed (best of 3), so
a figure is the stage's cost inside a captured step loop, launch overhead included.  Stages
replayed on their own do not advance a consistent state; the state is restored from a snapshot
after each stage, and the whole step is timed first, from the settled packing.

    python benchmarks/seed_stages.py --device cpu
    python benchmarks/seed_stages.py --device cuda:0
    python benchmarks/seed_stages.py --device cpu --case 3d
    python benchmarks/seed_stages.py --device cuda:0 --step-kernel persistent
"""

from __future__ import annotations

import argparse
import time

import warp as wp
from seed_common import add_case_arguments, running_case, start

from warpdem import coupling, ops, pore_pressure, precision
from warpdem.dem import eval_contacts, integrate, tick, update_neighbors
from warpdem.fluid_step import hsmac, predict
from warpdem.persistent import PersistentSteps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_case_arguments(ap)
    ap.add_argument("--repeat", type=int, default=500, help="launches of a stage per captured graph")
    ap.add_argument(
        "--step-kernel",
        choices=("graph", "persistent"),
        default="graph",
        help="time each stage as a captured graph of its launches, or inside the persistent kernel",
    )
    ap.add_argument("--block-dim", type=int, default=256, help="block of the persistent kernel")
    args = ap.parse_args()
    module = start(args)
    dev = args.device
    sim = running_case(module.Params(fluid_substeps=1), dev)
    m, s, w, c = sim.model, sim.state_data, sim.work, sim.coupling
    sim.begin_call()  # the snapshot every stage's timing goes back to (Simulation.rewind)
    name = wp.get_device(dev).name
    print(
        f"device: {dev} ({name}); {m.particle_count} particles, grid {tuple(c.grid.shape)}; {precision.PRECISION}; "
        f"stages as {args.step_kernel}" + (f" (block {args.block_dim})" if args.step_kernel == "persistent" else "")
    )

    def timeit(name: str, make) -> None:
        """``make(k)``: the operations of the stage at step k (warpdem.ops)."""
        if args.step_kernel == "persistent":  # the stage's operations, replayed by one block
            plan = PersistentSteps(
                lambda first, count: [op for j in range(count) for op in make(first + j)], 2, dev, args.block_dim
            )

            def replay():
                plan.launch(0, args.repeat)
        else:
            with wp.ScopedCapture(device=dev) as capture:
                for k in range(args.repeat):
                    ops.run(make(k))

            def replay():
                wp.capture_launch(capture.graph)

        replay()
        wp.synchronize_device(dev)
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            replay()
            wp.synchronize_device(dev)
            best = min(best, (time.perf_counter() - t0) / args.repeat)
        sim.rewind()
        print(f"{name:34s} {best * 1e6:8.2f} us")

    timeit("whole step", lambda k: sim.program(k, 1))
    timeit("1 neighbours (no rebuild)", lambda k: update_neighbors(m, s, w))
    timeit("2 contacts + cell force sums", lambda k: eval_contacts(m, s, w, k % 2, cell_forces=True))
    timeit("3-4 fluid forces + integrate", lambda k: integrate(m, s, w))
    timeit("5 porosity, gate, exchange", lambda k: coupling.porosity(m, s, w))
    timeit("5 excess pore pressure (paper)", lambda k: pore_pressure.generate(m, s, w))
    timeit("6 predictor", lambda k: predict(m, s, w))
    timeit("7 HSMAC", lambda k: hsmac(m, s, w, commit_porosity=True))
    timeit("fluid sample (pads + kernel)", lambda k: coupling.sample(m, s, w))
    timeit("  pads", lambda k: coupling.pad(m, s, w))
    timeit("clock", lambda k: tick(m, s, w))


if __name__ == "__main__":
    main()
