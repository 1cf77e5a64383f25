"""What a run's checkpoints cost as it goes on: the size and write time of every checkpoint of a
``seed_shaking`` run (its state, history and frame record's snapshots; the record's per-frame fields
go to the pieces in ``checkpoint.record/``, whose total size is printed at the end).

    python benchmarks/checkpoint_size.py --duration 0.3
"""

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path

import warp as wp

from warpdem.scene import select_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="float64")
    ap.add_argument("--duration", type=float, default=0.3, help="shaking time [s] (a frame every 1 ms)")
    args = ap.parse_args()
    select_precision(args.precision, command_line=True)
    logging.getLogger("warpdem").setLevel(logging.ERROR)
    wp.config.quiet = True
    import warpdem.simulation as simulation
    from warpdem.scenes import seed_shaking

    rows, save, out = [], simulation.Simulation.save_checkpoint, None

    def timed(self, path, *a, **k):
        t0 = time.perf_counter()
        save(self, path, *a, **k)
        if Path(path).parent == out:  # the shaking run's (not a deposition's in out/deposit)
            rows.append((time.perf_counter() - t0, os.path.getsize(path)))

    simulation.Simulation.save_checkpoint = timed
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        p = seed_shaking.Params(duration=args.duration, step_kernel="persistent")
        seed_shaking.run(p, out, args.device, quiet=True, figures=False)
        pieces = sum(f.stat().st_size for f in (out / "checkpoint.record").glob("*.npz"))
    print(f"{'checkpoint':>10} {'ms':>7} {'kB':>8}")
    for k, (t, size) in enumerate(rows):
        print(f"{k:>10} {t * 1e3:7.1f} {size / 1e3:8.1f}")
    print(
        f"{len(rows)} checkpoints, {sum(s for _t, s in rows) / 1e6:.2f} MB in all; record pieces {pieces / 1e3:.1f} kB"
    )


if __name__ == "__main__":
    main()
