"""Fluidisation: a bed of free spheres under a rising inflow (the set-up of scenes/fluidized_bed.py).

300 spheres of 1 mm (2500 kg/m^3) in a 4 mm column of 1 x 1 x 30 cells (free-slip sides, inflow at the
bottom, outlet at the top), fluid 1000 kg/m^3 with nu = 1e-5 m^2/s (Re_mf ~ 0.2), settled dry under
the buoyant gravity and immersed, then 12 inflow levels of 20 ms up to 2.5 x the Ergun U_mf of the
settled bed.  E = 1e8 Pa (dt = 4e-6 s) instead of glass's 6e10: the balance of drag and weight does
not involve the stiffness, which only has to keep the bed's elastic expansion under the unloading
drag slow against U (see the scene's docstring: with 1e7, U_mf comes out 18 % high).

Measured on the CPU: plateau 143.8 Pa against W_b/A = 144.5 Pa (ratio 0.995); U_mf 2.207 mm/s
against Ergun's 2.074 mm/s at the bed's eps_mf = 0.4799 (ratio 1.064).  The settled packing, and
with it eps_mf and U_mf, moves with round-off-level changes of the code (the morning's code gave
1.037 at eps_mf = 0.4785).  About 45 s on the CPU.
"""

import math

import numpy as np
import pytest

from warpdem.scenes import fluidized_bed


def test_bed_fluidizes_at_ergun_velocity(device):
    """The pressure drop plateaus at the buoyant weight per area within 5 %, and the minimum
    fluidisation velocity (fixed-bed fit meets the plateau) is within 10 % of Ergun's at the bed's own
    eps_mf (the edges' smeared porosity and the elastic unloading make it 4–6 % high at these cells)."""
    p = fluidized_bed.Params()
    r = fluidized_bed.simulate(p, device)
    u, dp = r.levels["superficial_velocity"], r.levels["pressure_drop"]
    assert 0.36 < r.eps_mf < 0.55  # a random packing between four flat walls
    assert np.sum((u > 0) & (dp < p.fixed_fraction * r.plateau)) >= 3  # enough fixed-bed levels to fit
    assert np.sum(u > 1.2 * r.u_mf) >= 3  # and enough on the plateau
    assert r.plateau == pytest.approx(r.buoyant_weight_per_area, rel=0.05)
    assert r.u_mf == pytest.approx(r.u_mf_ergun, rel=0.10)
    heights = r.levels["bed_height"]
    assert heights[-1] > heights[u < r.u_mf][-1]  # above U_mf the bed expands


def test_ergun_minimum_fluidization_root():
    """The predicted U_mf satisfies Ergun's gradient = (rho_p - rho_f)(1 - eps) g, and the fit of an exact
    Ergun line with a plateau recovers it."""
    p = fluidized_bed.Params(viscosity=1e-6)  # water: the inertial term matters (Re_mf ~ 15)
    eps = 0.42
    u_mf = fluidized_bed.ergun_minimum_fluidization(eps, p)
    weight = (p.particle_density - p.fluid_density) * (1.0 - eps) * p.gravity
    assert fluidized_bed.ergun_gradient(u_mf, eps, p) == pytest.approx(weight, rel=1e-12)
    height = 0.02
    u = u_mf * np.linspace(0.0, 2.5, 11)
    dp = np.minimum(fluidized_bed.ergun_gradient(u, eps, p), weight) * height
    measured, fit = fluidized_bed.measured_minimum_fluidization(u, dp, weight * height, 0.8)
    assert measured == pytest.approx(u_mf, rel=1e-9)
    a, b = fluidized_bed.ergun_coefficients(eps, p)
    np.testing.assert_allclose(fit, [a * height, b * height], rtol=1e-9)
    assert math.isfinite(fluidized_bed.wen_yu_minimum_fluidization(p))
