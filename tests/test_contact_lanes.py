"""Several threads per particle in the contact stage (kernels/contact.py: eval_contact_lanes and
merge_contact_lanes) against one thread per particle (eval_contacts), from one and the same state.

Reference: the one-thread kernel, which the DEM tests verify against analytic impacts, friction
and settling.  Each contact is evaluated from the same inputs in both, so every spring, partner,
overlap and count must agree exactly; only the order in which a particle's forces are summed
differs, so forces and torques agree to float32 round-off of the sum (stated bound below).
"""

import numpy as np
import pytest

import warpdem as wd
from warpdem import ops
from warpdem.capacity import contact_lane_buffers, set_capacity
from warpdem.dem import eval_contacts
from warpdem.errors import ConfigError
from warpdem.scenes import seed_shaking

PARAMS = {"particle_count": 16, "water": False, "max_duration": 0.15, "settle_speed": 0.05, "step_kernel": "graph"}


@pytest.fixture(scope="module")
def packing(tmp_path_factory):
    """A settled slab of 16 beads (deposited once for the module)."""
    tmp = tmp_path_factory.mktemp("lanes")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WARPDEM_CACHE", str(tmp / "cache"))
        data, _ = seed_shaking.settled_packing(seed_shaking.Params(**PARAMS), tmp, "cpu", quiet=True)
    return data


def _seed_sim(packing):
    sim, _ = seed_shaking.shaking_simulation(seed_shaking.Params(**PARAMS), packing, "cpu")
    return sim


def _evaluate(sim, lanes):
    """The contact stage once from the simulation's current state; every result as numpy."""
    m, s, c = sim.model, sim.state_data, sim.contacts
    parity = sim.step_count % 2
    overlap0 = s.particle_overlap.numpy().copy()
    sim.work.contact_lanes = contact_lane_buffers(m.particle_count, lanes, c.capacity, sim.device)
    sim.overflow.zero_()
    ops.run(eval_contacts(m, s, sim.work, parity, cell_forces=True))
    dst = c.buffers[1 - parity]
    out = {
        "count": dst.count.numpy().copy(),
        "partner": dst.partner.numpy().reshape(m.particle_count, -1).copy(),
        "xi": dst.xi.numpy().reshape(m.particle_count, c.capacity, 3).copy(),
        "f": s.particle_f.numpy().copy(),
        "torque": s.particle_torque.numpy().copy(),
        "overlap": s.particle_overlap.numpy().copy(),
        "cell": s.coupling.cell_force.numpy().copy(),
        "overflow": sim.overflow.numpy().copy(),
    }
    s.particle_overlap.assign(overlap0)  # a running maximum: the next evaluation starts from the same
    return out


def _history(out, i):
    """Particle i's (partner, spring) pairs, sorted by partner: the lanes store them in another order."""
    k = out["count"][i]
    order = np.argsort(out["partner"][i, :k], kind="stable")
    return out["partner"][i, :k][order], out["xi"][i, :k][order]


@pytest.mark.parametrize("lanes", [2, 3, 8])
def test_lanes_give_the_contacts_of_one_thread_per_particle(packing, lanes):
    sim = _seed_sim(packing)
    sim.step(300)  # a shaken packing: wall, plane and particle contacts with tangential history
    one = _evaluate(sim, 1)
    many = _evaluate(sim, lanes)
    free = sim.model.particle_fixed.numpy() == 0
    assert one["count"][free].mean() > 1.5  # wall, floor and particle contacts to compare
    np.testing.assert_array_equal(many["count"], one["count"])
    for i in range(sim.model.particle_count):
        p1, x1 = _history(one, i)
        pm, xm = _history(many, i)
        np.testing.assert_array_equal(pm, p1)
        np.testing.assert_array_equal(xm, x1)
    np.testing.assert_array_equal(many["overlap"], one["overlap"])
    np.testing.assert_array_equal(many["overflow"], one["overflow"])
    # a particle's <= 8 contact forces summed in another grouping: within a few ulps of the largest term
    scale = np.abs(one["f"]).max()
    np.testing.assert_allclose(many["f"], one["f"], rtol=0, atol=4 * np.finfo(np.float32).eps * scale)
    tscale = np.abs(one["torque"]).max()
    np.testing.assert_allclose(many["torque"], one["torque"], rtol=0, atol=4 * np.finfo(np.float32).eps * tscale)
    # the cells' float64 contact-force sums, added in another order
    np.testing.assert_allclose(many["cell"], one["cell"], rtol=1e-12, atol=0)
    assert one["cell"].sum() > 0


def test_lanes_report_a_full_history_as_one_thread_does(packing):
    """With 2 history slots a particle with more contacts overflows: both report the same need."""
    sim = _seed_sim(packing)
    sim.step(300)
    state = {k: a.numpy().copy() for k, a in sim.state_data.arrays().items()}
    small = _seed_sim(packing)
    set_capacity(small, small.neighbors.capacity, 2)
    for k, a in small.state_data.arrays().items():
        if k in state and a.shape == state[k].shape:
            a.assign(state[k])
    one = _evaluate(small, 1)
    many = _evaluate(small, 3)
    assert one["overflow"][1] > 2
    np.testing.assert_array_equal(many["overflow"], one["overflow"])
    np.testing.assert_array_equal(many["count"], one["count"])
    # (the truncated histories may keep different contacts: an overflow repeats the interval anyway)


def test_contact_lanes_are_checked():
    sim_kw = {"dt": 1e-6}
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 0.1]], 0.01, material=wd.Material(young=1e7, poisson=0.3, density=2500.0))
    model = b.finalize(device="cpu")
    for bad in (0, 65, 2.5, "auto", True):
        with pytest.raises(ConfigError, match="contact_lanes"):
            wd.Simulation(model, contact_lanes=bad, **sim_kw)
    assert wd.Simulation(model, contact_lanes=4, **sim_kw).contact_lanes == 4
    assert wd.Simulation(model, **sim_kw).contact_lanes == 1
    with pytest.raises(ConfigError, match="contact_lanes"):
        seed_shaking.Params(contact_lanes=0).validate()
