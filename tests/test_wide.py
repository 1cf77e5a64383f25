"""Worlds as an array axis (warpdem/wide.py): every operation of the step one launch over (world, index).

Reference: the same world run alone.  Each thread of a wide launch runs one index of one world with
that world's arguments, in the order its single run does (on the CPU a launch's threads run in order),
and the worlds whose branch or loop is not taken do nothing there: the batch must reproduce each world's
single run bit for bit -- including worlds whose HSMAC sweeps converge after other numbers of sweeps
and whose neighbour lists are rebuilt at other steps.
"""

import numpy as np
import pytest
from conftest import assert_same_state
from test_ensemble import VARIANTS, _sims, packing  # noqa: F401  (packing: the module's fixture)

from warpdem.ensemble import Batch
from warpdem.wide import WideSteps


def test_wide_batch_equals_each_world_alone_bit_for_bit(packing):  # noqa: F811
    p, data = packing
    alone = _sims(p, data, VARIANTS, "graph")
    for sim in alone:
        sim.step(150)
        sim.step(250)
    batched = _sims(p, data, VARIANTS, "auto")
    batch = Batch(batched, kernel="wide")
    batch.step(150)
    batch.step(250)
    launches = batch.launches()
    assert [len(worlds) for worlds, _plan in launches] == [3, 1]  # two step structures
    assert all(isinstance(plan, WideSteps) for _worlds, plan in launches)
    assert launches[0][1].worlds == 3
    outline = launches[0][1].outline()
    assert "while (any world):" in outline and "eval_contacts x" in outline, outline
    for a, b in zip(alone, batched, strict=True):
        assert b.step_count == 400
        assert_same_state(a, b)
    hsmac = [s.state_data.fluid.solver_stats.numpy().copy() for s in batched[:3]]
    assert len({tuple(h) for h in hsmac}) > 1, "the worlds' sweeps should differ: the test would not see the gate"
    assert not np.array_equal(batched[0].state().x, batched[1].state().x)


def _host_work(batch, steps: int, monkeypatch) -> tuple[int, int]:
    """(device-to-host reads, copy_words launches) of one ``batch.step(steps)`` call."""
    import warp as wp

    from warpdem import ops
    from warpdem.kernels.spans import copy_words

    reads, copies = [], []
    real_numpy, real_launch = wp.array.numpy, ops.launch

    def numpy(a):
        reads.append(1)
        return real_numpy(a)

    def launch(kernel, *args, **kwargs):
        copies.extend([1] if kernel is copy_words else [])
        return real_launch(kernel, *args, **kwargs)

    monkeypatch.setattr(wp.array, "numpy", numpy)
    monkeypatch.setattr(ops, "launch", launch)
    batch.step(steps)
    monkeypatch.undo()
    return len(reads), len(copies)


@pytest.mark.parametrize("kernel", ["persistent", "wide"])
def test_a_batch_call_reads_back_once_whatever_the_worlds(packing, kernel, monkeypatch):  # noqa: F811
    """Batch.step's host work does not grow with the worlds: the overflow snapshots of all worlds are
    one copy launch, and their overflow flags one read-back (capacity.FlagGather), for 2 worlds as for 5."""
    p, data = packing
    counts = {}
    for m in (2, 5):
        batch = Batch(_sims(p, data, [VARIANTS[0]] * m, "auto"), kernel=kernel)
        batch.step(20)  # recorded, compiled, buffers made
        counts[m] = _host_work(batch, 20, monkeypatch)
    assert counts[2] == counts[5] == (1, 2), counts  # copies: the snapshots, then the flags' gather


def test_wide_worlds_of_different_sizes_end_as_their_single_runs():
    """Worlds of 1, 3 and 5 beads dropped onto a plane from heights of up to 24 mm (each world's
    neighbour list rebuilt at steps of its own, as its beads pass the skin; contacts as they land) in one
    wide batch: the launches take the most indices any world has, the others' extra threads return,
    and each world ends in its single run's state bit for bit."""
    import warpdem as wd

    mat = wd.Material(young=1e7, poisson=0.3, density=2500.0, friction=0.3, damping_ratio=0.5)

    def builders():
        out = []
        for w in range(3):
            b = wd.SceneBuilder()
            b.add_particles([[0.021 * k, 0.0, 0.0102 + 3e-3 * w * k] for k in range(2 * w + 1)], 0.01, material=mat)
            b.add_plane(point=(0, 0, 0), normal=(0, 0, 1), material=mat)
            out.append(b)
        return out

    alone = [wd.Simulation(b.finalize("cpu"), dt=2e-5, step_kernel="graph") for b in builders()]
    for sim in alone:
        sim.step(4000)
    batch = wd.Batch.from_builders(builders(), "cpu", kernel="wide", dt=2e-5)
    batch.step(4000)
    assert [len(worlds) for worlds, plan in batch.launches() if isinstance(plan, WideSteps)] == [3]
    for a, b in zip(alone, batch.sims, strict=True):
        assert_same_state(a, b)
    assert [s.model.particle_count for s in batch.sims] == [1, 3, 5]
    assert all(s.contact_count().sum() > 0 for s in batch.sims), "the beads should have landed"


def test_auto_launches_many_cuda_worlds_wide_and_keeps_the_persistent_kernel_otherwise(monkeypatch):
    """Batch(kernel="auto"): the persistent kernel on the CPU at any M and on CUDA below
    WIDE_FROM_WORLDS, the wide launches on CUDA from there on (the crossover measured on an H100,
    docs/performance.md); a kernel named is kept."""
    import types

    import warp as wp

    from warpdem import ensemble
    from warpdem.ensemble import WIDE_FROM_WORLDS, batch_kernel

    assert [batch_kernel("auto", m, "cpu") for m in (2, WIDE_FROM_WORLDS, 10 * WIDE_FROM_WORLDS)] == ["persistent"] * 3
    assert batch_kernel("wide", 2, "cpu") == "wide" and batch_kernel("persistent", 10**5, "cpu") == "persistent"
    monkeypatch.setattr(wp, "get_device", lambda device: types.SimpleNamespace(is_cuda=True))
    assert ensemble.batch_kernel("auto", WIDE_FROM_WORLDS - 1, "cuda:0") == "persistent"
    assert ensemble.batch_kernel("auto", WIDE_FROM_WORLDS, "cuda:0") == "wide"


def test_auto_falls_back_to_the_persistent_kernel_when_the_worlds_cannot_go_wide(packing, monkeypatch):  # noqa: F811
    """A step the wide launches cannot replay: "auto" (here made to choose them) runs the persistent kernel
    instead, and each world ends as its single run, bit for bit; "wide", asked for by name, is refused."""
    from warpdem import ensemble, wide
    from warpdem.errors import SimulationError
    from warpdem.ops import UnsupportedStep

    p, data = packing

    def refuse(*args, **kwargs):
        raise UnsupportedStep("a test refusal")

    monkeypatch.setattr(ensemble, "batch_kernel", lambda kernel, worlds, device: "wide")
    monkeypatch.setattr(wide, "batched_wide", refuse)
    alone = _sims(p, data, VARIANTS[:2], "graph")
    for sim in alone:
        sim.step(60)
    batch = Batch(_sims(p, data, VARIANTS[:2], "auto"))
    batch.step(60)
    assert not any(isinstance(plan, WideSteps) for _worlds, plan in batch.launches())
    for a, b in zip(alone, batch.sims, strict=True):
        assert_same_state(a, b)
    with pytest.raises(SimulationError, match="cannot be batched: a test refusal"):
        Batch(_sims(p, data, VARIANTS[:2], "auto"), kernel="wide").step(10)


@pytest.mark.parametrize("sweep, lanes", [("red_black", 3), ("jacobi", 1)])
def test_wide_coupled_worlds_with_every_stage_end_as_their_single_runs(sweep, lanes):
    """Worlds of a coupled scene that runs every stage (the paper's p_ex, the implicit drag exchange and
    its drag-rate sampling, both HSMAC orders, several contact lanes per particle), their beads placed
    differently, launched wide: each ends in its single run's state bit for bit."""
    import warpdem as wd
    from warpdem.coupling import CouplingConfig
    from warpdem.fluid import FluidConfig, FluidGrid
    from warpdem.pore_pressure import PorePressureConfig

    def builder(w: int):
        b = wd.SceneBuilder()
        mat = wd.Material(1e7, 0.3, 2500.0)
        x = np.stack(np.meshgrid(*[np.arange(2) * 2.2e-3 + 1.5e-3] * 3, indexing="ij"), -1).reshape(-1, 3)
        b.add_particles(x + 1e-4 * w * np.array([1.0, 0.5, 2.0]), 1e-3, mat)
        b.add_plane((0, 0, 0), (0, 0, 1), mat)
        fluid = FluidConfig(velocity_scale=0.05, sweep=sweep)
        b.set_fluid(FluidGrid((3, 3, 3), (2e-3,) * 3), fluid, CouplingConfig(drag_exchange="implicit"),
                    PorePressureConfig("paper"))  # fmt: skip
        return b

    kwargs = {"dt": 1e-5, "fluid_substeps": 2, "contact_lanes": lanes}
    alone = [wd.Simulation(builder(w).finalize("cpu"), step_kernel="graph", **kwargs) for w in range(3)]
    for sim in alone:
        sim.step(60)
    batch = wd.Batch.from_builders([builder(w) for w in range(3)], "cpu", kernel="wide", **kwargs)
    batch.step(60)
    assert [len(worlds) for worlds, plan in batch.launches() if isinstance(plan, WideSteps)] == [3]
    for a, b in zip(alone, batch.sims, strict=True):
        assert_same_state(a, b)
        for name in ("p_rel", "p_ex", "porosity", "velocity"):
            np.testing.assert_array_equal(getattr(a.fields(), name), getattr(b.fields(), name), err_msg=name)
    assert not np.array_equal(batch.sims[0].fields().p_rel, batch.sims[2].fields().p_rel)
