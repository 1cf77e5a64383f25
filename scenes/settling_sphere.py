"""Settling sphere: one sphere released from rest in still fluid, against the drag ODE and its terminal velocity.

Unresolved coupling: the sphere (diameter d) sits in a closed box of 4 x 4 x nz cubic cells of side
``cell_ratio`` d (no-slip walls; nz >= 6, tall enough that the sphere ends its fall at least a cell
above the floor), far from the walls, so its own porosity is ~1 and the drag law is
Wen--Yu's dilute limit, the Schiller & Naumann (1933, Z. Ver. Dtsch. Ing. 77, 318) sphere drag
C_d = 24/Re (1 + 0.15 Re^0.687), Re = |v| d / nu (Clift, Grace & Weber 1978, *Bubbles, Drops and
Particles*, table 5.2).

References, both with buoyancy and the added mass C_M rho_f V (C_M = 1/2):

* the velocity history, from the particle's equation of motion integrated by RK4,
  (rho_p + C_M rho_f) V dv/dt = (rho_p - rho_f) V g - 3 pi mu d v (1 + 0.15 Re^0.687);
* the terminal velocity v_t, where drag balances the buoyant weight,
  (rho_p - rho_f) V g = 1/2 C_d rho_f (pi d^2 / 4) v_t^2 (solved by fixed-point iteration).

The measured terminal velocity is the sphere's speed at the end (``duration``, default the longer of
15 response times and the time to fall one cell, so that its wake has developed).  In a cell of
10 d the sphere's own wake raises the fluid velocity it sees by about d / h at low Re (2 % at
Re = 0.1): the sphere settles a little faster than in unbounded fluid.

Outputs in OUT: ``history.csv`` (time, velocity, the ODE's velocity, height), ``settling_sphere.png``
(the velocity history against the ODE and v_t), ``settling_sphere.usdc`` (the particle; the fluid
cells with velocity, pressure, p_ex and porosity), ``summary.json`` (terminal velocity measured
and by Schiller--Naumann, their ratio, Re, the largest deviation from the ODE).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import warpdem as wd
from warpdem.coupling import CouplingConfig
from warpdem.errors import ConfigError
from warpdem.figures import pyplot, save_figure
from warpdem.fluid import FluidConfig, FluidGrid
from warpdem.materials import MATERIAL_BOUNDS
from warpdem.runner import History, run_scene_frames
from warpdem.scene import check_params, param, scene_entry
from warpdem.usd import UsdWriter, write_frame

DESCRIPTION = "a sphere settling from rest in still fluid, against the Schiller-Naumann drag ODE and v_t"
log = logging.getLogger("warpdem")

#: cells of the box across (x, y); the sphere starts near the centre of the x-y plane, high in z
GRID_XY = (4, 4)


@dataclass(frozen=True)
class Params:
    diameter: float = param(0.8e-3, "sphere diameter d [m]", gt=0)
    particle_density: float = param(2500.0, "sphere density rho_p [kg/m^3]", **MATERIAL_BOUNDS["density"])
    fluid_density: float = param(1000.0, "fluid density rho_f [kg/m^3]", gt=0)
    viscosity: float = param(1.0e-6, "kinematic viscosity nu [m^2/s]", gt=0)
    gravity: float = param(9.81, "gravitational acceleration [m/s^2]", gt=0)
    added_mass_coefficient: float = param(0.5, "added-mass coefficient C_M [-]", ge=0)
    young: float = param(
        1.0e7,
        "Young's modulus of the sphere [Pa] (no contact: it only sets the reported steps)",
        **MATERIAL_BOUNDS["young"],
    )
    cell_ratio: float = param(
        10.0, "cell side / sphere diameter [-] (unresolved coupling: cells wider than the sphere)", ge=2
    )
    release: tuple = param((2.013, 1.979), "release point across the box in cell units (x, y) [-]")
    release_depth: float = param(1.4, "release point below the top of the box in cells [-]")
    box_cells: int = param(0, "cells of the box in z; 0: the most of 6 and the fall over duration + 1 cell", ge=0)
    steps_per_tau: int = param(40, "DEM steps per response time tau (dt = tau / steps_per_tau) [-]", ge=4)
    fluid_substeps: int = param(4, "advance the fluid every N DEM steps [-]", ge=1)
    duration: float = param(0.0, "simulated time [s]; 0: the longer of 15 tau and one cell's fall h / v_t", ge=0)
    frame_interval: float = param(0.0, "time between output frames [s]; 0: tau / 4", ge=0)
    usd: bool = param(True, "write settling_sphere.usdc")

    def validate(self) -> None:
        check_params(self)
        if self.particle_density <= self.fluid_density:
            raise ConfigError(
                f"particle_density = {self.particle_density} must exceed fluid_density = {self.fluid_density}"
            )
        for a, (c, n) in enumerate(zip(self.release, GRID_XY, strict=True)):
            if not 0.5 / self.cell_ratio < c < n - 0.5 / self.cell_ratio:
                raise ConfigError(f"release[{a}] = {c} cells must lie inside the box (0 .. {n})")
        if not 0.5 / self.cell_ratio < self.release_depth:
            raise ConfigError(
                f"release_depth = {self.release_depth} cells must put the sphere inside the box (> 0.5 / cell_ratio)"
            )

    @property
    def cell(self) -> float:
        """Cell side h [m]."""
        return self.cell_ratio * self.diameter


# ---------------------------------------------------------------------- references
def schiller_naumann_cd(re):
    """Schiller & Naumann (1933): C_d = 24/Re (1 + 0.15 Re^0.687) (Re < 1000)."""
    return 24.0 / re * (1.0 + 0.15 * re**0.687)


def terminal_velocity(p: Params) -> float:
    """v_t [m/s]: (rho_p - rho_f) V g = 1/2 C_d rho_f (pi d^2/4) v_t^2 with Schiller--Naumann's C_d (fixed point)."""
    d, nu = p.diameter, p.viscosity
    v = 1e-6
    for _ in range(500):
        cd = schiller_naumann_cd(v * d / nu)
        v = math.sqrt(4.0 * (p.particle_density - p.fluid_density) * p.gravity * d / (3.0 * cd * p.fluid_density))
    return v


def reynolds_number(p: Params) -> float:
    """Re_t = v_t d / nu at the terminal velocity [-]."""
    return terminal_velocity(p) * p.diameter / p.viscosity


def response_time(p: Params) -> float:
    """tau [s]: (rho_p + C_M rho_f) d^2 / (18 mu) / (1 + 0.15 Re_t^0.687), the linearised Schiller--Naumann
    response time at the terminal Reynolds number."""
    mu = p.fluid_density * p.viscosity
    m = p.particle_density + p.added_mass_coefficient * p.fluid_density
    return m * p.diameter**2 / (18.0 * mu) / (1.0 + 0.15 * reynolds_number(p) ** 0.687)


def settling_ode(p: Params, times) -> np.ndarray:
    """v(t) [m/s] at ``times`` from rest: (rho_p + C_M rho_f) V dv/dt = (rho_p - rho_f) V g
    - 3 pi mu d v (1 + 0.15 Re^0.687), classical RK4 with 20000 steps over the last time."""
    d, nu = p.diameter, p.viscosity
    mu = p.fluid_density * nu
    vol = math.pi * d**3 / 6.0
    m_eff = (p.particle_density + p.added_mass_coefficient * p.fluid_density) * vol
    weight = (p.particle_density - p.fluid_density) * vol * p.gravity

    def acc(v):
        re = max(v * d / nu, 1e-12)
        return (weight - 3.0 * math.pi * mu * d * v * (1.0 + 0.15 * re**0.687)) / m_eff

    times = np.asarray(times, np.float64)
    out, v, t = [], 0.0, 0.0
    h = float(times.max()) / 20000 if len(times) else 1.0
    for target in times:
        while t < target - 1e-15:
            step = min(h, target - t)
            k1 = acc(v)
            k2 = acc(v + 0.5 * step * k1)
            k3 = acc(v + 0.5 * step * k2)
            k4 = acc(v + step * k3)
            v += step * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0
            t += step
        out.append(v)
    return np.array(out)


# ---------------------------------------------------------------------- set-up
def time_step(p: Params) -> float:
    return response_time(p) / p.steps_per_tau


def box_cells(p: Params) -> int:
    """Cells in z: ``box_cells``, or enough that the sphere, falling as the ODE says over the run,
    stays at least one cell above the floor (at least 6)."""
    if p.box_cells:
        return p.box_cells
    duration = p.duration or default_duration(p)
    t = np.linspace(0.0, duration, 2001)
    v = settling_ode(p, t)
    fall = float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t))) / p.cell
    return max(6, math.ceil(p.release_depth + fall + 1.0))


def simulation(p: Params, device: str) -> wd.Simulation:
    """The box of still fluid with the sphere at rest at ``release``; dt = tau / steps_per_tau, the fluid
    advanced every ``fluid_substeps`` steps (its wake evolves on the viscous time h^2 / nu, not on tau)."""
    p.validate()
    h, nz = p.cell, box_cells(p)
    grid = FluidGrid(shape=(*GRID_XY, nz), spacing=(h, h, h), origin=(0.0, 0.0, 0.0))
    cfg = FluidConfig(density=p.fluid_density, viscosity=p.viscosity, velocity_scale=terminal_velocity(p))
    b = wd.SceneBuilder()
    x0 = [p.release[0] * h, p.release[1] * h, (nz - p.release_depth) * h]
    b.add_particles([x0], 0.5 * p.diameter, wd.Material(p.young, 0.3, p.particle_density))
    b.set_fluid(grid, cfg, CouplingConfig(added_mass_coefficient=p.added_mass_coefficient))
    return wd.Simulation(
        b.finalize(device=device), dt=time_step(p), gravity=(0.0, 0.0, -p.gravity), fluid_substeps=p.fluid_substeps
    )


def default_duration(p: Params) -> float:
    """The longer of 15 tau and the time to fall one cell at v_t [s]."""
    return max(15.0 * response_time(p), p.cell / terminal_velocity(p))


# ---------------------------------------------------------------------- scene
def run(p: Params, out: Path, device: str, quiet: bool = False, resume: Path | None = None) -> dict:
    p.validate()
    out = Path(out)
    sim = simulation(p, device)
    tau, v_t = response_time(p), terminal_velocity(p)
    duration = p.duration or default_duration(p)
    frame_interval = p.frame_interval or 0.25 * tau
    history = History(["time", "velocity", "height"])
    usd = None
    if p.usd:
        usd = UsdWriter(
            out / "settling_sphere.usdc", frame_rate=1.0 / frame_interval, save_every=20, append=resume is not None
        )

    def on_frame(s, k):
        st = s.state()
        history.add(time=s.time, velocity=-st.v[0, 2], height=st.x[0, 2])
        if usd is None:
            return
        write_frame(usd, s, k, (0.0, 0.0, -p.gravity), cell_size=p.cell)

    stats = run_scene_frames(
        sim,
        duration,
        frame_interval,
        out,
        history,
        on_frame=on_frame,
        quiet=quiet,
        resume=resume,
        usd=usd,
        write_outputs=lambda h: write_history(out, h, p, sim.dt),
    )
    plot(out)
    h = np.genfromtxt(out / "history.csv", delimiter=",", names=True)
    v_end = float(h["velocity"][-1])
    s = sim.state()
    return {
        "terminal_velocity_m_s": v_end,
        "reference_terminal_velocity_m_s": v_t,
        "terminal_velocity_ratio": v_end / v_t,
        "max_deviation_from_ode_over_v_t": float(np.max(np.abs(h["velocity"] - h["velocity_ode"])) / v_t),
        "reynolds_number": reynolds_number(p),
        "response_time_s": tau,
        "lateral_speed_over_v_t": float(np.hypot(s.v[0, 0], s.v[0, 1]) / v_t),
        "duration_s": sim.time,
        "dt_s": sim.dt,
        "steps": stats.steps,
        "steps_per_second": stats.steps_per_second,
    }


def write_history(out: Path, history: History, p: Params, dt: float) -> None:
    """history.csv with the ODE's velocity at each frame (leapfrog velocities live at t - dt/2) and v_t."""
    h = History(["time", "velocity", "velocity_ode", "terminal_velocity", "height"])
    if history.rows:
        t = history.column("time")
        ode = settling_ode(p, np.maximum(t - 0.5 * dt, 0.0))
        v_t = terminal_velocity(p)
        for row, v_ref in zip(history.rows, ode, strict=True):
            h.add(time=row[0], velocity=row[1], velocity_ode=v_ref, terminal_velocity=v_t, height=row[2])
    h.write_csv(out / "history.csv")


def plot(out: Path) -> list[Path]:
    """The sphere's velocity against time with the ODE's, from ``OUT/history.csv``."""
    plt = pyplot()

    out = Path(out)
    h = np.genfromtxt(out / "history.csv", delimiter=",", names=True)
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    ax.plot(h["time"] * 1e3, h["velocity"] * 1e3, "o", ms=3, label="warpdem")
    ax.plot(h["time"] * 1e3, h["velocity_ode"] * 1e3, "-", label="reference ODE (Schiller-Naumann, added mass)")
    ax.axhline(h["terminal_velocity"][0] * 1e3, color="0.5", ls=":", lw=0.8, label="terminal velocity v_t")
    ax.set(xlabel="time [ms]", ylabel="settling velocity [mm/s]", title="sphere settling from rest")
    ax.legend()
    ax.grid(alpha=0.3)
    return [save_figure(fig, out / "settling_sphere.png")]


main = scene_entry(__name__, "settling_sphere")  # python -m warpdem.scenes.settling_sphere


if __name__ == "__main__":
    raise SystemExit(main())
