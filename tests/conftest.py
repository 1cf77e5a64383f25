"""Shared pytest fixtures: every device-dependent test runs on the CPU and on each CUDA device present."""

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + [f"cuda:{k}" for k in range(wp.get_cuda_device_count())]


@pytest.fixture(params=DEVICES)
def device(request):
    """A Warp device name: "cpu" always, plus every CUDA device."""
    return request.param


def assert_same_state(a, b):
    """Two Simulations hold the same state, bit for bit (every array a checkpoint holds)."""
    import numpy as np

    ha, hb = a._host_copy(), b._host_copy()
    differ = [k for k in ha if not np.array_equal(ha[k], hb[k])]
    assert not differ, f"arrays that differ: {differ}"


def interrupt_when_written(proc, path, timeout=300):
    """SIGINT to the subprocess ``proc`` once ``path`` exists (it must still be running); returns its stderr."""
    import signal
    import time

    deadline = time.time() + timeout
    while not path.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=timeout)
    return err
