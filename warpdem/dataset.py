"""A run and an ensemble as labelled datasets (xarray): :func:`open_run` and :func:`open_ensemble`.

One run folder (:func:`run_dataset`, :func:`open_run`), every file it holds of these four:

* ``history.csv``: one variable per column over ``time`` (the seed scenes: ``max_abs_p_ex``,
  ``mean_p_ex``, ``outside``, ``kinetic_energy``, ``table_acceleration``).  A numbered family of columns
  ``NAME_0`` .. ``NAME_{n-1}`` is one variable ``NAME`` over (``time``, ``cell``) when n is the number
  of cells of ``cells.npz``, over (``time``, ``layer``) when it is the number of layers of ``layers.npz``
  (liquefaction_column's ``p_ex_j``, ``r_u_j``), else over (``time``, ``NAME_index``);
* ``cells.npz``: ``centers`` as the coordinates ``cell_x``, ``cell_y``, ``cell_z``; each series (one
  entry per frame) over ``time`` and, after it, ``cell`` (an axis of as many entries as cells;
  ``outside``: ``particle``, the free particles), ``component`` (a vector's x, y, z) or
  ``NAME_dimK``; a series of one number per frame (``flow``) over ``time`` alone; an array of one entry
  per cell (``sigma_v0``) over ``cell``;
* ``layers.npz``: ``z`` as the coordinate ``layer_z``, its other arrays over ``layer``;
* ``summary.json``: every number, nested keys joined by dots as in replicas.csv
  (``paper.P1_contrast.corr_with_displacement``), as a scalar.

Every variable is float64 (the int8 flags of ``outside`` too, exactly).  The time coordinate is
cells.npz's ``time`` (full precision) where it is history.csv's at its 9 significant digits, else
history.csv's.  A name already taken gets its file's stem in front (``cells_outside``: cells.npz's
per-particle flags beside history.csv's count ``outside``), except a numbered history.csv family
that is a cells.npz series written at 9 significant digits (the seed scenes' ``p_ex_c``): the
dataset holds it once, as cells.npz's ``p_ex``.  ``seed`` (from config.toml's parameters) is a
coordinate; the scene, device and build are attributes.

An ensemble (``warpdem run --replicas``): ``OUT/ensemble.zarr`` (zarr format 2, consolidated
metadata), the dataset of every world with a leading dimension ``world`` and the coordinates
``world``, ``replica``, ``seed`` and every swept parameter along it (``cell_x``, ... become
(``world``, ``cell``)); one chunk per world, the other dimensions whole.  A world is appended when it
finishes (:func:`record_worlds`, :func:`append_worlds`; the worlds finished within FLUSH_SECONDS of
the last write wait for the next, and the last world's end writes every one left), so an interrupted
or killed ensemble leaves a dataset of the worlds done (the consolidated metadata is rewritten by
each append, after its data); a resumed one appends the others, after cutting back what a killed
write had left beyond the consolidated metadata.  A world that failed is absent
(replicas.csv's ``status`` says why).  The worlds of one ensemble normally have the same frames; a
shorter one (a scene that stops early) is padded with NaN, a longer one extends ``time`` (the others
NaN there).  A world whose frame times differ from the dataset's by more than 1e-6 of the frame
interval is left out, with a warning.

xarray, zarr and dask are the optional extra ``data`` (``pip install -e ".[data]"``), imported only here
and only when used.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from .errors import ConfigError

log = logging.getLogger("warpdem")

#: the ensemble's dataset, in OUT
ZARR_NAME = "ensemble.zarr"
#: how to install what this module needs
INSTALL = 'pip install -e ".[data]"'
#: cells.npz series whose first axis after time is not per cell (scenes/seed_shaking.py: per free particle)
SERIES_AXES = {"outside": "particle"}
#: frame times of two worlds within this fraction of the frame interval are the same frames
TIME_TOLERANCE = 1e-6
#: an ensemble's finished worlds are appended together, at most once per this wall time [s] (and at its end)
FLUSH_SECONDS = 10.0
_FILES = ("history.csv", "cells.npz", "layers.npz", "summary.json")
_CHECKED_KEYS = ("file_kind", "file_format", "file_checksum")  # warpdem.files' keys of a checked .npz


def _xarray():
    """xarray, once zarr and dask are there too; else an ImportError saying what to install."""
    try:
        import dask  # noqa: F401  (open_ensemble's lazy arrays)
        import xarray
        import zarr  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            f"warpdem's datasets need xarray, zarr and dask ({exc.name} is not installed): {INSTALL}"
        ) from None
    return xarray


# ------------------------------------------------------------------------------------------ one run
def open_run(folder: str | os.PathLike):
    """The run folder's ``history.csv``, ``cells.npz``, ``layers.npz`` and ``summary.json`` as one
    :class:`xarray.Dataset` (module docstring); the same variables as its world in an ensemble."""
    return run_dataset(folder)


def run_dataset(folder: str | os.PathLike):
    """The dataset of one run folder (module docstring)."""
    xr = _xarray()
    folder = Path(folder)
    present = [name for name in _FILES if (folder / name).exists()]
    if not present:
        hint = f"; it holds {ZARR_NAME}: warpdem.open_ensemble" if (folder / ZARR_NAME).exists() else ""
        raise ConfigError(f"{folder} holds none of {', '.join(_FILES)}: not a warpdem run folder{hint}")
    history = _read_history(folder / "history.csv") if "history.csv" in present else {}
    cells = _read_npz(folder / "cells.npz") if "cells.npz" in present else {}
    layers = _read_npz(folder / "layers.npz") if "layers.npz" in present else {}
    time = _frame_times(history.get("time"), cells.get("time"))
    frames = None if time is None else len(time)
    ncell = len(cells["centers"]) if "centers" in cells else None
    nlayer = len(layers["z"]) if "z" in layers else None
    data: dict = {}
    coords: dict = {} if time is None else {"time": ("time", time)}
    families = _families([c for c in history if c != "time"])
    for stem, columns in families:
        if len(columns) == 1:
            data[_free(stem, data, "history")] = (("time",), history[stem])
            continue
        values = np.stack([history[c] for c in columns], axis=1)
        if stem in cells and _same_at_9_digits(cells[stem], values):
            continue  # cells.npz's series, at full precision
        n = values.shape[1]
        dim = "cell" if n == ncell else "layer" if n == nlayer else f"{stem}_index"
        data[_free(stem, data, "history")] = (("time", dim), values)
    if "centers" in cells:
        for a, axis in enumerate("xyz"[: cells["centers"].shape[1]]):
            coords[f"cell_{axis}"] = ("cell", np.asarray(cells["centers"][:, a], np.float64))
    if "z" in layers:
        coords["layer_z"] = ("layer", np.asarray(layers["z"], np.float64))
    for stem, arrays, dim, count in (("cells", cells, "cell", ncell), ("layers", layers, "layer", nlayer)):
        for name, value in arrays.items():
            if name in ("time", "centers", "z"):
                continue
            dims, value = _array_dims(name, value, frames, dim, count)
            data[_free(name, data, stem)] = (dims, np.asarray(value, np.float64))
    config = _read_config(folder / "config.toml")
    if "summary.json" in present:
        for key, value in _summary_numbers(json.loads((folder / "summary.json").read_text())).items():
            data[_free(key, data, "summary")] = ((), np.float64(value))
    if isinstance(config.get("params", {}).get("seed"), int):
        coords["seed"] = config["params"]["seed"]
    attrs = {k: config[k] for k in ("scene", "device", "precision") if isinstance(config.get(k), str)}
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _read_history(path: Path) -> dict[str, np.ndarray]:
    with open(path) as f:
        columns = f.readline().strip().split(",")
    values = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    values = values.reshape(-1, len(columns))
    return {c: values[:, j] for j, c in enumerate(columns)}


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files if k not in _CHECKED_KEYS}


def _summary_numbers(summary: dict) -> dict[str, float]:
    """The numbers of a nested summary by dotted key, as replicas.csv's columns (booleans as 0/1; text,
    lists and nulls left out)."""
    import pandas as pd  # xarray's own dependency

    row = pd.json_normalize(summary, sep=".").iloc[0]
    numbers = (bool, int, float, np.bool_, np.integer, np.floating)
    return {str(k): float(v) for k, v in row.items() if isinstance(v, numbers)}


def _read_config(path: Path) -> dict:
    import tomllib

    if not path.exists():
        return {}
    with open(path, "rb") as f:
        return tomllib.load(f)


def _frame_times(history_time, cells_time):
    if cells_time is not None and history_time is not None and _same_at_9_digits(cells_time, history_time):
        return np.asarray(cells_time, np.float64)
    return history_time if history_time is not None else cells_time


def _families(columns: list[str]) -> list[tuple[str, list[str]]]:
    """[(name, its columns)]: ``NAME_0 .. NAME_{n-1}`` (all of them, n >= 2) as one ``NAME``, every
    other column alone; in the order of the columns."""
    numbered: dict[str, dict[int, str]] = {}
    for c in columns:
        m = re.fullmatch(r"(.+)_(\d+)", c)
        if m:
            numbered.setdefault(m.group(1), {})[int(m.group(2))] = c
    whole = {s: [ix[k] for k in sorted(ix)] for s, ix in numbered.items() if sorted(ix) == list(range(max(2, len(ix))))}
    member = {c: s for s, cs in whole.items() for c in cs}
    out: list[tuple[str, list[str]]] = []
    for c in columns:
        stem = member.get(c)
        if stem is None:
            out.append((c, [c]))
        elif c == whole[stem][0]:
            out.append((stem, whole[stem]))
    return out


def _same_at_9_digits(a, b) -> bool:
    """``b`` is ``a`` as history.csv writes a number, 9 significant digits: within their rounding,
    at most 5e-9 of the value (1e-8 taken)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-8, atol=0.0, equal_nan=True))


def _free(name: str, taken: dict, prefix: str) -> str:
    return name if name not in taken else f"{prefix}_{name}"


def _array_dims(name: str, value: np.ndarray, frames: int | None, dim: str, count: int | None):
    """The dimensions of an array of cells.npz / layers.npz (module docstring), and the array."""
    value = np.asarray(value)
    if frames is not None and value.ndim >= 2 and value.shape[0] == frames:  # a series
        if value.shape[1:] == (1,):
            return ("time",), value[:, 0]
        dims = ["time"]
        for k, n in enumerate(value.shape[1:], start=1):
            if k == 1:
                dims.append(SERIES_AXES.get(name, dim if n == count else f"{name}_dim1"))
            elif k == 2 and n == 3 and dims[1] == dim:
                dims.append("component")
            else:
                dims.append(f"{name}_dim{k}")
        return tuple(dims), value
    if value.ndim >= 1 and value.shape[0] == count:  # one entry per cell (layer)
        return (dim, *(f"{name}_dim{k}" for k in range(1, value.ndim))), value
    return tuple(f"{name}_dim{k}" for k in range(value.ndim)), value


# ------------------------------------------------------------------------------------------ ensembles
def world_dataset(folder: str | os.PathLike, world: int, replica: int, seed, swept: dict):
    """World ``world``'s run dataset with the leading dimension ``world`` and its coordinates
    (``replica``, ``seed`` and the swept values; a summary number of a swept parameter's name is that
    coordinate)."""
    ds = run_dataset(folder).drop_vars(["seed", *swept], errors="ignore")
    ds.attrs.pop("device", None)  # the worlds of one ensemble may run on several
    along = [c for c in ds.coords if c not in ds.dims]
    ds = ds.reset_coords(along).expand_dims(world=[int(world)]).set_coords(along)
    coords = {"replica": ("world", [int(replica)])}
    if seed is not None:
        coords["seed"] = ("world", [seed])
    for key, value in swept.items():
        coords[key] = ("world", np.array([value], dtype=object if isinstance(value, str) else None))
    return ds.assign_coords(coords)


def append_worlds(path: str | os.PathLike, worlds: list) -> tuple[list[int], dict[int, str]]:
    """Add ``worlds`` (:func:`world_dataset` each) to the ensemble's zarr store ``path`` (created by the
    first call) in one write: returns the numbers of the worlds added and {number: why} of those left
    out (frame times not the dataset's).  A world the store holds already is skipped (a resumed run)."""
    xr = _xarray()
    path = Path(path)
    if (path / ".zmetadata").exists() and str(path.resolve()) not in _RESTORED:
        _restore_consolidated(path)
        _RESTORED.add(str(path.resolve()))
    store = xr.open_zarr(path, chunks=None) if (path / ".zmetadata").exists() else None
    have = set() if store is None else {int(v) for v in store["world"].values}
    fresh = [w for w in worlds if int(w["world"].values[0]) not in have]
    if not fresh:
        return [], {}
    longest = max(fresh, key=lambda w: w.sizes.get("time", 0))
    times = None if "time" not in longest.indexes else longest["time"].values
    if store is not None and "time" in store.indexes:
        old = store["time"].values
        times = old if times is None or len(times) <= len(old) else np.concatenate([old, times[len(old) :]])
    kept, refused = [], {}
    for w in fresh:
        problem = _time_problem(times, w)
        if problem:
            refused[int(w["world"].values[0])] = problem
        else:
            kept.append(w.assign_coords(time=times[: w.sizes["time"]]) if "time" in w.indexes else w)
    if not kept:
        return [], refused
    batch = xr.concat(
        kept, dim="world", join="outer", fill_value=np.nan, data_vars="all", coords="minimal", compat="override"
    )
    if store is None:
        _create(path, batch)
        return [int(v) for v in batch["world"].values], refused
    try:
        grow = {d: n for d, n in batch.sizes.items() if d != "world" and n > store.sizes.get(d, n)}
        if grow:
            _grow(path, store, batch, grow)
            store = xr.open_zarr(path, chunks=None)
        new = [name for name in batch.variables if name not in store.variables]
        if new:
            _add_variables(path, store, batch[new])
            store = xr.open_zarr(path, chunks=None)
        _conform(batch, store).to_zarr(path, append_dim="world", consolidated=True)
    except BaseException:  # an unfinished write: the next append checks the store again
        _RESTORED.discard(str(path.resolve()))
        raise
    return [int(v) for v in batch["world"].values], refused


#: stores this process has checked against their consolidated metadata (a write that was killed
#: ended the process that made it, so once per process is enough)
_RESTORED: set[str] = set()


def _restore_consolidated(path: Path) -> None:
    """Every array back to what the consolidated metadata says: a write that was killed may have
    lengthened some arrays (appended along ``world``, grown along ``time``) or made new ones that the
    metadata does not hold yet, and appending after it (xarray reads the arrays' own metadata) would
    start from there.  Those arrays are cut back and the new ones removed."""
    import zarr

    consolidated = json.loads((path / ".zmetadata").read_text())["metadata"]
    shapes = {key[: -len("/.zarray")]: tuple(v["shape"]) for key, v in consolidated.items() if key.endswith("/.zarray")}
    group = zarr.open_group(str(path), mode="r+", zarr_format=2, use_consolidated=False)
    changed = False
    for name, array in list(group.arrays()):
        if name not in shapes:
            del group[name]
            changed = True
        elif array.shape != shapes[name]:
            array.resize(shapes[name])
            changed = True
    if changed:
        log.warning("%s: the arrays of an unfinished write were cut back to its last complete one", path)
        zarr.consolidate_metadata(str(path), zarr_format=2)


def _chunks(ds) -> dict:
    """One chunk per world, the other dimensions whole."""
    return {
        name: {"chunks": tuple(1 if d == "world" else n for d, n in zip(v.dims, v.shape, strict=True))}
        for name, v in ds.variables.items()
        if v.dims
    }


def _create(path: Path, world) -> None:
    """The store of the first world: written beside ``path`` and renamed, so never half there."""
    tmp = path.with_name(f".{path.name}.tmp")
    for stale in (tmp, path):
        if stale.exists():
            shutil.rmtree(stale)
    world.to_zarr(tmp, mode="w", consolidated=True, zarr_format=2, encoding=_chunks(world))
    os.replace(tmp, path)


def _time_problem(times, world) -> str | None:
    """Why ``world``'s frame times are not ``times`` (None: they are, within TIME_TOLERANCE of a frame)."""
    if times is None or "time" not in world.indexes:
        return None
    t = world["time"].values
    steps = np.diff(times)
    tol = TIME_TOLERANCE * (float(np.min(steps)) if steps.size else 1.0)
    if len(t) <= len(times) and np.allclose(t, times[: len(t)], rtol=0.0, atol=tol):
        return None
    return f"its frame times ({t[:3]} ...) are not the dataset's ({times[:3]} ...)"


def _grow(path: Path, store, world, grow: dict[str, int]) -> None:
    """Lengthen every array along the dimensions of ``grow`` (NaN in the new part) and write the new
    part of an index coordinate (``time``) from ``world``; the metadata consolidated after."""
    import zarr

    group = zarr.open_group(str(path), mode="r+", zarr_format=2, use_consolidated=False)
    for _name, array in group.arrays():
        dims = array.attrs["_ARRAY_DIMENSIONS"]
        shape = tuple(grow.get(d, n) for d, n in zip(dims, array.shape, strict=True))
        if shape != array.shape:
            array.resize(shape)
    for dim in grow:
        if dim in group and dim in world.indexes:
            group[dim][store.sizes[dim] :] = world[dim].values[store.sizes[dim] :]
    zarr.consolidate_metadata(str(path), zarr_format=2)


def _add_variables(path: Path, store, new) -> None:
    """Variables of ``new`` that the store lacks: NaN for the worlds already there."""
    xr = _xarray()
    worlds = store.sizes["world"]
    fill = {}
    for name, v in new.variables.items():
        if "world" in v.dims:
            shape = tuple(worlds if d == "world" else n for d, n in zip(v.dims, v.shape, strict=True))
            fill[name] = (v.dims, np.full(shape, np.nan))
        else:  # a coordinate of a new dimension
            fill[name] = (v.dims, v.values)
    ds = xr.Dataset(fill).set_coords([c for c in new.coords if c in fill])
    ds.to_zarr(path, mode="a", consolidated=True, encoding=_chunks(ds))


def _conform(world, store):
    """``world`` padded with NaN to the store's sizes, with the store's variables it lacks (NaN) and
    the store's frame times."""
    pad = {d: (0, store.sizes[d] - n) for d, n in world.sizes.items() if d != "world" and store.sizes[d] > n}
    if pad:
        world = world.pad(pad)
    if "time" in store.indexes and "time" in world.dims:
        world = world.assign_coords(time=store["time"].values)
    for name, v in store.variables.items():
        if name not in world.variables and "world" in v.dims:
            shape = [1 if d == "world" else store.sizes[d] for d in v.dims]
            world[name] = (v.dims, np.full(shape, np.nan))
            if name in store.coords:
                world = world.set_coords(name)
    return world


def record_worlds(
    out: str | os.PathLike, worlds: list, tasks: list, scene: str, resume: bool = False, numbers: list | None = None
) -> list:
    """``tasks`` (world ``numbers[k]``'s run for task k, default k; ``worlds[w] = (params, swept values,
    replica)``, warpdem/replicas.py),
    each adding its world to ``OUT/ensemble.zarr`` when it has finished: the worlds finished since
    the last write are appended together once FLUSH_SECONDS have passed since it, and when the last
    task ends.  A new ensemble (not ``resume``) starts a new store.  Without xarray, zarr or dask:
    ``tasks`` as they are, said once.  A world that cannot be added is named in a warning; its
    results stand."""
    try:
        _xarray()
    except ImportError as exc:
        log.warning("%s not written (replicas.csv and worlds/ hold the numbers): %s", ZARR_NAME, exc)
        return list(tasks)
    out = Path(out)
    path = out / ZARR_NAME
    if not resume and path.exists():
        shutil.rmtree(path)
    attrs = {
        "scene": scene,
        "worlds": len(worlds),
        "replicas": 1 + max(r for _p, _s, r in worlds),
        "swept": json.dumps(list(worlds[0][1])),
    }
    lock = threading.Lock()
    pending: list = []
    state = {"left": len(tasks), "written": time.monotonic()}

    def write() -> None:
        batch = list(pending)
        pending.clear()
        state["written"] = time.monotonic()
        try:
            _added, refused = append_worlds(path, batch)
        except Exception as exc:  # the worlds' own files and replicas.csv stand
            numbers = [int(w["world"].values[0]) for w in batch]
            log.warning("worlds %s not added to %s: %s", numbers, path, exc)
            return
        for number, why in refused.items():
            log.warning("world %d not added to %s: %s", number, path, why)

    def recorded(w: int, task):
        def run():
            ds = None
            try:
                result = task()
                if isinstance(result, dict):  # a world that finished
                    p, swept, r = worlds[w]
                    try:
                        ds = world_dataset(out / "worlds" / f"w{w:05d}", w, r, getattr(p, "seed", None), swept)
                    except Exception as exc:  # its own files and replicas.csv stand
                        log.warning("world %d not added to %s: %s", w, path, exc)
                return result
            finally:
                with lock:
                    if ds is not None:
                        pending.append(ds.assign_attrs(attrs))
                    state["left"] -= 1
                    if pending and (state["left"] == 0 or time.monotonic() - state["written"] >= FLUSH_SECONDS):
                        write()

        return run

    numbers = range(len(tasks)) if numbers is None else numbers
    return [recorded(w, t) for w, t in zip(numbers, tasks, strict=True)]


def open_ensemble(path: str | os.PathLike):
    """An ensemble's dataset (module docstring), lazily: dask arrays of one chunk per world (the
    coordinates along ``world``, replica, seed and the swept values, in memory), worlds in order.
    ``path``: the ensemble's OUT folder or its ``ensemble.zarr``."""
    xr = _xarray()
    path = Path(path)
    store = path / ZARR_NAME if (path / ZARR_NAME).exists() else path
    if not (store / ".zmetadata").exists():
        raise ConfigError(
            f"{path} holds no {ZARR_NAME} with its consolidated metadata (.zmetadata): an ensemble run "
            "with xarray, zarr and dask installed writes it"
        )
    ds = xr.open_zarr(store, chunks={}, consolidated=True)
    labels = [c for c, v in ds.coords.items() if v.dims == ("world",) and c != "world"]
    ds = ds.assign_coords({c: ds[c].load() for c in labels})  # in memory: what groupby and sel read
    if not ds.indexes["world"].is_monotonic_increasing:
        ds = ds.sortby("world")
    return ds


def describe(path: str | os.PathLike) -> str:
    """What ``warpdem info OUT`` says of OUT's ensemble.zarr: worlds, dimensions, coordinates, variables."""
    path = Path(path)
    store = path / ZARR_NAME if (path / ZARR_NAME).exists() else path
    try:
        ds = open_ensemble(path)
    except ImportError as exc:
        return f"dataset: {store} (not read: {exc})"
    total = ds.attrs.get("worlds", "?")
    lines = [
        f"dataset: {store}: {ds.sizes['world']} of {total} worlds of {ds.attrs.get('scene', '?')} "
        f"(warpdem.open_ensemble({str(path)!r}))",
        "  dimensions: " + ", ".join(f"{d} = {n}" for d, n in ds.sizes.items()),
    ]
    if "time" in ds.indexes and ds.sizes["time"]:
        lines.append(f"  time: {float(ds['time'][0]):g} .. {float(ds['time'][-1]):g} s")
    for name, c in ds.coords.items():
        if c.dims == ("world",) and name != "world":
            values = sorted({v.item() if hasattr(v, "item") else v for v in c.values}, key=str)
            shown = ", ".join(map(str, values[:8])) + (", ..." if len(values) > 8 else "")
            lines.append(f"  {name}: {shown}")
    framed = [v for v in ds.data_vars if "time" in ds[v].dims]
    scalars = [v for v in ds.data_vars if ds[v].dims == ("world",)]
    other = [v for v in ds.data_vars if v not in framed and v not in scalars]
    for what, names in (("per frame", framed), ("per world", scalars), ("other", other)):
        if names:
            more = f", ... ({len(names) - 20} more)" if len(names) > 20 else ""
            lines.append(f"  {what} ({len(names)}): " + ", ".join(names[:20]) + more)
    return "\n".join(lines)


__all__ = [
    "ZARR_NAME",
    "append_worlds",
    "describe",
    "open_ensemble",
    "open_run",
    "record_worlds",
    "run_dataset",
    "world_dataset",
]
