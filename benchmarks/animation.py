"""Time of ``warpdem.animate`` on a finished run's files (the animation a run draws at its end).

Draws ``DIR``'s animation ``--repeat`` times into a scratch folder and prints, for each time and for
the best, the seconds in all (wall clock, and the CPU time of this process and of the encoder, which
a loaded machine changes less), per frame, and (where ``warpdem.animate`` has its ``Film``) how they
split into reading the USD and laying the figure out, and drawing and encoding the frames; with the
matplotlib backend and the encoder's frame size.

    PYTHONPATH=$PWD python -m warpdem.cli run seed_shaking --device cpu --out runs/seed --force
    PYTHONPATH=$PWD python benchmarks/animation.py runs/seed --repeat 2
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import matplotlib

from warpdem import animate as anim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path, help="a finished run's folder (its USD file and config.toml)")
    ap.add_argument("--repeat", type=int, default=2, help="times to draw it (the best is reported)")
    ap.add_argument("--max-frames", type=int, default=150, help="as `warpdem animate --max-frames`")
    args = ap.parse_args()
    totals, cpus = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            target = Path(tmp) / f"a{i}.mp4"
            t0, c0 = time.perf_counter(), _cpu()
            path = anim.animate(args.dir, out=target, max_frames=args.max_frames)
            total, cpu = time.perf_counter() - t0, _cpu() - c0
            totals.append(total)
            cpus.append(cpu)
            frames = _frames(path)
            line = f"run {i}: {path.name}, {frames} frames, {total:.2f} s ({1e3 * total / frames:.1f} ms/frame)"
            line += f", CPU {cpu:.2f} s"
            if hasattr(anim, "Film"):
                line += _split(args.dir, args.max_frames)
            print(line, flush=True)
    best = min(totals)
    line = f"best of {args.repeat}: {best:.2f} s, {1e3 * best / frames:.1f} ms/frame ({frames} frames)"
    print(f"{line}, CPU {min(cpus):.2f} s")
    print(f"matplotlib {matplotlib.__version__}, backend {_backend()}")


def _cpu() -> float:
    """CPU seconds of this process and of its finished children (the encoder)."""
    import resource

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _frames(path: Path) -> int:
    if path.suffix == ".gif":
        from PIL import Image

        return Image.open(path).n_frames
    import imageio_ffmpeg

    return imageio_ffmpeg.count_frames_and_secs(str(path))[0]


def _split(folder: Path, max_frames: int) -> str:
    """Set-up (USD read, layout, background) and frame drawing of ``Film``, timed apart (no encoder)."""
    import math

    t0 = time.perf_counter()
    runs = anim.runs_of(folder)
    codes = runs[0].codes
    film = anim.Film(runs, "displacement", codes[:: max(1, math.ceil(len(codes) / max_frames))], 90)
    t1 = time.perf_counter()
    for k in range(len(film)):
        film.frame(k)
    t2 = time.perf_counter()
    return f"; apart: set-up {t1 - t0:.2f} s, drawing {t2 - t1:.2f} s ({1e3 * (t2 - t1) / len(film):.1f} ms/frame)"


def _backend() -> str:
    return "Agg (FigureCanvasAgg)" if hasattr(anim, "Film") else matplotlib.get_backend()


if __name__ == "__main__":
    main()
