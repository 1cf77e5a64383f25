"""What the seed-case benchmarks share: their common arguments and a running case."""

from __future__ import annotations

import tempfile
from pathlib import Path

import warp as wp

from warpdem import precision
from warpdem.scene import select_precision
from warpdem.scenes import seed_shaking, seed_shaking_3d


def add_case_arguments(ap, device: bool = True) -> None:
    """``--device`` (unless ``device`` is False), ``--precision`` and ``--case``."""
    if device:
        ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default=None, choices=precision.CHOICES, help="build of the kernels (float32)")
    ap.add_argument("--case", choices=("slab", "3d"), default="slab")


def start(args):
    """Selects the build ``args.precision`` asks for and initialises Warp; returns the scene module of
    ``args.case``."""
    select_precision(args.precision, command_line=True)
    wp.init()
    return seed_shaking if args.case == "slab" else seed_shaking_3d


def running_case(p, device):
    """The shaking simulation of the scene parameters ``p`` from their settled packing (the scene's cache;
    made by deposition when missing), stepped through two graph stretches: the neighbour lists and
    contact histories of a running case, both parities captured or the persistent kernel compiled."""
    with tempfile.TemporaryDirectory() as tmp:
        data, _ = seed_shaking.settled_packing(p, Path(tmp), device, quiet=True)
    sim, _table = seed_shaking.shaking_simulation(p, data, device)
    sim.step(2 * sim.graph_steps)
    return sim
