"""Import real cutting recordings (ROS topic exports) into the project's trial format.

Input layout (the published ABB YuMi recordings): ``SRC/DATE/NN/`` per trial with

==================  =============================================  ==========================
file                columns used (after ``%time``, ns)             becomes
==================  =============================================  ==========================
``positions.txt``   ``field.vector.x,y,z``                         ``p`` (m)
``forces.txt``      ``field.wrench.force.x,y,z``                   ``f_s`` (N, not re-tared)
``f_ref.txt``       ``field.vector.x,y,z``                         ``f_r`` (N)
``trajectory.txt``  ``field.data``                                 ``p_d[:, 1]`` (Y set-point)
==================  =============================================  ==========================

(``trajectory.txt`` may be missing: the trial is imported with ``p_d`` all NaN and a
warning, since nothing downstream learns from the set-point; other files in the folder,
e.g. ``velocities.txt``, are ignored)

and ``SRC/descriptions.csv`` (``;`` separated, decimal commas): ``Folder name;Ka;Duration (s);
Sawing range (m);Repetitions;Z decrements (m);Object``.

The topics are irregular (~170-330 Hz) and stamped independently, so each trial is
aligned on the ``%time`` stamps and resampled onto one uniform grid (default 200 Hz, the
control rate) over the common span of positions/forces/f_ref: linear interpolation for
the measured signals, zero-order hold for the trajectory set-point (it is a piecewise
constant command; NaN before its first message).  ``p_d`` X and Z are NaN: the recordings
only carry the sawing (Y) set-point.  A gap longer than ``max_gap_s`` in any measured topic
splits the trial into segments (``<date>_<nn>_s<k>``, each with its own uniform grid);
a segment shorter than ``min_segment_s`` is dropped with a warning.  Each trial logs its
largest gap.  Any malformed file (bad header, wrong column count, non-numeric field,
non-increasing stamps) stops the import with ``path:line`` before anything is written.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from pipeline.data.trial import Trial, save_trial

log = logging.getLogger(__name__)

TOPICS: Dict[str, Tuple[str, ...]] = {
    "positions": ("field.vector.x", "field.vector.y", "field.vector.z"),
    "forces": ("field.wrench.force.x", "field.wrench.force.y", "field.wrench.force.z"),
    "f_ref": ("field.vector.x", "field.vector.y", "field.vector.z"),
    "trajectory": ("field.data",),
}
MEASURED = ("positions", "forces", "f_ref")  # interpolated linearly; define the common span
SET_POINT = "trajectory"  # optional: only p_d's Y, which no stage learns from
TIME_COLUMN = "%time"
DESCRIPTION_COLUMNS = ("Folder name", "Ka", "Duration (s)", "Sawing range (m)", "Repetitions",
                       "Z decrements (m)", "Object")
UNKNOWN_OBJECT = "unknown"


class RecordingFormatError(ValueError):
    """A recordings file is malformed; the message starts with ``path:line``."""


@dataclass
class Topic:
    """One ROS topic export: ``t_ns (n,)`` int64 stamps, ``values (n, k)`` float64."""

    path: Path
    t_ns: np.ndarray
    values: np.ndarray

    def max_gap_s(self, start_ns: int, end_ns: int) -> float:
        """Largest interval between stamps that overlaps [start, end] (s)."""
        d = np.diff(self.t_ns)
        overl = (self.t_ns[1:] > start_ns) & (self.t_ns[:-1] < end_ns)
        return float(d[overl].max()) * 1e-9 if overl.any() else 0.0


@dataclass
class Description:
    """One row of ``descriptions.csv``."""

    folder: str
    ka: float
    duration_s: float
    sawing_range_m: float
    repetitions: int
    z_decrement_m: float
    object: str


@dataclass
class ImportedTrial:
    trial: Trial
    rel_path: Path  # OUT_DIR-relative: <object>/<trial_id>.npz


@dataclass
class ImportSummary:
    trials: List[ImportedTrial] = field(default_factory=list)
    dropped: List[str] = field(default_factory=list)  # segment ids dropped as too short
    warnings: List[str] = field(default_factory=list)

    def per_object(self) -> Dict[str, Dict[str, float]]:
        out: Dict[str, Dict[str, float]] = {}
        for it in self.trials:
            o = out.setdefault(it.trial.object_class, {"trials": 0, "steps": 0, "duration_s": 0.0})
            o["trials"] += 1
            o["steps"] += len(it.trial)
            o["duration_s"] += len(it.trial) / it.trial.meta["rate_hz"]
        return dict(sorted(out.items()))

    def text(self) -> str:
        lines = [f"{'object':<12} {'trials':>6} {'steps':>8} {'duration (s)':>13}"]
        for obj, o in self.per_object().items():
            lines.append(f"{obj:<12} {o['trials']:>6} {o['steps']:>8} {o['duration_s']:>13.1f}")
        n = len(self.trials)
        steps = sum(len(it.trial) for it in self.trials)
        gaps = [it.trial.meta["max_gap_ms"] for it in self.trials]
        lines.append(f"{'total':<12} {n:>6} {steps:>8}")
        if gaps:
            lines.append(f"largest gap per trial: median {np.median(gaps):.1f} ms, max {max(gaps):.1f} ms")
        if self.dropped:
            lines.append(f"dropped short segments: {', '.join(self.dropped)}")
        return "\n".join(lines)


# --------------------------------------------------------------------------- parsing
def read_topic(path: Path, columns: Sequence[str]) -> Topic:
    """Parse one comma-separated topic export; errors name ``path:line``."""
    path = Path(path)
    if not path.exists():
        raise RecordingFormatError(f"{path}: file not found")
    with path.open("r", newline="") as fh:
        lines = fh.read().splitlines()
    if not lines:
        raise RecordingFormatError(f"{path}:1: empty file (expected a header line)")
    header = lines[0].split(",")
    if header[0] != TIME_COLUMN:
        raise RecordingFormatError(f"{path}:1: bad header: first column is {header[0]!r}, expected {TIME_COLUMN!r}")
    missing = [c for c in columns if c not in header]
    if missing:
        raise RecordingFormatError(f"{path}:1: bad header: no column(s) {', '.join(missing)}")
    idx = [header.index(c) for c in columns]
    # (line number, text); blank lines (e.g. a trailing one) carry no sample
    rows = [(i + 2, ln) for i, ln in enumerate(lines[1:]) if ln.strip()]
    n = len(rows)
    t_ns = np.empty(n, dtype=np.int64)
    values = np.empty((n, len(columns)), dtype=np.float64)
    for i, (lineno, ln) in enumerate(rows):
        fields = ln.split(",")
        if len(fields) != len(header):
            raise RecordingFormatError(f"{path}:{lineno}: {len(fields)} columns, the header has {len(header)}")
        try:
            t_ns[i] = int(fields[0])
        except ValueError:
            raise RecordingFormatError(f"{path}:{lineno}: {TIME_COLUMN} {fields[0]!r} is not an integer") from None
        for j, k in enumerate(idx):
            try:
                v = float(fields[k])
            except ValueError:
                raise RecordingFormatError(f"{path}:{lineno}: {header[k]} {fields[k]!r} is not a number") from None
            if not math.isfinite(v):
                raise RecordingFormatError(f"{path}:{lineno}: {header[k]} is {fields[k]!r} (not finite)")
            values[i, j] = v
    if n < 2:
        raise RecordingFormatError(f"{path}: {n} data lines, need at least 2 to interpolate")
    back = np.flatnonzero(np.diff(t_ns) <= 0)
    if back.size:
        raise RecordingFormatError(f"{path}:{rows[int(back[0]) + 1][0]}: {TIME_COLUMN} does not increase "
                                   f"({t_ns[back[0] + 1]} after {t_ns[back[0]]})")
    return Topic(path, t_ns, values)


def _decimal(text: str, path: Path, lineno: int, column: str) -> float:
    try:
        return float(text.strip().replace(",", "."))
    except ValueError:
        raise RecordingFormatError(f"{path}:{lineno}: {column} {text!r} is not a number") from None


def read_descriptions(path: Path) -> Dict[str, Description]:
    """``descriptions.csv`` -> folder (``DATE/NN``) -> :class:`Description`."""
    path = Path(path)
    with path.open("r", newline="", encoding="utf-8-sig") as fh:
        lines = fh.read().splitlines()
    if not lines:
        raise RecordingFormatError(f"{path}:1: empty file (expected a header line)")
    header = [h.strip() for h in lines[0].split(";")]
    if tuple(header) != DESCRIPTION_COLUMNS:
        raise RecordingFormatError(f"{path}:1: bad header {header}, expected {list(DESCRIPTION_COLUMNS)}")
    out: Dict[str, Description] = {}
    for i, ln in enumerate(lines[1:]):
        lineno = i + 2
        if not ln.strip():
            continue
        f = [x.strip() for x in ln.split(";")]
        if len(f) != len(header):
            raise RecordingFormatError(f"{path}:{lineno}: {len(f)} columns, the header has {len(header)}")
        folder = f[0].strip("/")
        if folder in out:
            raise RecordingFormatError(f"{path}:{lineno}: folder {folder!r} listed twice")
        reps = _decimal(f[4], path, lineno, header[4])
        if reps != int(reps):
            raise RecordingFormatError(f"{path}:{lineno}: Repetitions {f[4]!r} is not an integer")
        if not f[6]:
            raise RecordingFormatError(f"{path}:{lineno}: Object is empty")
        out[folder] = Description(
            folder=folder,
            ka=_decimal(f[1], path, lineno, header[1]),
            duration_s=_decimal(f[2], path, lineno, header[2]),
            sawing_range_m=_decimal(f[3], path, lineno, header[3]),
            repetitions=int(reps),
            z_decrement_m=_decimal(f[5], path, lineno, header[5]),
            object=f[6].lower(),
        )
    return out


# --------------------------------------------------------------------------- resampling
def _segments(topics: Dict[str, Topic], max_gap_s: float) -> List[Tuple[int, int]]:
    """[start, end] ns intervals of the measured topics' common span, cut at long gaps."""
    start = max(int(topics[k].t_ns[0]) for k in MEASURED)
    end = min(int(topics[k].t_ns[-1]) for k in MEASURED)
    if end <= start:
        return []
    holes = []  # (from, to) ns: an interval with no sample in at least one topic
    for k in MEASURED:
        t = topics[k].t_ns
        long = np.flatnonzero(np.diff(t) > max_gap_s * 1e9)
        holes += [(int(t[i]), int(t[i + 1])) for i in long]
    segs, cur = [], start
    for a, b in sorted(holes):
        if b <= cur or a >= end:
            continue
        if a > cur:
            segs.append((cur, a))
        cur = max(cur, b)
    if cur < end:
        segs.append((cur, end))
    return segs


def resample(topics: Dict[str, Topic], start_ns: int, end_ns: int, rate_hz: float) -> Dict[str, np.ndarray]:
    """Uniform grid ``start + k / rate`` inside [start, end]; returns ``t (N,)`` (s from start)
    and ``p``, ``f_s``, ``f_r``, ``p_d`` (``N x 3``)."""
    step_ns = 1e9 / rate_hz
    n = int(math.floor((end_ns - start_ns) / step_ns)) + 1
    k = np.arange(n)
    grid_rel = k * step_ns  # ns after start, float: exact enough (< 1 ns error over minutes)

    def lin(topic: Topic) -> np.ndarray:
        x = (topic.t_ns - start_ns).astype(np.float64)
        return np.stack([np.interp(grid_rel, x, topic.values[:, j]) for j in range(topic.values.shape[1])], axis=1)

    p_d = np.full((n, 3), np.nan)
    traj = topics.get(SET_POINT)
    if traj is not None:
        j = np.searchsorted((traj.t_ns - start_ns).astype(np.float64), grid_rel, side="right") - 1
        has = j >= 0  # zero-order hold: the last set-point published at or before the grid time
        p_d[has, 1] = traj.values[j[has], 0]
    return {"t": k / rate_hz, "p": lin(topics["positions"]), "f_s": lin(topics["forces"]),
            "f_r": lin(topics["f_ref"]), "p_d": p_d}


# --------------------------------------------------------------------------- import
def find_trial_folders(src: Path) -> List[Path]:
    """``SRC/DATE/NN`` folders holding a ``positions.txt``, sorted."""
    return sorted(p.parent for p in Path(src).glob("*/*/positions.txt"))


def convert_folder(folder: Path, rel: str, desc: Optional[Description], rate_hz: float,
                   max_gap_s: float, min_segment_s: float, summary: ImportSummary) -> List[ImportedTrial]:
    """One ``DATE/NN`` folder -> its trial segments (not written yet)."""
    topics = {name: read_topic(folder / f"{name}.txt", cols) for name, cols in TOPICS.items()
              if name != SET_POINT or (folder / f"{name}.txt").exists()}
    if SET_POINT not in topics:
        msg = f"{folder}: no {SET_POINT}.txt; imported with p_d NaN (no sawing set-point)"
        log.warning(msg)
        summary.warnings.append(msg)
    date, nn = rel.split("/")
    base_id = f"{date}_{nn}"
    obj = desc.object if desc else UNKNOWN_OBJECT
    if desc is None:
        msg = f"{folder}: no row for '{rel}' in descriptions.csv; imported as object '{UNKNOWN_OBJECT}'"
        log.warning(msg)
        summary.warnings.append(msg)
    segs = _segments(topics, max_gap_s)
    if not segs:
        raise RecordingFormatError(f"{folder}: positions, forces and f_ref have no common time span")
    span = (segs[0][0], segs[-1][1])
    gaps = {k: topics[k].max_gap_s(*span) for k in MEASURED}
    worst = max(gaps, key=gaps.get)
    msg = (f"{folder}: largest gap {gaps[worst] * 1e3:.1f} ms in {worst}.txt"
           + (f"; split into {len(segs)} segments at gaps > {max_gap_s * 1e3:.0f} ms" if len(segs) > 1 else ""))
    log.warning(msg)
    summary.warnings.append(msg)
    out = []
    for si, (a, b) in enumerate(segs):
        tid = base_id if len(segs) == 1 else f"{base_id}_s{si + 1}"
        if (b - a) * 1e-9 < min_segment_s:
            msg = f"{folder}: dropping segment {tid} ({(b - a) * 1e-9:.2f} s < {min_segment_s} s)"
            log.warning(msg)
            summary.warnings.append(msg)
            summary.dropped.append(tid)
            continue
        arrays = resample(topics, a, b, rate_hz)
        seg_gaps = {k: topics[k].max_gap_s(a, b) for k in MEASURED}
        meta = {
            "trial_id": tid,
            "class": obj,
            "source": "recording",
            "folder": rel,
            "date": date,
            "segment": si + 1,
            "segments": len(segs),
            "start_ns": int(a),
            "rate_hz": rate_hz,
            "max_gap_ms": round(max(seg_gaps.values()) * 1e3, 3),
            "topic_rate_hz": {k: round((len(topics[k].t_ns) - 1) / ((topics[k].t_ns[-1] - topics[k].t_ns[0]) * 1e-9), 1)
                              for k in topics},
            "p_d": ("Y: trajectory.txt set-point (zero-order hold, NaN before the first message); X, Z: NaN"
                    if SET_POINT in topics else "NaN: the folder has no trajectory.txt"),
            "f_s": "forces.txt force as recorded (not re-tared)",
        }
        if desc is not None:
            meta.update(ka=desc.ka, duration_s=desc.duration_s, sawing_range_m=desc.sawing_range_m,
                        repetitions=desc.repetitions, z_decrement_m=desc.z_decrement_m)
        trial = Trial(meta=meta, **arrays)
        out.append(ImportedTrial(trial, Path(obj) / f"{tid}.npz"))
    return out


def import_recordings(src: Path | str, out_dir: Path | str, rate_hz: float = 200.0, max_gap_s: float = 0.05,
                      min_segment_s: float = 1.0) -> ImportSummary:
    """Convert every ``SRC/DATE/NN`` folder into ``OUT_DIR/<object>/<date>_<nn>.npz``.

    All folders are parsed and resampled before the first file is written, so a malformed
    file leaves ``out_dir`` untouched.
    """
    src, out_dir = Path(src), Path(out_dir)
    if rate_hz <= 0 or max_gap_s <= 0 or min_segment_s < 0:
        raise ValueError("rate_hz and max_gap_s must be > 0, min_segment_s >= 0")
    if not src.is_dir():
        raise RecordingFormatError(f"{src}: recordings directory not found")
    folders = find_trial_folders(src)
    if not folders:
        raise RecordingFormatError(f"{src}: no trial folders DATE/NN/positions.txt")
    desc_path = src / "descriptions.csv"
    summary = ImportSummary()
    if desc_path.exists():
        descriptions = read_descriptions(desc_path)
    else:
        descriptions = {}
        msg = f"{desc_path}: not found; every trial is imported as object '{UNKNOWN_OBJECT}'"
        log.warning(msg)
        summary.warnings.append(msg)
    for folder in folders:
        rel = f"{folder.parent.name}/{folder.name}"
        summary.trials += convert_folder(folder, rel, descriptions.get(rel), rate_hz, max_gap_s,
                                         min_segment_s, summary)
    listed = set(descriptions) - {f"{f.parent.name}/{f.name}" for f in folders}
    for rel in sorted(listed):
        msg = f"{desc_path}: folder '{rel}' is described but has no recordings"
        log.warning(msg)
        summary.warnings.append(msg)
    for it in summary.trials:
        save_trial(it.trial, out_dir / it.rel_path)
    return summary
