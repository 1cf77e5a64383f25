"""USD output: time-sampled ``UsdGeom.Points`` for the particles and the fluid cells.

A viewer (usdview, Omniverse, Blender) needs: ``metersPerUnit = 1`` (everything is SI),
``upAxis = Z``, ``timeCodesPerSecond`` (here the number of output frames per simulated
second, so playback is in simulated real time), start/end time codes, a default prim,
and an extent on every frame.  Time code ``k`` is output frame ``k``.

The stage is saved after every ``save_every`` frames (USD writes a temporary file and
renames it), so a run that is interrupted leaves a readable file with every frame
saved so far.  The same frames go to a ParaView ``.pvd`` series beside it (warpdem/vtk.py) unless
``paraview = False``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from .errors import ConfigError, check_positive_int


def _vec3f_array(a: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


def _float_array(a: np.ndarray) -> Vt.FloatArray:
    return Vt.FloatArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32))


class UsdWriter:
    """Writes particle and fluid-cell frames to one USD file.

    path          output file (.usd, .usda or .usdc)
    frame_rate    output frames per simulated second [1/s] (becomes timeCodesPerSecond)
    save_every    save the stage after this many frames (1: every frame)
    paraview      also write the frames as a ParaView ``.pvd`` series beside the file (warpdem/vtk.py)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        frame_rate: float,
        save_every: int = 1,
        append: bool = False,
        paraview: bool = True,
    ) -> None:
        if not frame_rate > 0.0:
            raise ConfigError(f"frame_rate = {frame_rate!r} 1/s must be > 0")
        self.path = Path(path)
        self.vtk = None
        if paraview:
            from .vtk import VtkSeries

            self.vtk = VtkSeries(self.path.with_suffix(".pvd"), frame_rate, append=append)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.save_every = check_positive_int("save_every", save_every)
        self.frame_rate = float(frame_rate)
        self._particles = None
        self._fluid = None
        self._frames = 0
        self._last_code = -1
        if append and self.path.exists():
            self._reopen()
            return
        self.stage = Usd.Stage.CreateNew(str(self.path))
        UsdGeom.SetStageMetersPerUnit(self.stage, 1.0)
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z)
        self.stage.SetTimeCodesPerSecond(frame_rate)
        self.stage.SetFramesPerSecond(frame_rate)
        self.stage.SetStartTimeCode(0)
        self.stage.SetEndTimeCode(0)
        world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(world.GetPrim())
        self.stage.GetRootLayer().customLayerData = {"generator": "warpdem", "units": "SI (m, s, kg, Pa)"}

    def _reopen(self) -> None:
        """Continue an existing file (a resumed run): later frames overwrite or extend it."""
        self.stage = Usd.Stage.Open(str(self.path))
        self._last_code = int(self.stage.GetEndTimeCode())
        prim = self.stage.GetPrimAtPath("/World/particles")
        if prim:
            pts = UsdGeom.Points(prim)
            api = UsdGeom.PrimvarsAPI(pts)
            radii = 0.5 * np.array(pts.GetWidthsAttr().Get(), dtype=np.float64)
            self._particles = (pts, api.GetPrimvar("displacement"), api.GetPrimvar("speed"), radii)
        prim = self.stage.GetPrimAtPath("/World/fluid")
        if prim:
            pts = UsdGeom.Points(prim)
            api = UsdGeom.PrimvarsAPI(pts)
            self._fluid = (pts, {k: api.GetPrimvar(k) for k in ("velocity", "pressure", "p_ex", "porosity")})

    @property
    def frame_count(self) -> int:
        return self._last_code + 1

    def _code(self, frame: int) -> Usd.TimeCode:
        if frame > self._last_code:
            self._last_code = frame
            self.stage.SetEndTimeCode(frame)
        return Usd.TimeCode(frame)

    def add_particle_frame(
        self,
        frame: int,
        positions: np.ndarray,
        radii: np.ndarray,
        velocities: np.ndarray,
        displacement: np.ndarray,
        fixed: np.ndarray,
        ids: np.ndarray | None = None,
    ) -> None:
        """Frame ``frame`` of the particles: centres [m], radii [m], velocities [m/s], displacement from
        the start [m], fixed flag (1 = wall particle), ids (default 0..N-1)."""
        code = self._code(frame)
        if self._particles is None:
            pts = UsdGeom.Points.Define(self.stage, "/World/particles")
            pts.CreateWidthsAttr().Set(_float_array(2.0 * np.asarray(radii)))
            pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
            n = len(radii)
            pts.CreateIdsAttr().Set(Vt.Int64Array.FromNumpy(np.arange(n, dtype=np.int64) if ids is None else ids))
            api = UsdGeom.PrimvarsAPI(pts)
            fx = api.CreatePrimvar("fixed", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex)
            fx.Set(Vt.IntArray.FromNumpy(np.asarray(fixed, dtype=np.int32)))
            self._particles = (
                pts,
                api.CreatePrimvar("displacement", Sdf.ValueTypeNames.Vector3fArray, UsdGeom.Tokens.vertex),
                api.CreatePrimvar("speed", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex),
                np.asarray(radii, dtype=np.float64),
            )
        pts, disp, speed, r = self._particles
        pts.GetPointsAttr().Set(_vec3f_array(positions), code)
        pts.GetVelocitiesAttr().Set(_vec3f_array(velocities), code)
        disp.Set(_vec3f_array(displacement), code)
        speed.Set(_float_array(np.linalg.norm(velocities, axis=1)), code)
        lo = (positions - r[:, None]).min(axis=0) if len(r) else np.zeros(3)
        hi = (positions + r[:, None]).max(axis=0) if len(r) else np.zeros(3)
        pts.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), code)
        if self.vtk is not None:
            self.vtk.add_particles(frame, positions, r, velocities, displacement, fixed, ids)
        self._after_frame()

    def add_fluid_frame(
        self,
        frame: int,
        centers: np.ndarray,
        velocity: np.ndarray,
        pressure: np.ndarray,
        p_ex: np.ndarray | None,
        porosity: np.ndarray | None,
        cell_size: float | None = None,
    ) -> None:
        """Frame ``frame`` of the fluid cells: centres (M, 3) [m], cell-centre velocity (M, 3) [m/s],
        pressure [Pa], excess pore pressure [Pa], porosity [-] (any of the last two may be None)."""
        code = self._code(frame)
        centers = np.asarray(centers).reshape(-1, 3)
        count = centers.shape[0]
        if self._fluid is None:
            pts = UsdGeom.Points.Define(self.stage, "/World/fluid")
            width = cell_size if cell_size is not None else 1e-3
            pts.CreateWidthsAttr().Set(_float_array(np.full(count, 0.3 * width)))
            pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
            pts.GetPointsAttr().Set(_vec3f_array(centers))
            lo, hi = centers.min(axis=0), centers.max(axis=0)
            pts.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
            api = UsdGeom.PrimvarsAPI(pts)
            names = {
                "velocity": Sdf.ValueTypeNames.Vector3fArray,
                "pressure": Sdf.ValueTypeNames.FloatArray,
                "p_ex": Sdf.ValueTypeNames.FloatArray,
                "porosity": Sdf.ValueTypeNames.FloatArray,
            }
            self._fluid = (pts, {k: api.CreatePrimvar(k, t, UsdGeom.Tokens.vertex) for k, t in names.items()})
        pts, pv = self._fluid
        pts.GetPointsAttr().Set(_vec3f_array(centers), code)
        lo, hi = centers.min(axis=0), centers.max(axis=0)
        pts.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), code)
        pts.GetVelocitiesAttr().Set(_vec3f_array(np.asarray(velocity).reshape(-1, 3)), code)
        pv["velocity"].Set(_vec3f_array(np.asarray(velocity).reshape(-1, 3)), code)
        pv["pressure"].Set(_float_array(np.asarray(pressure).reshape(-1)), code)
        if p_ex is not None:
            pv["p_ex"].Set(_float_array(np.asarray(p_ex).reshape(-1)), code)
        if porosity is not None:
            pv["porosity"].Set(_float_array(np.asarray(porosity).reshape(-1)), code)
        if self.vtk is not None:
            self.vtk.add_fluid(frame, centers, velocity, pressure, p_ex, porosity)
        self._after_frame()

    def _after_frame(self) -> None:
        self._frames += 1
        if self._frames % self.save_every == 0:
            self.save()

    def save(self) -> None:
        self.stage.GetRootLayer().Save()
        if self.vtk is not None:
            self.vtk.save()

    def close(self) -> None:
        """Save the stage; the file stays valid and can be reopened."""
        self.save()


def write_particle_frame(writer: UsdWriter, sim, frame: int) -> None:
    """Convenience: write the current particle state of ``sim`` as frame ``frame``."""
    s = sim.state()
    m = sim.model
    writer.add_particle_frame(frame, s.x, m.host.radius, s.v, s.x - m.host.x0, m.host.fixed)


def write_frame(writer: UsdWriter, sim, frame: int, gravity: tuple, cell_size: float | None = None) -> None:
    """Convenience: the particles of ``sim`` and its fluid cells (total pressure under ``gravity`` [m/s^2],
    the solver's pressure, porosity) as frame ``frame``."""
    write_particle_frame(writer, sim, frame)
    f = sim.fluid
    writer.add_fluid_frame(
        frame, f.cell_centers(), f.cell_velocity(), f.total_pressure(gravity), f.pressure(), f.porosity(), cell_size
    )
