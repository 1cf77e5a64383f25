"""Memory of a world: the figures behind warpdem.scene.check_memory (the refusal of an ensemble or a run
that cannot fit).

Device: the bytes of every Warp array a batch of M deposition worlds in water (scenes/deposit.py,
``water = true``) holds after 200 steps (warpdem.ensemble.Batch, the ensemble's path), per world, for
worlds of several particle and cell counts; the bytes per particle and per cell follow from their
differences.  Host: the peak resident memory of ``warpdem run seed_shaking --replicas M`` (12 beads, a
short deposition and 2 ms of shaking) for two M, per world added.

    python benchmarks/world_bytes.py
"""

from __future__ import annotations

import gc
import logging
import subprocess
import sys
import tempfile

import numpy as np
import warp as wp

CASES = ((True, 12, 32), (True, 49, 32), (False, 49, 8))  # (slab, free particles, worlds M)
HOST = (2, 10)  # the M of the two ensembles whose peak memory is compared


def warp_bytes() -> int:
    return sum(getattr(a, "capacity", 0) or 0 for a in gc.get_objects() if isinstance(a, wp.array))


def device_bytes() -> list[tuple[int, int, float]]:
    from warpdem.ensemble import Batch
    from warpdem.scenes import deposit

    def batch(p, m):
        b = Batch.from_builders([deposit.build(p, "cpu") for _ in range(m)], "cpu", dt=p.dt, gravity=(0, 0, -9.81))
        b.step(200)
        return b

    batch(deposit.Params(particle_count=12, water=True), 2)  # the kernels loaded
    rows = []
    for slab, n, m in CASES:
        p = deposit.Params(particle_count=n, water=True, slab=slab)
        gc.collect()
        before = warp_bytes()
        b = batch(p, m)
        gc.collect()
        sim = b.sims[0]
        rows.append((sim.model.particle_count, int(np.prod(sim.fluid.grid.shape)), (warp_bytes() - before) / m))
        del b, sim
    return rows


def host_bytes(m: int) -> float:
    code = (
        "import resource\nfrom warpdem import cli\n"
        "args = ['run', 'seed_shaking', '--set', 'particle_count=12', '--set', 'max_duration=0.02', '--set',"
        " 'settle_speed=1.0', '--duration', '0.002', '--device', 'cpu', '--quiet', '--no-animation',"
        f" '--replicas', '{m}', '--out', {tempfile.mkdtemp()!r} + '/e', '--force']\n"
        "assert cli.main(args) == 0\nprint(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return float(out.split()[-1])


def main() -> None:
    logging.disable(logging.WARNING)
    wp.config.quiet = True
    rows = device_bytes()
    for particles, cells, per_world in rows:
        print(f"device: {particles} particles, {cells} cells: {per_world:.0f} bytes per world")
    (p0, c0, b0), (p1, _, b1), (p2, c2, b2) = rows
    per_particle = (b1 - b0) / (p1 - p0)
    per_cell = (b2 - b0 - per_particle * (p2 - p0)) / (c2 - c0)
    print(f"device: {per_particle:.0f} bytes per particle, {per_cell:.0f} per cell")
    peaks = [host_bytes(m) for m in HOST]
    print(f"host: {(peaks[1] - peaks[0]) / (HOST[1] - HOST[0]) / 1e6:.2f} MB per world of seed_shaking")


if __name__ == "__main__":
    main()
