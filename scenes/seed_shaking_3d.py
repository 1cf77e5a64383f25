"""The seed paper's shaking case in full 3-D: a 20 mm cubic container of fixed particles holding
343 particles (7^3, d = 2.0 +- 0.2 mm) in a 50 mm cube of water on 5 x 5 x 5 cells of 10 mm,
shaken at 200 gal, 5 Hz for 1 s (docs/model.md).  Everything else -- deposition in
water (cached), the pore-pressure model and its options, outputs -- is ``seed_shaking``'s; the
figures show the middle y layer of cells and the particles near it.
"""

from __future__ import annotations

from dataclasses import dataclass

from warpdem.scene import param, scene_entry
from warpdem.scenes import seed_shaking
from warpdem.scenes.seed_shaking import (  # noqa: F401 - the scene's entry points
    ENSEMBLE_HISTORY,
    ENSEMBLE_METRICS,
    footprint,
    plot,
    prepare,
    prepare_key,
    run,
)

DESCRIPTION = "the paper's case in full 3-D: 343 particles in a 20 mm cube container, 5 x 5 x 5 cells"
CUDA_PRECISION = "float64"  # on CUDA, as the slab (scenes/seed_shaking.py)


@dataclass(frozen=True)
class Params(seed_shaking.Params):
    particle_count: int = param(343, "number of free particles [-]", ge=1)
    slab: bool = param(False, "quasi-2-D slab (false: full 3-D)")


main = scene_entry(__name__, "seed_shaking_3d")  # python -m warpdem.scenes.seed_shaking_3d


if __name__ == "__main__":
    raise SystemExit(main())
