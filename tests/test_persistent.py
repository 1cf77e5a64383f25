"""The persistent step kernel (warpdem/persistent.py): one block replaying the recorded step.

References: the captured graph of the same launches (bit for bit on the CPU, where both run every
launch's indices in the same order), and for the barrier a two-stage kernel whose second stage
reads what other lanes wrote in the first.
"""

from pathlib import Path

import numpy as np
import pytest
import warp as wp
from conftest import assert_same_state

import warpdem as wd
from warpdem import ops
from warpdem.errors import ConfigError
from warpdem.kernels.stage import stage
from warpdem.persistent import PERSISTENT_CPU_MIN_STEPS, PersistentSteps, UnsupportedStep
from warpdem.scenes import seed_shaking


@stage
def _write_index(i: int, a: wp.array(dtype=int), offset: int):
    a[i] = i + offset


@stage
def _read_neighbour(i: int, a: wp.array(dtype=int), b: wp.array(dtype=int)):
    b[i] = a[(i + 1) % a.shape[0]]


@stage(indices=0)
def _count_down(flag: wp.array(dtype=int), counter: wp.array(dtype=int)):
    counter[0] = counter[0] + 1
    if counter[0] >= 5:
        flag[0] = 0


@stage(indices=2)
def _grid_index(i: int, j: int, g: wp.array(dtype=int, ndim=2)):
    g[i, j] = 100 * i + j


@wp.kernel
def _plain_kernel(a: wp.array(dtype=int)):
    a[wp.tid()] = 1


def test_a_stage_is_a_kernel_and_the_function_it_calls():
    """The kernel's thread (i, j) runs the stage's body at (i, j): the same array as NumPy's; the
    kernel takes the stage's parameters less its indices; index counts outside 0..3 are refused."""
    g = wp.zeros((3, 7), dtype=int)
    wp.launch(_grid_index, dim=(3, 7), inputs=[g])
    np.testing.assert_array_equal(g.numpy(), 100 * np.arange(3)[:, None] + np.arange(7)[None, :])
    assert _grid_index.key == "_grid_index" and _grid_index.indices == 2
    assert isinstance(_grid_index.stage, wp.Function) and list(_grid_index.arg_indices) == ["g"]
    assert _count_down.indices == 0 and list(_count_down.arg_indices) == ["flag", "counter"]
    with pytest.raises(ValueError, match="indices = 4 must be 0, 1, 2 or 3"):
        stage(indices=4)
    with pytest.raises(TypeError, match="1 parameters, fewer than its 2 indices"):
        stage(lambda i: None, indices=2)


def test_a_kernel_that_is_not_a_stage_or_not_importable_is_refused():
    a = wp.zeros(4, dtype=int)
    with pytest.raises(UnsupportedStep, match="kernel _plain_kernel is not a stage"):
        PersistentSteps(lambda first, count: [ops.Launch(_plain_kernel, dim=4, inputs=[a])], 1, "cpu", 1)

    @stage
    def local(i: int, a: wp.array(dtype=int)):
        a[i] = 2

    with pytest.raises(UnsupportedStep, match="stage local is not a top-level name of its module"):
        PersistentSteps(lambda first, count: [ops.Launch(local, dim=4, inputs=[a])], 1, "cpu", 1)


@pytest.mark.parametrize("lanes", [1, 64])
def test_barrier_between_stages_and_device_loop(lanes, monkeypatch):
    """Stage 2 reads the neighbour's stage-1 value, 3 times over (each time with a new offset): wrong
    without a barrier when the neighbour is another lane; a capture_while counts to 5 on the device."""
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", lanes > 1)
    n = 48
    a, b = wp.zeros(n, dtype=int), wp.zeros(n, dtype=int)
    g = wp.zeros((3, 7), dtype=int)
    flag, counter = wp.ones(1, dtype=int), wp.zeros(1, dtype=int)

    def program(first, count):
        out = []
        for k in range(first, first + count):
            out += [
                ops.Launch(_write_index, dim=n, inputs=[a, 10 * k]),
                ops.Launch(_read_neighbour, dim=n, inputs=[a, b]),
            ]
        out.append(ops.Launch(_grid_index, dim=(3, 7), inputs=[g]))
        return out + [ops.While(flag, [ops.Launch(_count_down, dim=1, inputs=[flag, counter])])]

    plan = PersistentSteps(program, 1, "cpu", lanes)
    assert plan.source_variants == 1
    # each step launches with offset 10 * (its step index within the period) = 0
    plan.launch(0, 3)
    expected = (np.arange(n) + 1) % n
    np.testing.assert_array_equal(b.numpy(), expected)
    np.testing.assert_array_equal(g.numpy(), 100 * np.arange(3)[:, None] + np.arange(7)[None, :])
    assert counter.numpy()[0] == 5 and flag.numpy()[0] == 0  # the loop ran to its own end, then no more


def test_steps_of_another_structure_get_their_own_code():
    a, b = wp.zeros(8, dtype=int), wp.zeros(8, dtype=int)

    def program(first, count):
        out = []
        for k in range(first, first + count):
            out.append(ops.Launch(_write_index, dim=8, inputs=[a, k]))
            if k % 2:
                out.append(ops.Launch(_read_neighbour, dim=8, inputs=[a, b]))
        return out

    plan = PersistentSteps(program, 4, "cpu", 1)
    assert plan.source_variants == 2
    plan.launch(2, 2)  # steps 2 and 3 of the pattern: a = i + 3 after step 3, b read from it
    np.testing.assert_array_equal(a.numpy(), np.arange(8) + 3)
    np.testing.assert_array_equal(b.numpy(), (np.arange(8) + 1) % 8 + 3)


def test_cpu_builds_of_every_block_size_are_one_kernel():
    """launch_bounds is a register hint for ptxas: the CPU build leaves it out, so blocks of any size
    share one generated module (one compile); the build written for CUDA carries the block's bound."""
    a = wp.zeros(8, dtype=int)

    def program(first, count):
        return [ops.Launch(_write_index, dim=8, inputs=[a, k]) for k in range(first, first + count)]

    one, many = (PersistentSteps(program, 1, "cpu", block) for block in (1, 64))
    assert one.module is many.module
    cuda = PersistentSteps(program, 1, "cpu", 64, written_for="cuda")
    assert "@wp.kernel(launch_bounds=(64, 1))" in Path(cuda.module.__file__).read_text()
    assert "launch_bounds" not in Path(one.module.__file__).read_text()
    with pytest.raises(ValueError, match="written_for = 'gpu'"):
        PersistentSteps(program, 1, "cpu", 1, written_for="gpu")


def test_profiling_build_stamps_every_operation_and_changes_no_result():
    """The clock stamps (benchmarks/persistent_profile.py) are stores only: the same results as the plain
    build; one site per barrier, in code order, with the branch not taken left unstamped."""
    n = 16
    a, b = wp.zeros(n, dtype=int), wp.zeros(n, dtype=int)
    flag = wp.zeros(1, dtype=int)

    def program(first, count):
        out = []
        for k in range(first, first + count):
            out.append(ops.Launch(_write_index, dim=n, inputs=[a, k]))
            out.append(ops.If(flag, [ops.Launch(_write_index, dim=n, inputs=[b, 100])]))
            out.append(ops.Launch(_read_neighbour, dim=n, inputs=[a, b]))
        return out

    plan = PersistentSteps(program, 2, "cpu", 1, profile_steps=5)
    assert plan.source_variants == 1  # the two phases differ in a value only
    labels = [label for label, _c, _n in plan.profile(0)]
    assert labels == ["step start", _write_index.key, "capture_if flag", _write_index.key, _read_neighbour.key]
    plan.launch(1, 5)
    np.testing.assert_array_equal(b.numpy(), (np.arange(n) + 1) % n + 1)  # a = i + 1 after phase 1
    rows = plan.profile(5)
    # step start: the 4 gaps between 5 steps; the branch (flag 0) never ran
    assert [r[2] for r in rows] == [4, 5, 5, 0, 5]
    assert all(c > 0 for _l, c, r in rows if r)  # the processor's time-stamp counter advances
    with pytest.raises(ValueError, match="at most 5 steps"):
        plan.launch(0, 6)


def _seed_sims(tmp_path, monkeypatch, fluid_substeps, block_dim, contact_lanes=1):
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    p = seed_shaking.Params(particle_count=12, max_duration=0.02, settle_speed=1.0, fluid_substeps=fluid_substeps)
    data, _ = seed_shaking.settled_packing(p, tmp_path, "cpu", quiet=True)
    sims = []
    for kind in ("graph", "persistent"):
        q = seed_shaking.Params(
            **{**p.__dict__, "step_kernel": kind, "block_dim": block_dim, "contact_lanes": contact_lanes}
        )
        sim, _ = seed_shaking.shaking_simulation(q, data, "cpu")
        assert sim.step_kernel == kind
        sims.append(sim)
    return sims


def test_persistent_kernel_matches_the_captured_graph_bit_for_bit(tmp_path, monkeypatch):
    """The seed slab (12 free particles, fluid every 3 steps: two step structures, period 6) over
    300 steps from a phase that is not 0, with the first neighbour build inside the kernel."""
    graph, persistent = _seed_sims(tmp_path, monkeypatch, fluid_substeps=3, block_dim=1)
    for sim in (graph, persistent):
        sim.step(100)
        sim.step(200)
    assert persistent._graphs["persistent"].source_variants == 2
    stats = persistent.state_data.fluid.solver_stats.numpy()
    assert stats[1] > 0  # HSMAC swept inside the kernel
    assert_same_state(graph, persistent)


def test_persistent_kernel_with_a_block_of_lanes(tmp_path, monkeypatch):
    """256 lanes (CPU fibers, run in lane order): every launch of the slab fits the block, so lane i
    does index i and the result is again the graph's, bit for bit; a missing barrier would show.
    Three threads per particle in the contact stage (the lanes' sums, then their merge), in both."""
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    graph, persistent = _seed_sims(tmp_path, monkeypatch, 1, 256, contact_lanes=3)
    assert graph.contact_lanes == persistent.contact_lanes == 3
    for sim in (graph, persistent):
        sim.step(60)
    assert_same_state(graph, persistent)


def test_step_kernel_choices_are_checked():
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 0.1]], 0.01, material=wd.Material(young=1e7, poisson=0.3, density=2500.0))
    model = b.finalize(device="cpu")
    assert wd.Simulation(model, dt=1e-5).step_kernel == "graph"  # auto on the CPU
    # a long run on the CPU: the persistent kernel's compile is repaid (PERSISTENT_CPU_MIN_STEPS)
    assert wd.Simulation(model, dt=1e-5, run_steps=PERSISTENT_CPU_MIN_STEPS).step_kernel == "persistent"
    assert wd.Simulation(model, dt=1e-5, run_steps=PERSISTENT_CPU_MIN_STEPS - 1).step_kernel == "graph"
    # on the CPU one lane runs every index in order: the size does not matter (two particles, block of one)
    b2 = wd.SceneBuilder()
    b2.add_particles([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2]], 0.01, material=wd.Material(1e7, 0.3, 2500.0))
    sim = wd.Simulation(b2.finalize(device="cpu"), dt=1e-5, block_dim=1, run_steps=10**6)
    assert sim.step_kernel == "persistent"
    for bad in (-1, 2.5, True):
        with pytest.raises(ConfigError, match="run_steps"):
            wd.Simulation(b.finalize(device="cpu"), dt=1e-5, run_steps=bad)
    with pytest.raises(ConfigError, match="step_kernel"):
        wd.Simulation(model, dt=1e-5, step_kernel="fused")
    with pytest.raises(ConfigError, match="block_dim"):
        wd.Simulation(model, dt=1e-5, block_dim=2048)
    with pytest.raises(ConfigError, match="block_dim"):
        wd.Simulation(b.finalize(device="cpu"), dt=1e-5, block_dim=0)


def test_auto_falls_back_to_graphs_when_the_step_cannot_be_replayed(monkeypatch):
    import warpdem.persistent as persistent

    def refuse(*args, **kwargs):
        raise UnsupportedStep("a test refusal")

    monkeypatch.setattr(persistent, "PersistentSteps", refuse)
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 0.1]], 0.01, material=wd.Material(young=1e7, poisson=0.3, density=2500.0))
    chosen = wd.Simulation(b.finalize(device="cpu"), dt=1e-5, step_kernel="persistent")
    with pytest.raises(UnsupportedStep, match="a test refusal"):
        chosen.step(10)
    auto = wd.Simulation(b.finalize(device="cpu"), dt=1e-5, step_kernel="persistent")
    auto.requested_step_kernel = "auto"  # as if "auto" had chosen it (on CUDA)
    auto.step(10)
    assert auto.step_kernel == "graph" and auto.step_count == 10
    np.testing.assert_allclose(auto.state().v[0, 2], -9.81 * 10 * 1e-5, rtol=1e-5)  # free fall
