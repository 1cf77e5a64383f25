"""Error types and parameter checks shared by every configuration object.

Every check names the parameter, the value it got and the allowed range, and
never fixes a bad value silently.
"""

from __future__ import annotations

import math
from collections.abc import Sequence


class ConfigError(ValueError):
    """A parameter is outside its allowed range (the message names it)."""


class SimulationError(RuntimeError):
    """The run cannot go on (non-finite state, excessive overlap, overflow that cannot grow)."""


def check_finite(name: str, value: float, allowed: str = "a finite number") -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{name} = {value!r} is not a finite number (allowed: {allowed})")
    return value


def check_positive(name: str, value: float, unit: str = "") -> float:
    value = check_finite(name, value, f"a finite number > 0{' ' + unit if unit else ''}")
    if not value > 0.0:
        raise ConfigError(f"{name} = {value!r}{' ' + unit if unit else ''} must be > 0")
    return value


def check_nonnegative(name: str, value: float, unit: str = "") -> float:
    value = check_finite(name, value, f"a finite number >= 0{' ' + unit if unit else ''}")
    if value < 0.0:
        raise ConfigError(f"{name} = {value!r}{' ' + unit if unit else ''} must be >= 0")
    return value


def check_open_range(name: str, value: float, lo: float, hi: float) -> float:
    value = check_finite(name, value)
    if not lo < value < hi:
        raise ConfigError(f"{name} = {value!r} must lie in the open interval ({lo}, {hi})")
    return value


def check_vec3(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in value)
    except TypeError as exc:
        raise ConfigError(f"{name} = {value!r} must be a sequence of 3 numbers") from exc
    if len(vals) != 3:
        raise ConfigError(f"{name} = {value!r} must have 3 components, got {len(vals)}")
    for k, v in enumerate(vals):
        check_finite(f"{name}[{k}]", v)
    return vals  # type: ignore[return-value]


def check_positive_int(name: str, value: int) -> int:
    if int(value) != value or value < 1:
        raise ConfigError(f"{name} = {value!r} must be an integer >= 1")
    return int(value)
