"""Files that are never half-written and can be checked: atomic writes, and .npz files that carry
their kind, a format version and a checksum of their contents (checkpoints, settled packings).

A reader gets either the arrays that were written or a :class:`CorruptFile` error that names the file
and what is wrong with it (truncated, not an .npz, another kind of file, another format version, a
checksum that does not match), never a traceback from the zip reader.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import ConfigError

#: keys every checked file holds beside its arrays
KIND, FORMAT, CHECKSUM = "file_kind", "file_format", "file_checksum"


class CorruptFile(ConfigError):
    """A file that cannot be used as what it claims to be (the message says why)."""


@contextmanager
def _atomic(path: str | os.PathLike, mode: str, suffix: str):
    """A file object on a temporary file beside ``path``; synced and renamed to ``path`` on success,
    removed on any failure (so ``path`` is the old file or the whole new one, never a part)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write through a temporary file in the same folder and rename: never a truncated file."""
    with _atomic(path, "w", ".tmp") as f:
        f.write(text)


def atomic_save_npz(path: str | os.PathLike, **arrays) -> None:
    """np.savez through a temporary file in the same folder, synced to disk, then renamed."""
    with _atomic(path, "wb", ".tmp.npz") as f:
        np.savez(f, **arrays)


def json_default(o):
    """NumPy scalars and arrays as JSON numbers and lists (``json.dumps(default=...)``)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def write_json(path: str | os.PathLike, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, default=json_default, allow_nan=True) + "\n")


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 of the arrays: each name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checked_npz(path: str | os.PathLike, kind: str, version: int, **arrays) -> None:
    """:func:`atomic_save_npz` of ``arrays`` with the file's kind, format version and checksum."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for reserved in (KIND, FORMAT, CHECKSUM):
        if reserved in arrays:
            raise ValueError(f"{reserved} is a reserved name")
    arrays[KIND] = np.array(kind)
    arrays[FORMAT] = np.array(int(version), np.int64)
    arrays[CHECKSUM] = np.array(checksum(arrays))
    atomic_save_npz(path, **arrays)


def load_checked_npz(path: str | os.PathLike, kind: str, version: int) -> dict[str, np.ndarray]:
    """The arrays of a :func:`save_checked_npz` file of this ``kind`` and format ``version``, checked
    against its checksum (the file keys are left out); :class:`CorruptFile` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{kind} {path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as exc:
        raise CorruptFile(f"{kind} {path} is truncated or not an .npz file ({type(exc).__name__}: {exc})") from None
    if KIND not in data or CHECKSUM not in data or FORMAT not in data:
        raise CorruptFile(
            f"{kind} {path} carries no format version or checksum: written by an older warpdem or by other code"
        )
    found = str(data[KIND])
    if found != kind:
        raise CorruptFile(f"{path} is a {found} file, not a {kind}")
    if int(data[FORMAT]) != int(version):
        raise CorruptFile(f"{kind} {path} has format {int(data[FORMAT])}; this warpdem reads format {version}")
    stored = str(data.pop(CHECKSUM))
    if checksum(data) != stored:
        raise CorruptFile(f"{kind} {path} is corrupt: its contents do not match its checksum")
    data.pop(KIND)
    data.pop(FORMAT)
    return data


def differences(theirs: dict, ours: dict, where: str, prefix: str = "") -> list[str]:
    """'key = A in the <where>, B here' for every entry in which the identity a file stores (``theirs``)
    and the one the caller expects (``ours``) differ; nested dictionaries by dotted keys."""
    out = []
    for k in sorted(set(theirs) | set(ours)):
        a, b = theirs.get(k, "(not set)"), ours.get(k, "(not set)")
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, where, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k} = {a} in the {where}, {b} here")
    return out


def move_aside(path: Path) -> Path:
    """Rename a bad file to ``<name>.bad-<n>`` beside it (kept for a look, out of the way); the new name."""
    n = 0
    while True:
        target = path.with_name(f"{path.name}.bad-{n}")
        if not target.exists():
            os.replace(path, target)
            return target
        n += 1


__all__ = [
    "CorruptFile",
    "atomic_save_npz",
    "atomic_write_text",
    "checksum",
    "differences",
    "load_checked_npz",
    "move_aside",
    "save_checked_npz",
    "write_json",
]
