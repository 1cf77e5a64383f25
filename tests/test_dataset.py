"""Runs and ensembles as labelled datasets (warpdem/dataset.py).

Reference: the files the runs wrote themselves, read here with numpy, csv and json: every number of
a world's history.csv, cells.npz and summary.json must be in ``ensemble.zarr`` at that world, exactly
(history.csv's numbered p_ex columns are cells.npz's p_ex at 9 significant digits: the dataset holds
cells.npz's, which must read back as the CSV's text), and :func:`warpdem.open_run` of the world's
folder must hold the same variables as the ensemble's world.
"""

import csv
import json
import logging

import numpy as np
import pytest

xr = pytest.importorskip("xarray")
pytest.importorskip("zarr")
pytest.importorskip("dask")

import warpdem as wd  # noqa: E402
from warpdem import dataset  # noqa: E402
from warpdem.errors import ConfigError  # noqa: E402

WORLDS = 4  # 2 replicas x amplitude = 2, 4
SHAKE = ["--set", "particle_count=6", "--set", "max_duration=0.01", "--set", "settle_speed=1"]
SHAKE += ["--set", "shake_frame_interval=0.0005", "--set", "figure_times=0.001,0.002,0.003", "--duration", "0.004"]


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    """The seed slab, 6 beads, 4 ms of shaking: ``warpdem run --replicas 2 --sweep amplitude=2,4``."""
    import os

    from warpdem import cli

    tmp = tmp_path_factory.mktemp("dataset")
    old = os.environ.get("WARPDEM_CACHE")
    os.environ["WARPDEM_CACHE"] = str(tmp / "cache")
    out = tmp / "ens"
    args = ["run", "seed_shaking", *SHAKE, "--device", "cpu", "--quiet", "--no-animation", "--keep", ""]
    try:
        assert cli.main([*args, "--replicas", "2", "--sweep", "amplitude=2,4", "--out", str(out)]) == 0
    finally:
        if old is None:
            os.environ.pop("WARPDEM_CACHE")
        else:
            os.environ["WARPDEM_CACHE"] = old
    return out


def _folder(out, w):
    return out / "worlds" / f"w{w:05d}"


def test_ensemble_dataset_has_the_worlds_dimensions_coordinates_and_variables(ensemble):
    ds = wd.open_ensemble(ensemble)
    frames = len(np.load(_folder(ensemble, 0) / "cells.npz")["time"])
    cells = len(np.load(_folder(ensemble, 0) / "cells.npz")["centers"])
    assert dict(ds.sizes) == {"world": WORLDS, "time": frames, "cell": cells, "component": 3, "particle": 6}
    assert ds["world"].values.tolist() == [0, 1, 2, 3]
    assert ds["replica"].values.tolist() == [0, 1, 0, 1]
    assert ds["seed"].values.tolist() == [1, 2, 1, 2]
    assert ds["amplitude"].values.tolist() == [2.0, 2.0, 4.0, 4.0]
    assert ds.attrs["scene"] == "seed_shaking" and ds.attrs["worlds"] == WORLDS
    for name, dims in {
        "max_abs_p_ex": ("world", "time"),
        "outside": ("world", "time"),
        "flow": ("world", "time"),
        "p_ex": ("world", "time", "cell"),
        "velocity": ("world", "time", "cell", "component"),
        "cells_outside": ("world", "time", "particle"),
        "cell_x": ("world", "cell"),
        "paper.P1_contrast.corr_with_displacement": ("world",),
    }.items():
        assert ds[name].dims == dims, name
    assert "history_p_ex" not in ds and "amplitude" not in ds.data_vars  # p_ex once; the sweep a coordinate
    # the per-world numbers are replicas.csv's (9 significant digits there)
    rows = list(csv.DictReader(open(ensemble / "replicas.csv")))
    for key in ("peak_p_ex_Pa", "packing_porosity", "paper.P1_contrast.corr_with_displacement"):
        np.testing.assert_allclose(ds[key].values, [float(r[key]) for r in rows], rtol=1e-8)


def test_each_world_holds_its_own_files_exactly(ensemble):
    ds = wd.open_ensemble(ensemble)
    for w in range(WORLDS):
        folder = _folder(ensemble, w)
        world = ds.sel(world=w).compute()
        cells = np.load(folder / "cells.npz")
        with open(folder / "history.csv") as f:
            header, *lines = [line.strip().split(",") for line in f if line.strip()]
        text = {c: [row[j] for row in lines] for j, c in enumerate(header)}
        np.testing.assert_array_equal(world["time"].values, cells["time"])
        for c in header:
            if c.startswith("p_ex_"):  # the p_ex family: cells.npz's p_ex, written as history.csv writes
                assert [f"{v:.9g}" for v in world["p_ex"].values[:, int(c[5:])]] == text[c], (w, c)
            elif c != "time":
                np.testing.assert_array_equal(world[c].values, np.array(text[c], np.float64), err_msg=f"{w} {c}")
        for name in cells.files:
            if name in ("time", "centers"):
                continue
            key = "cells_outside" if name == "outside" else name
            expect = cells[name][:, 0] if name == "flow" else cells[name]
            np.testing.assert_array_equal(world[key].values, expect, err_msg=f"{w} {name}")
        for a, axis in enumerate("xyz"):
            np.testing.assert_array_equal(world[f"cell_{axis}"].values, cells["centers"][:, a])
        summary = json.loads((folder / "summary.json").read_text())
        assert world["peak_p_ex_Pa"].item() == summary["peak_p_ex_Pa"]
        assert world["paper.P4_ejections.count_ever"].item() == summary["paper"]["P4_ejections"]["count_ever"]
        assert world["hsmac.courant"].item() == summary["hsmac"]["courant"]


def test_open_run_of_a_world_folder_is_that_world_of_the_ensemble(ensemble):
    ens = wd.open_ensemble(ensemble)
    for w in (0, 3):
        run = wd.open_run(_folder(ensemble, w))
        world = ens.sel(world=w).compute()
        assert set(run.data_vars) == set(world.data_vars)
        for name in run.data_vars:
            assert run[name].dims == world[name].dims, name
            np.testing.assert_array_equal(run[name].values, world[name].values, err_msg=name)
        assert int(run["seed"]) == int(world["seed"]) == 1 + w % 2
        assert run.attrs["scene"] == "seed_shaking"


def test_the_ensemble_opens_lazily_one_chunk_per_world(ensemble):
    import dask.array

    ds = wd.open_ensemble(ensemble)
    assert isinstance(ds["p_ex"].data, dask.array.Array)
    assert ds["p_ex"].chunks[0] == (1,) * WORLDS
    assert ds["peak_p_ex_Pa"].chunks == ((1,) * WORLDS,)
    peak = np.abs(ds["p_ex"]).max(("time", "cell")).compute()
    files = [np.abs(np.load(_folder(ensemble, w) / "cells.npz")["p_ex"]).max() for w in range(WORLDS)]
    np.testing.assert_array_equal(peak.values, files)
    by_amplitude = ds["peak_p_ex_Pa"].groupby("amplitude").max()  # the coordinates are in memory
    rows = list(csv.DictReader(open(ensemble / "replicas.csv")))
    expect = [max(float(r["peak_p_ex_Pa"]) for r in rows if float(r["amplitude"]) == a) for a in (2.0, 4.0)]
    np.testing.assert_allclose(by_amplitude.values, expect, rtol=1e-8)


def test_a_dataset_of_some_worlds_opens_with_those(ensemble, tmp_path):
    """As a killed run leaves it: the worlds appended so far, in order; a world appended again (a
    resumed run) is skipped; a shorter world is NaN after its frames, a longer one extends time."""
    store = tmp_path / "ensemble.zarr"

    def world(w):
        return dataset.world_dataset(_folder(ensemble, w), w, w % 2, 1 + w % 2, {"amplitude": 2.0 + 2 * (w // 2)})

    short = world(1).isel(time=slice(0, 5))
    assert dataset.append_worlds(store, [short]) == ([1], {})
    assert dataset.append_worlds(store, [world(3), world(1)]) == ([3], {})  # world 1 is there: skipped
    ds = wd.open_ensemble(store)
    frames = len(np.load(_folder(ensemble, 0) / "cells.npz")["time"])
    assert ds["world"].values.tolist() == [1, 3] and ds.sizes["time"] == frames
    mine = ds.sel(world=1).compute()
    np.testing.assert_array_equal(mine["max_abs_p_ex"].values[:5], short["max_abs_p_ex"].values[0])
    assert np.isnan(mine["max_abs_p_ex"].values[5:]).all() and np.isnan(mine["p_ex"].values[5:]).all()
    np.testing.assert_array_equal(ds.sel(world=3)["p_ex"].values, np.load(_folder(ensemble, 3) / "cells.npz")["p_ex"])
    assert dataset.append_worlds(store, [world(0)]) == ([0], {})
    assert wd.open_ensemble(store)["world"].values.tolist() == [0, 1, 3]
    odd = world(2).assign_coords(time=world(2)["time"].values * 1.5)  # another frame interval
    added, refused = dataset.append_worlds(store, [odd])
    assert added == [] and "frame times" in refused[2]


def test_appending_after_a_killed_write_starts_from_its_last_complete_one(ensemble, tmp_path, monkeypatch):
    """A write killed part-way leaves some arrays one world longer than the consolidated metadata says
    and arrays it does not list: the next append (a resumed run, a new process) cuts them back first."""
    import zarr

    store = tmp_path / "ensemble.zarr"

    def world(w):
        return dataset.world_dataset(_folder(ensemble, w), w, w % 2, 1 + w % 2, {"amplitude": 2.0 + 2 * (w // 2)})

    dataset.append_worlds(store, [world(0), world(1)])
    group = zarr.open_group(str(store), mode="r+", zarr_format=2, use_consolidated=False)
    for name in ("p_ex", "peak_p_ex_Pa", "amplitude"):  # as the killed write had left them
        group[name].resize((3, *group[name].shape[1:]))
    group.create_array("half_written", shape=(3,), dtype="f8", attributes={"_ARRAY_DIMENSIONS": ["world"]})
    assert wd.open_ensemble(store)["world"].values.tolist() == [0, 1]  # readable: the consolidated view
    monkeypatch.setattr(dataset, "_RESTORED", set())  # a new process
    assert dataset.append_worlds(store, [world(3)]) == ([3], {})
    ds = wd.open_ensemble(store)
    assert ds["world"].values.tolist() == [0, 1, 3] and "half_written" not in ds
    np.testing.assert_array_equal(ds.sel(world=3)["p_ex"].values, np.load(_folder(ensemble, 3) / "cells.npz")["p_ex"])
    assert ds["amplitude"].values.tolist() == [2.0, 2.0, 4.0]


WRITER = """
import sys
from warpdem import dataset
base = dataset.world_dataset(sys.argv[1], 0, 0, 1, {"amplitude": 2.0})
for k in range(10**6):
    dataset.append_worlds(sys.argv[2], [base.assign_coords(world=[k])])
"""


def test_a_writer_killed_at_a_random_moment_leaves_a_store_that_opens_and_continues(ensemble, tmp_path):
    """SIGKILL to a process appending worlds one by one, at a random moment of a write once the store
    holds two: the store opens with worlds 0..n-1, each that world's p_ex, and takes world n."""
    import os
    import random
    import subprocess
    import sys
    import time

    store = tmp_path / "ensemble.zarr"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(_folder(ensemble, 0)), str(store)], env=env)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (store / ".zmetadata").exists() and wd.open_ensemble(store).sizes["world"] >= 2:
                break
            time.sleep(0.05)
        time.sleep(random.uniform(0.0, 0.5))
    finally:
        proc.kill()
        proc.wait()
    ds = wd.open_ensemble(store)
    n = ds.sizes["world"]
    assert n >= 2 and ds["world"].values.tolist() == list(range(n))
    p_ex = np.load(_folder(ensemble, 0) / "cells.npz")["p_ex"]
    for w in (0, n - 1):
        np.testing.assert_array_equal(ds.sel(world=w)["p_ex"].values, p_ex)
    more = dataset.world_dataset(_folder(ensemble, 0), n, 0, 1, {"amplitude": 2.0})
    assert dataset.append_worlds(store, [more]) == ([n], {})
    assert wd.open_ensemble(store)["world"].values.tolist() == list(range(n + 1))


def test_record_worlds_appends_each_finished_world_and_leaves_out_a_failed_one(ensemble, tmp_path, monkeypatch):
    """The hook of warpdem/replicas.py with writes not held back (FLUSH_SECONDS = 0): after world 0's
    task the store holds world 0 alone; a world whose task raised is absent; the rest are there."""
    import shutil
    from types import SimpleNamespace

    monkeypatch.setattr(dataset, "FLUSH_SECONDS", 0.0)
    out = tmp_path / "ens"
    for w in range(3):
        shutil.copytree(_folder(ensemble, w), _folder(out, w))
    worlds = [(SimpleNamespace(seed=1 + w % 2), {"amplitude": 2.0 + 2 * (w // 2)}, w % 2) for w in range(3)]

    def finished(w):
        return lambda: json.loads((_folder(out, w) / "summary.json").read_text())

    def failed():
        raise RuntimeError("world 1 blew up")

    tasks = dataset.record_worlds(out, worlds, [finished(0), failed, finished(2)], "seed_shaking")
    assert tasks[0]()["steps"] == 4000
    assert wd.open_ensemble(out)["world"].values.tolist() == [0]
    with pytest.raises(RuntimeError):
        tasks[1]()
    tasks[2]()
    ds = wd.open_ensemble(out)
    assert ds["world"].values.tolist() == [0, 2] and ds["amplitude"].values.tolist() == [2.0, 4.0]
    np.testing.assert_array_equal(ds.sel(world=2)["p_ex"].values, np.load(_folder(out, 2) / "cells.npz")["p_ex"])


def test_a_run_of_layers_reads_its_numbered_columns_per_layer(tmp_path):
    """liquefaction_column's files (written here with the scene's own writers): history.csv's ``r_u_j``
    and ``p_ex_j`` as ``r_u`` and ``p_ex`` over (time, layer), layers.npz's ``z`` as ``layer_z``."""
    from warpdem.files import atomic_save_npz, write_json
    from warpdem.runner import History

    layers, frames = 3, 4
    h = History(["time", "settlement", *[f"r_u_{k}" for k in range(layers)], *[f"p_ex_{k}" for k in range(layers)]])
    rng = np.random.default_rng(1)
    rows = rng.normal(size=(frames, 2 * layers + 1))
    for t, row in enumerate(rows):
        h.add(time=1e-3 * t, settlement=row[0], **{f"r_u_{k}": row[1 + k] for k in range(layers)},
              **{f"p_ex_{k}": row[1 + layers + k] for k in range(layers)})  # fmt: skip
    h.write_csv(tmp_path / "history.csv")
    atomic_save_npz(tmp_path / "layers.npz", z=np.array([0.005, 0.015, 0.025]), sigma_v0=np.array([30.0, 20.0, 10.0]))
    write_json(tmp_path / "summary.json", {"settlement_m": 1e-4, "inside": {"layers": 2}, "name": "x"})
    ds = wd.open_run(tmp_path)
    assert dict(ds.sizes) == {"time": frames, "layer": layers}
    assert ds["p_ex"].dims == ds["r_u"].dims == ("time", "layer") and ds["sigma_v0"].dims == ("layer",)
    written = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(ds["r_u"].values, written[:, 2 : 2 + layers])
    np.testing.assert_array_equal(ds["p_ex"].values, written[:, 2 + layers :])
    np.testing.assert_array_equal(ds["layer_z"].values, [0.005, 0.015, 0.025])
    assert ds["settlement_m"].item() == 1e-4 and ds["inside.layers"].item() == 2.0 and "name" not in ds


def test_info_describes_the_ensemble_dataset(ensemble, capsys):
    from warpdem import cli

    assert cli.main(["info", str(ensemble)]) == 0
    out = capsys.readouterr().out
    assert f"{WORLDS} of {WORLDS} worlds of seed_shaking" in out
    assert "amplitude: 2.0, 4.0" in out and "max_abs_p_ex" in out


def test_without_xarray_the_ensemble_runs_and_says_why(monkeypatch, caplog, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray raises ImportError
    tasks = [lambda: {"x": 1.0}]
    with caplog.at_level(logging.WARNING, logger="warpdem"):
        assert dataset.record_worlds(tmp_path, [(None, {}, 0)], tasks, "deposit") == tasks
    assert len(caplog.records) == 1 and "ensemble.zarr not written" in caplog.text
    assert 'pip install -e ".[data]"' in caplog.text
    with pytest.raises(ImportError, match=r"xarray is not installed.*\.\[data\]"):
        wd.open_run(tmp_path)


def test_a_folder_without_the_files_is_refused_by_name(tmp_path):
    with pytest.raises(ConfigError, match="not a warpdem run folder"):
        wd.open_run(tmp_path)
    with pytest.raises(ConfigError, match="holds no ensemble.zarr"):
        wd.open_ensemble(tmp_path)
