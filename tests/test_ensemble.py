"""Ensembles (warpdem/ensemble.py): worlds batched in one launch of the persistent step kernel.

Reference: the same world run alone.  A world's blocks run the code it runs by itself, on arrays of
its own, so the batch must reproduce each world's single run bit for bit (on the CPU, the single run
with captured graphs is the persistent kernel's bit for bit: tests/test_persistent.py), and nothing
done to one world may change another.
"""

import dataclasses

import numpy as np
import pytest
from conftest import assert_same_state, interrupt_when_written

from warpdem.ensemble import Batch, run_worlds, split_worlds
from warpdem.errors import SimulationError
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
        assert_same_state(a, b)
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
    assert_same_state(reference.sims[0], moved[0])
    assert_same_state(reference.sims[2], moved[2])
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
    sims = run_worlds([world(v) for v in variants], progress=lambda done, total, steps: counted.append(done))
    assert counted[-1] == 3
    alone = _sims(p, data, variants, "graph")
    for a, b in zip(alone, sims, strict=True):
        for n in (100, 100, 57):
            a.step(n)
        assert b.step_kernel == "persistent"
        assert_same_state(a, b)


def test_a_failing_world_ends_alone():
    def ok():
        return 7

    def bad():
        raise ValueError("world 1 fails")

    results = run_worlds([ok, bad, ok])
    assert results[0] == results[2] == 7
    assert isinstance(results[1], ValueError)


def _shaking_worlds(p, data, variants, steps, spoil):
    """run_worlds tasks: each world's shaking simulation stepped ``steps`` calls; ``spoil(w, sim)`` may
    break world w before its first step."""

    def world(w, v):
        def task():
            q = dataclasses.replace(p, step_kernel="auto", block_dim=1, **v)
            sim, _ = seed_shaking.shaking_simulation(q, data, "cpu")
            spoil(w, sim)
            for n in steps:
                sim.step(n)
            return sim

        return task

    return [world(w, v) for w, v in enumerate(variants)]


@pytest.mark.parametrize("how", ["overflowing", "unrecordable"])
def test_a_world_failing_in_the_batched_call_fails_alone(packing, how):
    """World 1 fails inside the batch's step call -- its buffers keep overflowing (each repetition sees an
    overflow again), or its step cannot be recorded into the batched kernel (an error the batch cannot
    attribute: each world is then run again alone from the call's start).  World 1 alone fails, with its
    own error; worlds 0 and 2 run every call and end in their single runs' states bit for bit."""
    p, data = packing
    variants = VARIANTS[:3]
    steps = (100, 100, 57)

    def spoil(w, sim):
        if w != 1:
            return
        if how == "overflowing":

            def repeat_after_overflow(need=None):
                sim.rewind()  # back to the call's start, as after an overflow, and again
                return True

            sim.repeat_after_overflow = repeat_after_overflow
        else:

            def program(first, count):
                raise RuntimeError("world 1's step cannot be recorded")

            sim.program = program

    results = run_worlds(_shaking_worlds(p, data, variants, steps, spoil))
    if how == "overflowing":
        assert isinstance(results[1], SimulationError) and "kept overflowing" in str(results[1])
    else:
        assert isinstance(results[1], RuntimeError) and "cannot be recorded" in str(results[1])
    alone = _sims(p, data, [variants[0], variants[2]], "graph")
    for a, b in zip(alone, [results[0], results[2]], strict=True):
        for n in steps:
            a.step(n)
        assert b.step_count == 257
        assert_same_state(a, b)


def test_split_worlds_deals_devices_round_robin():
    assert split_worlds(5, ["cuda:0", "cuda:1"]) == ["cuda:0", "cuda:1", "cuda:0", "cuda:1", "cuda:0"]


# ---------------------------------------------------------------------------- the command line
DEPOSIT = ["--set", "particle_count=12", "--set", "frame_interval=0.001", "--set", "settle_speed=1e-9"]


def _cli(*args, check=True):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run(
        [sys.executable, "-m", "warpdem.cli", *args], capture_output=True, text=True, env=env, timeout=600
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def test_replica_of_an_ensemble_equals_its_single_run(tmp_path):
    """World 3 of `--replicas 2 --sweep friction=0.2,0.4` is seed 2 with friction 0.4: its packing is the
    single run's bit for bit; replicas.csv and summary.json hold one row per world and their statistics."""
    import csv
    import json

    ens = tmp_path / "ens"
    common = [*DEPOSIT, "--set", "max_duration=0.01", "--device", "cpu", "--quiet", "--no-animation"]
    _cli("run", "deposit", *common, "--replicas", "2", "--sweep", "friction=0.2,0.4", "--out", str(ens))
    single = tmp_path / "single"
    _cli("run", "deposit", *common, "--set", "seed=2", "--set", "friction=0.4", "--out", str(single))
    a, b = np.load(ens / "worlds" / "w00003" / "packing.npz"), np.load(single / "packing.npz")
    assert np.array_equal(a["x"], b["x"]) and a["time"] == b["time"]
    rows = list(csv.DictReader(open(ens / "replicas.csv")))
    assert [(r["seed"], r["friction"], r["status"]) for r in rows] == [
        ("1", "0.2", "ok"),
        ("2", "0.2", "ok"),
        ("1", "0.4", "ok"),
        ("2", "0.4", "ok"),
    ]
    summary = json.loads((ens / "summary.json").read_text())
    assert summary["worlds"] == 4 and summary["failed"] == 0
    stats = summary["combinations"][1]["statistics"]["kinetic_energy_J"]
    energies = [float(r["kinetic_energy_J"]) for r in rows[2:]]
    assert stats["count"] == 2
    # replicas.csv holds 9 significant digits: the difference of two of them is good to ~1e-9 of each
    np.testing.assert_allclose(stats["mean"], np.mean(energies), rtol=1e-8)
    np.testing.assert_allclose(stats["std"], np.std(energies, ddof=1), rtol=1e-6)
    assert "friction" in (ens / "ensemble.toml").read_text()


def test_an_ensemble_over_one_device_named_twice_equals_it_named_once(tmp_path):
    """`--device cpu,cpu` deals the worlds out to two entries of the device list (split_worlds): each
    world's packing is the one `--device cpu` makes, bit for bit (the multi-GPU path, `cuda:0,cuda:1`,
    exercised on one device)."""
    common = [*DEPOSIT, "--set", "max_duration=0.01", "--quiet", "--no-animation", "--replicas", "3"]
    for name, device in (("one", "cpu"), ("two", "cpu,cpu")):
        _cli("run", "deposit", *common, "--device", device, "--out", str(tmp_path / name))
    for w in range(3):
        a = np.load(tmp_path / "one" / "worlds" / f"w{w:05d}" / "packing.npz")
        b = np.load(tmp_path / "two" / "worlds" / f"w{w:05d}" / "packing.npz")
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            if k.startswith("state_") or k in ("x", "radius", "time"):
                assert np.array_equal(a[k], b[k]), f"world {w}: {k}"


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--sweep", "friction"], "must have the form key=v1,v2"),
        (["--sweep", "frction=0.1,0.2"], "did you mean 'friction'"),
        (["--sweep", "friction=0.1,,0.2"], "every value must be non-empty"),
        (["--sweep", "friction=a,b"], "friction = 'a' is not a valid float"),
        (["--sweep", "friction=0.1,0.1"], "a value is repeated"),
        (["--sweep", "friction=0.1", "--sweep", "friction=0.2"], "given twice"),
        (["--sweep", "friction=-0.1,0.2"], "friction"),
        (["--replicas", "0"], "--replicas 0 must be an integer >= 1"),
        (["--replicas", "2", "--sweep", "seed=1,2"], "--sweep seed with --replicas > 1"),
        (["--replicas", "2", "--keep", "5"], "--keep 5: worlds are numbered 0..1"),
        (["--replicas", "2", "--keep", "x"], "--keep 'x' must be world numbers"),
    ],
)
def test_bad_ensemble_flags_are_named(tmp_path, capsys, flags, needle):
    from warpdem import cli

    out = tmp_path / "x"
    assert cli.main(["run", "deposit", "--device", "cpu", "--quiet", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert not (out / "worlds").exists()


def test_replicas_of_a_scene_without_a_seed_are_refused(tmp_path, capsys):
    from warpdem import cli

    args = ["run", "lid_driven_cavity", "--device", "cpu", "--quiet", "--out", str(tmp_path / "x"), "--replicas", "2"]
    assert cli.main(args) == 2
    assert "no 'seed' parameter" in capsys.readouterr().err


def test_interrupted_ensemble_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGINT: every world finishes its frame and writes its checkpoint, exit 130; --resume of the
    ensemble.toml ends with every world's packing equal, bit for bit, to an uninterrupted ensemble's."""
    import os
    import subprocess
    import sys

    common = [*DEPOSIT, "--set", "max_duration=0.06", "--device", "cpu", "--quiet", "--no-animation", "--replicas", "2"]
    full = tmp_path / "full"
    _cli("run", "deposit", *common, "--sweep", "friction=0.2,0.4", "--out", str(full))
    part = tmp_path / "part"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "warpdem.cli", "run", "deposit", *common, "--sweep", "friction=0.2,0.4"]
    proc = subprocess.Popen([*cmd, "--out", str(part)], stderr=subprocess.PIPE, text=True, env=env)
    err = interrupt_when_written(proc, part / "worlds" / "w00003" / "checkpoint.npz")
    assert proc.returncode == 130, err
    assert "ensemble.toml" in err
    stopped = [
        float(np.load(part / "worlds" / f"w{w:05d}" / "checkpoint.npz")["state_clock_time"][0]) for w in range(4)
    ]
    assert len(set(stopped)) == 1 and 0.0 < stopped[0] < 0.06  # lockstep: every world at the same frame
    _cli("run", "--resume", str(part / "ensemble.toml"), "--quiet", "--no-animation")
    for w in range(4):
        a = np.load(full / "worlds" / f"w{w:05d}" / "packing.npz")
        b = np.load(part / "worlds" / f"w{w:05d}" / "packing.npz")
        assert a["time"] == b["time"] and np.array_equal(a["x"], b["x"]), w
    assert (part / "replicas.csv").read_text().count("\n") == 5


def test_seed_scene_ensemble_writes_its_figures_for_the_kept_worlds(tmp_path, monkeypatch):
    """The seed slab, 2 replicas x 2 amplitudes: two depositions (the amplitude does not change the
    packing), the histograms, the p_ex band and the sweep figure; USD and Fig. 1 for --keep 0,3 only."""
    import json

    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "ens"
    flags = ["--set", "particle_count=6", "--set", "max_duration=0.01", "--set", "settle_speed=1"]
    flags += ["--set", "shake_frame_interval=0.0005", "--set", "figure_times=0.001,0.002,0.003"]
    _cli(
        "run",
        "seed_shaking",
        *flags,
        "--duration",
        "0.004",
        "--device",
        "cpu",
        "--quiet",
        "--replicas",
        "2",
        "--sweep",
        "amplitude=2,4",
        "--keep",
        "0,3",
        "--out",
        str(out),
    )
    assert sorted(p.name for p in (out / "prepare").iterdir()) == ["p00000", "p00001"]
    for name in ("histograms.png", "history_band.png", "sweep_amplitude.png"):
        assert (out / name).stat().st_size > 5000, name
    for w in range(4):
        folder = out / "worlds" / f"w{w:05d}"
        assert (folder / "shaking.usdc").exists() == (w in (0, 3))
        assert (folder / "fig1_t0.001.png").exists() == (w in (0, 3))
        assert json.loads((folder / "summary.json").read_text())["steps"] == 4000
    # the animation shows the kept worlds side by side: two panels of 4.6 in at 90 dpi
    import imageio_ffmpeg

    meta = next(imageio_ffmpeg.read_frames(str(out / "animation.mp4")))
    assert meta["size"][0] >= 2 * 4.6 * 90 - 2, meta["size"]
    # the same seed with either amplitude starts from the same packing
    x0 = [np.load(out / "worlds" / f"w{w:05d}" / "snapshots.npz")["radius"] for w in range(4)]
    assert np.array_equal(x0[0], x0[2]) and not np.array_equal(x0[0], x0[1])


def test_a_batch_of_builders_free_falls_each_world():
    """Batch.from_builders: worlds of different sizes and heights in one launch; each bead falls freely
    (no contact) by the leapfrog's exact discrete fall g dt^2 n (n + 1) / 2 (velocity first, then
    position) within float32 round-off, whatever the other worlds hold."""
    import warpdem as wd

    mat = wd.Material(young=1e7, poisson=0.3, density=2500.0)
    builders = []
    for w in range(3):
        b = wd.SceneBuilder()
        b.add_particles([[0.1 * k, 0.0, 1.0 + w] for k in range(w + 1)], 0.01, material=mat)
        builders.append(b)
    batch = wd.Batch.from_builders(builders, "cpu", dt=1e-4, step_kernel="persistent", block_dim=1)
    batch.step(1000)
    dt, n = 1e-4, 1000
    for w, sim in enumerate(batch.sims):
        z = sim.state().x[:, 2]
        np.testing.assert_allclose(z, 1.0 + w - 9.81 * dt**2 * n * (n + 1) / 2, atol=2e-6 * (1 + w))
        assert sim.step_count == 1000
    assert next(iter(batch._plans.values()))[0][1].worlds == 3
