"""ParaView output: a ``.pvd`` time series of the particles and the fluid cells (VTK XML).

Each output frame is two VTK unstructured-grid files written with meshio (``<stem>_vtk/particles_NNNNN.vtu``:
one vertex per particle with ``radius``, ``diameter``, ``velocity``, ``displacement``, ``speed``,
``fixed``, ``id``; ``fluid_NNNNN.vtu``: one vertex per cell centre with ``velocity``, ``pressure``,
``p_ex``, ``porosity``), the same fields as the USD (warpdem/usd.py); the ``.pvd`` collection lists
them with their simulated time [s] (part 0: particles, part 1: fluid).  Open the ``.pvd`` in ParaView
and draw the particles with the Point Gaussian representation, scale array ``radius``.

Every file is written to a temporary name and renamed, so an interrupted run leaves whole files; the
collection is rewritten with the USD's saves and at the end.  A resumed run (``append``) keeps the
collection's earlier frames.
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .files import atomic_write_text


def _write_vtu(path: Path, points: np.ndarray, point_data: dict[str, np.ndarray]) -> None:
    import meshio

    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    cells = [("vertex", np.arange(points.shape[0], dtype=np.int64).reshape(-1, 1))]
    mesh = meshio.Mesh(points, cells, point_data={k: np.ascontiguousarray(v) for k, v in point_data.items()})
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.vtu")
    os.close(fd)
    try:
        meshio.write(tmp, mesh, file_format="vtu", compression=None)  # half the time of zlib; the frames are small
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class VtkSeries:
    """Frames of particles and fluid cells as VTK files with a ``.pvd`` collection (module docstring).

    path        the collection (``.pvd``); the frames go to ``<stem>_vtk/`` beside it
    frame_rate  output frames per simulated second [1/s] (frame k is at t = k / frame_rate)
    append      continue an existing collection (a resumed run)
    """

    def __init__(self, path: str | os.PathLike, frame_rate: float, append: bool = False) -> None:
        self.path = Path(path)
        self.folder = self.path.with_name(self.path.stem + "_vtk")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.frame_rate = float(frame_rate)
        self.entries: dict[tuple[int, int], str] = {}  # (frame, part) -> file, relative to the .pvd
        if append and self.path.exists():
            for ds in ET.parse(self.path).getroot().iter("DataSet"):
                frame = round(float(ds.get("timestep")) * self.frame_rate)
                self.entries[(frame, int(ds.get("part")))] = ds.get("file")

    def _add(self, frame: int, part: int, name: str, points, data) -> None:
        file = self.folder / f"{name}_{int(frame):05d}.vtu"
        _write_vtu(file, points, data)
        self.entries[(int(frame), part)] = f"{self.folder.name}/{file.name}"

    def add_particles(self, frame, positions, radii, velocities, displacement, fixed, ids=None) -> None:
        n = len(radii)
        v = np.asarray(velocities, np.float64).reshape(-1, 3)
        self._add(
            frame,
            0,
            "particles",
            positions,
            {
                "radius": np.asarray(radii, np.float64),
                "diameter": 2.0 * np.asarray(radii, np.float64),
                "velocity": v,
                "displacement": np.asarray(displacement, np.float64).reshape(-1, 3),
                "speed": np.linalg.norm(v, axis=1),
                "fixed": np.asarray(fixed, np.int32),
                "id": np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, np.int64),
            },
        )

    def add_fluid(self, frame, centers, velocity, pressure, p_ex=None, porosity=None) -> None:
        centers = np.asarray(centers, np.float64).reshape(-1, 3)
        data = {
            "velocity": np.asarray(velocity, np.float64).reshape(-1, 3),
            "pressure": np.asarray(pressure, np.float64).reshape(-1),
        }
        if p_ex is not None:
            data["p_ex"] = np.asarray(p_ex, np.float64).reshape(-1)
        if porosity is not None:
            data["porosity"] = np.asarray(porosity, np.float64).reshape(-1)
        self._add(frame, 1, "fluid", centers, data)

    def save(self) -> None:
        """Write the collection: every frame so far, in time order."""
        root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
        coll = ET.SubElement(root, "Collection")
        for (frame, part), file in sorted(self.entries.items()):
            ET.SubElement(coll, "DataSet", timestep=repr(frame / self.frame_rate), group="", part=str(part), file=file)
        ET.indent(root)
        atomic_write_text(self.path, ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n")


def read_series(path: str | os.PathLike) -> list[tuple[float, int, object]]:
    """(time [s], part, meshio.Mesh) of every data set of a ``.pvd`` collection, read back with meshio."""
    import meshio

    path = Path(path)
    out = []
    for ds in ET.parse(path).getroot().iter("DataSet"):
        out.append((float(ds.get("timestep")), int(ds.get("part")), meshio.read(path.parent / ds.get("file"))))
    return out


__all__ = ["VtkSeries", "read_series"]
