"""The numbers behind the seed paper's four phenomena of the shaken saturated packing, from recorded histories.

The paper's container of beads in water, shaken horizontally with a table acceleration
a(t) = A sin(2 pi f t + phase) along +x, shows (P1) an excess pore water pressure p_ex that is higher on
one side of the container in step with the shaking, (P2) a horizontal flow of the pore water that goes
with that contrast, (P3) excursions of p_ex that rise and die away, and (P4) beads thrown out of the
container.  Each function here takes the histories a run records (numpy arrays in SI units: time [s],
p_ex per frame and fluid cell [Pa], fluid velocity [m/s], which beads are outside) and returns the
figures that show, or fail to show, one of them, as plain dicts of floats, ints, lists and None that
``json.dumps`` writes as they are (a figure that cannot be formed, a correlation with a constant series
for one, is None, never NaN).  Pure numpy: no Warp, no device.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["contrast_vs_table", "ejections", "excursions", "flow_vs_contrast", "pearson", "side_cells"]


# --------------------------------------------------------------------------------------------- helpers


def _num(x) -> float | None:
    """A finite number as a Python float, anything else (NaN, inf, None) as None (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _plain(v):
    """A numpy scalar as the Python value it holds (ids as int / str for JSON)."""
    return v.item() if isinstance(v, np.generic) else v


def pearson(x, y) -> float | None:
    """Pearson correlation of two equal-length series: both centred, the sum of products divided by the
    square root of the product of the sums of squares; None if either series is constant (or empty, or the
    result is not finite)."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"pearson: series of different lengths {x.size} and {y.size}")
    if x.size < 2 or x.max() == x.min() or y.max() == y.min():
        # a constant series: its centred values would be rounding noise, not a zero
        return None
    x, y = x - x.mean(), y - y.mean()
    den = math.sqrt(float(np.sum(x * x)) * float(np.sum(y * y)))
    if not (den > 0.0 and math.isfinite(den)):
        return None
    r = _num(np.sum(x * y) / den)
    return None if r is None else min(1.0, max(-1.0, r))


def _wrap_deg(angle: float) -> float:
    """An angle [deg] wrapped to (-180, 180]."""
    a = math.fmod(angle, 360.0)
    if a <= -180.0:
        a += 360.0
    elif a > 180.0:
        a -= 360.0
    return a


def _time(time, name: str) -> np.ndarray:
    t = np.asarray(time, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{name}: time must be 1-D, got shape {t.shape}")
    return t


def _rms(x) -> float | None:
    x = np.asarray(x, dtype=float)
    return _num(np.sqrt(np.mean(x * x))) if x.size else None


# --------------------------------------------------------------------------------------------- P1


def side_cells(centers, cell_size, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The fluid cells on the container's -x side and on its +x side.

    The -x side is the cells that hold the container's inner face x = lo[0] (|x_centre - lo[0]| <= half
    the cell width, so a face on a cell boundary takes the cells on both sides of it), the +x side those
    that hold x = hi[0]; in both cases only cells whose centre lies within the container's y and z range
    [lo[1], hi[1]] x [lo[2], hi[2]] (1e-9 m tolerance).  The container is taken where it stands at rest.
    ``centers`` (n, 3) cell centres [m], ``cell_size`` the cells' width along x [m], ``lo`` / ``hi`` the
    container's inner box corners [m].  Returns two (n,) bool masks (minus_x, plus_x); they may be empty
    or overlap for a container narrower than a cell (``contrast_vs_table`` then says so)."""
    c = np.asarray(centers, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"side_cells: centers must have shape (n, 3), got {c.shape}")
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    tol, half = 1e-9, 0.5 * float(cell_size)
    inside = np.all((c[:, 1:] >= lo[1:] - tol) & (c[:, 1:] <= hi[1:] + tol), axis=1)
    minus = inside & (np.abs(c[:, 0] - lo[0]) <= half + tol)
    plus = inside & (np.abs(c[:, 0] - hi[0]) <= half + tol)
    return minus, plus


def _harmonic_fit(t: np.ndarray, y: np.ndarray, omega: float):
    """Least squares y ~ c0 + c1 cos(omega t) + c2 sin(omega t); (c0, c1, c2, r2) or None when the
    three columns are not independent (fewer than 3 distinct phases); a constant y gives
    (y, 0, 0, None).  r2 = 1 - SS_res / SS_tot."""
    if t.size < 3:
        return None
    if y.max() == y.min():
        # a constant: no component at any frequency (a fit would leave rounding noise with a phase)
        return float(y[0]), 0.0, 0.0, None
    m = np.column_stack([np.ones_like(t), np.cos(omega * t), np.sin(omega * t)])
    coef, _res, rank, _sv = np.linalg.lstsq(m, y, rcond=None)
    if rank < 3 or not np.all(np.isfinite(coef)):
        return None
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    ss_res = float(np.sum((y - m @ coef) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0.0 else None
    return float(coef[0]), float(coef[1]), float(coef[2]), _num(r2)


def contrast_vs_table(
    time,
    p_ex,
    minus,
    plus,
    amplitude: float,
    frequency: float,
    phase: float,
    skip: float = 0.002,
    times: Sequence[float] = (),
    *,
    onset_threshold: float = 100.0,
    return_series: bool = False,
) -> dict:
    """P1: is p_ex higher on one side of the container in step with the shaking?

    Series.  dp(t) = mean p_ex over the ``minus`` cells (the -x side) - mean over the ``plus`` cells (the
    +x side) [Pa].  The table's acceleration along +x is a(t) = A sin(w t + phase), w = 2 pi f; its
    velocity about its mean, the integral of a less its mean over whole periods, is
    v(t) = -(A / w) cos(w t + phase); its displacement about its mean is d(t) = -(A / w^2) sin(w t + phase)
    = -a(t) / w^2 (all three positive toward +x).  These periodic forms are used as they are: a table
    started from rest with phase != pi/2 also drifts at (A / w) cos(phase) (``Sinusoid.displacement``),
    and that drift is no part of d(t) here.

    Sign conventions (read them with "the leading side" = the side of the container toward which the
    table is displaced at that moment, "the trailing side" = the other one):

    * ``corr_with_displacement`` > 0: dp > 0 (p_ex higher on the -x side) while d > 0 (table displaced
      toward +x), i.e. p_ex higher on the TRAILING side at the largest displacements; < 0: higher on
      the LEADING side (the -x side while the table is displaced toward -x).
    * ``corr_with_acceleration`` = -``corr_with_displacement`` exactly (a = -w^2 d): > 0 means p_ex is
      higher on the -x side while the table accelerates toward +x, i.e. on the side whose wall pushes
      into the soil, which at the largest displacements is the leading side.
    * ``corr_with_velocity`` > 0: p_ex higher on the -x side while the table moves toward +x, i.e. on
      the side the table moves away from (trailing in the direction of motion), a quarter period away
      from the largest displacements.

    Fundamental.  The least-squares fit dp ~ c0 + c1 cos(w t) + c2 sin(w t) over t > skip gives dp's
    component at the shaking frequency, R sin(w t + psi) with R = ``fundamental_amplitude_Pa``
    = sqrt(c1^2 + c2^2).  Writing d(t) = D sin(w t + psi_d) (D = A / w^2 > 0 for A > 0),
    ``phase_lead_deg`` = psi - psi_d wrapped to (-180, 180]: the angle by which dp's fundamental LEADS the
    table's displacement.  So dp = K d(t - lag) with K > 0 gives phase_lead_deg = -360 f lag (a dp that
    follows the displacement by lag has a negative lead), and K < 0 adds 180 deg.  0 deg: dp's fundamental
    is highest (-x side most above the +x side) exactly when the table is displaced furthest toward +x
    (p_ex high on the trailing side); +-180 deg: the -x side is highest when the table is furthest toward
    -x (p_ex high on the leading side); +90 deg: dp peaks a quarter period before the displacement toward
    +x peaks, i.e. when the table moves fastest toward +x.  ``lag_s`` = -phase_lead_deg / (360 f), the
    same angle as a delay of dp's fundamental behind d(t), in [-1/(2f), 1/(2f)).  The fundamental split
    into its parts along the two table shapes, dp_1(t) = P_d d(t) / D + P_v v(t) / (A / w):
    ``fundamental_with_displacement_Pa`` P_d = R cos(lead) (< 0: higher on the leading side at the
    largest displacements) and ``fundamental_with_velocity_Pa`` P_v = R sin(lead) (> 0: higher on the -x
    side while the table moves toward +x).  ``fit_r2`` is the share of dp's variance (t > skip) that the
    fit explains; ``fundamental_offset_Pa`` is c0.

    Also returned: ``rms_difference_Pa`` (rms of dp), ``rms_p_ex_sides_Pa`` (rms of p_ex over the cells
    of both sides), ``rms_p_ex_minus_x_Pa`` / ``rms_p_ex_plus_x_Pa`` (each side's cells), all over
    t > skip; ``difference_at_Pa``: dp at each of ``times`` by linear interpolation, keyed "%.3f" (None
    for a time outside the record); ``onset_time_s``: the first recorded time at which |p_ex| of any cell
    (all of ``p_ex``'s columns, whole record) exceeds ``onset_threshold`` [Pa] (None if it never does);
    ``cells_minus_x`` / ``cells_plus_x`` (the cells' indices); ``samples`` (frames with t > skip); and,
    with ``return_series``, ``dp`` (the whole record, one value per frame [Pa]).  The first ``skip``
    seconds (p_ex still zero) are left out of the correlations, the fit and the rms.  A correlation
    with a constant series is None (so a constant dp gives None for all three), and so is any figure
    that cannot be formed.  Side masks that are empty or share a cell, or no frame after ``skip``, give
    the cells and ``undefined`` (why) instead of the figures, not an error.

    ``time`` (m,) [s]; ``p_ex`` (m, n) [Pa]; ``minus`` / ``plus`` (n,) bool (``side_cells``);
    ``amplitude`` A [m/s^2], ``frequency`` f [Hz] > 0, ``phase`` [rad] of the table's acceleration."""
    t = _time(time, "contrast_vs_table")
    p = np.asarray(p_ex, dtype=float)
    if p.ndim != 2 or p.shape[0] != t.size:
        raise ValueError(f"contrast_vs_table: p_ex must have shape ({t.size}, n), got {p.shape}")
    minus, plus = np.asarray(minus, dtype=bool), np.asarray(plus, dtype=bool)
    if minus.shape != (p.shape[1],) or plus.shape != (p.shape[1],):
        raise ValueError(
            f"contrast_vs_table: minus / plus must have shape ({p.shape[1]},), got {minus.shape} / {plus.shape}"
        )
    if not float(frequency) > 0.0:
        raise ValueError(f"contrast_vs_table: frequency = {frequency!r} must be > 0")
    cells = {
        "cells_minus_x": [int(k) for k in np.flatnonzero(minus)],
        "cells_plus_x": [int(k) for k in np.flatnonzero(plus)],
    }
    if not minus.any() or not plus.any() or (minus & plus).any():
        return {**cells, "undefined": "the container's -x and +x faces do not lie in distinct cells"}
    keep = t > skip
    if not keep.any():
        return {**cells, "undefined": f"no frame after the first {skip:g} s that are left out"}

    f, amp, phi = float(frequency), float(amplitude), float(phase)
    w = 2.0 * math.pi * f
    dp = p[:, minus].mean(axis=1) - p[:, plus].mean(axis=1)
    tk, dk = t[keep], dp[keep]
    a = amp * np.sin(w * tk + phi)
    v = -(amp / w) * np.cos(w * tk + phi)
    d = -(amp / w**2) * np.sin(w * tk + phi)

    fit = _harmonic_fit(tk, dk, w) if np.all(np.isfinite(dk)) else None
    fund = dict.fromkeys(
        (
            "fundamental_amplitude_Pa",
            "fundamental_offset_Pa",
            "phase_lead_deg",
            "lag_s",
            "fundamental_with_displacement_Pa",
            "fundamental_with_velocity_Pa",
            "fit_r2",
        )
    )
    if fit is not None:
        c0, c1, c2, r2 = fit
        big = math.hypot(c1, c2)
        fund.update(fundamental_amplitude_Pa=_num(big), fundamental_offset_Pa=_num(c0), fit_r2=r2)
        if big > 0.0 and amp != 0.0:
            # x1 cos(wt) + x2 sin(wt) = R sin(wt + psi), psi = atan2(x1, x2); d(t) = -(A/w^2) sin(wt + phi)
            psi = math.atan2(c1, c2)
            psi_d = math.atan2(-amp * math.sin(phi), -amp * math.cos(phi))
            lead = _wrap_deg(math.degrees(psi - psi_d))
            rad = math.radians(lead)
            fund.update(
                phase_lead_deg=lead,
                lag_s=-lead / (360.0 * f),
                fundamental_with_displacement_Pa=_num(big * math.cos(rad)),
                fundamental_with_velocity_Pa=_num(big * math.sin(rad)),
            )

    over = np.flatnonzero(np.any(np.abs(p) > float(onset_threshold), axis=1))
    sides = p[keep][:, minus | plus]
    out = {
        **cells,
        "samples": int(keep.sum()),
        "skip_s": float(skip),
        "corr_with_acceleration": pearson(dk, a),
        "corr_with_velocity": pearson(dk, v),
        "corr_with_displacement": pearson(dk, d),
        **fund,
        "rms_difference_Pa": _rms(dk),
        "rms_p_ex_sides_Pa": _rms(sides),
        "rms_p_ex_minus_x_Pa": _rms(p[keep][:, minus]),
        "rms_p_ex_plus_x_Pa": _rms(p[keep][:, plus]),
        "difference_at_Pa": {
            f"{s:.3f}": (_num(np.interp(s, t, dp)) if t[0] <= s <= t[-1] else None) for s in map(float, times)
        },
        "onset_threshold_Pa": float(onset_threshold),
        "onset_time_s": float(t[over[0]]) if over.size else None,
    }
    if return_series:
        out["dp"] = [_num(x) for x in dp]
    return out


# --------------------------------------------------------------------------------------------- P2


def _lagged(t: np.ndarray, x: np.ndarray, y: np.ndarray, lag: float, skip: float):
    """x(t) and y(t - lag) on the frames where t > skip and t - lag lies within (skip, t_end] of the
    record (y by linear interpolation)."""
    ts = t - lag
    use = (t > skip) & (ts > skip) & (ts >= t[0]) & (ts <= t[-1])
    return x[use], np.interp(ts[use], t, y)


def _slope(x: np.ndarray, y: np.ndarray) -> float | None:
    """Least-squares slope of y ~ b + g x; None for a constant x."""
    if x.size < 2 or x.max() == x.min():
        return None
    xc = x - x.mean()
    return _num(np.sum(xc * (y - y.mean())) / np.sum(xc * xc))


def flow_vs_contrast(time, dp, flow, skip: float = 0.002, *, max_lag: float = 0.02) -> dict:
    """P2: does the pore water flow with the side contrast of p_ex?

    ``dp`` (m,) [Pa]: p_ex on the container's -x side less that on its +x side (``contrast_vs_table``'s
    series); ``flow`` (m,) [m/s]: the horizontal fluid flow through the container, > 0 toward +x;
    ``time`` (m,) [s].  Over t > skip:

    * ``corr_flow_dp``: the Pearson correlation of flow with dp.  > 0: the water flows toward +x while
      the -x side is high, i.e. from the high side toward the low side (down the pressure difference,
      as Darcy's law has it); < 0: toward the high side.
    * ``gain_m_per_s_per_Pa``: the least-squares slope g of flow ~ b + g dp [m/s/Pa] (None for a constant
      dp).
    * ``best_lag_s``: the lag tau in [-max_lag, max_lag], on a grid of ``lag_step_s`` (the median frame
      interval), at which |corr(flow(t), dp(t - tau))| is largest (dp interpolated linearly; only frames
      with both t and t - tau after ``skip`` and within the record); tau > 0: the flow follows dp by
      tau.  ``corr_at_best_lag`` (signed) and ``gain_at_best_lag_m_per_s_per_Pa`` are the correlation
      and the slope at that lag.

    Figures that cannot be formed (a constant series, fewer than 3 frames) are None."""
    t = _time(time, "flow_vs_contrast")
    x = np.asarray(dp, dtype=float)
    y = np.asarray(flow, dtype=float)
    if x.shape != t.shape or y.shape != t.shape:
        raise ValueError(f"flow_vs_contrast: dp {x.shape} and flow {y.shape} must have the time's shape {t.shape}")
    keep = t > skip
    out = {
        "samples": int(keep.sum()),
        "skip_s": float(skip),
        "corr_flow_dp": None,
        "gain_m_per_s_per_Pa": None,
        "best_lag_s": None,
        "corr_at_best_lag": None,
        "gain_at_best_lag_m_per_s_per_Pa": None,
        "lag_step_s": None,
        "max_lag_s": float(max_lag),
    }
    if keep.sum() < 3:
        return out
    out["corr_flow_dp"] = pearson(y[keep], x[keep])
    out["gain_m_per_s_per_Pa"] = _slope(x[keep], y[keep])
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if not step > 0.0:
        return out
    out["lag_step_s"] = step
    n = int(math.floor(abs(float(max_lag)) / step + 1e-9))
    best = None
    for k in range(-n, n + 1):
        yk, xk = _lagged(t, y, x, k * step, skip)
        if yk.size < 3:
            continue
        r = pearson(yk, xk)
        # ties go to the smaller |lag| (k = 0 first, then the nearest)
        if r is not None and (best is None or abs(r) > abs(best[1]) or (abs(r) == abs(best[1]) and abs(k) < best[0])):
            best = (abs(k), r, k, xk, yk)
    if best is not None:
        _, r, k, xk, yk = best
        out.update(best_lag_s=k * step, corr_at_best_lag=r, gain_at_best_lag_m_per_s_per_Pa=_slope(xk, yk))
    return out


# --------------------------------------------------------------------------------------------- P3


def excursions(time, signal, threshold: float, skip: float = 0.0) -> dict:
    """P3: the excursions of a signal (p_ex of a cell, or dp) beyond +-threshold and how fast they die away.

    Over the frames with t >= skip, an excursion is a run of consecutive frames with |signal| > threshold.
    Each has (in ``peaks``, in time order): ``start_s`` / ``end_s`` (its first and last frame's times),
    ``peak_s`` and ``peak`` (the frame of the largest |signal| in it and the signal there, signed), and
    ``decay_s``: the time from the peak until |signal| first falls below |peak| / e (searched to the end
    of the record, the crossing placed by linear interpolation between the two frames around it; None if
    it never falls that low), so that p = P exp(-(t - t0) / tau) sampled finely gives tau.
    Returned: ``count``; ``per_second`` = count / (t_end - max(skip, t_0)) (None for a zero duration);
    ``decay_times_s`` (one per excursion, None where it never decays); ``median_decay_s`` (over those
    that do; None if none); ``peaks``; ``final_over_peak`` = the last frame's signal / the signal at the
    largest |signal| of the frames after skip (signed; None if that is 0); ``threshold``, ``duration_s``.
    ``time`` (m,) [s], ``signal`` (m,), ``threshold`` >= 0 in the signal's unit."""
    t = _time(time, "excursions")
    s = np.asarray(signal, dtype=float)
    if s.shape != t.shape:
        raise ValueError(f"excursions: signal {s.shape} must have the time's shape {t.shape}")
    thr = float(threshold)
    if not thr >= 0.0:
        raise ValueError(f"excursions: threshold = {threshold!r} must be >= 0")
    idx = np.flatnonzero(t >= skip)
    out = {
        "count": 0,
        "per_second": None,
        "decay_times_s": [],
        "median_decay_s": None,
        "peaks": [],
        "final_over_peak": None,
        "threshold": thr,
        "duration_s": None,
    }
    if idx.size == 0:
        return out
    i0 = int(idx[0])
    duration = float(t[-1] - max(float(skip), float(t[i0])))
    out["duration_s"] = _num(duration)
    mag = np.abs(s)
    over = np.zeros(t.size, dtype=bool)
    over[i0:] = mag[i0:] > thr
    # runs of True: rising edges (start) and falling edges (one past the end)
    edge = np.diff(np.concatenate([[0], over.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)
    peaks, decays = [], []
    for a, b in zip(starts, stops, strict=True):
        ip = int(a + np.argmax(mag[a:b]))
        level = mag[ip] / math.e
        below = np.flatnonzero(mag[ip + 1 :] < level)
        decay = None
        if below.size:
            j = ip + 1 + int(below[0])
            # the signed signal is linear between frames j-1 and j; it crosses +-level (the sign of
            # frame j-1, where |signal| >= level) at the fraction q of that interval
            target = math.copysign(level, s[j - 1])
            q = (s[j - 1] - target) / (s[j - 1] - s[j])
            decay = _num(t[j - 1] + q * (t[j] - t[j - 1]) - t[ip])
        decays.append(decay)
        peaks.append(
            {
                "start_s": float(t[a]),
                "end_s": float(t[b - 1]),
                "peak_s": float(t[ip]),
                "peak": _num(s[ip]),
                "decay_s": decay,
            }
        )
    done = [x for x in decays if x is not None]
    ibig = i0 + int(np.argmax(mag[i0:]))
    out.update(
        count=len(peaks),
        per_second=_num(len(peaks) / duration) if duration > 0.0 else None,
        decay_times_s=decays,
        median_decay_s=_num(np.median(done)) if done else None,
        peaks=peaks,
        final_over_peak=_num(s[-1] / s[ibig]) if s[ibig] != 0.0 else None,
    )
    return out


# --------------------------------------------------------------------------------------------- P4


def ejections(time, outside, ids=None) -> dict:
    """P4: the beads thrown out of the container.

    ``outside`` (m, k) bool: per frame, whether each of k free beads is outside the container;
    ``time`` (m,) [s]; ``ids`` (k,): the bead id of each column (default: the column index).  Returned:
    ``count_ever`` (beads outside in at least one frame), ``count_at_end`` (outside in the last frame),
    ``max_simultaneous`` (most beads outside in one frame), and ``events``, one per bead ever outside,
    sorted by ``first_out_s`` (ties in column order): {"bead": id, "first_out_s": the first frame it is
    outside, "back_in_s": the first frame after that it is inside again (None if it never is),
    "exits": how many times it went from inside (or the record's start) to outside, "out_at_end": bool}."""
    t = _time(time, "ejections")
    o = np.asarray(outside, dtype=bool)
    if o.ndim != 2 or o.shape[0] != t.size:
        raise ValueError(f"ejections: outside must have shape ({t.size}, k), got {o.shape}")
    k = o.shape[1]
    ids = list(range(k)) if ids is None else [_plain(v) for v in ids]
    if len(ids) != k:
        raise ValueError(f"ejections: {len(ids)} ids for {k} beads")
    events = []
    for c in np.flatnonzero(o.any(axis=0)):
        col = o[:, c]
        first = int(np.argmax(col))
        back = np.flatnonzero(~col[first:])
        exits = int(np.sum(np.diff(np.concatenate([[False], col]).astype(np.int8)) == 1))
        events.append(
            {
                "bead": ids[c],
                "first_out_s": float(t[first]),
                "back_in_s": float(t[first + int(back[0])]) if back.size else None,
                "exits": exits,
                "out_at_end": bool(col[-1]),
            }
        )
    events.sort(key=lambda e: e["first_out_s"])  # stable: ties keep the column order
    return {
        "count_ever": len(events),
        "count_at_end": int(o[-1].sum()) if t.size else 0,
        "max_simultaneous": int(o.sum(axis=1).max()) if t.size else 0,
        "events": events,
    }
