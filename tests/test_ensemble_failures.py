"""What an ensemble does with worlds that fail or are stopped, and what a resumed run reports.

References: the worlds' single runs (a world that fails costs the others nothing, so they end as they
end alone, bit for bit on the CPU), the exit statuses of docs/ensembles.md, and the uninterrupted run
(a resumed run's summary counts the whole run's steps and fluid solves, as the run that never stopped).
"""

import json
import os
import signal

import numpy as np
import pytest

from warpdem.scene import run_in_folder
from warpdem.scenes import seed_shaking

#: the seed slab, small: 6 beads; a deposition that settles by its first frame after 1 ms (settle_speed
#: 1 m/s, faster than any bead of it) or never (1e-9 m/s) within max_duration = 2 ms
SMALL = {"particle_count": 6, "max_duration": 0.002, "frame_interval": 0.0005, "shake_frame_interval": 0.0005}
SETS = [a for k, v in SMALL.items() for a in ("--set", f"{k}={v}")]
SETS += ["--set", "figure_times=0.0005,0.001,0.002", "--device", "cpu", "--quiet", "--no-animation", "--keep", ""]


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
