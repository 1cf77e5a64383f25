"""Porosity of the seed case's deposited packing over preparation seeds and preparation friction.

    python benchmarks/loose_packing.py --friction 0.25 0.5 --seeds 1 2 3 4 5 6 7 8 --out runs/packings

Each (friction, seed) deposits the 49 beads in water (scenes/deposit.py, ``water = true``) and
reports the packing's porosity (``deposit.packing_porosity``: the container's inner box up to the
highest free bead's centre) and height.  Prints one line per packing and the mean and standard
deviation per friction; writes ``packings.json`` in OUT.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from warpdem.scenes import deposit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--friction", type=float, nargs="+", default=[0.25, 0.5])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 9)))
    ap.add_argument("--out", type=Path, default=Path("runs/packings"))
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    rows = []
    for mu in a.friction:
        for seed in a.seeds:
            p = deposit.Params(water=True, seed=seed, friction=mu)
            folder = a.out / f"mu{mu:g}_seed{seed}"
            folder.mkdir(parents=True, exist_ok=True)
            s = deposit.run(p, folder, a.device, quiet=True)
            d = np.load(folder / "packing.npz")
            eps = deposit.packing_porosity(p, d["x"], d["radius"])
            rows.append({"friction": mu, "seed": seed, "porosity": eps, "settled": s["settled"], **s})
            print(
                f"friction {mu:g} seed {seed}: porosity {eps:.4f}, height {1e3 * s['packing_height_m']:.2f} mm, "
                f"settled {s['settled']} at {s['time_s']:.3f} s",
                flush=True,
            )
    for mu in a.friction:
        e = np.array([r["porosity"] for r in rows if r["friction"] == mu])
        print(
            f"friction {mu:g}: porosity {e.mean():.4f} +- {e.std(ddof=1) if len(e) > 1 else 0.0:.4f} "
            f"(min {e.min():.4f}, max {e.max():.4f}, {len(e)} seeds)"
        )
    (a.out / "packings.json").write_text(json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    main()
