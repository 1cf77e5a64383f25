"""Packed bed: water forced up through a column of fixed spheres, pressure drop against Ergun (1952).

A column one cell across (1 x 1 x nz cubic cells of side h = ``per_cell`` x ``lattice_spacing``;
free-slip sides, inflow U at the bottom, pressure outlet at the top) holds ``bed_cells`` cells of
fixed spheres of diameter d on a simple cubic lattice (``per_cell`` x ``per_cell`` spheres across,
spacing s), with ``cells_below`` and ``cells_above`` cells of clear water below and above.  The
bed's porosity is that of the lattice, eps = 1 - pi d^3 / (6 s^3) (0.4769 for the defaults), which
the porosity stage must reproduce cell by cell.

For each superficial velocity U of ``superficial_velocities`` a fresh run goes to steady state (the
pressure gradient changes by less than ``steady_tol`` over ``check_steps`` steps), and the relative
cell pressures (pressure minus the hydrostatic part) give

* the pressure gradient through the bed's interior (cells one in from each end of the bed, away from
  the porosity jump at its faces), compared with Ergun (1952, Chem. Eng. Prog. 48, 89):
  -dp/dz = 150 mu U (1-eps)^2 / (eps^3 d^2) + 1.75 rho_f U^2 (1-eps) / (eps^3 d);
* the pressure drop across the whole bed [Pa], between the clear-water cells next to it, compared
  with Ergun's gradient times the bed length.

The drag law (Ergun for eps <= 0.8) is the same equation written per particle, so agreement tests the
coupling -- porosity, interpolation, implicit drag and its return to the fluid, and HSMAC -- from
the viscous (Re_p = U d / nu = 0.1) to the inertial regime (Re_p = 30).  The scene runs the coupling's
"volume" reading (``particle_fluid``; CouplingConfig's default is "centre").  Measured (defaults, CPU,
2026-12-25): the interior gradient equals Ergun's to 1.3e-6 at every U; the whole-bed drop is
0.9559-0.9566 of Ergun's gradient x bed length (U = 1e-4..3e-2 m/s).  Every bead, those next to the
bed's ends included, sees the bed's porosity and U / eps (kernels/coupling.py: the porosity of the
cells its volume lies in, the superficial velocity over it); the 4.4 % left is the face on each end,
whose control volume is half bed, half clear water: the fluid balances the drag there at the face's
porosity (1 + eps) / 2, so the whole-bed drop is 1 - (h / L)(1 - eps) / (1 + eps) of Ergun's
(docs/model.md, "The bed's edge").  With ``particle_fluid = "centre"`` (porosity and interstitial
velocity interpolated trilinearly) the interior gradient equals Ergun's to 1.4e-6 and the whole-bed
drop is 0.8966-0.8970 of Ergun x L: the beads within half a cell of the bed's ends see a porosity
interpolated toward the clear water's and get less drag.

Outputs in OUT: ``pressure_drop.csv`` (per U: gradient and drop, Ergun's, ratios, porosity, Re_p),
``packed_bed.png`` (gradient against U with the Ergun curve), ``packed_bed.usdc`` (frame k: the
steady state at the k-th velocity; particles and fluid cells), ``summary.json``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import warpdem as wd
from warpdem.coupling import PARTICLE_FLUID, CouplingConfig
from warpdem.errors import ConfigError
from warpdem.figures import pyplot, save_figure
from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid
from warpdem.materials import MATERIAL_BOUNDS
from warpdem.scene import atomic_write_text, check_params, param, scene_entry
from warpdem.usd import UsdWriter, write_frame

DESCRIPTION = "water through a column of fixed spheres: pressure drop (Pa, Pa/m) against Ergun (1952)"
log = logging.getLogger("warpdem")


@dataclass(frozen=True)
class Params:
    diameter: float = param(0.999e-3, "sphere diameter d [m]", gt=0)
    lattice_spacing: float = param(1.0e-3, "spacing s of the simple cubic lattice [m] (>= d; sets the porosity)", gt=0)
    per_cell: int = param(4, "spheres across a cell (cell side h = per_cell x s) [-]", ge=1)
    bed_cells: int = param(8, "cells of the column filled with spheres [-]", ge=3)
    cells_below: int = param(3, "clear-water cells below the bed [-]", ge=1)
    cells_above: int = param(3, "clear-water cells above the bed [-]", ge=1)
    particle_density: float = param(
        2500.0, "sphere density [kg/m^3] (fixed spheres: only for the material)", **MATERIAL_BOUNDS["density"]
    )
    fluid_density: float = param(1000.0, "fluid density rho_f [kg/m^3]", gt=0)
    viscosity: float = param(1.0e-6, "kinematic viscosity nu [m^2/s]", gt=0)
    particle_fluid: str = param(
        "volume",
        "how a bead reads the fluid's porosity and velocity (CouplingConfig.particle_fluid)",
        choices=tuple(PARTICLE_FLUID),
    )
    superficial_velocities: tuple = param(
        (1.0e-4, 3.0e-4, 1.0e-3, 3.0e-3, 1.0e-2, 3.0e-2), "superficial inflow velocities U [m/s]", gt=0
    )
    steady_tol: float = param(1.0e-4, "steady when the gradient changes by less than this fraction per check [-]", gt=0)
    check_steps: int = param(50, "steps between steady-state checks [-]", ge=1)
    max_checks: int = param(30, "most checks per velocity [-]", ge=1)
    usd: bool = param(True, "write packed_bed.usdc")

    def validate(self) -> None:
        check_params(self)
        if self.lattice_spacing < self.diameter:
            raise ConfigError(f"lattice_spacing = {self.lattice_spacing} m must be >= diameter = {self.diameter} m")
        if not self.superficial_velocities:
            raise ConfigError("superficial_velocities = () must name at least one velocity")

    @property
    def cell(self) -> float:
        """Cell side h [m]."""
        return self.per_cell * self.lattice_spacing

    @property
    def porosity(self) -> float:
        """The lattice's porosity 1 - pi d^3 / (6 s^3) [-]."""
        return 1.0 - math.pi * self.diameter**3 / (6.0 * self.lattice_spacing**3)

    @property
    def interior(self) -> tuple[int, int]:
        """(first, last) cell of the bed's interior, one cell in from each end of the bed."""
        return self.cells_below + 1, self.cells_below + self.bed_cells - 2


def ergun_gradient(u_s, eps: float, p: Params):
    """Ergun (1952): -dp/dz = 150 mu U (1-eps)^2 / (eps^3 d^2) + 1.75 rho_f U^2 (1-eps) / (eps^3 d) [Pa/m]."""
    mu = p.fluid_density * p.viscosity
    d = p.diameter
    u_s = np.asarray(u_s, np.float64)
    return 150.0 * mu * u_s * (1 - eps) ** 2 / (eps**3 * d**2) + 1.75 * p.fluid_density * u_s**2 * (1 - eps) / (
        eps**3 * d
    )


def simulation(p: Params, u_s: float, device: str) -> wd.Simulation:
    """The column with inflow ``u_s`` [m/s]; dt the smallest of 0.2 h / (U / 0.4) (Courant of the
    interstitial flow), 0.1 h^2 / nu and 2 ms."""
    p.validate()
    h, s = p.cell, p.lattice_spacing
    nz = p.cells_below + p.bed_cells + p.cells_above
    grid = FluidGrid(shape=(1, 1, nz), spacing=(h, h, h), origin=(0.0, 0.0, 0.0))
    bcs = {f: FluidBoundary.free_slip() for f in ("x-", "x+", "y-", "y+")}
    bcs["z-"] = FluidBoundary.moving((0.0, 0.0, u_s))
    bcs["z+"] = FluidBoundary.outlet(0.0)
    cfg = FluidConfig(density=p.fluid_density, viscosity=p.viscosity, velocity_scale=max(u_s, 1e-6), boundaries=bcs)
    ax = (np.arange(p.per_cell) + 0.5) * s
    az = p.cells_below * h + (np.arange(p.per_cell * p.bed_cells) + 0.5) * s
    x = np.array([[a, b_, c] for c in az for b_ in ax for a in ax])
    b = wd.SceneBuilder()
    b.add_particles(x, 0.5 * p.diameter, wd.Material(1e7, 0.3, p.particle_density), fixed=True)
    b.set_fluid(grid, cfg, CouplingConfig(particle_fluid=p.particle_fluid))
    dt = min(0.2 * h / max(u_s / 0.4, 1e-9), 0.1 * h * h / p.viscosity, 2e-3)
    return wd.Simulation(b.finalize(device=device), dt=dt, gravity=(0.0, 0.0, -9.81))


def interior_gradient(sim, p: Params) -> float:
    """-dp/dz [Pa/m] between the centres of the bed's first and last interior cells."""
    lo, hi = p.interior
    pr = sim.fluid.pressure()[0, 0, :]
    return float((pr[lo] - pr[hi]) / ((hi - lo) * p.cell))


def steady_state(sim, p: Params) -> dict:
    """Step until the interior gradient is steady; the gradient, the bed's drop and its porosities."""
    last, steps = math.inf, 0
    for _ in range(p.max_checks):
        sim.step(p.check_steps)
        steps += p.check_steps
        grad = interior_gradient(sim, p)
        if abs(grad - last) <= p.steady_tol * abs(grad):
            break
        last = grad
    pr = sim.fluid.pressure()[0, 0, :]
    eps = sim.fluid.porosity()[0, 0, :]
    lo, hi = p.interior
    return {
        "gradient": grad,
        "pressure_drop": float(pr[p.cells_below - 1] - pr[p.cells_below + p.bed_cells]),
        "porosity": float(np.mean(eps[lo : hi + 1])),
        "bed_porosity": float(np.mean(eps[p.cells_below : p.cells_below + p.bed_cells])),
        "steady": abs(grad - last) <= p.steady_tol * abs(grad),
        "steps": steps,
    }


def run(p: Params, out: Path, device: str, quiet: bool = False, resume: Path | None = None) -> dict:
    if resume is not None:
        raise ConfigError("packed_bed does not resume (each velocity is a short run): start it again")
    p.validate()
    out = Path(out)
    usd = UsdWriter(out / "packed_bed.usdc", frame_rate=1.0, save_every=1) if p.usd else None
    rows = []
    length = p.bed_cells * p.cell
    try:
        for k, u_s in enumerate(p.superficial_velocities):
            sim = simulation(p, float(u_s), device)
            st = steady_state(sim, p)
            ergun = float(ergun_gradient(u_s, st["porosity"], p))
            ergun_drop = float(ergun_gradient(u_s, st["bed_porosity"], p)) * length
            rows.append(
                {
                    "superficial_velocity": float(u_s),
                    "reynolds": float(u_s) * p.diameter / p.viscosity,
                    "porosity": st["porosity"],
                    "gradient": st["gradient"],
                    "ergun_gradient": ergun,
                    "gradient_ratio": st["gradient"] / ergun,
                    "pressure_drop": st["pressure_drop"],
                    "ergun_pressure_drop": ergun_drop,
                    "pressure_drop_ratio": st["pressure_drop"] / ergun_drop,
                    "steady": float(st["steady"]),
                    "steps": float(st["steps"]),
                }
            )
            if not quiet:
                log.info(
                    "U = %.3g m/s: -dp/dz = %.5g Pa/m (Ergun %.5g, ratio %.4f), dP = %.5g Pa",
                    u_s,
                    st["gradient"],
                    ergun,
                    st["gradient"] / ergun,
                    st["pressure_drop"],
                )
            if usd is not None:
                write_frame(usd, sim, k, (0.0, 0.0, -9.81), cell_size=p.cell)
    finally:
        if usd is not None:
            usd.close()
    names = list(rows[0])
    lines = [",".join(names)] + [",".join(f"{r[n]:.9g}" for n in names) for r in rows]
    atomic_write_text(out / "pressure_drop.csv", "\n".join(lines) + "\n")
    plot(out)
    ratios = np.array([r["gradient_ratio"] for r in rows])
    return {
        "superficial_velocity_m_s": [r["superficial_velocity"] for r in rows],
        "pressure_drop_Pa": [r["pressure_drop"] for r in rows],
        "ergun_pressure_drop_Pa": [r["ergun_pressure_drop"] for r in rows],
        "pressure_drop_ratio": [r["pressure_drop_ratio"] for r in rows],
        "pressure_gradient_Pa_m": [r["gradient"] for r in rows],
        "ergun_pressure_gradient_Pa_m": [r["ergun_gradient"] for r in rows],
        "pressure_gradient_ratio": ratios.tolist(),
        "max_gradient_error": float(np.max(np.abs(ratios - 1.0))),
        "porosity": rows[0]["porosity"],
        "lattice_porosity": p.porosity,
        "bed_length_m": length,
        "all_steady": all(r["steady"] for r in rows),
    }


def plot(out: Path) -> list[Path]:
    """Pressure gradient and drop against U with the Ergun curve, from ``OUT/pressure_drop.csv``."""
    plt = pyplot()

    out = Path(out)
    t = np.atleast_1d(np.genfromtxt(out / "pressure_drop.csv", delimiter=",", names=True))
    u = t["superficial_velocity"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    if len(u) > 1:  # Ergun's gradient / U = b U + a is linear in U: its line through the tabulated values
        uu = np.geomspace(u.min() / 1.5, u.max() * 1.5, 200)
        b, a = np.polyfit(u, t["ergun_gradient"] / u, 1)
        ax[0].loglog(uu, (a + b * uu) * uu, "-", label="Ergun (1952)")
    else:
        ax[0].loglog(u, t["ergun_gradient"], "x", label="Ergun (1952)")
    ax[0].loglog(u, t["gradient"], "o", label="warpdem, bed interior")
    ax[0].set(
        xlabel="superficial velocity U [m/s]", ylabel="-dp/dz [Pa/m]", title="pressure drop per length, bed interior"
    )
    ax[1].semilogx(u, t["gradient_ratio"], "o-", label="gradient / Ergun")
    ax[1].semilogx(u, t["pressure_drop_ratio"], "s--", label="whole-bed drop / Ergun x length")
    ax[1].axhspan(0.95, 1.05, color="0.9", label="5 %")
    ax[1].set(xlabel="superficial velocity U [m/s]", ylabel="ratio [-]", title="against Ergun")
    for x in ax:
        x.grid(alpha=0.3, which="both")
        x.legend(fontsize=8)
    return [save_figure(fig, out / "packed_bed.png")]


main = scene_entry(__name__, "packed_bed")  # python -m warpdem.scenes.packed_bed


if __name__ == "__main__":
    raise SystemExit(main())
