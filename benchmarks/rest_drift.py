"""Drift of p_ex in a packing at rest: the scenario of tests/test_pore_pressure.py's rest test on any
device, printing the peak |p_ex| of each pore-pressure model at both of its time steps instead of asserting it.

The test holds the peak over 1e4 steps below 5 % of sigma'_v0 (0.57 Pa) on the CPU; on CUDA
the float32 build is marked as a known failure (6.7-329 Pa measured 2026-12-13, before the solid
volume took each centre with its compensated remainder; 234 / 487 Pa on an H100 on 2026-12-17, before
the scenario waited for every bead to be at rest).  This prints what a device gives now:

    python benchmarks/rest_drift.py cuda:0
    WARPDEM_PRECISION=float64 python benchmarks/rest_drift.py cuda:0
"""

import argparse
import tempfile
from pathlib import Path

from warpdem.scenes import seed_shaking


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("device", nargs="?", default="cuda:0", help="Warp device (cuda:0)")
    device = ap.parse_args().device
    with tempfile.TemporaryDirectory() as tmp:
        rows = seed_shaking.rest_drift(device, Path(tmp))
    for model, dt, sigma, peak in rows:
        bound = 0.05 * sigma
        print(
            f"REST device {device} {model} dt {dt:g}: sigma'_v0 {sigma:.2f} Pa, "
            f"peak |p_ex| {peak:.3g} Pa, bound {bound:.3g} Pa"
        )


if __name__ == "__main__":
    main()
