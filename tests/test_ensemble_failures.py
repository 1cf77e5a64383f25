"""What an ensemble does with worlds that fail or are stopped, and what a resumed run reports.

References: the worlds' single runs (a world that fails costs the others nothing, so they end as they
end alone, bit for bit on the CPU), the exit statuses of docs/ensembles.md, and the uninterrupted run
(a resumed run's summary counts the whole run's steps and fluid solves, as the run that never stopped).
"""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from warpdem import cli
from warpdem.scene import run_in_folder
from warpdem.scenes import seed_shaking, seed_shaking_3d

#: the seed slab, small: 6 beads; a deposition that settles by its first frame after 1 ms (settle_speed
#: 1 m/s, faster than any bead of it) or never (1e-9 m/s) within max_duration = 2 ms
SMALL = {"particle_count": 6, "max_duration": 0.002, "frame_interval": 0.0005, "shake_frame_interval": 0.0005}
SETS = [a for k, v in SMALL.items() for a in ("--set", f"{k}={v}")]
SETS += ["--set", "figure_times=0.0005,0.001,0.002", "--device", "cpu", "--quiet", "--no-animation", "--keep", ""]


def _rows(folder):
    return list(csv.DictReader(open(folder / "replicas.csv")))


def test_worlds_whose_deposition_or_shaking_fails_fail_alone(tmp_path, monkeypatch, caplog):
    """--sweep settle_speed=1,1e-9 --sweep amplitude=2,1e7: the deposition of settle_speed 1e-9 cannot
    settle (worlds 2 and 3 start from it), and at 1e7 m/s^2 the beads overlap by more than the limit
    within the first millisecond (world 1).  Exit 3; those rows say 'failed' with their seeds and reasons,
    the deposition's naming only parameters the scene takes; world 0 runs to the end (batched with world 1
    until it fails), its history the single run's byte for byte."""
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "ens"
    sweep = ["--sweep", "settle_speed=1,1e-9", "--sweep", "amplitude=2,1e7", "--out", str(out)]
    assert cli.main(["run", "seed_shaking", *SETS, "--set", "seed=3", "--duration", "0.002", *sweep]) == 3
    assert cli.EXIT_FAILED == 3 and "3 of 4 worlds failed" in caplog.text
    rows = _rows(out)
    assert [(r["seed"], r["status"]) for r in rows] == [("3", "ok")] + [("3", "failed")] * 3
    assert rows[1]["reason"].startswith("SimulationError: overlap of "), rows[1]["reason"]
    reason = rows[3]["reason"]
    assert "the deposition of seed 3 did not settle within max_duration = 0.002 s" in reason, reason
    assert "raise max_duration or settle_speed" in reason and rows[2]["reason"] == reason
    named = {"max_duration", "settle_speed"}
    for scene in (seed_shaking, seed_shaking_3d):  # what the message names, the scenes take
        fields = {f.name: f for f in dataclasses.fields(scene.Params)}
        assert named <= set(fields) and all(fields[n].metadata["bounds"] == {"gt": 0} for n in named)
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["failed"], summary["stopped"], summary["world_steps"]) == (3, 0, 2000)
    assert [(f["world"], f["seed"]) for f in summary["failures"]] == [(1, 3), (2, 3), (3, 3)]
    assert [c["failed"] for c in summary["combinations"]] == [0, 1, 1, 1]
    assert sorted(p.name for p in (out / "prepare").iterdir()) == ["p00000", "p00001"]
    assert rows[0]["reason"] == "" and not (out / "worlds" / "w00002").exists()
    single = tmp_path / "single"
    single.mkdir()
    p = seed_shaking.Params(**SMALL, seed=3, settle_speed=1.0, duration=0.002, figure_times=(0.0005, 0.001, 0.002))
    run_in_folder(seed_shaking, "seed_shaking", p, single, "cpu", True, figures=False)
    assert (out / "worlds" / "w00000" / "history.csv").read_text() == (single / "history.csv").read_text()


def test_a_resumed_run_reports_the_whole_runs_steps_and_fluid_statistics(tmp_path, monkeypatch):
    """The seed slab for 4000 steps straight, and stopped by SIGTERM at its 4th frame (step 2000, its
    checkpoint written) then resumed: the same summary.json steps and HSMAC statistics (solves, sweeps,
    extremes), and the same history; one HSMAC solve per fluid step (fluid_substeps = 1)."""
    import warpdem.runner as runner

    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    p = seed_shaking.Params(**SMALL, settle_speed=1.0, duration=0.004, figure_times=(0.0005, 0.001, 0.002))
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    for folder in (straight, stopped):
        folder.mkdir()
    whole = run_in_folder(seed_shaking, "seed_shaking", p, straight, "cpu", True, figures=False)
    frames = runner.run_scene_frames

    def stop_at_frame_4(sim, until, interval, out, history, *, on_frame, **kw):
        def frame(s, k):
            on_frame(s, k)
            if k == 4:
                os.kill(os.getpid(), signal.SIGTERM)  # caught: the run stops at the end of this frame

        return frames(sim, until, interval, out, history, on_frame=frame, **kw)

    monkeypatch.setattr(seed_shaking, "run_scene_frames", stop_at_frame_4)
    with pytest.raises(runner.Interrupted):
        run_in_folder(seed_shaking, "seed_shaking", p, stopped, "cpu", True, figures=False)
    monkeypatch.setattr(seed_shaking, "run_scene_frames", frames)
    checkpoint = stopped / "checkpoint.npz"
    assert int(np.load(checkpoint)["meta_steps"]) == 2000
    resumed = run_in_folder(seed_shaking, "seed_shaking", p, stopped, "cpu", True, figures=False, resume=checkpoint)
    assert whole["steps"] == resumed["steps"] == 4000
    assert whole["hsmac"] == resumed["hsmac"]
    assert whole["hsmac"]["solves"] == 4000
    assert (straight / "history.csv").read_text() == (stopped / "history.csv").read_text()
    assert json.loads((stopped / "summary.json").read_text())["steps"] == 4000


def test_sigterm_stops_the_running_worlds_and_a_failed_world_stays_failed(tmp_path, monkeypatch):
    """SIGTERM while world 0 shakes (world 1's deposition failed): exit 130, world 0 'stopped' (resumable,
    its checkpoint written), world 1 'failed', and summary.json counts one of each.  The resume ends world 0
    (exit 3: world 1 fails again), its summary counting the whole run's steps and HSMAC solves."""
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    part = tmp_path / "part"
    args = [*SETS, "--set", "shake_frame_interval=0.0001", "--duration", "0.005", "--sweep", "settle_speed=1,1e-9"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "warpdem.cli", "run", "seed_shaking", *args, "--out", str(part)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    checkpoint = part / "worlds" / "w00000" / "checkpoint.npz"
    deadline = time.time() + 300
    while not checkpoint.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be stopped"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "warpdem run --resume" in err and "ensemble.toml" in err
    rows = _rows(part)
    assert [(r["status"], r["reason"][:7]) for r in rows] == [("stopped", "SIGTERM"), ("failed", "prepara")]
    summary = json.loads((part / "summary.json").read_text())
    assert (summary["stopped"], summary["failed"], summary["world_steps"]) == (1, 1, 0)
    stopped_at = int(np.load(checkpoint)["meta_steps"])
    assert 0 < stopped_at < 5000
    assert cli.main(["run", "--resume", str(part / "ensemble.toml"), "--quiet", "--no-animation"]) == 3
    rows = _rows(part)
    assert [r["status"] for r in rows] == ["ok", "failed"]
    world = json.loads((part / "worlds" / "w00000" / "summary.json").read_text())
    assert world["steps"] == world["hsmac"]["solves"] == 5000
    summary = json.loads((part / "summary.json").read_text())
    assert (summary["stopped"], summary["failed"], summary["world_steps"]) == (0, 1, 5000)
