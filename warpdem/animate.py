"""``warpdem animate DIR``: an MP4 (or, without an encoder, a GIF) of a run, drawn from its USD file.

One panel per run (an ensemble's folder: its worlds with a USD, side by side, at most four): the x-z
plane (for a 3-D run the middle layer of cells in y, and the particles near it), the particles drawn
to scale and coloured by their displacement since the start or by their speed, the excess pore
pressure p_ex of the fluid cells behind them (a diverging colour scale, centred on zero, fixed over
the whole run), the fluid velocity as arrows, and on screen the simulated time and, for a shaken
scene, the table's acceleration and displacement (from the run's ``config.toml``: a(t) = A sin(2 pi f
t + phase), ``warpdem.Sinusoid``).  At most ``max_frames`` output frames are drawn (every k-th).

The figure is laid out and its unchanging parts drawn once; a frame redraws only the panels' boxes and
the time line over them (``Film``), and its raw RGBA pixels go down a pipe to the ffmpeg that
``imageio-ffmpeg`` ships (H.264); Pillow makes a GIF when that encoder cannot be used.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from .errors import ConfigError

log = logging.getLogger("warpdem")

COLORS = ("displacement", "speed")


class _Run:
    """What one panel draws: per time code the particles and the fluid cells of a USD file."""

    def __init__(self, usd: Path) -> None:
        from pxr import Usd, UsdGeom

        self.path = usd
        stage = self.stage = Usd.Stage.Open(str(usd))  # kept: its prims live as long as it does
        self.rate = stage.GetTimeCodesPerSecond()
        self.codes = list(range(int(stage.GetStartTimeCode()), int(stage.GetEndTimeCode()) + 1))
        self.particles = stage.GetPrimAtPath("/World/particles")
        self.fluid = stage.GetPrimAtPath("/World/fluid")
        self.table = _table(usd.parent)
        if self.particles:
            pts = UsdGeom.Points(self.particles)
            self.radius = 0.5 * np.array(pts.GetWidthsAttr().Get(), np.float64)
            api = UsdGeom.PrimvarsAPI(pts)
            self.fixed = np.array(api.GetPrimvar("fixed").Get(), np.int32)
            self._points, self._disp = pts.GetPointsAttr(), api.GetPrimvar("displacement")
            self._speed = api.GetPrimvar("speed")
        if self.fluid:
            pts = UsdGeom.Points(self.fluid)
            api = UsdGeom.PrimvarsAPI(pts)
            self.centers = np.array(pts.GetPointsAttr().Get(self.codes[0]), np.float64)
            self._p_ex, self._vel = api.GetPrimvar("p_ex"), api.GetPrimvar("velocity")

    def particles_at(self, code: int):
        x = np.array(self._points.Get(code), np.float64)
        disp = np.array(self._disp.Get(code), np.float64)
        speed = np.array(self._speed.Get(code), np.float64)
        return x, np.linalg.norm(disp, axis=1), speed

    def fluid_at(self, code: int):
        p = self._p_ex.Get(code)
        p = np.zeros(len(self.centers)) if p is None else np.array(p, np.float64)
        return p, np.array(self._vel.Get(code), np.float64).reshape(-1, 3)


def _table(folder: Path):
    """The table's a(t) and displacement of a shaken run (config.toml), else None."""
    import tomllib

    cfg = folder / "config.toml"
    if not cfg.exists():
        return None
    params = tomllib.loads(cfg.read_text()).get("params", {})
    if not {"amplitude", "frequency"} <= set(params):
        return None
    from .simulation import Sinusoid

    return Sinusoid(float(params["amplitude"]), float(params["frequency"]), phase=float(params.get("phase", 0.0)))


def runs_of(folder: Path) -> list[_Run]:
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder")
    own = sorted(folder.glob("*.usdc")) + sorted(folder.glob("*.usda")) + sorted(folder.glob("*.usd"))
    if own:
        # the run's last stage (a scene's main output, e.g. shaking.usdc, not its deposition's)
        return [_Run(max(own, key=lambda p: p.stat().st_mtime))]
    worlds = sorted((folder / "worlds").glob("w*/*.usdc")) if (folder / "worlds").is_dir() else []
    if worlds:
        return [_Run(p) for p in worlds[:4]]
    raise ConfigError(f"{folder} holds no USD file to animate (nor an ensemble's worlds with one)")


def animate(folder, out=None, color: str = "displacement", max_frames: int = 150, fps: int = 20, dpi: int = 90) -> Path:
    """Draw the run (or the ensemble) in ``folder``; returns the file written (``animation.mp4``, or
    ``animation.gif`` without an encoder)."""
    logging.getLogger("matplotlib").setLevel(logging.WARNING)  # not its font searches
    if color not in COLORS:
        raise ConfigError(f"color = {color!r} must be one of {COLORS}")
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
        raise ConfigError(f"max_frames = {max_frames!r} must be an integer >= 1")
    folder = Path(folder)
    runs = runs_of(folder)
    codes = runs[0].codes
    shown = codes[:: max(1, math.ceil(len(codes) / max_frames))]
    film = Film(runs, color, shown, dpi)
    target = Path(out) if out is not None else folder / "animation.mp4"
    if target.suffix.lower() != ".gif":
        try:
            _write_mp4(film, target, fps)
            return target
        except Exception as exc:  # no encoder, or it failed: a GIF with Pillow
            log.warning("no MP4 encoder (%s): writing a GIF", exc)
            target = target.with_suffix(".gif")
    _write_gif(film, target, fps)
    return target


class Film:
    """The animation's figure, laid out once.  Its background (the colour bars, the panels' axes: tick
    marks, tick labels and axis labels; their titles) is drawn once; each frame sets the panels' data
    (particle offsets and colours, the p_ex mesh, the arrows), pastes the background back and draws
    over it only the panels' boxes (their patch, data, spines and inner texts) and the time line:
    blitting on matplotlib's Agg canvas.  A frame overlaps nothing of the background but the tick
    marks' inner ends, which the spines cover, as in the full draw, where they come after the data:
    a frame is the figure a full redraw gives (``redrawn``), pixel for pixel."""

    def __init__(self, runs: list[_Run], color: str, shown: list[int], dpi: int) -> None:
        from matplotlib.animation import adjusted_figsize
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.runs, self.shown = runs, shown
        size = adjusted_figsize(4.6 * len(runs), 6.2, dpi, 2)  # even pixel counts (h264's 4:2:0 frames)
        fig = self.fig = Figure(figsize=size, dpi=dpi, layout="constrained")
        self.canvas = FigureCanvasAgg(fig)
        self.axes = fig.subplots(1, len(runs), squeeze=False)[0]
        self.updates = []
        for ax, run in zip(self.axes, runs, strict=True):
            self.updates.append(_panel(ax, fig, run, color, shown))
            title = run.path.parent.name if len(runs) > 1 else run.path.name
            ax.set_title(title, fontsize=8, y=1.0)  # where it goes (nothing above a panel), not placed again each frame
        self.text = fig.suptitle("", fontsize=9)
        self._set(0)
        self.canvas.draw()  # lays the figure out (the same for every frame: fixed limits, scales, labels) ...
        fig.set_layout_engine("none")  # ... and keeps it
        self._show(axes=True, rest=False)
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(fig.bbox)
        self._show(axes=False, rest=True)
        self.size = self.canvas.get_width_height()  # (width, height) [pixels]

    def __len__(self) -> int:
        return len(self.shown)

    def _show(self, axes: bool, rest: bool) -> None:
        """Shows or hides the panels' axes (ticks and labels) and titles, outside the panels' boxes, and
        the rest of the panels with the time line."""
        for ax in self.axes:
            for artist in (ax.xaxis, ax.yaxis, ax.title):
                artist.set_visible(axes)
            for artist in (ax.patch, *ax.spines.values(), *ax.collections, *ax.texts):
                artist.set_visible(rest)
        self.text.set_visible(rest)

    def _set(self, k: int) -> None:
        """The artists' data for frame k."""
        for update in self.updates:
            update(k)
        t = self.shown[k] / self.runs[0].rate
        line = f"t = {t:.4f} s"
        table = self.runs[0].table
        if table is not None:
            a = float(table(t)[0])
            x = float(table.displacement(np.array([t]))[0, 0])
            line += f"    table: a = {a:+.2f} m/s^2, displacement {1e3 * x:+.3f} mm"
        self.text.set_text(line)

    def frame(self, k: int) -> memoryview:
        """Frame k, RGBA, (height, width, 4) bytes of the canvas (valid until the next frame)."""
        self._set(k)
        self.canvas.restore_region(self.background)
        for artist in (*self.axes, self.text):
            self.fig.draw_artist(artist)
        return self.canvas.buffer_rgba()

    def redrawn(self, k: int) -> np.ndarray:
        """Frame k from a full redraw of the figure (what ``frame`` reproduces), a copy."""
        self._set(k)
        self._show(axes=True, rest=True)
        try:
            self.canvas.draw()
            return np.array(self.canvas.buffer_rgba())
        finally:
            self._show(axes=False, rest=True)


def _write_mp4(film: Film, target: Path, fps: int, bitrate_kbps: int = 1800) -> None:
    """H.264 in an MP4 (yuv420p), the raw RGBA frames piped to the ffmpeg of ``imageio-ffmpeg`` (the
    command line of matplotlib's ``FFMpegWriter``); a failure removes what ffmpeg wrote."""
    import contextlib
    import subprocess
    import tempfile

    import imageio_ffmpeg

    width, height = film.size
    command = [imageio_ffmpeg.get_ffmpeg_exe(), "-f", "rawvideo", "-vcodec", "rawvideo", "-s", f"{width}x{height}"]
    command += ["-pix_fmt", "rgba", "-framerate", str(fps), "-loglevel", "error", "-i", "pipe:"]
    command += ["-vcodec", "h264", "-pix_fmt", "yuv420p", "-b", f"{bitrate_kbps}k", "-y", str(target)]
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err)
        try:
            try:
                for k in range(len(film)):
                    proc.stdin.write(film.frame(k))
            except BrokenPipeError:
                pass  # ffmpeg stopped: its exit status and message follow
            finally:
                with contextlib.suppress(BrokenPipeError):
                    proc.stdin.close()
                proc.wait()
            if proc.returncode:
                err.seek(0)
                message = " ".join(err.read().decode(errors="replace").split())  # one line
                raise RuntimeError(f"ffmpeg exited with {proc.returncode}: {message}")
        except BaseException:
            if target.is_file():
                target.unlink()
            raise


def _write_gif(film: Film, target: Path, fps: int) -> None:
    from PIL import Image

    frames = [Image.fromarray(np.asarray(film.frame(k))).convert("RGB") for k in range(len(film))]
    frames[0].save(target, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)


def _panel(ax, fig, run: _Run, color: str, shown: list[int]):
    """Set up one run's panel; returns update(k), which sets the artists to frame k (code shown[k])."""
    from matplotlib.collections import EllipseCollection

    artists_fluid = None
    y_mid = None
    if run.fluid:
        c = run.centers
        ys = np.unique(np.round(c[:, 1], 12))
        y_mid = ys[len(ys) // 2]
        layer = np.isclose(c[:, 1], y_mid)
        fluid = [(p[layer], v[layer]) for p, v in map(run.fluid_at, shown)]  # the layer's p_ex, velocity per frame
        xs, zs = np.unique(np.round(c[layer, 0], 12)), np.unique(np.round(c[layer, 2], 12))
        dx = xs[1] - xs[0] if len(xs) > 1 else 1.0
        dz = zs[1] - zs[0] if len(zs) > 1 else 1.0
        ix = np.rint((c[layer, 0] - xs[0]) / dx).astype(int)
        iz = np.rint((c[layer, 2] - zs[0]) / dz).astype(int)
        bound = max(max(float(np.abs(p).max()) for p, _v in fluid), 1e-12)
        grid = np.zeros((len(zs), len(xs)))
        mesh = ax.pcolormesh(
            np.append(xs - dx / 2, xs[-1] + dx / 2) * 1e3,
            np.append(zs - dz / 2, zs[-1] + dz / 2) * 1e3,
            grid,
            cmap="coolwarm",
            vmin=-bound,
            vmax=bound,
        )
        fig.colorbar(mesh, ax=ax, label="p_ex [Pa]", location="bottom", shrink=0.8, pad=0.02)
        top_speed = max(max(float(np.linalg.norm(v, axis=1).max()) for _p, v in fluid), 1e-12)
        quiver = ax.quiver(  # the fastest cell of the run: an arrow of 0.9 cell
            c[layer, 0] * 1e3,
            c[layer, 2] * 1e3,
            np.zeros(ix.size),
            np.zeros(ix.size),
            color="k",
            angles="xy",
            scale_units="xy",
            scale=top_speed / (0.9 * min(dx, dz) * 1e3),
            width=0.004,
        )
        ax.text(
            0.01,
            0.99,
            f"arrows: fluid velocity (longest {1e3 * top_speed:.3g} mm/s)",
            transform=ax.transAxes,
            va="top",
            fontsize=7,
        )
        extent = ((xs[0] - dx / 2) * 1e3, (xs[-1] + dx / 2) * 1e3, (zs[0] - dz / 2) * 1e3, (zs[-1] + dz / 2) * 1e3)
        artists_fluid = (ix, iz, mesh, quiver, grid)
    coll = None
    if run.particles:
        x0, _, _ = run.particles_at(run.codes[0])
        near = np.ones(len(x0), bool)
        if y_mid is not None and np.ptp(x0[:, 1]) > 4 * run.radius.max():  # 3-D: the particles near the layer
            near = np.abs(x0[:, 1] - y_mid) < 2 * run.radius.max()
        d = 2e3 * run.radius[near]
        coll = EllipseCollection(
            d, d, np.zeros(d.size), units="xy", offsets=x0[near][:, [0, 2]] * 1e3, transOffset=ax.transData
        )
        coll.set_cmap("viridis")
        column = 1 if color == "displacement" else 2
        parts = []  # per frame: the drawn particles' x, z [mm] and |displacement| [m] or speed [m/s]
        for part in map(run.particles_at, shown):
            parts.append((part[0][near][:, [0, 2]] * 1e3, part[column][near]))
        free = run.fixed[near] == 0
        top = max(max(float(v[free].max()) if free.any() else 0.0 for _xz, v in parts), 1e-12)
        coll.set_clim(0.0, 1e3 * top)
        coll.set_edgecolor("k")
        coll.set_linewidth(0.2)
        ax.add_collection(coll)
        unit = "displacement [mm]" if color == "displacement" else "speed [mm/s]"
        fig.colorbar(coll, ax=ax, label=f"particle {unit}", location="bottom", shrink=0.8, pad=0.02)
        if not run.fluid:
            pad = 2e3 * run.radius.max()
            ax.set(xlim=(x0[:, 0].min() * 1e3 - pad, x0[:, 0].max() * 1e3 + pad))
            ax.set(ylim=(x0[:, 2].min() * 1e3 - pad, x0[:, 2].max() * 1e3 + pad))
    if run.fluid:
        ax.set(xlim=extent[:2], ylim=extent[2:])
    ax.set(xlabel="x [mm]", ylabel="z [mm]", aspect="equal")

    def update(k: int) -> None:
        if artists_fluid is not None:
            ix, iz, mesh, quiver, grid = artists_fluid
            p, v = fluid[k]
            grid[iz, ix] = p
            mesh.set_array(grid.ravel())
            quiver.set_UVC(v[:, 0], v[:, 2])
        if coll is not None:
            xz, value = parts[k]
            coll.set_offsets(xz)
            coll.set_array(1e3 * value)

    return update


__all__ = ["COLORS", "Film", "animate"]
