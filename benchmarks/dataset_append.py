"""The cost of writing an ensemble's worlds into ``ensemble.zarr`` (warpdem/dataset.py).

A world folder shaped as the seed slab's (``--frames`` output frames of 25 cells and 49 beads: the
paper's 1 s at 0.5 ms is 2001; history.csv's 6 columns and 25 p_ex columns, cells.npz's seven series,
a summary.json of 67 numbers) is written once with the project's own writers, and its dataset is
appended to a new store in batches of each size of ``--batches`` (as :func:`record_worlds` writes the
worlds finished since the last write together).  Printed: the time to build a world's dataset from
its files (after a first build that imports xarray); per batch its wall time and the time per
world; then the time to open the store of every world written and to read one variable of all worlds.

    python benchmarks/dataset_append.py --frames 2001 --batches 1 1 1 16 64
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from warpdem import dataset
from warpdem.files import atomic_save_npz, write_json
from warpdem.runner import History

CELLS, BEADS, NUMBERS = 25, 49, 67


def write_world(folder: Path, frames: int) -> None:
    """A world folder of the seed slab's shape, random numbers in it."""
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    scalars = ["table_acceleration", "mean_p_ex", "max_abs_p_ex", "outside", "kinetic_energy"]
    h = History(["time", *scalars, *[f"p_ex_{c}" for c in range(CELLS)]])
    p_ex = rng.normal(size=(frames, CELLS))
    for k in range(frames):
        h.add(time=5e-4 * k, **dict(zip(scalars, rng.normal(size=5), strict=True)),
              **{f"p_ex_{c}": p_ex[k, c] for c in range(CELLS)})  # fmt: skip
    h.write_csv(folder / "history.csv")
    series = {name: rng.normal(size=(frames, CELLS)) for name in ("r_u", "porosity", "contact_force")}
    atomic_save_npz(
        folder / "cells.npz",
        centers=rng.uniform(size=(CELLS, 3)),
        sigma_v0=rng.uniform(size=CELLS),
        p_ex=p_ex,
        velocity=rng.normal(size=(frames, CELLS, 3)),
        outside=(rng.uniform(size=(frames, BEADS)) < 0.1).astype(np.int8),
        flow=rng.normal(size=(frames, 1)),
        time=5e-4 * np.arange(frames),
        **series,
    )
    write_json(folder / "summary.json", {f"group{k % 5}": {f"number_{k}": float(k)} for k in range(NUMBERS)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2001, help="output frames per world")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 1, 1, 16, 64], help="worlds per write")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "w00000"
        write_world(folder, args.frames)
        dataset.world_dataset(folder, 0, 0, 1, {"amplitude": 2.0})  # xarray imported
        start = time.perf_counter()
        base = dataset.world_dataset(folder, 0, 0, 1, {"amplitude": 2.0})
        print(f"a world's dataset from its files: {time.perf_counter() - start:.3f} s")
        store = Path(tmp) / dataset.ZARR_NAME
        number = 0
        for size in args.batches:
            batch = [base.assign_coords(world=[number + k]) for k in range(size)]
            start = time.perf_counter()
            dataset.append_worlds(store, batch)
            wall = time.perf_counter() - start
            number += size
            print(f"batch of {size:4d} worlds: {wall:7.3f} s, {1e3 * wall / size:7.1f} ms per world")
        start = time.perf_counter()
        ds = dataset.open_ensemble(store)
        opened = time.perf_counter() - start
        start = time.perf_counter()
        ds["max_abs_p_ex"].max().compute()
        read = time.perf_counter() - start
        sizes = json.dumps(dict(ds.sizes))
        print(f"open {number} worlds ({sizes}): {opened:.3f} s; max_abs_p_ex of every world read in {read:.3f} s")


if __name__ == "__main__":
    main()
