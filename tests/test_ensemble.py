"""Ensembles (warpdem/ensemble.py): worlds batched in one launch of the persistent step kernel.

Reference: the same world run alone.  A world's blocks run the code it runs by itself, on arrays of
its own, so the batch must reproduce each world's single run bit for bit (on the CPU, the single run
with captured graphs is the persistent kernel's bit for bit: tests/test_persistent.py), and nothing
done to one world may change another.
"""

import dataclasses

import numpy as np
import pytest

from warpdem.ensemble import Batch, run_worlds, split_worlds
from warpdem.scenes import seed_shaking

VARIANTS = [
    {"amplitude": 2.0},
    {"amplitude": 3.0, "frequency": 7.0},
    {"bulk_modulus": 1.0e9, "friction": 0.4},
    {"pore_pressure": "conservative"},  # another step structure: a launch of its own
]


@pytest.fixture(scope="module")
def packing(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ensemble")
    p = seed_shaking.Params(particle_count=12, max_duration=0.02, settle_speed=1.0, step_kernel="graph")
    import os

    old = os.environ.get("WARPDEM_CACHE")
    os.environ["WARPDEM_CACHE"] = str(tmp / "cache")
    try:
        data, _ = seed_shaking.settled_packing(p, tmp, "cpu", quiet=True)
    finally:
        if old is None:
            os.environ.pop("WARPDEM_CACHE")
        else:
            os.environ["WARPDEM_CACHE"] = old
    return p, data


def _sims(p, data, variants, step_kernel):
    sims = []
    for v in variants:
        q = dataclasses.replace(p, step_kernel=step_kernel, block_dim=1, **v)
        sim, _ = seed_shaking.shaking_simulation(q, data, "cpu")
        sims.append(sim)
    return sims


def _assert_same(a, b):
    ha, hb = a._host_copy(), b._host_copy()
    differ = [k for k in ha if not np.array_equal(ha[k], hb[k])]
    assert not differ, f"arrays that differ: {differ}"


def test_batch_equals_each_world_alone_bit_for_bit(packing):
    p, data = packing
    alone = _sims(p, data, VARIANTS, "graph")
    for sim in alone:
        sim.step(150)
        sim.step(250)
    batched = _sims(p, data, VARIANTS, "auto")  # auto: the batched persistent kernel
    batch = Batch(batched)
    batch.step(150)
    batch.step(250)
    launches = next(iter(batch._plans.values()))
    assert [len(worlds) for worlds, _plan in launches] == [3, 1]  # two step structures
    assert launches[0][1].worlds == 3
    for a, b in zip(alone, batched, strict=True):
        assert b.step_kernel == "persistent" and b.step_count == 400
        _assert_same(a, b)
    # the worlds did differ: the variants' states are not one another's
    assert not np.array_equal(batched[0].state().x, batched[1].state().x)


def test_moving_one_worlds_bead_changes_no_other_world(packing):
    p, data = packing
    variants = VARIANTS[:3]
    reference = Batch(_sims(p, data, variants, "auto"))
    reference.step(300)
    moved = _sims(p, data, variants, "auto")
    x = moved[1].state_data.particle_x.numpy()
    free = np.flatnonzero(moved[1].model.host.fixed == 0)
    x[free[0]] += np.array([0.0, 0.0, 4e-3], x.dtype)  # 4 mm up: out of its contacts, another fluid cell
    moved[1].state_data.particle_x.assign(x)
    Batch(moved).step(300)
    _assert_same(reference.sims[0], moved[0])
    _assert_same(reference.sims[2], moved[2])
    assert not np.array_equal(reference.sims[1].state().x, moved[1].state().x)


def test_run_worlds_batches_the_step_calls_of_one_world_code(packing):
    """Code written for one simulation, once per world in lockstep: the same states as each alone."""
    p, data = packing
    variants = VARIANTS[:3]

    def world(v):
        def task():
            q = dataclasses.replace(p, step_kernel="auto", block_dim=1, **v)
            sim, _ = seed_shaking.shaking_simulation(q, data, "cpu")
            for n in (100, 100, 57):
                sim.step(n)
            return sim

        return task

    counted = []
    sims = run_worlds([world(v) for v in variants], progress=lambda done, total: counted.append(done))
    assert counted[-1] == 3
    alone = _sims(p, data, variants, "graph")
    for a, b in zip(alone, sims, strict=True):
        for n in (100, 100, 57):
            a.step(n)
        assert b.step_kernel == "persistent"
        _assert_same(a, b)


def test_a_failing_world_ends_alone():
    def ok():
        return 7

    def bad():
        raise ValueError("world 1 fails")

    results = run_worlds([ok, bad, ok])
    assert results[0] == results[2] == 7
    assert isinstance(results[1], ValueError)


def test_split_worlds_deals_devices_round_robin():
    assert split_worlds(5, ["cuda:0", "cuda:1"]) == ["cuda:0", "cuda:1", "cuda:0", "cuda:1", "cuda:0"]
