"""Two-way particle--fluid coupling against independent references.

* a single sphere settling from rest: Schiller--Naumann drag with buoyancy and added mass
  (terminal velocity and the approach v(t) from the same ODE integrated by RK4);
* a packed bed of fixed spheres: pressure drop per length vs the Ergun (1952) equation;
* a closed (periodic) box with particles and fluid: total momentum conserved;
* the drag laws' limits (Wen--Yu at eps -> 1 is Schiller--Naumann).
"""

import math

import numpy as np
import pytest

import warpdem as wd
from warpdem import ops
from warpdem.coupling import CouplingConfig, sample
from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid
from warpdem.scenes import packed_bed, settling_sphere
from warpdem.scenes.settling_sphere import schiller_naumann_cd

RHO_F, RHO_P, G, C_M = 1000.0, 2500.0, 9.81, 0.5


@pytest.mark.parametrize(
    ("diameter", "nu", "re_range"), [(1.1e-3, 1e-4, (0.05, 0.2)), (0.28e-3, 1e-6, (5, 20)), (0.8e-3, 1e-6, (50, 200))]
)
def test_single_sphere_settling(device, diameter, nu, re_range):
    """Terminal velocity within 3 % of Schiller--Naumann, and v(t) within 3 % of v_t of the ODE at
    t = 0.5, 1, 2 tau_eff.  Cells are 10 d (unresolved coupling: the sphere's own wake in its
    cell lowers the relative velocity by ~ d/h at low Re; 2 % measured at Re = 0.1).  Set-up:
    scenes/settling_sphere.py (4 x 4 x nz cells, dt = tau / 40, the fluid every 4 steps)."""
    p = settling_sphere.Params(
        diameter=diameter,
        viscosity=nu,
        particle_density=RHO_P,
        fluid_density=RHO_F,
        gravity=G,
        added_mass_coefficient=C_M,
        cell_ratio=10.0,
        steps_per_tau=40,
        fluid_substeps=4,
    )
    v_t = settling_sphere.terminal_velocity(p)
    re = v_t * diameter / nu
    assert re_range[0] < re < re_range[1]
    h = p.cell
    # response time at the terminal Reynolds number (linearised SN drag)
    tau = settling_sphere.response_time(p)
    sim = settling_sphere.simulation(p, device)
    dt = sim.dt
    samples = [0.5 * tau, tau, 2.0 * tau]
    v_sim, t_sim = [], []
    for t in samples:
        sim.step(round((t - sim.time) / dt))
        s = sim.state()
        v_sim.append(-s.v[0, 2])
        t_sim.append(s.time - 0.5 * dt)  # leapfrog velocities live at half steps
    v_ref = settling_sphere.settling_ode(p, t_sim)
    np.testing.assert_allclose(v_sim, v_ref, atol=0.03 * v_t)
    # terminal: after the sphere has fallen about one cell, so its wake has developed
    t_end = max(15.0 * tau, 1.0 * h / v_t)
    sim.step(round((t_end - sim.time) / dt))
    s = sim.state()
    assert -s.v[0, 2] == pytest.approx(v_t, rel=0.03)
    assert abs(s.v[0, 0]) < 0.01 * v_t and abs(s.v[0, 1]) < 0.01 * v_t


@pytest.mark.parametrize("u_s", [1e-4, 3e-3, 3e-2])
def test_packed_bed_ergun(device, u_s):
    """Pressure drop per length through the bed's interior cells within 5 % of Ergun at the bed's own
    porosity, from the viscous (Re_p = 0.1) to the inertial (Re_p = 30) regime.  Set-up:
    scenes/packed_bed.py (fixed spheres of 0.999 mm on a 1 mm simple cubic lattice, 4 x 4 per cell,
    8 cells high, clear water above and below, inflow at the bottom, outlet at the top)."""
    p = packed_bed.Params(diameter=0.999e-3, lattice_spacing=1e-3, fluid_density=RHO_F, viscosity=1e-6)
    sim = packed_bed.simulation(p, u_s, device)
    st = packed_bed.steady_state(sim, p)  # to steady state: the gradient stops changing
    grad, eps = st["gradient"], st["porosity"]
    assert eps == pytest.approx(1.0 - math.pi / 6.0 * 0.999**3, rel=2e-3)  # the lattice's own porosity
    assert grad == pytest.approx(packed_bed.ergun_gradient(u_s, eps, p), rel=0.05)


def test_periodic_box_conserves_momentum(device):
    """Particles colliding in fluid in a closed (all-periodic) box with no external force: the total
    momentum sum m v + rho_f eps u V stays constant to float32 round-off over 1000 steps. One fluid
    cell: pressure and viscous fluxes vanish identically, so drag and added mass (returned to the
    fluid with their own weights) are the only exchange."""
    rng = np.random.default_rng(7)
    h = 0.01
    grid = FluidGrid(shape=(1, 1, 1), spacing=(h, h, h), origin=(0.0, 0.0, 0.0))
    bcs = {f: FluidBoundary.periodic() for f in ("x-", "x+", "y-", "y+", "z-", "z+")}
    cfg = FluidConfig(density=RHO_F, viscosity=1e-6, velocity_scale=0.1, boundaries=bcs)
    b = wd.SceneBuilder()
    x = np.array([[0.3, 0.5, 0.5], [0.7, 0.5, 0.52], [0.5, 0.3, 0.45], [0.5, 0.75, 0.5]]) * h
    v = rng.uniform(-0.05, 0.05, (4, 3))
    v[0, 0], v[1, 0] = 0.1, -0.1
    b.add_particles(x, 0.5e-3, wd.Material(1e8, 0.3, RHO_P, friction=0.3, damping_ratio=0.2), velocities=v)
    b.set_fluid(grid, cfg, CouplingConfig())
    sim = wd.Simulation(b.finalize(device=device), dt=2e-6, gravity=(0.0, 0.0, 0.0))
    mass = sim.model.host.mass

    def momentum():
        s = sim.state()
        u = sim.fluid.face_velocities()
        eps = sim.fluid.porosity()[0, 0, 0]
        fluid = RHO_F * eps * h**3 * np.array([u[0][0, 0, 0], u[1][0, 0, 0], u[2][0, 0, 0]])
        return (mass[:, None] * s.v).sum(axis=0) + fluid, np.abs(mass[:, None] * s.v).sum()

    p0, scale = momentum()
    for _ in range(10):
        sim.step(100)
        p, _s = momentum()
        np.testing.assert_allclose(p, p0, atol=1e-5 * scale)
    assert sim.contact_count().sum() >= 0


@pytest.mark.parametrize("re", [0.01, 1.0, 50.0, 500.0])
def test_wen_yu_reduces_to_schiller_naumann(device, re):
    """gamma |u - v| at eps -> 1 equals the Schiller--Naumann drag 1/2 C_d rho (pi d^2/4) |u - v|^2."""
    import warp as wp

    from warpdem.kernels.coupling import DRAG_ERGUN_WEN_YU, drag_gamma

    @wp.kernel
    def probe(out: wp.array(dtype=float), speed: float, d: float, mu: float):
        out[0] = drag_gamma(DRAG_ERGUN_WEN_YU, 1.0, speed, d, wp.pi * d * d * d / 6.0, 1000.0, mu)

    d, mu = 1e-3, 1e-3
    speed = re * mu / (RHO_F * d)
    out = wp.zeros(1, dtype=float, device=device)
    wp.launch(probe, dim=1, inputs=[out, speed, d, mu], device=device)
    force = float(out.numpy()[0]) * speed
    cd = schiller_naumann_cd(re) if re < 1000 else 0.44
    assert force == pytest.approx(0.5 * cd * RHO_F * math.pi * d**2 / 4.0 * speed**2, rel=1e-5)


def test_closed_box_sources_balance_with_a_sphere_on_the_boundary(device):
    """A sphere moving along a wall that is the grid's bottom face, in a closed incompressible box:
    the volume sources must sum to zero (the part of the sphere beyond the face stays in the boundary
    cell), or no HSMAC solve can converge.  Every solve must converge."""
    h = 2e-3
    grid = FluidGrid(shape=(2, 2, 2), spacing=(h, h, h), origin=(0.0, 0.0, 0.0))
    b = wd.SceneBuilder()
    mat = wd.Material(1e7, 0.3, RHO_P)
    b.add_particles([[1.3e-3, 2.0e-3, 0.5e-3]], 0.5e-3, mat, velocities=[[0.05, 0.0, 0.0]])
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    b.set_fluid(grid, FluidConfig(density=RHO_F, viscosity=1e-6, velocity_scale=0.05), CouplingConfig())
    sim = wd.Simulation(b.finalize(device=device), dt=1e-5, gravity=(0.0, 0.0, 0.0))
    sim.step(20)
    stats = sim.fluid.stats()
    assert stats["not_converged"] == 0 and stats["solves"] == 20
    assert sim.state_data.coupling.cell_solid.numpy().sum() == pytest.approx(math.pi / 6 * 1e-9, rel=1e-6)


@pytest.mark.parametrize("gradient_force", [True, False])
def test_pressure_gradient_force_and_buoyancy_on_a_bead_at_rest(device, gradient_force):
    """A bead at rest in still water (drag off) with an imposed relative pressure p = G x: in its first
    step it must gain dv = -dt [G/(rho_s + C_M rho_f), 0, g (rho_s - rho_f)/(rho_s + C_M rho_f)]
    (-V_p grad p and buoyancy, with the added mass C_M rho_f V_p in the inertia) within 1e-5, the
    gradient read exactly from the cells (a linear field).  With pressure_gradient_force = False the
    x part must be 0 and buoyancy stay as it was."""
    h, n, slope, dt = 2e-3, 4, 1.0e4, 1e-5
    grid = FluidGrid(shape=(n, n, n), spacing=(h, h, h), origin=(0.0, 0.0, 0.0))
    coupling = CouplingConfig(drag="none", pressure_gradient_force=gradient_force)
    b = wd.SceneBuilder()
    b.add_particles([[2 * h, 2 * h, 2 * h]], 0.4e-3, wd.Material(1e7, 0.3, RHO_P))
    b.set_fluid(grid, FluidConfig(density=RHO_F, viscosity=1e-6, velocity_scale=0.05), coupling)
    sim = wd.Simulation(b.finalize(device=device), dt=dt, gravity=(0.0, 0.0, -G))
    x_cells = (np.arange(n) + 0.5) * h
    sim.fluid.set_pressure(slope * x_cells[:, None, None] * np.ones((n, n, n)))
    ops.run(sample(sim.model, sim.state_data, sim.work))  # what the particle sees in the next interval
    sim.step(1)
    dv = sim.state().v[0]
    inertia = RHO_P + C_M * RHO_F
    expected_x = -dt * slope / inertia if gradient_force else 0.0
    assert dv[0] == pytest.approx(expected_x, rel=1e-5, abs=1e-12)
    assert dv[2] == pytest.approx(-dt * G * (RHO_P - RHO_F) / inertia, rel=1e-5)
    assert abs(dv[1]) < 1e-12


def test_coupling_config_refuses_a_non_boolean_pressure_switch():
    with pytest.raises(wd.ConfigError, match="pressure_gradient_force"):
        CouplingConfig(pressure_gradient_force="no")
