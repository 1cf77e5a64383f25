"""The packed bed's edge: what the beads of the cells across the bed's top and bottom see, and the
pressure drop across the whole bed (scenes/packed_bed.py on its default grid: 4 mm cells, 8 cells of
fixed 0.999 mm spheres on a 1 mm simple cubic lattice, 3 clear-water cells below and above).

The bed's edges lie on cell faces and no sphere crosses them, so every cell of the bed holds the
lattice's porosity eps = 1 - pi d^3 / (6 s^3) and the clear cells 1; the flux eps u of the column is
the inflow U through every face (continuity).  A bead anywhere in the bed is in the bed's pores: it
must see eps and the interstitial velocity U / eps, at the edges as in the interior, and the whole
bed's drop is then Ergun's gradient times its length, less what the two faces on the bed's ends
miss: their control volumes are half bed, half clear water, and the fluid balances the drag given to
them at the face's porosity (1 + eps) / 2 instead of eps, so each keeps 2 eps / (1 + eps) of its
half cell's drop and the whole bed 1 - (h / L)(1 - eps) / (1 + eps) = 0.9558 of Ergun x L
(docs/model.md, "The bed's edge").  That is the scene's reading, ``particle_fluid = "volume"``; the
coupling's default "centre" (eps and the interstitial velocity interpolated trilinearly) gives the
beads within half a cell of the edges the linear interpolation of the cells' porosities between the
cell centres (0.674 and 0.543 for 0.478) and the whole bed 0.897 of Ergun x L.
"""

import math

import numpy as np
import pytest

from warpdem.coupling import CouplingConfig
from warpdem.errors import ConfigError
from warpdem.scenes import packed_bed

U = 1.0e-3  # Re_p = 1


def test_bed_edge(device):
    """The scene's reading ("volume"): every bead, the layers next to the bed's top and bottom
    included, sees the lattice's porosity (to 1e-5) and the interstitial velocity U / eps (to 1e-4
    relative); at steady state the drop across the whole bed (between the clear-water cells next to
    it) is within 5 % of Ergun's gradient x the bed's length, and within 1e-3 of the edge faces'
    1 - (h / L)(1 - eps) / (1 + eps) of it; the interior gradient within 0.1 % of Ergun's (5 % in
    test_coupling.py)."""
    p = packed_bed.Params()
    assert p.particle_fluid == "volume"
    sim = packed_bed.simulation(p, U, device)
    st = packed_bed.steady_state(sim, p)
    s = sim.state_data
    eps_p = s.particle_porosity.numpy().astype(np.float64)
    u_p = s.particle_fluid_velocity.numpy().astype(np.float64)
    eps = 1.0 - math.pi * p.diameter**3 / (6.0 * p.lattice_spacing**3)
    np.testing.assert_allclose(eps_p, eps, atol=1e-5)
    np.testing.assert_allclose(u_p[:, 2], U / eps, rtol=1e-4)
    np.testing.assert_allclose(u_p[:, :2], 0.0, atol=1e-6 * U)
    assert st["steady"]
    length = p.bed_cells * p.cell
    ergun_drop = packed_bed.ergun_gradient(U, st["bed_porosity"], p) * length
    assert st["pressure_drop"] == pytest.approx(ergun_drop, rel=0.05)
    edge_faces = 1.0 - p.cell / length * (1.0 - eps) / (1.0 + eps)
    assert st["pressure_drop"] / ergun_drop == pytest.approx(edge_faces, rel=1e-3)
    assert st["gradient"] == pytest.approx(packed_bed.ergun_gradient(U, st["porosity"], p), rel=1e-3)


def test_bed_edge_centre_reading(device):
    """The coupling's default reading ("centre"): every bead sees the porosity interpolated linearly
    along the column between the cell centres (to 1e-5: the edge layers the clear water's blend), the
    interior gradient is Ergun's to 0.1 % and the whole bed's drop 0.897 +- 0.01 of Ergun x L."""
    p = packed_bed.Params(particle_fluid="centre")
    sim = packed_bed.simulation(p, U, device)
    st = packed_bed.steady_state(sim, p)
    s = sim.state_data
    z = s.particle_x.numpy().astype(np.float64)[:, 2]
    cells = sim.fluid.porosity()[0, 0, :].astype(np.float64)
    centres = (np.arange(cells.size) + 0.5) * p.cell
    eps_p = s.particle_porosity.numpy().astype(np.float64)
    np.testing.assert_allclose(eps_p, np.interp(z, centres, cells), atol=1e-5)
    eps = 1.0 - math.pi * p.diameter**3 / (6.0 * p.lattice_spacing**3)
    assert eps_p.max() - eps > 0.1  # the layers next to the edges see the blend
    assert st["steady"]
    ergun_drop = packed_bed.ergun_gradient(U, st["bed_porosity"], p) * p.bed_cells * p.cell
    assert st["pressure_drop"] / ergun_drop == pytest.approx(0.897, abs=0.01)
    assert st["gradient"] == pytest.approx(packed_bed.ergun_gradient(U, st["porosity"], p), rel=1e-3)


def test_particle_fluid_is_checked():
    """A reading other than "centre" or "volume" is a ConfigError naming the field and the values."""
    allowed = r"must be one of \('centre', 'volume'\)"
    with pytest.raises(ConfigError, match=r"CouplingConfig.particle_fluid = 'trilinear' " + allowed):
        CouplingConfig(particle_fluid="trilinear")
    with pytest.raises(ConfigError, match=r"particle_fluid = 'x' " + allowed):
        packed_bed.Params(particle_fluid="x").validate()
