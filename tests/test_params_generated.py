"""Every parameter of every scene, with values of every kind its declaration rules out.

The cases are generated from the declarations (``warpdem.scene.param``: the default's type, the bounds
``gt``/``ge``/``lt``/``le``, the ``choices``), not listed by hand: for a number, the bounds themselves where
they are strict, values just past and far past them, nan and infinities for a float, a word, an empty
value, a float for an int; for a flag (bool), words and numbers that are not true or false; for a choice,
a word that is none of them (and an empty one); for a tuple, one entry too few and one too many, an
entry that is nan or a word, an entry past the bounds.  Each goes through the command line in process
(``warpdem run SCENE --set NAME=VALUE``, ``warpdem.cli.main``) and must end with status 2 and one line
that names the parameter and what it allows, with no traceback, before any scene runs or any simulation
is built (both replaced by a trap), and with nothing written to --out.

Reference: the contract of README.md ("A bad input ends the command with status 2 and one line naming
it") and of ``warpdem.scene.check_params``.
"""

from __future__ import annotations

import dataclasses
import importlib
import shutil

import pytest

import warpdem as wd
from warpdem import cli
from warpdem.errors import range_text


def _below(bound: float, strict: bool, integer: bool) -> list:
    """Values under a lower bound: the bound itself (when strict), just under it, far under it."""
    if integer:
        values = [int(bound) - 1, int(bound) - 1000]
    else:
        values = [bound - 1e-9 * max(1.0, abs(bound)), bound - 1e3 * max(1.0, abs(bound)), -1e300]
    return ([int(bound) if integer else bound] if strict else []) + values


def _above(bound: float, strict: bool, integer: bool) -> list:
    """Values over an upper bound: the bound itself (when strict), just over it, huge."""
    values = [int(bound) + 1, 10**30] if integer else [bound + 1e-9 * max(1.0, abs(bound)), 1e300]
    return ([int(bound) if integer else bound] if strict else []) + values


def _past_bounds(bounds: dict, integer: bool) -> list:
    out = []
    if "gt" in bounds or "ge" in bounds:
        out += _below(bounds.get("gt", bounds.get("ge")), "gt" in bounds, integer)
    if "lt" in bounds or "le" in bounds:
        out += _above(bounds.get("lt", bounds.get("le")), "lt" in bounds, integer)
    return out


def _text(v) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def wrong_values(f: dataclasses.Field) -> list[tuple[str, str]]:
    """(value as typed on the command line, what is wrong with it) for every kind of value that the
    declaration of ``f`` rules out."""
    default = f.default_factory() if f.default is dataclasses.MISSING else f.default
    bounds, choices = f.metadata.get("bounds", {}), f.metadata.get("choices")
    cases: list[tuple[str, str]] = []
    if choices is not None:
        cases += [("no-such-choice", "not a choice"), (choices[0].upper() + "_x", "not a choice")]
        if "" not in choices:
            cases.append(("", "empty"))
    elif isinstance(default, bool):
        cases += [("maybe", "a word"), ("2", "a number"), ("0.5", "a fraction"), ("", "empty")]
    elif isinstance(default, int):
        cases += [("2.5", "a float for an int"), ("many", "a word"), ("", "empty"), ("nan", "nan")]
        cases += [(_text(v), "past a bound") for v in _past_bounds(bounds, integer=True)]
    elif isinstance(default, float):
        cases += [("nan", "nan"), ("inf", "inf"), ("-inf", "-inf"), ("many", "a word"), ("", "empty")]
        cases += [(_text(v), "past a bound") for v in _past_bounds(bounds, integer=False)]
    elif isinstance(default, tuple):
        n = len(default)
        good = [_text(v) for v in default]
        cases += [(",".join(good[:-1]), "one entry too few"), (",".join([*good, good[-1]]), "one too many")]
        cases += [(",".join(["nan", *good[1:]]), "a nan entry"), (",".join([*good[:-1], "many"]), "a word entry")]
        cases += [(",".join(["inf", *good[1:]]), "an inf entry")]
        if n > 1:
            cases.append(("", "empty"))
        cases += [(",".join([_text(v), *good[1:]]), "an entry past a bound") for v in _past_bounds(bounds, False)]
    return cases  # text without choices (a file's path): nothing its declaration rules out


def wrong_toml_values(f: dataclasses.Field) -> list[tuple[str, str]]:
    """(TOML value, what is wrong with it) of a type that the declaration of ``f`` rules out: what a
    config file can hold and the command line cannot (a bool or a list for a number, a float for an int,
    a number for a flag or a choice)."""
    default = f.default_factory() if f.default is dataclasses.MISSING else f.default
    if f.metadata.get("choices") is not None:
        return [("3", "a number for a choice"), ('"no-such-choice"', "not a choice")]
    if isinstance(default, bool):
        return [("0.5", "a fraction"), ("2", "a number"), ('"maybe"', "a word"), ("[true]", "a list")]
    if isinstance(default, int):
        return [("2.5", "a float for an int"), ("true", "a bool"), ('"many"', "a word"), ("[1]", "a list")]
    if isinstance(default, float):
        return [("true", "a bool"), ("nan", "nan"), ("-inf", "-inf"), ('"many"', "a word"), ("[1.0]", "a list")]
    if isinstance(default, tuple):
        good = [repr(float(v)) for v in default]
        return [
            ("[" + ", ".join(good[:-1]) + "]", "one entry too few"),
            ("[" + ", ".join([*good, good[-1]]) + "]", "one too many"),
            ("[" + ", ".join(["true", *good[1:]]) + "]", "a bool entry"),
            ("[" + ", ".join(["nan", *good[1:]]) + "]", "a nan entry"),
            ("true", "a bool"),
        ]
    return []


def allowed_words(f: dataclasses.Field, reason: str) -> list[str]:
    """Fragments the refusal must hold to say what ``f`` allows."""
    default = f.default_factory() if f.default is dataclasses.MISSING else f.default
    bounds, choices = f.metadata.get("bounds", {}), f.metadata.get("choices")
    if choices is not None:
        return list(choices)
    if isinstance(default, bool):
        return ["true or false"]
    if isinstance(default, tuple) and reason not in ("a nan entry", "an inf entry", "an entry past a bound"):
        return [f"{len(default)} comma-separated numbers"]
    if bounds:
        return [range_text(**bounds)]
    return ["an integer"] if isinstance(default, int) and not isinstance(default, bool) else ["finite number"]


def _cases(wrong):
    """One pytest case per (scene, parameter, wrong value) that ``wrong(field)`` gives."""
    for scene in cli.scene_names():
        module = importlib.import_module(f"warpdem.scenes.{scene}")
        for f in dataclasses.fields(module.Params):
            for value, reason in wrong(f):
                yield pytest.param(scene, f.name, value, reason, id=f"{scene}-{f.name}={value}")


CASES = list(_cases(wrong_values))
TOML_CASES = list(_cases(wrong_toml_values))


def test_the_generated_cases_cover_every_scene_and_kind():
    """Several hundred cases; every scene, and every kind of declaration, is met."""
    assert len(CASES) > 500 and len(TOML_CASES) > 500, (len(CASES), len(TOML_CASES))
    assert {c.values[0] for c in CASES} == set(cli.scene_names())
    reasons = {c.values[3] for c in CASES}
    for kind in ("not a choice", "a word", "a float for an int", "nan", "inf", "past a bound", "one entry too few"):
        assert kind in reasons, kind


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """The --out of every case (never made: a case that makes it fails, and it is removed for the next)."""
    folder = tmp_path_factory.mktemp("generated") / "out"
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def trapped():
    """Every scene's run and every Simulation replaced by a trap: a refusal must come before either."""
    mp = pytest.MonkeyPatch()

    def trap(*args, **kwargs):
        raise AssertionError("reached a scene's run or a Simulation before the refusal")

    for scene in cli.scene_names():
        mp.setattr(importlib.import_module(f"warpdem.scenes.{scene}"), "run", trap)
    mp.setattr(wd.Simulation, "__init__", trap)
    yield
    mp.undo()


def refused_by_name(out, capsys, argv, scene, name, reason):
    """``warpdem *argv``: status 2, one line naming ``name`` and what it allows, nothing in ``out``."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # (argparse)
        code = exc.code
    finally:
        written = out.exists()
        shutil.rmtree(out, ignore_errors=True)
    err = capsys.readouterr().err
    assert code == 2, f"{reason}: {err}"
    assert err.startswith("error: ") and err.strip().count("\n") == 0 and "Traceback" not in err, err
    assert name in err, err
    f = {f.name: f for f in dataclasses.fields(importlib.import_module(f"warpdem.scenes.{scene}").Params)}[name]
    for words in allowed_words(f, reason):
        assert words in err, f"{reason}: {words!r} not in {err}"
    assert not written


@pytest.mark.parametrize(("scene", "name", "value", "reason"), CASES)
def test_a_wrong_value_is_refused_by_name(trapped, out, capsys, scene, name, value, reason):
    argv = ["run", scene, "--set", f"{name}={value}", "--device", "cpu", "--quiet", "--out", str(out)]
    refused_by_name(out, capsys, argv, scene, name, reason)


@pytest.mark.parametrize(("scene", "name", "value", "reason"), TOML_CASES)
def test_a_wrong_value_in_a_config_file_is_refused_by_name(trapped, out, capsys, scene, name, value, reason):
    config = out.parent / "config.toml"
    config.write_text(f"[params]\n{name} = {value}\n")
    argv = ["run", scene, "--config", str(config), "--device", "cpu", "--quiet", "--out", str(out)]
    refused_by_name(out, capsys, argv, scene, name, reason)
