"""Atomic, byte-reproducible file writes: every output file is complete or absent.

Each writer puts the bytes into a temporary file next to the target (``.<name>.<pid>.tmp``,
same directory so the rename cannot cross file systems), flushes it to disk and renames it
over the target with ``os.replace``.  A stage killed at any point (SIGTERM, SIGKILL) leaves
either the old file, the new one, or no file, never a truncated one; a stray ``.tmp`` of a
killed process is removed by DVC with the stage's other outputs before the next run.

The bytes depend on the data only: JSON with sorted keys and a fixed layout, ``.npz``
archives with a fixed time stamp (``numpy.savez`` stamps each member with the current
time, so two runs of the same stage would differ).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip member can carry


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def atomic_write(path: Path | str, write: Callable[[io.BufferedWriter], None]) -> Path:
    """Call ``write(fh)`` on a temporary binary file, then move it to ``path`` (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: Path | str, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def dumps_json(obj: Any, indent: int | None = 2) -> str:
    """The project's JSON layout: sorted keys, ``indent`` spaces, a final newline."""
    return json.dumps(obj, indent=indent, sort_keys=True, allow_nan=True) + "\n"


def atomic_write_json(path: Path | str, obj: Any, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON (:func:`dumps_json`) to ``path`` atomically."""
    return atomic_write_text(path, dumps_json(obj, indent))


def npz_bytes(arrays: Mapping[str, Any], compress: bool = False) -> bytes:
    """The bytes of an ``.npz`` archive of ``arrays`` (readable by ``numpy.load``), with a
    fixed member time stamp and member order = the mapping's order."""
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_DATE)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def atomic_write_npz(path: Path | str, arrays: Mapping[str, Any], compress: bool = False) -> Path:
    """Write ``arrays`` as an ``.npz`` archive (:func:`npz_bytes`) to ``path`` atomically."""
    return atomic_write_bytes(path, npz_bytes(arrays, compress))
