"""warpdem.paper_metrics (the figures behind the paper's P1-P4) against analytic constructions.

Every series here is built from a known formula (the table's motion, exponential pulses, a hand-made
matrix of beads outside), so each figure has an exact expected value; the tolerances are stated where
they are asserted.  Pure numpy, fast.
"""

import json
import math

import numpy as np
import pytest

from warpdem import paper_metrics as pm

A, F = 2.0, 5.0  # the paper's shaking: 200 gal at 5 Hz
W = 2.0 * math.pi * F
D = A / W**2  # the table's displacement amplitude [m]


def assert_plain(obj):
    """Only JSON's own Python types, no numpy scalars (np.float64 is a float subclass, so check the type
    exactly), and json.dumps must take it without NaN / inf."""

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                assert type(k) is str, k
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
        else:
            assert x is None or type(x) in (bool, int, float, str), (type(x), x)
            if type(x) is float:
                assert math.isfinite(x), x

    walk(obj)
    json.dumps(obj, allow_nan=False)


def displacement(t, phase=0.0):
    """The table's displacement about its mean for a(t) = A sin(w t + phase): d = -a / w^2."""
    return -D * np.sin(W * t + phase)


def side_history(dp, rng, noise=0.0):
    """p_ex of 6 cells: 0, 1 on the -x side, 2, 3 on the +x side, 4, 5 elsewhere; a common part on every
    cell (which the contrast must cancel) plus -x side = +dp/2, +x side = -dp/2, plus white noise."""
    m = dp.size
    common = 30.0 + 5.0 * np.linspace(0.0, 1.0, m)[:, None]
    p = np.repeat(common, 6, axis=1)
    p[:, 0:2] += 0.5 * dp[:, None]
    p[:, 2:4] -= 0.5 * dp[:, None]
    p += noise * rng.standard_normal(p.shape)
    minus = np.array([True, True, False, False, False, False])
    plus = np.array([False, False, True, True, False, False])
    return p, minus, plus


def wrapped_diff_deg(a, b):
    return (a - b + 180.0) % 360.0 - 180.0


# ------------------------------------------------------------------------------------------ side_cells


def grid_centers(shape=(5, 1, 5), h=0.010):
    i, j, k = np.indices(shape)
    return np.stack([(i + 0.5) * h, (j + 0.5) * h, (k + 0.5) * h], axis=-1).reshape(-1, 3)


def test_side_cells_on_a_small_grid():
    # 5 x 1 x 5 cells of 10 mm (centres at 5, 15, ..., 45 mm), container x in [15, 35] mm, y in
    # [0, 10] mm (the one cell layer), z in [2, 22] mm.  The face x = 15 mm lies in column i = 1 (centre
    # 15 mm; i = 0 and 2 are 10 mm away, more than half a cell), x = 35 mm in i = 3; in z only the
    # centres 5 and 15 mm lie in [2, 22] mm (k = 0, 1; k = 2's centre is 25 mm).  Flat row-major index
    # of (i, 0, k) in shape (5, 1, 5) is 5 i + k.  Exact.
    minus, plus = pm.side_cells(grid_centers(), 0.010, (0.015, 0.0, 0.002), (0.035, 0.010, 0.022))
    assert np.flatnonzero(minus).tolist() == [5, 6]
    assert np.flatnonzero(plus).tolist() == [15, 16]
    # a face on a cell boundary (x = 20 mm, between i = 1 and i = 2) takes both cells; exact
    minus, _ = pm.side_cells(grid_centers(), 0.010, (0.020, 0.0, 0.002), (0.035, 0.010, 0.022))
    assert np.flatnonzero(minus).tolist() == [5, 6, 10, 11]


def test_contrast_undefined_when_both_faces_share_a_cell():
    # container x in [12, 18] mm: both faces in column i = 1, no sides to compare
    c = grid_centers()
    minus, plus = pm.side_cells(c, 0.010, (0.012, 0.0, 0.002), (0.018, 0.010, 0.022))
    t = np.linspace(0.0, 0.1, 11)
    out = pm.contrast_vs_table(t, np.zeros((t.size, c.shape[0])), minus, plus, A, F, 0.0)
    assert "undefined" in out and out["cells_minus_x"] == out["cells_plus_x"] == [5, 6]
    assert_plain(out)


# ------------------------------------------------------------------------------------------ P1


@pytest.mark.parametrize("phase", [0.0, math.pi / 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("lag", [0.0, 0.010])
def test_contrast_follows_the_table_displacement(lag, sign, phase):
    # dp = K d(t - lag) with K = +-1e5 Pa/m (|K| D = 203 Pa) on 1 s at 0.1 ms, white noise of 2 Pa on
    # every cell (fixed seed)
    rng = np.random.default_rng(1)
    t = np.arange(10001) * 1e-4
    k = sign * 1e5
    dp = k * displacement(t - lag, phase)
    p, minus, plus = side_history(dp, rng, noise=2.0)
    out = pm.contrast_vs_table(t, p, minus, plus, A, F, phase, times=(0.05, 0.1, 2.0), return_series=True)
    assert_plain(out)
    # correlation with d: cos(w lag) for K > 0, -cos(w lag) for K < 0, to 0.01 (noise lowers it by ~1e-4);
    # with the acceleration exactly the opposite (a = -w^2 d)
    expect = sign * math.cos(W * lag)
    assert out["corr_with_displacement"] == pytest.approx(expect, abs=0.01)
    assert out["corr_with_acceleration"] == pytest.approx(-out["corr_with_displacement"], abs=1e-12)
    if lag == 0.0:
        assert sign * out["corr_with_displacement"] > 0.99
        assert abs(out["corr_with_velocity"]) < 0.05  # v is in quadrature with d
    # fundamental: amplitude |K| A / w^2 within 1 %, lead = -360 f lag (+180 for K < 0) within 1 deg
    assert out["fundamental_amplitude_Pa"] == pytest.approx(abs(k) * D, rel=0.01)
    lead = -360.0 * F * lag + (180.0 if sign < 0 else 0.0)
    assert abs(wrapped_diff_deg(out["phase_lead_deg"], lead)) < 1.0
    assert -180.0 < out["phase_lead_deg"] <= 180.0
    # parts along d and v: K d(t - lag) = K cos(w lag) d(t) - K D sin(w lag) v(t) / (A / w) (d' = v), so
    # P_d = K D cos(w lag), P_v = -K D sin(w lag), each within 1 % of |K| D
    assert out["fundamental_with_displacement_Pa"] == pytest.approx(k * D * math.cos(W * lag), abs=0.01 * abs(k) * D)
    assert out["fundamental_with_velocity_Pa"] == pytest.approx(-k * D * math.sin(W * lag), abs=0.01 * abs(k) * D)
    if sign > 0:
        assert out["lag_s"] == pytest.approx(lag, abs=1.0 / (360.0 * F))  # 1 deg of the period: 0.56 ms
    assert out["fit_r2"] > 0.99
    # rms of dp: |K| D / sqrt(2) within 1 % (0.998 s is not a whole number of periods)
    assert out["rms_difference_Pa"] == pytest.approx(abs(k) * D / math.sqrt(2.0), rel=0.01)
    # dp at the asked times: the construction within 5 Pa (noise of the mean of two cells, 1.4 Pa rms,
    # on each side); outside the record None
    for s in (0.05, 0.1):
        assert out["difference_at_Pa"][f"{s:.3f}"] == pytest.approx(k * float(displacement(s - lag, phase)), abs=5.0)
    assert out["difference_at_Pa"]["2.000"] is None
    assert len(out["dp"]) == t.size
    assert out["samples"] == int(np.sum(t > 0.002))
    assert out["cells_minus_x"] == [0, 1] and out["cells_plus_x"] == [2, 3]


def test_contrast_high_on_the_leading_side():
    # the docstring's convention in words: p_ex rises on the side the table is displaced toward (the
    # leading side), 100 Pa at the largest displacement, nothing on the other side.  Then (exact by
    # construction: dp = -100 Pa d / D) corr with d = -1, with a = +1, lead = 180 deg, P_d = -100 Pa.
    t = np.arange(10001) * 1e-4
    d = displacement(t)
    p = np.zeros((t.size, 2))
    p[:, 0] = 100.0 * np.clip(-d / D, 0.0, None)  # the -x side: high while d < 0
    p[:, 1] = 100.0 * np.clip(d / D, 0.0, None)  # the +x side: high while d > 0
    out = pm.contrast_vs_table(t, p, np.array([True, False]), np.array([False, True]), A, F, 0.0)
    assert_plain(out)
    assert out["corr_with_displacement"] == pytest.approx(-1.0, abs=1e-9)
    assert out["corr_with_acceleration"] == pytest.approx(1.0, abs=1e-9)
    assert abs(wrapped_diff_deg(out["phase_lead_deg"], 180.0)) < 1e-6
    assert out["fundamental_with_displacement_Pa"] == pytest.approx(-100.0, rel=1e-9)


def test_contrast_of_noise_alone_is_uncorrelated():
    # dp white noise, 10001 samples: the correlations' spread is 1 / sqrt(1e4) = 0.01, so < 0.1 is 10 sigma
    rng = np.random.default_rng(7)
    t = np.arange(10001) * 1e-4
    p, minus, plus = side_history(np.zeros(t.size), rng, noise=50.0)
    out = pm.contrast_vs_table(t, p, minus, plus, A, F, 0.0)
    assert_plain(out)
    for key in ("corr_with_displacement", "corr_with_velocity", "corr_with_acceleration"):
        assert abs(out[key]) < 0.1
    assert "dp" not in out


def test_contrast_constant_and_onset():
    # a constant dp: correlations and phase None; p_ex = 1000 Pa/s (t - 0.1 s) after 0.1 s in one cell
    # exceeds 100 Pa first at the first sample after 0.2 s (exact: the sample index is known)
    t = np.arange(1001) * 1e-3
    p = np.zeros((t.size, 6))
    p[:, 0:2] = 40.0
    p[:, 5] = 1000.0 * np.clip(t - 0.1, 0.0, None)
    minus = np.array([True, True, False, False, False, False])
    plus = np.array([False, False, True, True, False, False])
    out = pm.contrast_vs_table(t, p, minus, plus, A, F, 0.0)
    assert_plain(out)
    assert out["corr_with_displacement"] is None and out["corr_with_velocity"] is None
    assert out["corr_with_acceleration"] is None
    assert out["phase_lead_deg"] is None and out["fit_r2"] is None
    assert out["fundamental_amplitude_Pa"] == pytest.approx(0.0, abs=1e-9)
    assert out["rms_difference_Pa"] == pytest.approx(40.0, rel=1e-12)
    first = int(np.flatnonzero(1000.0 * (t - 0.1) > 100.0)[0])
    assert out["onset_time_s"] == t[first] and abs(out["onset_time_s"] - 0.201) < 1e-9
    out = pm.contrast_vs_table(t, p, minus, plus, A, F, 0.0, onset_threshold=1e4)
    assert out["onset_time_s"] is None
    assert_plain(out)


def test_contrast_with_nan_is_json_safe():
    # a blown-up run: non-finite p_ex gives None, never NaN
    t = np.arange(101) * 1e-3
    p = np.ones((t.size, 6))
    p[50:, 0] = np.nan
    minus = np.array([True, True, False, False, False, False])
    plus = np.array([False, False, True, True, False, False])
    out = pm.contrast_vs_table(t, p, minus, plus, A, F, 0.0, times=(0.07,), return_series=True)
    assert_plain(out)
    assert out["rms_difference_Pa"] is None and out["dp"][60] is None


# ------------------------------------------------------------------------------------------ P2


def broadband(t):
    """A contrast with several frequencies (so the correlation's peak over the lag is sharp) [Pa]."""
    return 200.0 * np.sin(W * t) + 60.0 * np.sin(2 * math.pi * 17 * t + 0.4) + 40.0 * np.sin(2 * math.pi * 97 * t + 1.1)


@pytest.mark.parametrize(("lag", "gain"), [(0.003, 2e-6), (-0.003, -2e-6)])
def test_flow_follows_the_contrast(lag, gain):
    # flow = g dp(t - lag) + noise (1 % of the flow's rms, fixed seed), 1 s at 0.2 ms
    rng = np.random.default_rng(3)
    t = np.arange(5001) * 2e-4
    dp = broadband(t)
    flow = gain * broadband(t - lag)
    flow = flow + 0.01 * np.std(flow) * rng.standard_normal(t.size)
    out = pm.flow_vs_contrast(t, dp, flow)
    assert_plain(out)
    assert out["lag_step_s"] == pytest.approx(2e-4, rel=1e-9)
    assert abs(out["best_lag_s"] - lag) <= 2e-4 + 1e-12  # within one sample
    assert abs(out["corr_at_best_lag"]) > 0.99
    assert out["corr_at_best_lag"] * gain > 0  # the gain's sign
    assert out["gain_at_best_lag_m_per_s_per_Pa"] == pytest.approx(gain, rel=0.02)
    # at zero lag the same sign, weaker (the 97 Hz part is 105 deg out of step)
    assert out["corr_flow_dp"] * gain > 0 and abs(out["corr_flow_dp"]) < abs(out["corr_at_best_lag"])


def test_flow_with_a_constant_contrast():
    t = np.arange(101) * 1e-3
    out = pm.flow_vs_contrast(t, np.full(t.size, 5.0), np.sin(t))
    assert_plain(out)
    assert out["corr_flow_dp"] is None and out["gain_m_per_s_per_Pa"] is None and out["best_lag_s"] is None


# ------------------------------------------------------------------------------------------ P3


TAU = 2e-3
DT = 1e-5
STARTS = (2000, 7000, 12000)  # sample indices of the pulses: 20, 70, 120 ms
PEAKS = (500.0, 800.0, -300.0)  # [Pa]


def pulse_train(n=12301):
    """Three pulses P exp(-(t - t_i) / tau), each starting on a sample; the record ends 3 ms after the
    last one starts (t_end = 0.123 s)."""
    t = np.arange(n) * DT
    s = np.zeros(n)
    for i, peak in zip(STARTS, PEAKS, strict=True):
        s[i:] += peak * np.exp(-(t[i:] - t[i]) / TAU)
    return t, s


def test_excursions_of_exponential_pulses():
    t, s = pulse_train()
    out = pm.excursions(t, s, threshold=50.0)
    assert_plain(out)
    assert out["count"] == 3
    # decay time tau within 1 % (linear interpolation between samples 0.5 % of tau apart)
    for d in out["decay_times_s"]:
        assert d == pytest.approx(TAU, rel=0.01)
    assert out["median_decay_s"] == pytest.approx(TAU, rel=0.01)
    # 3 excursions over the 0.123 s record (exact up to rounding)
    assert out["duration_s"] == pytest.approx(t[-1], rel=1e-12)
    assert out["per_second"] == pytest.approx(3 / t[-1], rel=1e-12)
    for e, i, peak in zip(out["peaks"], STARTS, PEAKS, strict=True):
        # the peak and the start on the pulse's first sample (exact); the end the last sample above the
        # threshold, tau ln(|P| / 50 Pa) after the start, within one sample (the last pulse is cut by the
        # record's end before it falls to 50 Pa)
        assert e["peak_s"] == t[i] and e["start_s"] == t[i] and e["peak"] == pytest.approx(peak, rel=1e-9)
        end = min(t[i] + TAU * math.log(abs(peak) / 50.0), t[-1])
        assert abs(e["end_s"] - end) <= DT + 1e-12
    # the last sample / the largest |signal| (the 800 Pa peak): -300 exp(-1.5) / 800, to 1e-9 relative
    assert out["final_over_peak"] == pytest.approx(-300.0 * math.exp(-(t[-1] - t[STARTS[2]]) / TAU) / 800.0, rel=1e-9)
    # skipping the first 50 ms drops the first pulse; 2 over 0.073 s (exact up to rounding)
    out = pm.excursions(t, s, threshold=50.0, skip=0.05)
    assert_plain(out)
    assert out["count"] == 2 and out["per_second"] == pytest.approx(2 / (t[-1] - 0.05), rel=1e-12)


def test_excursion_that_never_decays():
    # rises to 100 by 50 ms, then sinks linearly to 50 at the end: never below 100 / e = 36.8
    t = np.arange(1001) * 1e-4
    s = np.where(t < 0.05, 2000.0 * t, 100.0 - 1000.0 * (t - 0.05))
    out = pm.excursions(t, s, threshold=10.0)
    assert_plain(out)
    assert out["count"] == 1 and out["decay_times_s"] == [None] and out["median_decay_s"] is None
    assert out["peaks"][0]["peak_s"] == pytest.approx(0.05, abs=1e-12)
    assert out["final_over_peak"] == pytest.approx(0.5, rel=1e-9)  # exact up to rounding


def test_excursions_none_over_threshold():
    t = np.arange(11) * 1e-3
    out = pm.excursions(t, np.zeros(t.size), threshold=1.0)
    assert_plain(out)
    assert out["count"] == 0 and out["peaks"] == [] and out["final_over_peak"] is None
    assert out["per_second"] == 0.0


# ------------------------------------------------------------------------------------------ P4


def test_ejections_hand_made():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    o = np.zeros((5, 4), dtype=bool)
    o[2:, 1] = True  # bead 11: out from 0.2 s to the end
    o[[1, 4], 2] = True  # bead 12: out at 0.1 s, back at 0.2 s, out again at 0.4 s
    o[1:3, 3] = True  # bead 13: out at 0.1 s, back at 0.3 s; bead 10 never out
    out = pm.ejections(t, o, ids=np.array([10, 11, 12, 13]))
    assert_plain(out)
    # exact: per-frame counts 0, 2, 2, 1, 2
    assert out["count_ever"] == 3 and out["count_at_end"] == 2 and out["max_simultaneous"] == 2
    assert out["events"] == [
        {"bead": 12, "first_out_s": 0.1, "back_in_s": 0.2, "exits": 2, "out_at_end": True},
        {"bead": 13, "first_out_s": 0.1, "back_in_s": 0.3, "exits": 1, "out_at_end": False},
        {"bead": 11, "first_out_s": 0.2, "back_in_s": None, "exits": 1, "out_at_end": True},
    ]
    # default ids: the columns
    assert [e["bead"] for e in pm.ejections(t, o)["events"]] == [2, 3, 1]


def test_ejections_none():
    t = np.arange(4) * 0.1
    out = pm.ejections(t, np.zeros((4, 3), dtype=bool))
    assert_plain(out)
    assert out == {"count_ever": 0, "count_at_end": 0, "max_simultaneous": 0, "events": []}


def test_pearson():
    # exact cases: proportional, anti-proportional, constant
    x = np.arange(10.0)
    assert pm.pearson(x, 3 * x + 1) == pytest.approx(1.0, abs=1e-12)
    assert pm.pearson(x, -x) == pytest.approx(-1.0, abs=1e-12)
    assert pm.pearson(x, np.full(10, 0.1)) is None


def test_contrast_on_the_slab_grid_with_the_former_side_contrast_figures():
    """The checks the scene's former ``side_contrast`` had, on made-up histories of the slab's 5 x 1 x 5
    cells of 10 mm (cell (i, 0, k) is row 5 i + k) and the 20-mm container at x = 15..35 mm, z = 2..22 mm:
    over 1 s of a = A sin(2 pi 5 t), a difference dp = c sin(omega t) correlates with a by 1 and with the
    table's velocity about its mean, -(A / omega) cos(omega t), by 0; dp = -c cos(omega t) the other way
    round (1e-3: the 2-ms start left out breaks whole periods, ~1e-4); its rms is c / sqrt(2) (3e-3); a
    common level cancels; noise correlates with neither (1000 samples: |r| ~ 0.03, bound 0.15); a
    container narrower than a cell, or a run no longer than the 2 ms left out, has no figures."""
    h = 0.01
    centers = np.array([[(i + 0.5) * h, 0.00115, (k + 0.5) * h] for i in range(5) for k in range(5)])
    lo, hi = (0.015, 0.0, 0.002), (0.035, 0.0023, 0.022)
    t = np.arange(1001) * 1e-3
    omega = 2 * np.pi * 5.0
    rng = np.random.default_rng(7)
    minus, plus = pm.side_cells(centers, h, lo, hi)
    for signal, key, other in (
        (np.sin(omega * t), "corr_with_acceleration", "corr_with_velocity"),
        (-np.cos(omega * t), "corr_with_velocity", "corr_with_acceleration"),
    ):
        p = rng.normal(0.0, 1e-3, (t.size, 25)) + 100.0
        p[:, [5, 6]] += 30.0 * signal[:, None]
        r = pm.contrast_vs_table(t, p, minus, plus, 2.0, 5.0, 0.0, times=(0.05,))
        assert r["cells_minus_x"] == [5, 6] and r["cells_plus_x"] == [15, 16]
        assert abs(r[key] - 1.0) < 1e-3 and abs(r[other]) < 1e-3, r
        assert r["rms_difference_Pa"] == pytest.approx(30.0 / np.sqrt(2.0), rel=3e-3)
        assert r["difference_at_Pa"]["0.050"] == pytest.approx(30.0 * signal[50], abs=1e-2)
    p = rng.normal(0.0, 1.0, (t.size, 25))
    r = pm.contrast_vs_table(t, p, minus, plus, 2.0, 5.0, 0.0)
    assert abs(r["corr_with_acceleration"]) < 0.15 and abs(r["corr_with_velocity"]) < 0.15
    narrow = pm.side_cells(centers, h, (0.012, 0.0, 0.002), (0.018, 0.0023, 0.022))
    r = pm.contrast_vs_table(t, p, *narrow, 2.0, 5.0, 0.0)
    assert r["cells_minus_x"] == r["cells_plus_x"] == [5, 6] and "undefined" in r
    assert "corr_with_acceleration" not in r
    r = pm.contrast_vs_table(t[:3], p[:3], minus, plus, 2.0, 5.0, 0.0)
    assert "undefined" in r and "corr_with_acceleration" not in r
