"""An ensemble's output frames on the device (warpdem/frames.py): per frame one health measure over all
the worlds, one gather launch and one device-to-host copy, whatever the number of worlds.

References: (1) the host's work of a frame counted -- device-to-host copies (``wp.array.numpy``,
``wp.copy``) and launches (``wp.launch``, ``wp.launch_tiled``, ``wp.capture_launch``) -- the same for 2 worlds as for 5;
(2) the same world run alone: its frames' results (the history rows and per-cell records of the seed
slab's run, kept in its checkpoint) bit for bit (on the CPU a batched world runs its single run's
kernels in its order: tests/test_ensemble.py).
"""

import dataclasses
import functools

import numpy as np
import pytest
import warp as wp

from warpdem.ensemble import run_worlds
from warpdem.scenes import seed_shaking

#: the seed slab, tiny: 6 beads, 4 frames of 0.5 ms after frame 0
BASE = dict(particle_count=6, max_duration=0.01, settle_speed=1.0, duration=0.002, shake_frame_interval=0.0005)


@pytest.fixture(scope="module")
def params(tmp_path_factory):
    """The scene's parameters, with its packing deposited once into a cache of the module's own."""
    mp = pytest.MonkeyPatch()
    mp.setenv("WARPDEM_CACHE", str(tmp_path_factory.mktemp("frames_cache")))
    p = seed_shaking.Params(**BASE)
    seed_shaking.prepare(p, tmp_path_factory.mktemp("frames_prepare"), "cpu", quiet=True)
    yield p
    mp.undo()


def _world(p, folder, amplitude):
    q = dataclasses.replace(p, amplitude=amplitude)
    folder.mkdir(parents=True, exist_ok=True)
    return functools.partial(seed_shaking.run, q, folder, "cpu", quiet=True, figures=False)


def _frame_results(folder) -> dict:
    """The run's frame results as its checkpoint keeps them (float64, not rounded as history.csv is):
    the history, and the frame record with its pieces."""
    from warpdem.runner import read_record

    with np.load(folder / "checkpoint.npz") as data:
        out = {k: data[k] for k in data.files if k.startswith("extra_history")}
    out.update(read_record(folder / "checkpoint.npz"))
    assert any(k.startswith("series_") for k in out), sorted(out)
    return out


class _Counter:
    """Device-to-host copies and launches, in every thread, from :meth:`start` on."""

    def __init__(self, monkeypatch) -> None:
        self.reads = self.launches = 0
        numpy, copy = wp.array.numpy, wp.copy

        def counted_numpy(a):
            self.reads += 1
            return numpy(a)

        def counted_copy(dest, src, *args, **kwargs):
            self.reads += dest.device.is_cpu and not src.device.is_cpu
            return copy(dest, src, *args, **kwargs)

        def counted(fn):
            def call(*args, **kwargs):
                self.launches += 1
                return fn(*args, **kwargs)

            return call

        monkeypatch.setattr(wp.array, "numpy", counted_numpy)
        monkeypatch.setattr(wp, "copy", counted_copy)
        for name in ("launch", "launch_tiled", "capture_launch"):
            monkeypatch.setattr(wp, name, counted(getattr(wp, name)))

    def now(self) -> tuple[int, int]:
        return self.reads, self.launches


def test_a_frame_copies_once_whatever_the_worlds(params, tmp_path, monkeypatch):
    """Between two lockstep rounds (one output frame of every world: its steps, health check and
    on_frame), the host reads the device twice -- the overflow flags and the frame's gather, once each for
    all worlds -- and makes the same launches, for 2 worlds as for 5."""
    per_frame = {}
    for m in (2, 5):
        counter = _Counter(monkeypatch)
        marks = []
        tasks = [_world(params, tmp_path / f"m{m}" / f"w{w}", 2.0 + 0.5 * w) for w in range(m)]
        results = run_worlds(tasks, progress=lambda done, total, steps, c=counter, marks=marks: marks.append(c.now()))
        monkeypatch.undo()
        assert all(isinstance(r, dict) for r in results), results
        # rounds: 0 builds and asks for frame 0, 1 reads frame 0 (and compiles), 2.. a frame each
        assert len(marks) == 6, marks
        per_frame[m] = [tuple(b - a for a, b in zip(marks[k], marks[k + 1], strict=True)) for k in (2, 3)]
    assert per_frame[2] == per_frame[5], per_frame
    assert [reads for reads, _launches in per_frame[2]] == [2, 2], per_frame


def test_each_worlds_frames_equal_its_single_run_bit_for_bit(params, tmp_path):
    """Three worlds of the slab (amplitudes 2, 3 and 4 m/s^2) in lockstep: each world's history rows
    and per-cell frame records are its single run's bit for bit, and the worlds do differ."""
    amplitudes = (2.0, 3.0, 4.0)
    results = run_worlds([_world(params, tmp_path / "batch" / f"w{w}", a) for w, a in enumerate(amplitudes)])
    assert all(isinstance(r, dict) for r in results), results
    batched = [_frame_results(tmp_path / "batch" / f"w{w}") for w in range(len(amplitudes))]
    for w, a in enumerate(amplitudes):
        _world(params, tmp_path / "alone" / f"w{w}", a)()
        alone = _frame_results(tmp_path / "alone" / f"w{w}")
        assert sorted(alone) == sorted(batched[w]) and "extra_history" in alone
        mine = batched[w]
        same = {k: alone[k].shape == mine[k].shape and alone[k].tobytes() == mine[k].tobytes() for k in alone}
        differ = [k for k, equal in same.items() if not equal]  # (bits: r_u is NaN where sigma'_v0 = 0)
        assert not differ, f"world {w}: {differ}"
    assert batched[0]["extra_history"].shape[0] == 5  # frames 0..4
    assert not np.array_equal(batched[0]["extra_history"], batched[2]["extra_history"])


def test_the_worlds_not_kept_write_no_usd_and_no_figure(tmp_path):
    """`--replicas 3 --keep 1` of the deposition: every world writes its numbers, world 1 alone its USD and
    figure (the animation of an ensemble draws the worlds with a USD: warpdem/animate.py)."""
    from warpdem.replicas import run_ensemble
    from warpdem.scenes import deposit

    p = deposit.Params(particle_count=4, max_duration=0.005, settle_speed=1.0)
    out = tmp_path / "ens"
    out.mkdir()
    summary = run_ensemble(deposit, "deposit", p, out, ["cpu"], 3, [], "1", quiet=True)
    assert summary["worlds"] == 3 and summary["failed"] == 0
    for w in range(3):
        folder = out / "worlds" / f"w{w:05d}"
        assert (folder / "packing.npz").exists() and (folder / "history.csv").exists()
        assert (folder / "deposit.usdc").exists() == (w == 1), w
        assert (folder / "deposit.png").exists() == (w == 1), w


def test_a_write_through_the_simulation_drops_the_frames_copy(params, tmp_path):
    """A frame that sets the body acceleration (as the liquefaction column does when its shaking ends)
    then reads the clock reads the new value, not the frame's gathered one."""
    from warpdem.runner import run_frames

    data, _ = seed_shaking.settled_packing(params, tmp_path, "cpu", quiet=True)
    seen = {}

    def task(w):
        def run():
            sim, _ = seed_shaking.shaking_simulation(params, data, "cpu")

            def on_frame(s, k):
                if k == 2:
                    s.set_body_acceleration((0.0, 0.0, 0.0))
                seen[w, k] = np.array(s.read(s.clock.body_acceleration))

            run_frames(sim, 0.0015, 0.0005, on_frame=on_frame, quiet=True)

        return run

    assert run_worlds([task(0), task(1)]) == [None, None]
    for w in range(2):
        assert np.abs(seen[w, 1]).max() > 0.01  # a(t) = 2 sin(2 pi 5 t + pi) m/s^2: 0.031 at t = 0.5 ms
        assert np.array_equal(seen[w, 2], np.zeros_like(seen[w, 2]))


def _drop(w: int):
    """Three beads of 10 mm falling onto a plane from up to 1.2 + 2 w mm, a neighbour skin of 0.1 mm: the
    list's rebuild flag is set at many frames (the health check's rebuild then runs in the frame)."""
    import warpdem as wd

    mat = wd.Material(young=1e8, poisson=0.3, density=2500.0, friction=0.3, damping_ratio=0.5)
    b = wd.SceneBuilder()
    b.add_particles([[0.021 * k, 0.0, 0.0102 + 1e-3 * (w + 1) * k] for k in range(3)], 0.01, material=mat)
    b.add_plane(point=(0, 0, 0), normal=(0, 0, 1), material=mat)
    return wd.Simulation(b.finalize("cpu"), dt=2e-5, skin=1e-4, step_kernel="graph")


def test_frames_whose_health_check_rebuilds_the_list_equal_the_single_runs(monkeypatch):
    """Three worlds of falling beads, a frame every 10 steps: each world's positions, velocities and health
    at every frame are its single run's bit for bit, and the single runs did rebuild the neighbour list in
    the health check of some frames."""
    from warpdem import runner

    def frames(w: int, flags: list | None = None) -> list:
        rows = []

        def on_frame(s, k):
            st = s.state()
            rows.append(np.concatenate([st.x.ravel(), st.v.ravel(), st.force.ravel()]))

        sim = _drop(w)
        if flags is not None:
            check = runner.check_health

            def recorded(s):
                flags.append(int(s.neighbors.rebuild_flag.numpy()[0]))
                check(s)

            monkeypatch.setattr(runner, "check_health", recorded)
        runner.run_frames(sim, 0.04, 2e-4, on_frame=on_frame, quiet=True)
        monkeypatch.undo()
        return rows

    batched = run_worlds([functools.partial(frames, w) for w in range(3)])
    for w in range(3):
        flags: list = []
        alone = frames(w, flags)
        assert len(alone) == 201 and sum(flags) >= 5, sum(flags)
        assert len(batched[w]) == 201
        differ = [k for k, (a, b) in enumerate(zip(alone, batched[w], strict=True)) if a.tobytes() != b.tobytes()]
        assert not differ, f"world {w}: frames {differ[:5]}..."


def _cavity(lid_speed: float):
    from warpdem.fluid import FluidBoundary, FluidConfig, FluidGrid, stable_time_step
    from warpdem.scene import fluid_simulation

    n = 8
    grid = FluidGrid((n, 1, n), (1.0 / n,) * 3)
    lid = {"z+": FluidBoundary.moving((lid_speed, 0.0, 0.0)), "y-": "free_slip", "y+": "free_slip"}
    cfg = FluidConfig(density=1.0, viscosity=0.01, boundaries=lid)
    # (captured graphs: in a batch each such world steps by itself; the frames are gathered all the same)
    return fluid_simulation(grid, cfg, stable_time_step(grid, cfg), device="cpu", graph_steps=50, step_kernel="graph")


def test_fluid_only_worlds_read_their_frames_from_the_gather():
    """Two lid-driven cavities in lockstep (no particles: no health measure, the fluid's fields and
    statistics in the gather), a frame every 20 steps: every frame read from the world's frame copy, and
    each world's fluid velocity, pressure and HSMAC solves at every frame its single run's bit for bit."""
    from warpdem.runner import run_frames

    copied = []

    def frames(lid_speed: float) -> list:
        rows = []

        def on_frame(s, k):
            f = s.fluid
            copied.append(s.frame_copy is not None)
            rows.append(np.concatenate([f.cell_velocity().ravel(), f.pressure().ravel(), [f.stats()["solves"]]]))

        sim = _cavity(lid_speed)
        run_frames(sim, 100 * sim.dt, 20 * sim.dt, on_frame=on_frame, quiet=True)
        return rows

    speeds = (1.0, 0.5)
    batched = run_worlds([functools.partial(frames, u) for u in speeds])
    assert copied == [True] * 12
    for w, u in enumerate(speeds):
        alone = frames(u)
        assert len(alone) == len(batched[w]) == 6
        assert all(a.tobytes() == b.tobytes() for a, b in zip(alone, batched[w], strict=True)), w
    assert not np.array_equal(batched[0][-1], batched[1][-1])
