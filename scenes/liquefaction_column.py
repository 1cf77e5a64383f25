"""Beyond the paper: a level saturated deposit shaken in 3-D -- excess pore pressure ratio by depth.

A square column (flat walls, water with a free surface on top: p_ex = 0 there) is filled by
raining ``particle_count`` spheres onto its floor in water and letting them settle (the
incompressible fluid, no pore-pressure generation) until no bead moves faster than
``settle_speed`` (at least ``settle_time``, at most ``max_settle_time``), then shaken horizontally
in the table's frame with an excess-pore-pressure model (``pore_pressure``, default "conservative":
storage 1/K_w and the whole porosity change, warpdem/pore_pressure.py).
Recorded at every frame: the excess pore pressure ratio r_u = p_ex / sigma'_v0 averaged over each
horizontal layer of cells (sigma'_v0 from the settled deposit's buoyant weight), and the settlement of the
deposit's surface (the mean height of its top particles).  r_u is reported for the layers inside
the deposit only, those with sigma'_v0 at least 5 % of the bottom layer's (NaN above): the layer
that holds the surface carries a few beads, and a ratio to its near-zero stress means nothing.

The defaults (10 000 beads of 2 mm, E = 1e9 Pa so that dt = 4e-6 s resolves the contacts) are a
GPU-sized run; ``--set particle_count=500 --set duration=0.01`` is a CPU smoke run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

import warpdem as wd
from warpdem.coupling import CouplingConfig
from warpdem.errors import ConfigError
from warpdem.figures import pyplot, save_figure
from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid
from warpdem.geometry import loose_array
from warpdem.materials import MATERIAL_BOUNDS
from warpdem.pore_pressure import MODELS, PorePressureConfig
from warpdem.runner import History, check_frame_interval, run_frames, run_scene_frames
from warpdem.scene import atomic_save_npz, check_params, param, scene_entry
from warpdem.scenes import deposit
from warpdem.scenes.seed_shaking import effective_stress
from warpdem.usd import UsdWriter, write_particle_frame

#: r_u is reported for layers with sigma'_v0 >= this fraction of the largest (the bottom layer's)
INSIDE_FRACTION = 0.05

DESCRIPTION = "beyond the paper: a shaken saturated 3-D deposit (1e4 beads), r_u by depth and settlement"
CUDA_PRECISION = "float64"  # on CUDA, as the seed case (scenes/seed_shaking.py): r_u at rest must stay 0


@dataclass(frozen=True)
class Params:
    particle_count: int = param(10_000, "number of beads [-]", ge=1)
    diameter: float = param(2.0e-3, "mean bead diameter [m]", gt=0)
    diameter_spread: float = param(0.2e-3, "half-width of the uniform diameter distribution [m]", ge=0)
    density: float = param(2650.0, "bead density [kg/m^3]", **MATERIAL_BOUNDS["density"])
    young: float = param(
        1.0e9, "Young's modulus [Pa] (softer than glass: resolvable with dt below)", **MATERIAL_BOUNDS["young"]
    )
    poisson: float = param(0.3, "Poisson's ratio [-]", **MATERIAL_BOUNDS["poisson"])
    friction: float = param(0.5, "inter-particle friction [-]", **MATERIAL_BOUNDS["friction"])
    damping_ratio: float = param(0.5, "damping ratio h [-]", **MATERIAL_BOUNDS["damping_ratio"])
    width: float = param(40.0e-3, "inner width and depth of the column [m]", gt=0)
    height: float = param(120.0e-3, "height of the water column (the fluid grid) [m]", gt=0)
    cell_size: float = param(5.0e-3, "fluid cell size [m]", gt=0)
    fluid_density: float = param(1000.0, "water density [kg/m^3]", gt=0)
    fluid_viscosity: float = param(1.0e-6, "kinematic viscosity [m^2/s]", gt=0)
    bulk_modulus: float = param(2.04e9, "bulk modulus of water K_w [Pa]", gt=0)
    pore_pressure: str = param("conservative", "excess pore pressure model (warpdem/pore_pressure.py)", choices=MODELS)
    amplitude: float = param(2.0, "table acceleration amplitude [m/s^2]", ge=0)
    frequency: float = param(5.0, "shaking frequency [Hz]", gt=0)
    duration: float = param(1.0, "shaking time [s]", gt=0)
    settle_time: float = param(0.3, "shortest deposition time in water before shaking [s]", gt=0)
    settle_speed: float = param(0.01, "the deposit is at rest when no bead moves faster [m/s]", gt=0)
    max_settle_time: float = param(2.0, "longest deposition time: not at rest by then is an error [s]")
    dt: float = param(4.0e-6, "time step [s]", gt=0)
    fluid_substeps: int = param(1, "advance the fluid every N DEM steps", ge=1)
    gravity: float = param(9.81, "gravitational acceleration [m/s^2]", ge=0)
    frame_interval: float = param(5.0e-3, "time between output frames [s]", gt=0)
    seed: int = param(3, "random seed [-]", ge=0)

    def validate(self) -> None:
        check_params(self)
        check_frame_interval("frame_interval", self.frame_interval, self.dt)
        if not self.max_settle_time >= self.settle_time:
            raise ConfigError(
                f"max_settle_time = {self.max_settle_time} s must be >= settle_time = {self.settle_time} s"
            )
        for name in ("width", "height"):
            n = getattr(self, name) / self.cell_size
            if abs(n - round(n)) > 1e-6 * n:
                raise ConfigError(f"{name} = {getattr(self, name)} m must be a whole number of cell_size")


def footprint(p: Params) -> tuple[int, int]:
    """(particles, fluid cells) of the column, from the parameters alone (warpdem.scene.check_memory)."""
    return p.particle_count, round(p.width / p.cell_size) ** 2 * round(p.height / p.cell_size)


def build(p: Params, device: str, pore_pressure: str | None) -> wd.SceneBuilder:
    """The column; ``pore_pressure`` None: the settling phase's incompressible fluid with the whole volume source."""
    rng = np.random.default_rng(p.seed)
    r_max = 0.5 * (p.diameter + p.diameter_spread)
    radii = 0.5 * rng.uniform(p.diameter - p.diameter_spread, p.diameter + p.diameter_spread, p.particle_count)
    x = loose_array(
        p.particle_count, (0, 0, 0), (p.width, p.width, p.height), r_max, rng, slab=False, spacing_factor=1.1
    )
    mat = wd.Material(p.young, p.poisson, p.density, p.friction, p.damping_ratio)
    b = wd.SceneBuilder()
    b.add_particles(x, radii, mat)
    for point, normal in (
        ((0, 0, 0), (0, 0, 1)),
        ((0, 0, 0), (1, 0, 0)),
        ((p.width, 0, 0), (-1, 0, 0)),
        ((0, 0, 0), (0, 1, 0)),
        ((0, p.width, 0), (0, -1, 0)),
    ):
        b.add_plane(point, normal, mat)
    n_xy, n_z = round(p.width / p.cell_size), round(p.height / p.cell_size)
    grid = FluidGrid(shape=(n_xy, n_xy, n_z), spacing=(p.cell_size,) * 3)
    cfg = FluidConfig(
        density=p.fluid_density,
        viscosity=p.fluid_viscosity,
        velocity_scale=0.1,
        boundaries={"z+": FluidBoundary.outlet(0.0)},
        check_interval=2,
    )
    pore = None if pore_pressure is None else PorePressureConfig(model=pore_pressure, bulk_modulus=p.bulk_modulus)
    b.set_fluid(grid, cfg, CouplingConfig(), pore)
    return b


def surface_height(x: np.ndarray, radii: np.ndarray) -> float:
    """Mean top of the highest 10 % of the beads [m]: the deposit's surface."""
    top = x[:, 2] + radii
    k = max(1, len(top) // 10)
    return float(np.mean(np.sort(top)[-k:]))


def run(p: Params, out: Path, device: str, quiet: bool = False, resume: Path | None = None) -> dict:
    p.validate()
    # 1 deposition in water (incompressible, no pore-pressure generation)
    settle = wd.Simulation(
        build(p, device, None).finalize(device=device),
        dt=p.dt,
        gravity=(0, 0, -p.gravity),
        fluid_substeps=p.fluid_substeps,
    )

    def at_rest(s) -> bool:
        return s.time >= p.settle_time - 0.5 * p.dt and deposit.settled(s, p.settle_speed)

    settle_stats = run_frames(settle, p.max_settle_time, p.frame_interval, quiet=quiet, stop_when=at_rest)
    if not at_rest(settle):
        speed = float(np.linalg.norm(settle.state().v, axis=1).max())
        raise wd.SimulationError(
            f"the deposit is not at rest after max_settle_time = {p.max_settle_time} s (largest bead speed "
            f"{speed:.3g} m/s > settle_speed = {p.settle_speed} m/s): raise max_settle_time or settle_speed"
        )
    packed = settle.particle_state()
    # 2 shaking with the excess pore pressure model
    sim = wd.Simulation(
        build(p, device, p.pore_pressure).finalize(device=device),
        dt=p.dt,
        gravity=(0, 0, -p.gravity),
        fluid_substeps=p.fluid_substeps,
    )
    sim.load_particle_state(packed)
    sim.set_body_acceleration(wd.Sinusoid(amplitude=p.amplitude, frequency=p.frequency, direction=(-1, 0, 0)))
    grid = sim.fluid.grid
    sigma = effective_stress(sim, p)  # (nx, ny, nz)
    layer_sigma = sigma.mean(axis=(0, 1))
    inside = layer_sigma >= INSIDE_FRACTION * layer_sigma.max()  # the layers r_u is reported for
    radii = sim.model.host.radius
    h0 = surface_height(sim.state().x, radii)
    nz = grid.shape[2]
    history = History(["time", "settlement", *[f"r_u_{k}" for k in range(nz)], *[f"p_ex_{k}" for k in range(nz)]])
    usd = UsdWriter(out / "column.usdc", frame_rate=1.0 / p.frame_interval, save_every=20, append=resume is not None)

    def on_frame(s, k):
        p_layer = s.excess_pressure().mean(axis=(0, 1))
        with np.errstate(divide="ignore", invalid="ignore"):
            r_u = np.where(inside, p_layer / layer_sigma, np.nan)
        row = {"time": s.time, "settlement": h0 - surface_height(s.state().x, radii)}
        row.update({f"r_u_{j}": r_u[j] for j in range(nz)})
        row.update({f"p_ex_{j}": p_layer[j] for j in range(nz)})
        history.add(**row)
        write_particle_frame(usd, s, k)

    atomic_save_npz(out / "layers.npz", z=grid.axis_coordinates(2), sigma_v0=layer_sigma)
    stats = run_scene_frames(
        sim, p.duration, p.frame_interval, out, history, on_frame=on_frame, quiet=quiet, resume=resume, usd=usd
    )
    plot(out)
    h = np.genfromtxt(out / "history.csv", delimiter=",", names=True)
    ru = np.stack([h[f"r_u_{j}"] for j in range(nz)], axis=1)
    return {
        "particles": p.particle_count,
        "surface_height_m": h0,
        "final_settlement_m": float(h["settlement"][-1]),
        "max_r_u": float(np.nanmax(ru)) if np.isfinite(ru).any() else None,
        "min_r_u": float(np.nanmin(ru)) if np.isfinite(ru).any() else None,
        "settle_time_s": settle.time,
        "settle_steps_per_second": settle_stats.steps_per_second,
        "shaking_steps_per_second": stats.steps_per_second,
        "particle_steps_per_second": stats.steps_per_second * p.particle_count,
        "shaking_wall_time_s": stats.wall_time,
    }


def plot(out: Path) -> list[Path]:
    plt = pyplot()

    h = np.genfromtxt(out / "history.csv", delimiter=",", names=True)
    layers = np.load(out / "layers.npz")
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True, constrained_layout=True)
    for j, z in enumerate(layers["z"]):
        if layers["sigma_v0"][j] >= INSIDE_FRACTION * layers["sigma_v0"].max():
            ax[0].plot(h["time"], h[f"r_u_{j}"], label=f"z = {z * 1e3:.1f} mm")
    ax[0].set(ylabel="r_u = p_ex / sigma'_v0 (layer mean)")
    ax[0].legend(fontsize=7, ncol=2)
    ax[1].plot(h["time"], h["settlement"] * 1e3)
    ax[1].set(xlabel="time [s]", ylabel="settlement of the surface [mm]")
    return [save_figure(fig, out / "column.png")]


main = scene_entry(__name__, "liquefaction_column")  # python -m warpdem.scenes.liquefaction_column


if __name__ == "__main__":
    raise SystemExit(main())
