"""Smoke runs of the pore-pressure scenes: every output named in their docstrings is written and sane.
(The physics is verified in test_pore_pressure.py; these check the scenes' plumbing end to end.)"""

import json

import numpy as np
import pytest
from pxr import Usd

import warpdem as wd
from warpdem.scenes import liquefaction_column, seed_shaking, seed_shaking_3d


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
    gave 4.9 kPa (benchmarks/RESULTS.md)."""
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
