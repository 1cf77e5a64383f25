"""The frame record of a run with a checkpoint (runner.FrameRecord, run_frames): its series go into
append-only pieces beside the checkpoint, so that the checkpoint does not grow with the run.

Reference: the record the run holds in memory.  The pieces, read back (runner.read_record), give it
exactly; the checkpoint holds no series; resuming continues it, and a piece of another run is refused.
"""

import shutil

import numpy as np
import pytest

import warpdem as wd
from warpdem.files import CorruptFile
from warpdem.runner import FrameRecord, read_record, record_piece_path, run_frames

DT, FRAME = 2e-5, 2e-4  # 10 steps a frame


def _falling_bead():
    mat = wd.Material(young=1e7, poisson=0.3, density=2500.0, damping_ratio=0.5)
    b = wd.SceneBuilder()
    b.add_particles([[0.0, 0.0, 0.0105]], 0.01, mat)
    b.add_plane((0, 0, 0), (0, 0, 1), mat)
    return wd.Simulation(b.finalize("cpu"), dt=DT)


def _run(until, checkpoint, resume=None):
    sim, record = _falling_bead(), FrameRecord(["z", "v"])

    def on_frame(s, k):
        st = s.state()
        record.add(z=st.x[0, 2], v=st.v[0])
        if k == 4:
            record.snap("x_at_4", st.x)

    run_frames(sim, until, FRAME, on_frame=on_frame, quiet=True, record=record, checkpoint=checkpoint,
               checkpoint_every=3, resume=resume)  # fmt: skip
    return record


def test_the_pieces_hold_the_series_and_the_checkpoint_does_not(tmp_path):
    ckpt = tmp_path / "ck.npz"
    record = _run(20 * FRAME, ckpt)
    assert record.rows() == 21  # frames 0 .. 20
    with np.load(ckpt) as data:
        assert not [k for k in data.files if k.startswith("extra_record_series_")]
        assert int(data["extra_record_rows"]) == 21
    # a checkpoint every 3 frames (at frames 3, 6, .. 18: rows 0-3, 4-6, ...) and at the end (rows 19-20)
    firsts = sorted(int(p.stem) for p in (tmp_path / "ck.record").glob("*.npz"))
    assert firsts == [0, 4, 7, 10, 13, 16, 19]
    got, want = read_record(ckpt), record.arrays()
    assert sorted(got) == sorted(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_a_resumed_run_continues_the_pieces_and_refuses_another_runs(tmp_path):
    """Stopped at frame 10 and resumed to 20: the record equals the uninterrupted run's bit for bit;
    the same resume with a piece of another run in its place is refused, naming the piece."""
    whole = _run(20 * FRAME, tmp_path / "whole.npz")
    part = tmp_path / "part"
    part.mkdir()
    _run(10 * FRAME, part / "ck.npz")
    keep = tmp_path / "keep"
    shutil.copytree(part, keep)
    resumed = _run(20 * FRAME, part / "ck.npz", resume=part / "ck.npz")
    want = whole.arrays()
    for got in (resumed.arrays(), read_record(part / "ck.npz")):
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    other = tmp_path / "other"
    other.mkdir()
    _run(10 * FRAME, other / "ck.npz")
    shutil.copy(record_piece_path(other / "ck.npz", 4), record_piece_path(keep / "ck.npz", 4))
    with pytest.raises(CorruptFile, match=r"record piece .*ck.record/00000004.npz does not belong"):
        _run(20 * FRAME, keep / "ck.npz", resume=keep / "ck.npz")


def test_a_checkpoint_with_the_series_inside_still_resumes(tmp_path):
    """A checkpoint of the earlier form (the series inside it, no pieces) resumes, and the resumed run's
    record equals the uninterrupted run's; its next checkpoint has pieces from row 0."""
    from warpdem.checkpoint import CHECKPOINT_FORMAT
    from warpdem.files import load_checked_npz, save_checked_npz

    whole = _run(20 * FRAME, tmp_path / "whole.npz")
    ckpt = tmp_path / "ck.npz"
    _run(10 * FRAME, ckpt)
    data = load_checked_npz(ckpt, "checkpoint", CHECKPOINT_FORMAT)
    series = {f"extra_record_{k}": v for k, v in read_record(ckpt).items() if k.startswith("series_")}
    data = {k: v for k, v in data.items() if k not in ("extra_record_rows", "extra_record_token")}
    save_checked_npz(ckpt, "checkpoint", CHECKPOINT_FORMAT, **data, **series)
    for piece in (tmp_path / "ck.record").glob("*.npz"):
        piece.unlink()
    resumed = _run(20 * FRAME, ckpt, resume=ckpt)
    want = whole.arrays()
    for got in (resumed.arrays(), read_record(ckpt)):
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert record_piece_path(ckpt, 0).exists()
