"""A table of bad inputs: each ends the command with status 2 and one line naming the input and what is
allowed, prints no traceback, and leaves nothing half-written in --out (CPU, in process unless the
input is the environment).

Reference: the contract itself -- the parameter's name (and the allowed range or the closest name)
must be in the message.
"""

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpdem import cli

SMALL = ["--set", "particle_count=12", "--set", "frame_interval=0.001", "--device", "cpu", "--quiet", "--no-animation"]

# (arguments after `warpdem`, text the error must hold)
FLAGS = [
    (["run", "depost"], "did you mean 'deposit'"),
    (["run", "deposit", "--set", "diamter=0.002"], "did you mean 'diameter'"),
    (["run", "deposit", "--set", "diameter"], "must have the form key=value"),
    (["run", "seed_shaking", "--set", "amplitude=nan"], "amplitude = nan is not a finite number (allowed: a finite"),
    (["run", "seed_shaking", "--set", "amplitude=inf"], "amplitude"),
    (["run", "seed_shaking", "--set", "amplitude=-1"], "amplitude"),
    (["run", "seed_shaking", "--set", "phase=nan"], "phase"),
    (["run", "seed_shaking", "--set", "frequency=0"], "frequency"),
    (["run", "seed_shaking", "--set", "bulk_modulus=-2e9"], "bulk_modulus"),
    (["run", "seed_shaking", "--set", "pore_pressure=fancy"], "pore_pressure = 'fancy' must be one of"),
    (["run", "seed_shaking", "--set", "shaking=sideways"], "shaking = 'sideways'"),
    (["run", "seed_shaking", "--set", "figure_times=0.1,0.2"], "figure_times"),
    (["run", "seed_shaking", "--set", "figure_times=2.0,0.1,0.1"], "figure_times entry 2.0 s must lie in"),
    (["run", "seed_shaking", "--set", "step_kernel=fused"], "step_kernel = 'fused' must be one of"),
    (["run", "seed_shaking", "--set", "block_dim=2048"], "block_dim = 2048 must be in [1, 1024]"),
    (["run", "seed_shaking", "--set", "seed=-1"], "seed = -1 must be >= 0"),
    (["run", "liquefaction_column", "--set", "seed=-3"], "seed = -3 must be >= 0"),
    (["run", "seed_shaking", "--set", "contact_lanes=0"], "contact_lanes"),
    (["run", "seed_shaking", "--set", "fluid_substeps=0"], "fluid_substeps"),
    (["run", "seed_shaking", "--set", "drag=stokes"], "drag = 'stokes' must be one of"),
    (["run", "deposit", "--set", "dt=0"], "dt"),
    (["run", "deposit", "--set", "particle_count=2.5"], "particle_count = '2.5' is not a valid int"),
    (["run", "deposit", "--set", "particle_count=many"], "particle_count"),
    (["run", "deposit", "--set", "slab=maybe"], "slab = 'maybe' is not a valid bool"),
    (["run", "deposit", "--set", "friction=-0.1"], "friction = -0.1 must be >= 0"),
    (["run", "deposit", "--set", "poisson=0.7"], "poisson = 0.7 must be in (-1, 0.5)"),
    (["run", "deposit", "--set", "damping_ratio=-1"], "damping_ratio = -1.0 must be >= 0"),
    (["run", "deposit", "--set", "diameter_spread=0.01"], "diameter_spread"),
    (["run", "deposit", "--set", "domain_width=0.055"], "domain_width"),
    (["run", "deposit", "--set", "particle_count=100000"], "particle_count = 100000"),
    (["run", "deposit", "--set", "slab_gap=1.0"], "slab_gap = 1.0 must be > 1"),
    (["run", "deposit", "--set", "dt=-1e-6"], "dt = -1e-06 s must be > 0"),
    (["run", "liquefaction_column", "--set", "amplitude=nan"], "amplitude = nan is not a finite number"),
    (["run", "lid_driven_cavity", "--set", "dt_safety=1.5"], "dt_safety = 1.5 must be in (0, 1]"),
    (["run", "lid_driven_cavity", "--set", "sweep=sor"], "sweep = 'sor' must be one of ('red_black', 'jacobi')"),
    (["run", "packed_bed", "--set", "superficial_velocities=1e-3,-1e-3,1e-2,2e-2,3e-2,4e-2"], "[1] = -0.001 m/s"),
    (["run", "seed_shaking", "--set", "contact_lanes=65"], "contact_lanes = 65 must be in [1, 64]"),
    (["run", "deposit", "--duration", "-1"], "max_duration"),
    (["run", "deposit", "--duration", "nan"], "max_duration"),
    (["run", "packed_bed", "--duration", "1"], "--duration: scene packed_bed has no duration parameter"),
    (["run", "deposit", "--device", "gpu"], "device = 'gpu' is not on this machine"),
    (["run", "deposit", "--device", "cuda:9"], "device = 'cuda:9' is not on this machine"),
    (["run", "deposit", "--replicas", "0"], "--replicas 0 must be an integer >= 1"),
    (["run", "deposit", "--sweep", "frction=0.1,0.2"], "did you mean 'friction'"),
    (["run", "deposit", "--sweep", "friction=0.1,,0.2"], "every value must be non-empty"),
    (["run", "deposit", "--replicas", "2", "--keep", "7"], "--keep 7: worlds are numbered 0..1"),
    (["run", "--resume", "nowhere/checkpoint.npz"], "needs the checkpoint and the config.toml"),
    (["run", "--resume", "nowhere/ensemble.toml", "--set", "friction=0.3"], "--set with --resume of an ensemble"),
    (["run", "--resume", "nowhere/ensemble.toml", "--duration", "0.1"], "--duration with --resume of an ensemble"),
    (["run", "deposit", "--keep", "0"], "--keep 0: it chooses the worlds of an ensemble"),
    (["run"], "needs a SCENE"),
    (["info", "nowhere"], "nowhere is not a folder"),
    (["plot", "."], "holds no config.toml"),
]


def _run(capsys, argv, out=None):
    args = list(argv)
    if out is not None and args[:1] == ["run"] and "--resume" not in args:
        args += ["--out", str(out), "--device", "cpu", "--quiet"] if "--device" not in args else ["--out", str(out)]
    code = cli.main(args)
    return code, capsys.readouterr().err


def _no_half_written(out: Path) -> None:
    if out.exists():
        left = [p.name for p in out.rglob("*") if ".tmp" in p.name]
        assert not left, left


@pytest.mark.parametrize(("argv", "needle"), FLAGS, ids=[" ".join(a) for a, _ in FLAGS])
def test_bad_flag_or_value(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    code, err = _run(capsys, argv, out)
    assert code == 2, err
    assert needle in err, err
    assert err.strip().count("\n") == 0, err  # one line
    _no_half_written(out)


def test_help_states_what_each_parameter_allows(capsys):
    """A scene's --help shows each declared range next to the unit: the bounds the checks above enforce."""
    from warpdem.scene import scene_main
    from warpdem.scenes import deposit

    with pytest.raises(SystemExit):
        scene_main(deposit, "deposit", ["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "slab thickness / largest particle diameter [-] (> 1)" in text
    assert "number of free particles [-] (>= 1)" in text


# ---------------------------------------------------------------------------- config files
@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("particle_count = 10\ndiameter = = 2\n", "line 2"),
        ("particle_count = 10\nfrobnicate = 3\n", "unknown parameter 'frobnicate'"),
        ('particle_count = "many"\n', "particle_count = 'many' is not a valid int"),
        ("[params]\nslab = 3.5\n", "slab = 3.5 is not a valid bool"),
        ("dt = -1e-6\n", "dt"),
    ],
)
def test_bad_config_file(tmp_path, capsys, text, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    code, err = _run(capsys, ["run", "deposit", "--config", str(cfg)], tmp_path / "out")
    assert code == 2 and needle in err, err
    if needle == "line 2":
        assert str(cfg) in err


@pytest.mark.parametrize(
    ("scene", "text", "needle"),
    [
        ("seed_shaking", 'scene = "deposit"\n[params]\nfriction = 0.3\n', "is of scene 'deposit', not 'seed_shaking'"),
        (None, 'scene = "deposit"\nreplicas = 4\nsweep = ["friction=0.1,0.2"]\n[params]\n', "replicas, sweep would be"),
        (None, 'scene = "deposit"\ncolour = "red"\n[params]\n', "colour would be ignored (a run reads scene, device"),
        (None, 'scene = "deposit"\ndevice = "cuda:99"\n[params]\n', "device = 'cuda:99' is not on this machine"),
    ],
    ids=["another scene", "an ensemble's file", "an unknown key", "its device is used"],
)
def test_what_a_config_file_holds_is_used_or_refused(tmp_path, capsys, scene, text, needle):
    cfg = tmp_path / "config.toml"
    cfg.write_text(text)
    argv = ["run", *([scene] if scene else []), "--config", str(cfg), "--quiet", "--out", str(tmp_path / "out")]
    code, err = _run(capsys, argv)
    assert code == 2 and needle in err, err
    assert not (tmp_path / "out").exists()


def test_a_config_file_that_is_missing(tmp_path, capsys):
    code, err = _run(capsys, ["run", "deposit", "--config", str(tmp_path / "none.toml")], tmp_path / "out")
    assert code == 2 and "none.toml: cannot read" in err, err


# ---------------------------------------------------------------------------- files
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A short deposition (checkpoint.npz, packing.npz, config.toml) to damage copies of."""
    out = tmp_path_factory.mktemp("bad-inputs") / "run"
    assert cli.main(["run", "deposit", *SMALL, "--set", "max_duration=0.004", "--out", str(out)]) == 0
    return out


def _copy_run(finished_run, tmp_path) -> Path:
    folder = tmp_path / "copy"
    shutil.copytree(finished_run, folder)
    return folder


def test_a_truncated_checkpoint(finished_run, tmp_path, capsys):
    folder = _copy_run(finished_run, tmp_path)
    ckpt = folder / "checkpoint.npz"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    code, err = _run(capsys, ["run", "--resume", str(ckpt)])
    assert code == 2 and "is truncated or not an .npz file" in err and str(ckpt) in err, err
    _no_half_written(folder)


def test_a_checkpoint_whose_contents_were_changed(finished_run, tmp_path, capsys):
    folder = _copy_run(finished_run, tmp_path)
    ckpt = folder / "checkpoint.npz"
    data = dict(np.load(ckpt))
    data["state_particle_x"] = data["state_particle_x"] + np.float32(1e-3)
    np.savez(ckpt, **data)  # the stored checksum is the old one
    code, err = _run(capsys, ["run", "--resume", str(ckpt)])
    assert code == 2 and "is corrupt: its contents do not match its checksum" in err, err


def test_a_checkpoint_of_another_run(finished_run, tmp_path, capsys):
    """A checkpoint copied into a run folder of other parameters: refused, naming what differs."""
    other = tmp_path / "other"
    args = ["run", "deposit", *SMALL, "--set", "max_duration=0.002", "--set", "friction=0.4", "--out", str(other)]
    assert cli.main(args) == 0
    capsys.readouterr()
    shutil.copyfile(finished_run / "checkpoint.npz", other / "checkpoint.npz")
    code, err = _run(capsys, ["run", "--resume", str(other / "checkpoint.npz")])
    assert code == 2 and "belongs to another run" in err, err
    assert "params.friction = 0.25 in the checkpoint, 0.4 here" in err, err
    assert "params.max_duration = 0.004 in the checkpoint, 0.002 here" in err, err


def test_a_file_of_another_kind_given_as_checkpoint(finished_run, tmp_path, capsys):
    folder = _copy_run(finished_run, tmp_path)
    shutil.copyfile(folder / "packing.npz", folder / "checkpoint.npz")
    code, err = _run(capsys, ["run", "--resume", str(folder / "checkpoint.npz")])
    assert code == 2 and "is a packing file, not a checkpoint" in err, err


def test_a_checkpoint_that_is_not_a_file_of_warpdem(finished_run, tmp_path, capsys):
    folder = _copy_run(finished_run, tmp_path)
    np.savez(folder / "checkpoint.npz", x=np.zeros(3))
    code, err = _run(capsys, ["run", "--resume", str(folder / "checkpoint.npz")])
    assert code == 2 and "carries no format version or checksum" in err, err


def test_a_truncated_packing(finished_run, tmp_path, capsys):
    bad = tmp_path / "packing.npz"
    bad.write_bytes((finished_run / "packing.npz").read_bytes()[:200])
    code, err = _run(capsys, ["run", "seed_shaking", "--set", f"packing={bad}"], tmp_path / "out")
    assert code == 2 and "is truncated or not an .npz file" in err, err


def test_a_packing_of_another_parameter_set(finished_run, tmp_path, capsys):
    """The deposit above has 12 beads, dry, friction 0.25: the seed case wants 49 in water at 0.5."""
    packing = finished_run / "packing.npz"
    code, err = _run(capsys, ["run", "seed_shaking", "--set", f"packing={packing}"], tmp_path / "out")
    assert code == 2 and "was made for another deposition" in err, err
    assert "particle_count = 12 in the packing, 49 here" in err and "water = False in the packing" in err, err


def test_an_output_folder_that_cannot_be_made(tmp_path, capsys):
    code, err = _run(capsys, ["run", "deposit", *SMALL, "--out", "/proc/warpdem-out"])
    assert code == 2 and "output folder /proc/warpdem-out cannot be written" in err, err


def test_an_output_folder_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code, err = _run(capsys, ["run", "deposit", *SMALL, "--out", str(f)])
    assert code == 2 and "is a file" in err, err


def test_a_full_disk_is_named_and_leaves_no_part_file(tmp_path, capsys, monkeypatch):
    """Every write goes through warpdem/files.py; a disk that fills at the first sync ends the command
    with the file's name, and the temporary file is removed."""
    import warpdem.files as files

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device", "config.toml")

    monkeypatch.setattr(files.os, "fsync", full)
    out = tmp_path / "out"
    code, err = _run(capsys, ["run", "deposit", *SMALL, "--out", str(out)])
    assert code == 2 and "cannot write config.toml: No space left on device" in err, err
    _no_half_written(out)
    assert not (out / "config.toml").exists()


def test_a_non_empty_output_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, err = _run(capsys, ["run", "deposit", *SMALL, "--out", str(out)])
    assert code == 2 and "--force" in err
    assert (out / "keep.txt").read_text() == "mine"


# ---------------------------------------------------------------------------- the environment
def test_an_unknown_precision_in_the_environment(tmp_path):
    env = dict(os.environ, WARPDEM_PRECISION="float16")
    proc = subprocess.run([sys.executable, "-m", "warpdem.cli", "list"], capture_output=True, text=True, env=env)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "error: WARPDEM_PRECISION = 'float16' must be one of ('float32', 'float64') "
        "(the floating-point build of kernels)"
    )


def test_an_unknown_precision_flag(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "warpdem.cli", "run", "deposit", "--precision", "float16"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "invalid choice: 'float16'" in proc.stderr and "Traceback" not in proc.stderr


def test_a_cpu_run_prints_no_cuda_warning(tmp_path):
    """No CUDA device asked for: nothing about CUDA on stderr (a machine without a driver included)."""
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "warpdem.cli",
            "run",
            "deposit",
            *SMALL,
            "--set",
            "max_duration=0.001",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "CUDA" not in proc.stderr, proc.stderr


def test_errors_print_no_traceback(tmp_path):
    """Three of the table's inputs through the real command (a subprocess): one line, no traceback."""
    for args in (
        ["run", "seed_shaking", "--set", "amplitude=nan"],
        ["run", "deposit", "--set", "particle_count=2.5"],
        ["run", "--resume", str(tmp_path / "checkpoint.npz")],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "warpdem.cli", *args, "--out", str(tmp_path / "o")], capture_output=True, text=True
        )
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: "), proc.stderr
        assert proc.stderr.strip().count("\n") == 0, proc.stderr


def test_a_shortened_run_keeps_the_default_figure_times_inside_it(tmp_path, capsys, monkeypatch):
    """``--duration`` below the paper's figure times (0.06, 0.116, 0.122 s) is not refused: the default
    times within the run are kept, the others left out; times set explicitly after the end are refused."""
    from warpdem.scenes import seed_shaking

    assert seed_shaking.Params(duration=0.118).figures_at() == (0.06, 0.116)
    assert seed_shaking.Params(duration=0.05).figures_at() == ()
    assert seed_shaking.Params().figures_at() == seed_shaking.PAPER_FIGURE_TIMES
    ran = []
    monkeypatch.setattr(seed_shaking, "run", lambda p, out, **kw: ran.append(p) or {})
    argv = ["run", "seed_shaking", "--duration", "0.05", "--device", "cpu", "--quiet", "--no-animation"]
    assert cli.main([*argv, "--out", str(tmp_path / "a")]) == 0, capsys.readouterr().err
    assert ran[0].duration == 0.05 and ran[0].figures_at() == ()
    code, err = _run(capsys, [*argv, "--set", "figure_times=0.01,0.02,0.06"], tmp_path / "b")
    assert code == 2 and "figure_times entry 0.06 s must lie in [0, duration = 0.05 s]" in err, err


# ---------------------------------------------------------------------------- memory
def test_an_ensemble_that_cannot_fit_is_refused_before_any_world_is_made(tmp_path, capsys, monkeypatch):
    """--replicas 10000000: the estimate (warpdem.scene.check_memory, 1200 bytes per particle and per cell
    on the device, 3.5 MB per world on the host) exceeds the free memory; refused naming both, before the
    worlds' parameters are made (world_params is not reached) and before the folder exists."""
    import warpdem.replicas as replicas

    def no_worlds(*args, **kwargs):
        raise AssertionError("the worlds were made before the refusal")

    monkeypatch.setattr(replicas, "world_params", no_worlds)
    out = tmp_path / "out"
    code, err = _run(capsys, ["run", "seed_shaking", "--replicas", "10000000"], out)
    assert code == 2, err
    assert "10000000 worlds of scene seed_shaking (81 particles and 25 fluid cells each) need about" in err, err
    assert "in system memory, more than the" in err and "free there" in err, err
    assert not out.exists()


def test_the_estimate_against_the_free_memory(tmp_path, capsys, monkeypatch):
    """With 1 MB free, two deposition worlds in water (81 particles, 25 cells: 2 x (3.5 MB + 127 kB)) are
    refused, and a sweep's largest world (3-D: 633 particles, 125 cells) is the one counted; a single run
    too (one world of 3.5 MB + its arrays)."""
    import warpdem.scene as scene

    monkeypatch.setattr(scene, "available_memory", lambda device: 1_000_000)
    base = ["run", "deposit", "--set", "water=true"]
    code, err = _run(capsys, [*base, "--replicas", "2"], tmp_path / "a")
    assert code == 2 and "2 worlds of scene deposit (81 particles and 25 fluid cells each) need about 7.2" in err, err
    assert "more than the 1 MB free there" in err, err
    code, err = _run(capsys, [*base, "--sweep", "slab=true,false"], tmp_path / "b")
    assert code == 2 and "2 worlds of scene deposit (633 particles and 125 fluid cells each)" in err, err
    code, err = _run(capsys, base, tmp_path / "c")
    assert code == 2 and "one world of scene deposit (81 particles and 25 fluid cells) needs about 3.6" in err, err
    monkeypatch.setattr(scene, "available_memory", lambda device: 7_300_000)  # just enough for two
    scene.check_memory("deposit", (81, 25), 2, ["cpu"])


def test_a_world_too_large_for_the_memory(tmp_path, capsys):
    code, err = _run(capsys, ["run", "lid_driven_cavity", "--set", "n=200000"], tmp_path / "out")
    assert code == 2 and "one world of scene lid_driven_cavity (0 particles and 40000000000 fluid cells)" in err
    assert not (tmp_path / "out").exists()


def test_a_piped_config_for_a_run_that_restarts_in_the_other_build(tmp_path, capsys):
    """A run in the other build restarts the command, which reads --config again: a pipe is refused."""
    import os

    from warpdem import precision

    other = "float64" if precision.PRECISION == "float32" else "float32"
    r, w = os.pipe()
    os.write(w, b"friction = 0.4\n")
    os.close(w)
    try:
        code, err = _run(capsys, ["run", "deposit", "--config", f"/dev/fd/{r}", "--precision", other], tmp_path / "o")
    finally:
        os.close(r)
    assert code == 2 and f"--config /dev/fd/{r} is not a file, and the run restarts in the {other} build" in err, err
