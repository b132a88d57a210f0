"""The trial format shared by ``collect``, the recordings import and ``preprocess``.

One trial is one ``.npz`` file (``data/trials/<class>/<trial_id>.npz``) holding, sampled on
a uniform grid at the control rate (200 Hz, 5 ms):

===========  ========  ===============================================================
array        shape     meaning
===========  ========  ===============================================================
``t``        (N,)      time since trial start, s
``p``        (N, 3)    knife-edge position (world frame, m) from forward kinematics
``f_s``      (N, 3)    measured force on the knife (world frame, N; tared, noisy);
                       +Z when the object pushes the knife up
``f_r``      (N, 3)    reference force of the controller, N (u = Ka (f_s - f_r))
``p_d``      (N, 3)    desired trajectory (m); NaN where the controller has none (MPC)
``meta``     ()        JSON string: class, split, gains, gain_source, size, seed, outcome,
                       time_to_board_s, ... (see :class:`Trial`)
===========  ========  ===============================================================

Files are written atomically (temporary file + ``os.replace``) so an interrupted stage
never leaves a half-written trial behind.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List

import numpy as np

from pipeline.atomic import atomic_write_npz

ARRAYS = ("t", "p", "f_s", "f_r", "p_d")
OUTCOMES = ("success", "timeout", "torque_limit", "non_finite")


class TrialFormatError(ValueError):
    """A trial file is missing, malformed or inconsistent; the message names the file."""


@dataclass
class Trial:
    t: np.ndarray
    p: np.ndarray
    f_s: np.ndarray
    f_r: np.ndarray
    p_d: np.ndarray
    meta: Dict[str, Any] = field(default_factory=dict)

    @property
    def trial_id(self) -> str:
        return str(self.meta.get("trial_id", "trial"))

    @property
    def object_class(self) -> str:
        return str(self.meta.get("class", "unknown"))

    @property
    def split(self) -> str:
        return str(self.meta.get("split", "train"))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def validate(self, where: str = "") -> None:
        name = where or self.trial_id
        n = len(self)
        for key in ARRAYS:
            a = getattr(self, key)
            want = (n,) if key == "t" else (n, 3)
            if a.shape != want:
                raise TrialFormatError(f"{name}: array '{key}' has shape {a.shape}, expected {want}")


def save_trial(trial: Trial, path: Path | str) -> Path:
    """Write ``trial`` to ``path`` atomically."""
    path = Path(path)
    trial.validate(str(path))
    arrays = {k: np.asarray(getattr(trial, k), dtype=np.float64) for k in ARRAYS}
    return atomic_write_npz(path, {**arrays, "meta": np.array(json.dumps(trial.meta, sort_keys=True))}, compress=True)


def load_trial(path: Path | str) -> Trial:
    path = Path(path)
    if not path.exists():
        raise TrialFormatError(f"{path}: trial file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ARRAYS + ("meta",) if k not in z.files]
            if missing:
                raise TrialFormatError(f"{path}: missing arrays {missing}")
            arrays = {k: np.array(z[k]) for k in ARRAYS}
            meta = json.loads(str(z["meta"]))
    except TrialFormatError:
        raise
    except Exception as exc:  # zip/npz/json errors
        raise TrialFormatError(f"{path}: not a readable trial file ({exc})") from exc
    trial = Trial(**arrays, meta=meta)
    trial.validate(str(path))
    return trial


def trial_paths(root: Path | str) -> List[Path]:
    """All trial files below ``root`` (``<root>/<class>/*.npz``), in a stable order."""
    root = Path(root)
    return sorted(p for p in root.glob("*/*.npz") if not p.name.startswith("."))


def iter_trials(root: Path | str) -> Iterator[Trial]:
    for path in trial_paths(root):
        yield load_trial(path)
