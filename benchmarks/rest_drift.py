"""Drift of p_ex in a packing at rest: the scenario of tests/test_pore_pressure.py's rest test on any
device, printing the peak |p_ex| at both of its time steps instead of asserting it.

The test holds the peak over 1e4 gated steps below 5 % of sigma'_v0 (0.57 Pa) on the CPU; on CUDA
the float32 build is marked as a known failure (6.7-329 Pa measured 2026-12-13, before the solid
volume took each centre with its compensated remainder).  This prints what a device gives now:

    python benchmarks/rest_drift.py cuda:0
    WARPDEM_PRECISION=float64 python benchmarks/rest_drift.py cuda:0
"""

import sys
import tempfile
from pathlib import Path

import numpy as np

import warpdem as wd
from warpdem.scenes import deposit, seed_shaking

device = sys.argv[1] if len(sys.argv) > 1 else "cuda:0"
with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    dp = deposit.Params(particle_count=15, settle_speed=2e-3, max_duration=0.6, frame_interval=0.005)
    deposit.run(dp, tmp, device, quiet=True)
    d = dict(np.load(tmp / "packing.npz"))
state = {k[len("state_") :]: v for k, v in d.items() if k.startswith("state_")}
wet = seed_shaking.Params(particle_count=15, gate=False, bulk_modulus=1e30)
sim = wd.Simulation(seed_shaking.build(wet, d["x"], d["radius"], device).finalize(device), dt=1e-6)
sim.load_particle_state(state)
sim.step(20_000)
settled = sim.particle_state()
p = seed_shaking.Params(particle_count=15, gate=True)
for dt in (2.5e-7, 1e-6):
    sim = wd.Simulation(seed_shaking.build(p, d["x"], d["radius"], device).finalize(device), dt=dt)
    sim.load_particle_state(settled)
    sigma = seed_shaking.effective_stress(sim, p).max()
    peak = 0.0
    for _ in range(10):
        sim.step(1000)
        peak = max(peak, float(np.abs(sim.fluid.pressure()).max()))
    print(
        f"REST device {device} dt {dt:g}: sigma'_v0 {sigma:.2f} Pa, peak |p_ex| {peak:.3g} Pa,"
        f" bound {0.05 * sigma:.3g} Pa",
        flush=True,
    )
