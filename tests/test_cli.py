"""The ``warpdem`` command end to end (subprocesses on the CPU): run, list, info, validation errors,
checkpoints, and SIGINT followed by --resume giving the state of an uninterrupted run bit for bit."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import interrupt_when_written

import warpdem as wd
from warpdem.runner import run_frames

CLI = [sys.executable, "-m", "warpdem.cli"]
# a small, fast deposition: 12 particles, frames every 1 ms
SMALL = ["--set", "particle_count=12", "--set", "frame_interval=0.001", "--device", "cpu", "--quiet", "--no-animation"]


def warpdem(*args, check=True, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, env=env, timeout=600, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def test_list_names_every_scene():
    out = warpdem("list").stdout
    assert "deposit" in out and "rain" in out


def test_run_writes_config_summary_usd_and_info(tmp_path):
    out = tmp_path / "dep"
    warpdem("run", "deposit", *SMALL, "--set", "max_duration=0.02", "--out", str(out))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"] == "deposit" and summary["device"] == "cpu"
    assert summary["time_s"] == pytest.approx(0.02)
    assert (out / "deposit.usdc").exists() and (out / "packing.npz").exists()
    assert "particle_count = 12" in (out / "config.toml").read_text()
    info = warpdem("info", str(out)).stdout
    assert "21 frames" in info and "particle_count = 12" in info
    history = np.genfromtxt(out / "history.csv", delimiter=",", names=True)
    assert len(history) == 21 and history["time"][-1] == pytest.approx(0.02)
    png = out / "deposit.png"
    png.unlink()
    assert warpdem("plot", str(out)).stdout.strip() == str(png) and png.stat().st_size > 1000
    # the written config repeats the run exactly
    again = tmp_path / "again"
    warpdem("run", "--config", str(out / "config.toml"), "--out", str(again), "--quiet", "--no-animation")
    a, b = np.load(out / "packing.npz"), np.load(again / "packing.npz")
    assert np.array_equal(a["x"], b["x"])
    # a non-empty output folder is refused without --force
    proc = warpdem("run", "deposit", *SMALL, "--out", str(out), check=False)
    assert proc.returncode == 2 and "--force" in proc.stderr


@pytest.mark.parametrize(
    ("setting", "needle"),
    [
        ("dt=-1e-6", "dt"),
        ("diameter=0", "diameter"),
        ("poisson=0.7", "poisson"),
        ("friction=-0.1", "friction"),
        ("damping_ratio=-1", "damping_ratio"),
        ("particle_count=2.5", "particle_count"),
        ("dimater=0.002", "did you mean 'diameter'"),
    ],
)
def test_bad_parameters_are_named(tmp_path, setting, needle):
    proc = warpdem("run", "deposit", "--set", setting, "--out", str(tmp_path / "x"), "--device", "cpu", check=False)
    assert proc.returncode == 2
    assert needle in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_device_the_machine_lacks_is_named_with_those_it_has(tmp_path, capsys):
    """--device gpu (not a Warp device) and cuda:N past the machine's last GPU end with status 2 and the
    devices there are, before anything is built (in process: warpdem.cli.main)."""
    import warp as wp

    from warpdem import cli

    have = ", ".join(["cpu"] + [f"cuda:{k}" for k in range(wp.get_cuda_device_count())])
    for bad in ("gpu", f"cuda:{wp.get_cuda_device_count()}"):
        assert cli.main(["run", "deposit", "--device", bad, "--quiet", "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert f"device = '{bad}' is not on this machine (it has: {have})" in err, err
        assert not (tmp_path / "x").exists()


def test_malformed_toml_names_file_and_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("particle_count = 10\ndiameter = = 2\n")
    proc = warpdem("run", "deposit", "--config", str(bad), "--out", str(tmp_path / "x"), check=False)
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "line 2" in proc.stderr


def test_sigint_then_resume_equals_uninterrupted(tmp_path):
    """Ctrl-C finishes the frame, writes a checkpoint, exits 130; --resume ends bit-identical (CPU)."""
    settings = [*SMALL, "--set", "max_duration=0.25", "--set", "settle_speed=1e-9"]
    full = tmp_path / "full"
    warpdem("run", "deposit", *settings, "--out", str(full))

    part = tmp_path / "part"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [*CLI, "run", "deposit", *settings, "--out", str(part)], stderr=subprocess.PIPE, text=True, env=env
    )
    ckpt = part / "checkpoint.npz"
    err = interrupt_when_written(proc, ckpt)
    assert proc.returncode == 130, err
    assert "resume" in err
    t_stop = float(np.load(ckpt)["state_clock_time"][0])
    assert 0.0 < t_stop < 0.25

    warpdem("run", "--resume", str(ckpt), "--quiet", "--no-animation")
    a, b = np.load(full / "packing.npz"), np.load(part / "packing.npz")
    assert a["time"] == b["time"]
    assert np.array_equal(a["x"], b["x"])
    from pxr import Usd

    stage = Usd.Stage.Open(str(part / "deposit.usdc"))
    assert stage.GetEndTimeCode() == 250.0


def test_blow_up_stops_with_named_particle_and_checkpoint(tmp_path):
    """A dt far above the critical step makes overlaps explode: the run stops, naming the particle,
    step and time, and the checkpoint holds the last good frame."""
    mat = wd.Material(young=1e9, poisson=0.3, density=2500.0, damping_ratio=0.0)
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 1.05e-3]], 1e-3, mat, velocities=[[0.0, 0.0, -20.0]])
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    sim = wd.Simulation(b.finalize(device="cpu"), dt=2e-5, gravity=(0, 0, 0))
    ckpt = tmp_path / "ck.npz"
    with pytest.raises(wd.SimulationError, match=r"overlap of .* particle 0 .* step \d+ \(t = "):
        run_frames(sim, 1e-3, 2e-5, checkpoint=ckpt)
    data = np.load(ckpt)
    assert data["state_particle_x"][0, 2] > 0.95e-3  # the last good state, before the deep overlap


def test_resume_refuses_a_foreign_checkpoint(tmp_path):
    mat = wd.Material(young=1e9, poisson=0.3, density=2500.0)
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 0.0]], 1e-3, mat)
    sim = wd.Simulation(b.finalize(device="cpu"), dt=1e-6)
    sim.save_checkpoint(tmp_path / "one.npz")
    b2 = wd.SceneBuilder()
    b2.add_particles([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]], 1e-3, mat)
    sim2 = wd.Simulation(b2.finalize(device="cpu"), dt=1e-6)
    with pytest.raises(wd.ConfigError, match="1 particles"):
        sim2.load_checkpoint(tmp_path / "one.npz")
    assert Path(tmp_path / "one.npz").stat().st_size > 0


def test_ctrl_c_outside_the_time_loop_exits_130_with_a_message(tmp_path, monkeypatch, capsys):
    """A KeyboardInterrupt outside run_frames (compiling, plotting) ends the command with status 130
    and a line saying what is kept, not a traceback."""
    from warpdem import cli
    from warpdem.scenes import deposit

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(deposit, "run", interrupted)
    assert cli.main(["run", "deposit", *SMALL, "--out", str(tmp_path / "x")]) == 130
    err = capsys.readouterr().err
    assert "interrupted outside the time loop" in err and "Traceback" not in err


def test_a_small_scene_on_a_gpu_says_once_that_the_cpu_is_faster(monkeypatch, caplog):
    """runner.advise_small_scene: a single world stepped by the persistent kernel on CUDA gets one line
    (the CPU is faster alone; --replicas is how a GPU pays off), once per process; on the CPU, or for a
    world of a batch, none."""
    from types import SimpleNamespace

    import warp as wp

    from warpdem import runner

    def sim(device, batch=None):
        grid = SimpleNamespace(shape=(5, 1, 5))
        return SimpleNamespace(
            device=device,
            batch=batch,
            step_kernel="persistent",
            fluid=SimpleNamespace(grid=grid),
            model=SimpleNamespace(particle_count=81),
        )

    monkeypatch.setattr(runner, "_ADVISED", [])
    real = wp.get_device
    monkeypatch.setattr(wp, "get_device", lambda d=None: SimpleNamespace(is_cuda=True) if d == "cuda:0" else real(d))
    with caplog.at_level("WARNING", logger="warpdem"):
        runner.advise_small_scene(sim("cpu"))
        runner.advise_small_scene(sim("cuda:0", batch=object()))
        assert not caplog.records
        runner.advise_small_scene(sim("cuda:0"))
        runner.advise_small_scene(sim("cuda:0"))
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "81 particles, 25 fluid cells" in lines[0] and "--replicas" in lines[0], lines
