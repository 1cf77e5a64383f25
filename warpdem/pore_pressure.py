"""Excess pore water pressure: the model's configuration and its one device field.

Three readings of the seed paper's model (docs/model.md, "Excess pore pressure", derives them and
says what each is for); a scene chooses one with :class:`PorePressureConfig`:

``paper``          the paper's text taken literally.  The continuity is incompressible, with the
                   whole porosity change -d(eps)/dt (the water a bead displaces goes somewhere);
                   p_ex is a field of its own, generated each fluid step as -K_w G d(eps) where
                   the cell's contact-force sum rose (G = 1), felt by the particles as
                   -V_p grad(p + p_ex) until the next fluid step replaces it (a pressure added to
                   the incompressible solve would be taken back by its projection): it lives one
                   fluid interval, so it scales like K_w N dt d(eps)/dt.
``conservative``   the physical model: storage 1/K_w and the whole -d(eps)/dt in the continuity,
                   no gate; p_ex is the fluid's pressure relative to the frame-hydrostatic one.
                   Mass is conserved: a sealed box whose beads shuffle keeps its mean p_ex.
``gated_storage``  storage 1/K_w with the gated source: the gate put into a mass balance.  In a
                   closed domain its mean pressure keeps every gated compaction (the ratchet,
                   mean p_ex = -(K_w / N_cells) sum G d(eps), tested): kept as the counter-example
                   that shows why the gate cannot enter a mass balance.

The model sets the fluid's storage and the coupling's volume source; a scene that gives a
:class:`PorePressureConfig` leaves ``FluidConfig.inverse_bulk_modulus`` at 0 and
``CouplingConfig.volume_source`` at its default.  Without one, those two low-level settings are used
as given and p_ex is the fluid's relative pressure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import ops
from .errors import ConfigError
from .frames import host
from .kernels.pore_pressure import generate_excess_pressure

MODELS = ("paper", "conservative", "gated_storage")


@dataclass(frozen=True)
class PorePressureConfig:
    """Which excess-pore-pressure model a scene runs, and the bulk modulus of water.

    model         "paper", "conservative" or "gated_storage" (module docstring)
    bulk_modulus  K_w [Pa], > 0 and finite (2.04e9 for water); "conservative" and "gated_storage"
                  take the storage 1/K_w from it, "paper" the generation -K_w G d(eps)
    """

    model: str = "conservative"
    bulk_modulus: float = 2.04e9

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ConfigError(f"PorePressureConfig.model = {self.model!r} must be one of {MODELS}")
        k = self.bulk_modulus
        if isinstance(k, bool) or not isinstance(k, (int, float, np.floating)) or not math.isfinite(k) or k <= 0:
            raise ConfigError(f"PorePressureConfig.bulk_modulus = {k!r} must be a finite number > 0 [Pa]")

    @property
    def storage(self) -> float:
        """The continuity's storage coefficient [1/Pa]: 0 (incompressible) for "paper", else 1/K_w."""
        return 0.0 if self.model == "paper" else 1.0 / self.bulk_modulus

    @property
    def volume_source(self) -> str:
        """The continuity's volume source (``CouplingConfig.volume_source``)."""
        return "gated" if self.model == "gated_storage" else "full"


def separate(config: PorePressureConfig | None) -> bool:
    """True for the paper's model: a p_ex of its own (``State.cell_p_ex``) beside the fluid's relative
    pressure.  In the others ``cell_p_ex`` stays zero and p_ex is the fluid's ``cell_p_rel``; the particles
    feel the gradient of cell_p_rel + cell_p_ex, one field and one code path for every model."""
    return config is not None and config.model == "paper"


def check_settings(config: PorePressureConfig | None, fluid_config, coupling_config) -> None:
    """Refuse a model of another type, and a fluid storage or volume source set by hand beside a model that
    sets them."""
    if config is not None and not isinstance(config, PorePressureConfig):
        raise ConfigError(f"pore_pressure must be a warpdem.PorePressureConfig, got {type(config).__name__}")
    if config is None:
        return
    if fluid_config is not None and fluid_config.inverse_bulk_modulus != 0.0:
        raise ConfigError(
            f"FluidConfig.inverse_bulk_modulus = {fluid_config.inverse_bulk_modulus!r} beside "
            f"PorePressureConfig(model={config.model!r}): the model sets the storage from its bulk_modulus; "
            "leave inverse_bulk_modulus at 0"
        )
    if coupling_config is not None and coupling_config.volume_source != "full":
        raise ConfigError(
            f"CouplingConfig.volume_source = {coupling_config.volume_source!r} beside "
            f"PorePressureConfig(model={config.model!r}): the model sets the volume source; leave it at 'full'"
        )


def generate(m, s, w) -> list:
    """Stage 5, after the porosity and the gate: the paper's p_ex of this interval into ``s.cell_p_ex``
    (nothing else; nothing in the other models)."""
    if not separate(m.pore_pressure):
        return []
    c = s.coupling
    return [
        ops.Launch(
            generate_excess_pressure,
            dim=s.cell_p_ex.shape,
            inputs=[wp.float64(m.pore_pressure.bulk_modulus), c.cell_gate, c.cell_delta_porosity],
            outputs=[s.cell_p_ex],
            device=m.device,
        ),
    ]


def excess_pressure(m, s) -> np.ndarray:
    """(nx, ny, nz) excess pore pressure p_ex [Pa] (host, float64): the separate field for "paper", the
    fluid's relative pressure otherwise."""
    p = s.cell_p_ex if separate(m.pore_pressure) else s.fluid.cell_p_rel
    return host(p).astype(np.float64)
