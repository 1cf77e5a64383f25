"""Smoke runs of the pore-pressure scenes: every output named in their docstrings is written and sane.
(The physics is verified in test_pore_pressure.py; these check the scenes' plumbing end to end.)"""

import json

import numpy as np
import pytest
from pxr import Usd

import warpdem as wd
from warpdem.scenes import deposit, liquefaction_column, seed_shaking, seed_shaking_3d


@pytest.mark.parametrize("module", [seed_shaking, seed_shaking_3d])
def test_seed_shaking_smoke(tmp_path, monkeypatch, module):
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    p = module.Params(
        particle_count=12, max_duration=0.02, settle_speed=1.0, duration=0.004, figure_times=(0.002, 0.003, 0.004)
    )
    out = tmp_path / "run"
    out.mkdir()
    summary = module.run(p, out, "cpu", quiet=True)
    json.dumps(summary)  # serialisable
    assert summary["steps"] == 4000 and summary["particles"] == 12
    assert summary["step_kernel"] == "graph"  # auto on the CPU
    assert summary["hsmac"]["not_converged"] == 0 and summary["hsmac"]["nonfinite"] == 0
    claims = summary["paper"]
    assert claims["P1_contrast"]["cells_minus_x"] and claims["P1_contrast"]["cells_plus_x"]
    assert claims["P4_ejections"]["count_ever"] == summary["max_outside"] == 0
    for name in (
        "history.csv",
        "cells.npz",
        "snapshots.npz",
        "history.png",
        "shaking.usdc",
        "fig1_t0.002.png",
        "fig2_t0.004.png",
    ):
        assert (out / name).stat().st_size > 0, name
    cells = np.load(out / "cells.npz")
    assert cells["p_ex"].shape == (5, len(cells["centers"]))  # frames 0..4
    assert np.all(np.isfinite(cells["p_ex"]))
    assert np.all((cells["porosity"] > 0.1) & (cells["porosity"] <= 1.0))
    stage = Usd.Stage.Open(str(out / "shaking.usdc"))
    assert stage.GetPrimAtPath("/World/fluid") and stage.GetEndTimeCode() == 4.0
    # the cached packing is reused by a second run (no new deposition folder)
    out2 = tmp_path / "run2"
    out2.mkdir()
    module.run(p, out2, "cpu", quiet=True)
    assert not (out2 / "deposit").exists()


def test_a_resumed_shaking_run_keeps_the_frames_before_its_checkpoint(tmp_path, monkeypatch):
    """Stopped at 2 ms and resumed to 4 ms, the run's cells.npz, snapshots.npz and history.csv must
    equal those of one uninterrupted 4-ms run, bit for bit (CPU): the per-frame cell fields and the
    figure snapshots taken before the checkpoint travel in it (runner.FrameRecord)."""
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    kw = dict(particle_count=12, max_duration=0.02, settle_speed=1.0)
    runs = {}
    for name in ("full", "part"):
        runs[name] = tmp_path / name
        runs[name].mkdir()
    seed_shaking.run(
        seed_shaking.Params(duration=0.004, figure_times=(0.001, 0.002, 0.004), **kw), runs["full"], "cpu", True
    )
    first = seed_shaking.Params(duration=0.002, figure_times=(0.001, 0.002, 0.002), **kw)
    seed_shaking.run(first, runs["part"], "cpu", quiet=True)
    rest = seed_shaking.Params(duration=0.004, figure_times=(0.001, 0.002, 0.004), **kw)
    seed_shaking.run(rest, runs["part"], "cpu", quiet=True, resume=runs["part"] / "checkpoint.npz")
    for file in ("cells.npz", "snapshots.npz"):
        a, b = np.load(runs["full"] / file), np.load(runs["part"] / file)
        assert sorted(a.keys()) == sorted(b.keys()), file
        for key in a.keys():
            assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), (file, key)
    assert np.load(runs["part"] / "cells.npz")["p_ex"].shape[0] == 5  # frames 0..4
    assert (runs["full"] / "history.csv").read_text() == (runs["part"] / "history.csv").read_text()


def small_column(**overrides) -> liquefaction_column.Params:
    """300 beads, a 0.01-s minimum settle, 5 ms of shaking with the fluid every 5 steps (CPU-sized)."""
    kw = dict(particle_count=300, settle_time=0.01, duration=0.005, fluid_substeps=5, frame_interval=2.5e-3)
    return liquefaction_column.Params(**{**kw, **overrides})


def test_liquefaction_column_smoke(tmp_path):
    """A short run end to end; settle_speed = 10 m/s lets it shake after the 0.01-s minimum (the beads
    are still falling: a smoke test, not a deposit)."""
    p = small_column(settle_speed=10.0)
    summary = liquefaction_column.run(p, tmp_path, "cpu", quiet=True)
    assert summary["particles"] == 300 and summary["surface_height_m"] > 0.0
    h = np.genfromtxt(tmp_path / "history.csv", delimiter=",", names=True)
    assert len(h) == 3 and (tmp_path / "column.png").exists()


def test_liquefaction_column_refuses_to_shake_a_deposit_not_at_rest(tmp_path):
    """Beads still falling after max_settle_time: an error naming the parameters, not a shaken suspension."""
    p = small_column(max_settle_time=0.01)
    with pytest.raises(wd.SimulationError, match="max_settle_time = 0.01 s.*settle_speed = 0.01 m/s"):
        liquefaction_column.run(p, tmp_path, "cpu", quiet=True)


def test_a_cached_packing_is_keyed_on_the_code_that_made_it(tmp_path):
    """The packing cache key carries a digest of the sources: a packing deposited by other code
    (here: one changed byte in one file) is not reused.  Found the hard way: a packing cached by a
    morning's code, reused in the evening, ended the 1-s seed case at 296 kPa where a fresh one
    gave 4.9 kPa (docs/notes/results.md)."""
    from warpdem.scene import source_digest
    from warpdem.scenes import deposit

    code = tmp_path / "pkg"
    (code / "sub").mkdir(parents=True)
    (code / "a.py").write_text("x = 1\n")
    (code / "sub" / "b.py").write_text("y = 2\n")
    first = source_digest([code])
    assert source_digest([code]) == first  # deterministic
    (code / "sub" / "b.py").write_text("y = 3\n")
    assert source_digest([code]) != first
    (code / "sub" / "b.py").write_text("y = 2\n")
    (code / "c.txt").write_text("not code")
    assert source_digest([code]) == first  # only the Python sources count
    assert deposit.packing_key(deposit.Params())["code"] == source_digest()


def test_kinematic_shaking_keeps_the_container_in_the_tank(tmp_path, monkeypatch):
    """Kinematic shaking moves the container inside the fixed tank.  A table starting from rest with the
    paper's a(t) = A sin(2 pi f t) drifts at A/(2 pi f) = 6.4 cm/s: its outer wall, 13 mm from the tank's
    side wall, would reach it at t = 0.23 s, so the 1-s run is refused before any deposition, naming
    ``phase`` (it used to fail at 0.29 s with a 2-radius overlap).  With phase = pi/2 the container
    follows X(t) = (A/w^2)(1 - cos w t), checked against the fixed particles' positions after 4 ms
    (analytic, within the first-order bound dt max|V| of the position update, 0.4 % of X here); in the
    table frame the phase enters the body acceleration -a(0)."""
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    with pytest.raises(wd.ConfigError, match=r"phase = 0 rad.*side wall \(13\.0 mm away\) at t = 0\.230 s"):
        seed_shaking.Params(shaking="kinematic", phase=0.0).validate()
    seed_shaking.Params(shaking="kinematic", duration=0.2).validate()  # 12.7 mm of drift: still inside
    # the displacement formula against a double integral of a(t) (trapezoids, 2e5 intervals)
    t = np.linspace(0.0, 1.0, 200_001)
    a = 2.0 * np.sin(2 * np.pi * 5.0 * t + 0.3)
    v = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * np.diff(t))])
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    assert np.abs(wd.Sinusoid(2.0, 5.0, phase=0.3).displacement(t)[:, 0] - x).max() < 1e-9

    p = seed_shaking.Params(
        particle_count=12, max_duration=0.02, settle_speed=1.0, duration=1.0, shaking="kinematic", phase=np.pi / 2
    )
    p.validate()
    data, _ = seed_shaking.settled_packing(p, tmp_path, "cpu", quiet=True)
    sim, _table = seed_shaking.shaking_simulation(p, data, "cpu")
    fixed = sim.model.host.fixed != 0
    x0 = sim.state().x[fixed]
    sim.step(4000)
    moved = sim.state().x[fixed] - x0
    expected = wd.Sinusoid(2.0, 5.0, phase=np.pi / 2).displacement(sim.time)[0]  # 16.0 um
    assert expected == pytest.approx(2.0 / (2 * np.pi * 5.0) ** 2 * (1 - np.cos(2 * np.pi * 5.0 * 0.004)))
    # x += dt V per step is a rectangle rule of the table velocity: first order, within dt max|V| = 64 nm
    assert np.abs(moved[:, 0] - expected).max() < sim.dt * 2.0 / (2 * np.pi * 5.0)
    assert np.abs(moved[:, 1:]).max() < 1e-12

    frame = seed_shaking.Params(particle_count=12, max_duration=0.02, settle_speed=1.0, phase=np.pi / 2)
    sim, _table = seed_shaking.shaking_simulation(frame, data, "cpu")
    assert sim.clock.body_acceleration.numpy()[0] == pytest.approx([-2.0, 0.0, 0.0], abs=1e-6)


def test_kinematic_shaking_counts_particles_against_the_moving_container(tmp_path, monkeypatch):
    """With kinematic shaking the container moves 4 mm in 0.1 s and carries its beads: the count of
    particles outside follows it (none), where a count against its starting box finds some (the beads
    near its +x wall are then beyond that box's wall)."""
    monkeypatch.setenv("WARPDEM_CACHE", str(tmp_path / "cache"))
    p = seed_shaking.Params(
        particle_count=12, max_duration=0.02, settle_speed=1.0, duration=0.1, shaking="kinematic", phase=np.pi / 2
    )
    data, _ = seed_shaking.settled_packing(p, tmp_path, "cpu", quiet=True)
    sim, _table = seed_shaking.shaking_simulation(p, data, "cpu")
    sim.step(100_000)
    x = sim.state().x[sim.model.host.fixed == 0]
    lo, hi = deposit.container_geometry(seed_shaking.deposit_params(p))
    assert wd.Sinusoid(2.0, 5.0, phase=np.pi / 2).displacement(sim.time)[0] == pytest.approx(4.05e-3, rel=1e-3)
    assert seed_shaking.outside_container(x, lo, hi).sum() >= 1
    assert not seed_shaking.outside_beads(p, sim.time, x, lo, hi).any()
