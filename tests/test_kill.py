"""SIGKILL at any moment loses nothing: the last checkpoint stays loadable (it is replaced by rename,
never rewritten in place), and resuming from it ends, bit for bit on the CPU, where the uninterrupted
run ends.  Reference: the uninterrupted run itself.

20 trials: a deposition is started (two at a time), killed at a moment drawn at random (seeded) after
its first checkpoint appeared, then resumed with ``warpdem run --resume``, and its packing and history
compared with the uninterrupted run's.
"""

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from warpdem import cli
from warpdem.checkpoint import CHECKPOINT_FORMAT
from warpdem.files import load_checked_npz

TRIALS = 20
ARGS = ["--set", "particle_count=12", "--set", "frame_interval=0.0005", "--set", "max_duration=0.03"]
ARGS += ["--set", "settle_speed=1e-9", "--device", "cpu", "--quiet", "--no-animation"]


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "warpdem.cli", *args], env=env, **kw)


def _kill(k, folder, window, rng_seed):
    """Start a run, kill it with SIGKILL at a random moment after its first checkpoint; its checkpoint
    must load.  Returns the time it had reached."""
    rng = random.Random(rng_seed)
    proc = _cli("run", "deposit", *ARGS, "--out", str(folder), stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    ckpt = folder / "checkpoint.npz"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    time.sleep(rng.uniform(0.0, window))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    load_checked_npz(ckpt, "checkpoint", CHECKPOINT_FORMAT)  # loadable, whatever the moment
    return float(np.load(ckpt)["state_clock_time"][0])


def test_sigkill_at_random_moments_then_resume_equals_the_uninterrupted_run(tmp_path):
    full = tmp_path / "full"
    start = time.time()
    proc = _cli("run", "deposit", *ARGS, "--out", str(full), stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    first = None
    while proc.poll() is None:
        if first is None and (full / "checkpoint.npz").exists():
            first = time.time()
        time.sleep(0.005)
    assert proc.returncode == 0
    window = time.time() - (first or start)  # from the first checkpoint to the end of the run
    reference = np.load(full / "packing.npz")
    history = (full / "history.csv").read_text()
    folders = [tmp_path / f"t{k:02d}" for k in range(TRIALS)]
    with ThreadPoolExecutor(max_workers=2) as pool:  # the kills, two at a time
        stopped = list(pool.map(lambda k: _kill(k, folders[k], window, 1000 + k), range(TRIALS)))
    for k, folder in enumerate(folders):  # each resumed (in this process: its kernels are compiled once)
        assert cli.main(["run", "--resume", str(folder / "checkpoint.npz"), "--quiet", "--no-animation"]) == 0, k
        b = np.load(folder / "packing.npz")
        assert b["time"] == reference["time"], k
        assert np.array_equal(b["x"], reference["x"]), f"trial {k} (stopped at t = {stopped[k]} s)"
        assert (folder / "history.csv").read_text() == history, k
    stops = {round(t, 6) for t in stopped}
    assert len(stops) >= 2, f"the kills all fell at one checkpoint: {stops}"  # the moments did differ
    for folder in folders:
        shutil.rmtree(folder)
