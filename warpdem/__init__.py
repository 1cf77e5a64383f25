"""warpdem: DEM spheres in a porosity-weighted Navier-Stokes fluid, with excess pore water pressure."""

import os
import sys
import tempfile

import warp as wp

from . import precision

#: what Warp's native library prints at start-up on a machine without a CUDA driver: not a problem for
#: a CPU run, so it is not shown (a CUDA device asked for there is refused by name: scene.resolve_device)
NO_DRIVER_NOTICE = "Could not find or load the NVIDIA CUDA driver"


def _init_warp() -> None:
    """wp.init() with the native library's missing-driver notice left out of stderr (the rest kept);
    a no-op when the caller has started Warp already."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2 (a detached process): nothing to filter
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        capture.seek(0)
        text = capture.read().decode(errors="replace")
    kept = [line for line in text.splitlines(keepends=True) if NO_DRIVER_NOTICE not in line]
    sys.stderr.write("".join(kept))
    sys.stderr.flush()


wp.config.log_level = wp.LOG_WARNING  # no start-up banner
_init_warp()

precision.install()  # before any kernel module is imported: the float64 build rewrites them

from .dataset import open_ensemble, open_run  # noqa: E402
from .ensemble import Batch  # noqa: E402
from .errors import ConfigError, SimulationError  # noqa: E402
from .materials import Material  # noqa: E402
from .model import Model, SceneBuilder, State  # noqa: E402
from .pore_pressure import PorePressureConfig  # noqa: E402
from .simulation import Simulation, Sinusoid  # noqa: E402

__all__ = [
    "Batch",
    "ConfigError",
    "Material",
    "Model",
    "PorePressureConfig",
    "SceneBuilder",
    "Simulation",
    "SimulationError",
    "Sinusoid",
    "State",
    "open_ensemble",
    "open_run",
]
__version__ = "0.1.0"
