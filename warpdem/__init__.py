"""warpdem: DEM spheres in a porosity-weighted Navier-Stokes fluid, with excess pore water pressure."""

import warp as wp

from . import precision

precision.install()  # before any kernel module is imported: the float64 build rewrites them

from .ensemble import Batch  # noqa: E402
from .errors import ConfigError, SimulationError  # noqa: E402
from .materials import Material  # noqa: E402
from .model import Model, SceneBuilder, State  # noqa: E402
from .pore_pressure import PorePressureConfig  # noqa: E402
from .simulation import Simulation, Sinusoid  # noqa: E402

wp.config.log_level = wp.LOG_WARNING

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
]
__version__ = "0.1.0"
