"""DEM throughput: particle-steps per second of warpdem against Warp's own ``example_dem``.

Both run the same particle count on the same device in the same process:

* warpdem: full Hertz--Mindlin with tangential history, rotation, damping and Coulomb
  friction, a Verlet list rebuilt from the device's displacement check, a box of five
  planes; a dense block of spheres (touching lattice with jitter) collapsing under
  gravity, so every particle has contacts.
* example_dem: the kernels of ``warp.examples.core.example_dem`` (linear spring-dashpot,
  no history, no rotation), driven as that example drives them -- hash grid built once
  per frame, 64 substeps captured in one graph -- on the same lattice size.

    python benchmarks/dem_throughput.py --device cuda:0 --sizes 65536 262144 1048576 4194304 --bandwidth 3010
    python benchmarks/dem_throughput.py --device cpu --sizes 4096 32768
    python benchmarks/dem_throughput.py --device cuda:0 --sizes 1048576 4194304 --locality

The floor (``--bandwidth`` GB/s, e.g. the measured device copy bandwidth) is the ideal DRAM traffic of
one warpdem step (:func:`bytes_per_particle_step`) over that bandwidth; "% of floor" = floor time /
measured time.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

import warpdem as wd
from warpdem import precision
from warpdem.scene import select_precision


def lattice(count: int, spacing: float, rng, jitter: float = 0.01) -> np.ndarray:
    side = int(np.ceil(count ** (1.0 / 3.0)))
    idx = np.arange(side**3)[:count]
    ijk = np.stack([idx % side, (idx // side) % side, idx // (side * side)], axis=1).astype(np.float64)
    return (ijk + 0.5) * spacing + rng.uniform(-jitter, jitter, (count, 3)) * spacing


def bytes_per_particle_step(neighbors: float, contacts: float, real: int = 4) -> float:
    """Ideal DRAM bytes one particle moves per step: every per-particle array element read or written
    once (``real`` bytes a float: 4 in the float32 build, 8 in float64; 4 an int), a partner's data
    counted as cache hits (so this is a lower bound).  The neighbour list is rebuilt only when the
    skin demands (every device), so its rebuilds are left out: a lower bound too.

    contacts   x, x_residual, v, omega (12 reals), radius, inv_mass (2 reals), material, fixed (8),
               neighbour count and indices (4 + 4 n), history in (count 4, per contact 3 reals + a
               partner id), overlap (1 real) read; history out (the same), force, torque (6 reals),
               overlap (1 real) written
    integrate  f, torque, v, omega, x, x_residual, x_ref (21 reals), inv_mass, inv_inertia (2 reals),
               fixed (4) read; x, x_residual, v, omega (12 reals) written
    """
    f = real
    contact = 14 * f + 8 + 4 + 4 * neighbors + 2 * (4 + contacts * (3 * f + 4)) + f + 6 * f + f
    integrate = 23 * f + 4 + 12 * f
    return contact + integrate


def bench_warpdem(count: int, device: str, steps: int, order: str = "lattice") -> dict:
    """``order``: "lattice" (particles listed along the lattice, as built), "shuffled" (listed in random
    order: the memory order of a well-mixed packing), "reordered" (shuffled, then Simulation.reorder)."""
    rng = np.random.default_rng(0)
    radius = 1.0e-3
    mat = wd.Material(young=1.0e8, poisson=0.3, density=2500.0, friction=0.3, damping_ratio=0.3)
    # touching cubic lattice (overlap 0.05 % of r: 6 contacts each) with random velocities: a dense,
    # agitated packing in which every particle keeps colliding
    x = lattice(count, 2.0 * radius * 0.99975, rng, jitter=0.0)
    v = rng.uniform(-0.05, 0.05, (count, 3))
    if order != "lattice":
        x = x[rng.permutation(count)]
    side = float(x.max()) + radius
    b = wd.SceneBuilder()
    b.add_particles(x, radius, mat, velocities=v)
    for point, normal in (
        ((0, 0, 0), (0, 0, 1)),
        ((0, 0, 0), (1, 0, 0)),
        ((side, 0, 0), (-1, 0, 0)),
        ((0, 0, 0), (0, 1, 0)),
        ((0, side, 0), (0, -1, 0)),
    ):
        b.add_plane(point, normal, mat)
    sim = wd.Simulation(b.finalize(device=device), dt=2.0e-6, gravity=(0, 0, -9.81), graph_steps=100)
    if order == "reordered":
        sim.reorder()
    sim.step(200)  # compile, capture, grow buffers
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    sim.step(steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t0
    contacts = float(sim.contact_count().mean())
    neighbors = float(sim.neighbors.count.numpy().mean())
    return {
        "particles": count,
        "steps": steps,
        "seconds": wall,
        "particle_steps_per_s": count * steps / wall,
        "mean_contacts": contacts,
        "mean_neighbors": neighbors,
        "bytes_per_particle_step": bytes_per_particle_step(
            neighbors, contacts, wp.types.type_size_in_bytes(wd.precision.real)
        ),
    }


def bench_example_dem(count: int, device: str, frames: int) -> dict:
    from warp.examples.core import example_dem as ex

    rng = np.random.default_rng(42)
    radius = 0.1
    substeps = 64
    frame_dt = 1.0 / 60.0
    x = wp.array(lattice(count, 2.0 * radius, rng) + np.array([0.0, 0.5, 0.0]), dtype=wp.vec3, device=device)
    v = wp.array(np.tile([0.0, 0.0, 15.0], (count, 1)), dtype=wp.vec3, device=device)
    f = wp.zeros_like(v)
    grid = wp.HashGrid(128, 128, 128, device=device)
    grid.reserve(count)

    def frame():
        grid.build(x, radius * 5.0)
        for _ in range(substeps):
            wp.launch(
                ex.apply_forces, dim=count, inputs=[grid.id, x, v, f, radius, 8000.0, 2.0, 1.0, 100000.0], device=device
            )
            wp.launch(
                ex.integrate, dim=count, inputs=[x, v, f, (0.0, -9.8, 0.0), frame_dt / substeps, 64.0], device=device
            )

    with wp.ScopedCapture(device=device) as cap:
        frame()
    for _ in range(2):
        wp.capture_launch(cap.graph)
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(frames):
        wp.capture_launch(cap.graph)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t0
    steps = frames * substeps
    return {"particles": count, "steps": steps, "seconds": wall, "particle_steps_per_s": count * steps / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default=None, choices=precision.CHOICES, help="build of the kernels (float32)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[4096, 32768])
    ap.add_argument("--steps", type=int, default=None, help="warpdem steps per size (default: scaled to size)")
    ap.add_argument("--bandwidth", type=float, default=0.0, help="memory bandwidth [GB/s] for the floor")
    ap.add_argument(
        "--locality",
        action="store_true",
        help="instead: warpdem with the particles in lattice, shuffled, and shuffled-then-reordered memory order",
    )
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args()
    select_precision(args.precision, command_line=True)
    wp.init()
    name = wp.get_device(args.device).name
    print(f"device: {args.device} ({name}), warp {wp.__version__}, {precision.PRECISION}")
    if args.locality:
        locality(args)
        return
    print(
        f"{'particles':>10} {'warpdem p-steps/s':>18} {'example_dem p-steps/s':>22} {'ratio':>6} {'contacts':>9}"
        f" {'B/p-step':>9} {'% of floor':>10}"
    )
    rows = []
    for count in args.sizes:
        budget = 2e8 if args.device.startswith("cuda") else 2e6
        steps = args.steps or max(100, int(budget / count) // 100 * 100)
        ours = bench_warpdem(count, args.device, steps)
        theirs = bench_example_dem(count, args.device, max(1, steps // 64))
        ratio = ours["particle_steps_per_s"] / theirs["particle_steps_per_s"]
        floor = ""
        if args.bandwidth > 0.0:
            ideal = args.bandwidth * 1e9 / ours["bytes_per_particle_step"]  # particle-steps/s at the floor
            ours["percent_of_floor"] = 100.0 * ours["particle_steps_per_s"] / ideal
            floor = f"{ours['percent_of_floor']:>10.1f}"
        print(
            f"{count:>10} {ours['particle_steps_per_s']:>18.3e} {theirs['particle_steps_per_s']:>22.3e} "
            f"{ratio:>6.2f} {ours['mean_contacts']:>9.2f} {ours['bytes_per_particle_step']:>9.0f} {floor}"
        )
        rows.append({"warpdem": ours, "example_dem": theirs, "ratio": ratio})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": name, "rows": rows}, fh, indent=2)


def locality(args) -> None:
    """The gain of Simulation.reorder: one row per size, particle-steps/s for each memory order."""
    budget = 2e8 if args.device.startswith("cuda") else 2e6
    orders = ("lattice", "shuffled", "reordered")
    print(f"{'particles':>10} " + " ".join(f"{o + ' p-steps/s':>22}" for o in orders) + f" {'reordered/shuffled':>19}")
    rows = []
    for count in args.sizes:
        steps = args.steps or max(100, int(budget / count) // 100 * 100)
        rates = {o: bench_warpdem(count, args.device, steps, o)["particle_steps_per_s"] for o in orders}
        gain = rates["reordered"] / rates["shuffled"]
        print(f"{count:>10} " + " ".join(f"{rates[o]:>22.3e}" for o in orders) + f" {gain:>19.2f}")
        rows.append({"particles": count, **rates, "gain": gain})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": wp.get_device(args.device).name, "locality": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
