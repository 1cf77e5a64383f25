"""Results to look at: the ParaView series (read back with meshio against the run's USD and cells.npz),
the animation (its frames counted by the encoder's own reader), the GIF without an encoder, and the
progress bar on a terminal (CPU)."""

import io
import sys

import numpy as np
import pytest

from warpdem import cli
from warpdem.vtk import read_series


@pytest.fixture(scope="module")
def seed_run(tmp_path_factory):
    """The seed slab, 8 beads, 10 ms of shaking at 1-ms frames (11 frames), with its animation."""
    tmp = tmp_path_factory.mktemp("outputs")
    mp = pytest.MonkeyPatch()
    mp.setenv("WARPDEM_CACHE", str(tmp / "cache"))
    out = tmp / "run"
    args = ["run", "seed_shaking", "--set", "particle_count=8", "--set", "max_duration=0.01", "--set", "settle_speed=1"]
    args += ["--set", "figure_times=0.001,0.002,0.003", "--duration", "0.01", "--device", "cpu", "--quiet"]
    try:
        assert cli.main([*args, "--out", str(out)]) == 0
    finally:
        mp.undo()
    return out


def test_paraview_series_holds_the_usd_frames(seed_run):
    from pxr import Usd, UsdGeom

    series = read_series(seed_run / "shaking.pvd")
    times = sorted({t for t, _part, _mesh in series})
    np.testing.assert_allclose(times, np.arange(11) * 1e-3, atol=1e-12)
    assert len(series) == 2 * 11
    stage = Usd.Stage.Open(str(seed_run / "shaking.usdc"))
    usd_points = UsdGeom.Points(stage.GetPrimAtPath("/World/particles")).GetPointsAttr()
    cells = np.load(seed_run / "cells.npz")
    for t, part, mesh in series:
        k = round(t * 1e3)
        if part == 0:  # particles: the USD's points (float32 there) and the fields the USD has
            assert set(mesh.point_data) >= {"radius", "velocity", "displacement", "speed", "fixed", "id"}
            np.testing.assert_allclose(mesh.points, np.array(usd_points.Get(k)), rtol=0, atol=1e-8)
            np.testing.assert_allclose(
                mesh.point_data["speed"], np.linalg.norm(mesh.point_data["velocity"], axis=1), rtol=1e-12
            )
        else:  # fluid cells: p_ex and porosity of the frame, as cells.npz has them
            np.testing.assert_allclose(mesh.point_data["p_ex"], cells["p_ex"][k], rtol=1e-12, atol=0)
            np.testing.assert_allclose(mesh.point_data["porosity"], cells["porosity"][k], rtol=1e-12, atol=0)
            assert mesh.points.shape == (25, 3)


def test_the_animation_has_a_frame_per_output_frame(seed_run):
    import imageio_ffmpeg

    frames, _secs = imageio_ffmpeg.count_frames_and_secs(str(seed_run / "animation.mp4"))
    assert frames == 11


def test_the_animation_frames_are_the_full_redraws_in_order(seed_run):
    """Each blitted frame (the background pasted back, the panels and the time line drawn over it) is
    the full redraw of the figure at that frame, pixel for pixel; the MP4's decoded frame k is that
    redraw up to the encoder's loss (mean |difference| < 1.2 of 255 levels, 0.67-0.85 measured) and
    nearer to it than to any other frame's."""
    import imageio_ffmpeg

    from warpdem.animate import Film, runs_of

    runs = runs_of(seed_run)
    film = Film(runs, "displacement", runs[0].codes, 90)
    redrawn = []
    for k in range(len(film)):
        blitted = np.array(film.frame(k))
        redrawn.append(film.redrawn(k)[..., :3].astype(int))
        assert np.array_equal(blitted[..., :3], redrawn[-1]), k
        assert (blitted[..., 3] == 255).all()
    frames = imageio_ffmpeg.read_frames(str(seed_run / "animation.mp4"))
    meta = next(frames)
    assert tuple(meta["size"]) == film.size
    decoded = [np.frombuffer(f, np.uint8).reshape(film.size[1], film.size[0], 3) for f in frames]
    assert len(decoded) == len(film) == 11
    for k, frame in enumerate(decoded):
        error = [np.abs(frame - r).mean() for r in redrawn]
        assert error[k] < 1.2 and int(np.argmin(error)) == k, (k, error)


def test_animate_strides_to_max_frames_and_falls_back_to_a_gif(seed_run, tmp_path, monkeypatch):
    import imageio_ffmpeg
    from PIL import Image

    def no_encoder():
        raise RuntimeError("no ffmpeg here")

    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", no_encoder)
    assert cli.main(["animate", str(seed_run), "--output", str(tmp_path / "a.mp4"), "--max-frames", "4"]) == 0
    gif = Image.open(tmp_path / "a.gif")
    assert gif.n_frames == 4  # frames 0, 3, 6, 9 of 11
    assert not (tmp_path / "a.mp4").exists()


def test_an_encoder_failing_midway_leaves_a_gif_and_no_partial_mp4(seed_run, tmp_path, monkeypatch, caplog):
    import imageio_ffmpeg
    from PIL import Image

    fake = tmp_path / "ffmpeg"  # writes part of its output file, then stops with status 3
    fake.write_text('#!/bin/sh\nfor a; do out=$a; done\nhead -c 1000 > "$out"\nexit 3\n')
    fake.chmod(0o755)
    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", lambda: str(fake))
    assert cli.main(["animate", str(seed_run), "--output", str(tmp_path / "a.mp4"), "--max-frames", "2"]) == 0
    assert not (tmp_path / "a.mp4").exists()
    assert Image.open(tmp_path / "a.gif").n_frames == 2
    assert "ffmpeg exited with 3" in caplog.text


def test_animate_refuses_a_folder_without_usd(tmp_path, capsys):
    assert cli.main(["animate", str(tmp_path)]) == 2
    assert "holds no USD file" in capsys.readouterr().err


def test_frame_interval_and_usd_save_interval_are_checked(tmp_path):
    import warpdem as wd
    from warpdem.errors import ConfigError
    from warpdem.runner import run_frames
    from warpdem.usd import UsdWriter

    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 1.0]], 0.01, material=wd.Material(young=1e7, poisson=0.3, density=2500.0))
    sim = wd.Simulation(b.finalize("cpu"), dt=1e-4)
    with pytest.raises(
        ConfigError, match=r"frame_interval = 4e-05 s must be more than half the time step dt = 0.0001 s"
    ):
        run_frames(sim, 0.01, 4e-5)
    assert sim.time == 0.0  # refused before any step
    run_frames(sim, 0.001, 6e-5)  # 0.6 dt: one step per frame
    assert sim.time == pytest.approx(0.001)
    with pytest.raises(ConfigError, match=r"save_every = 0 must be an integer >= 1"):
        UsdWriter(tmp_path / "a.usdc", frame_rate=10.0, save_every=0)


def test_progress_bar_on_a_terminal_and_log_lines_elsewhere(monkeypatch, caplog):
    import logging

    import warpdem as wd
    from warpdem.runner import run_frames

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    mat = wd.Material(young=1e7, poisson=0.3, density=2500.0)
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 1.0]], 0.01, material=mat)
    sim = wd.Simulation(b.finalize("cpu"), dt=1e-4)
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    run_frames(sim, 0.05, 0.01)
    text = term.getvalue()
    assert "t / 0.05 s" in text and "t = 0.0500 s" in text and "steps/s" in text and "ETA" in text, text
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # not a terminal: log lines
    with caplog.at_level(logging.INFO, logger="warpdem"):
        run_frames(sim, 0.1, 0.01)
    assert any("t = 0.1000 / 0.1000 s" in r.getMessage() and "steps/s" in r.getMessage() for r in caplog.records)
