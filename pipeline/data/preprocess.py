"""The ``preprocess`` stage: trials -> normalized block datasets.

Reads every trial below ``trials_dir`` (``<class>/<trial_id>.npz``, :mod:`pipeline.data.trial`),
cuts each into non-overlapping blocks of M steps with :func:`block_features`, fits the
:class:`Normalizer` on the training split only and writes ``out_dir``:

- ``{train,val,test}.npz``: ``blocks (NB, M, 9)`` float32 normalized, trial by trial;
  ``trial_start (NT+1,)`` int64 offsets; ``trial_id``, ``trial_class``, ``trial_role``,
  ``trial_regime`` (``tracking`` | ``exploration``, NT,) and ``trial_ka`` (NT, 3) float64, the
  trial's admittance gain per axis (meta ``gains.ka`` of simulated trials, ``ka`` of
  recordings; NaN if unknown);
- ``stats.json`` (the Normalizer), ``meta.json`` (block size, counts, classes, skipped trials).

Trials:
- ``source: trials``: split and role come from each trial's meta (written by ``collect``);
- ``source: recordings``: roles from ``preprocess.recordings.roles`` (object -> seen/unseen),
  objects without a role are skipped with a warning; seen trials go to train/val by
  ``val_fraction`` (deterministic, seeded by ``seed`` and the object), unseen ones to test.

A trial shorter than one block, a NaN/inf, a wrong sampling period, a missing or unreadable
file stop the stage with an error naming the trial *before anything is written*.  A trial
with at least one block but fewer than ``history_blocks + 1`` cannot give a single
(history, next block) sample: it is skipped with a warning and listed in ``meta.json``.
Outputs go to a temporary sibling directory first and replace ``out_dir`` by renames, so
an interrupted run leaves the previous output (or none), never half of one; the stage makes
the D1/D2 embedding (:mod:`pipeline.evaluation.embedding`) inside :func:`staged_preprocess`'s
block, before that replacement.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence

import numpy as np

from pipeline.atomic import atomic_write_json
from pipeline.config import Params
from pipeline.data.blocks import block_features
from pipeline.data.datasets import SplitData, save_split
from pipeline.data.normalize import Normalizer
from pipeline.data.trial import Trial, TrialFormatError, load_trial, trial_paths
from pipeline.seeding import stable_seed

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
ROLES = ("seen", "unseen")
REGIMES = ("tracking", "exploration")
DATA_DIR = "data"  # the trials of preprocess.source are in data/<source>


class PreprocessError(ValueError):
    """Bad input for preprocess; the message names the trial or file."""


@dataclass
class TrialBlocks:
    """One trial's blocks, before normalization: ``blocks`` is ``NB x M x 9`` (float64)."""

    trial_id: str
    object_class: str
    role: str
    split: str
    blocks: np.ndarray
    path: str
    regime: str = "tracking"
    ka: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # (3,)


@dataclass
class PreprocessResult:
    out_dir: Path
    meta: Dict
    splits: Dict[str, SplitData]
    normalizer: Normalizer
    skipped: List[Dict[str, str]] = field(default_factory=list)


def trials_dir_for(params: Params, root: Path | str = ".") -> Path:
    """Where the stage reads trials: ``data/<preprocess.source>`` (``data/trials``, the
    simulated trials, or ``data/recordings``; dvc.yaml's dependency is the same path)."""
    return Path(root) / DATA_DIR / params.preprocess.source


# --------------------------------------------------------------------------- loading
def _check_trial(trial: Trial, path: Path, block_size: int, step_s: float) -> None:
    """Finite arrays, at least one block, the control period: else an error naming the file."""
    name = f"{path} (trial '{trial.trial_id}')"
    for key in ("t", "p", "f_s", "f_r"):  # p_d may be NaN where no trajectory is commanded
        a = getattr(trial, key)
        bad = ~np.isfinite(a)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise PreprocessError(f"{name}: array '{key}' has {int(bad.sum())} NaN/inf values (first at step {row})")
    if len(trial) < block_size:
        raise PreprocessError(
            f"{name}: {len(trial)} steps is shorter than one block (preprocess.block_size = {block_size})"
        )
    if len(trial) > 1:
        dt = float(np.median(np.diff(trial.t)))
        if abs(dt - step_s) > 0.01 * step_s:
            raise PreprocessError(
                f"{name}: sampled every {dt * 1e3:.3f} ms, expected {step_s * 1e3:.3f} ms (sim.control_hz); "
                "resample it first (python -m pipeline.recordings import does)"
            )


def _assign_recording_splits(trials: List[tuple], params: Params) -> List[tuple]:
    """Roles from params; seen -> train/val by val_fraction (seeded per object), unseen -> test.

    ``trials`` are ``(path, Trial)`` pairs; returns ``(path, Trial, role, split)`` for the
    trials whose object has a role.
    """
    rec = params.preprocess.recordings
    by_object: Dict[str, List[tuple]] = {}
    for path, trial in trials:
        by_object.setdefault(trial.object_class, []).append((path, trial))
    out = []
    for obj in sorted(by_object):
        items = sorted(by_object[obj], key=lambda pt: pt[1].trial_id)
        role = rec.roles.get(obj)
        if role is None:
            log.warning("preprocess: object '%s' has no role in preprocess.recordings.roles; "
                        "skipping its %d trials", obj, len(items))
            continue
        if role == "unseen":
            out += [(p, t, role, "test") for p, t in items]
            continue
        n_val = int(round(rec.val_fraction * len(items)))
        if len(items) >= 2:  # keep both splits non-empty when there is anything to split
            n_val = min(max(n_val, 1 if rec.val_fraction > 0 else 0), len(items) - 1)
        rng = np.random.default_rng(stable_seed(params.seed, "recordings-val", obj))
        val = set(rng.permutation(len(items))[:n_val].tolist())
        out += [(p, t, role, "val" if i in val else "train") for i, (p, t) in enumerate(items)]
    return out


def _sim_split(trial: Trial, path: Path) -> tuple:
    role, split = trial.meta.get("role"), trial.meta.get("split")
    if role not in ROLES:
        raise PreprocessError(f"{path}: meta 'role' is {role!r}, expected one of {ROLES}")
    if split not in SPLITS:
        raise PreprocessError(f"{path}: meta 'split' is {split!r}, expected one of {SPLITS}")
    return role, split


def trial_regime_ka(trial: Trial, path: Path) -> tuple[str, np.ndarray]:
    """The trial's regime (meta ``regime``, default tracking: recordings and older trials are
    tracking-controller data) and its Ka per axis ``(3,)`` (``gains.ka`` or ``ka``; NaN if absent)."""
    regime = str(trial.meta.get("regime", "tracking"))
    if regime not in REGIMES:
        raise PreprocessError(f"{path}: meta 'regime' is {regime!r}, expected one of {REGIMES}")
    ka = (trial.meta.get("gains") or {}).get("ka", trial.meta.get("ka"))
    if ka is None:
        return regime, np.full(3, np.nan)
    ka = np.broadcast_to(np.asarray(ka, dtype=np.float64), (3,)).copy()
    return regime, ka


def load_trial_blocks(params: Params, trials_dir: Path | str,
                      paths: Optional[Sequence[Path]] = None) -> tuple[List[TrialBlocks], List[Dict[str, str]]]:
    """Load, check and block every trial; returns (kept trials, skipped trials with reasons).

    All files are read and checked before the caller writes anything.
    """
    pp = params.preprocess
    trials_dir = Path(trials_dir)
    if paths is None:
        if not trials_dir.is_dir():
            raise PreprocessError(f"{trials_dir}: trials directory not found (source: {pp.source})")
        paths = trial_paths(trials_dir)
    if not paths:
        raise PreprocessError(f"{trials_dir}: no trial files (<class>/<trial_id>.npz)")
    step_s = 1.0 / params.sim.control_hz
    loaded = []
    for path in paths:
        try:
            trial = load_trial(path)
        except TrialFormatError as exc:
            raise PreprocessError(str(exc)) from exc
        _check_trial(trial, Path(path), pp.block_size, step_s)
        loaded.append((Path(path), trial))

    if pp.source == "recordings":
        labelled = _assign_recording_splits(loaded, params)
    else:
        labelled = [(p, t, *_sim_split(t, p)) for p, t in loaded]

    seen_ids: Dict[tuple, Path] = {}
    kept, skipped = [], []
    for path, trial, role, split in labelled:
        key = (trial.object_class, trial.trial_id)
        if key in seen_ids:
            raise PreprocessError(f"{path}: trial id '{trial.trial_id}' of class '{trial.object_class}' "
                                  f"also in {seen_ids[key]}")
        seen_ids[key] = path
        blocks = block_features(trial.p, trial.f_s, trial.f_r, pp.block_size)
        if blocks.shape[0] < pp.history_blocks + 1:
            reason = (f"{blocks.shape[0]} blocks < history_blocks + 1 = {pp.history_blocks + 1}: "
                      "no (history, next block) sample")
            log.warning("preprocess: skipping %s: %s", path, reason)
            skipped.append({"trial_id": trial.trial_id, "class": trial.object_class, "reason": reason})
            continue
        regime, ka = trial_regime_ka(trial, path)
        kept.append(TrialBlocks(trial.trial_id, trial.object_class, role, split, blocks, str(path), regime, ka))
    if not any(t.split == "train" for t in kept):
        raise PreprocessError(f"{trials_dir}: no usable training trial; cannot fit the normalization")
    return kept, skipped


# --------------------------------------------------------------------------- assembling
def build_split(trials: Sequence[TrialBlocks], normalizer: Normalizer, block_size: int) -> SplitData:
    """Concatenate and normalize the trials of one split (possibly none)."""
    lengths = np.array([t.blocks.shape[0] for t in trials], dtype=np.int64)
    start = np.zeros(len(trials) + 1, dtype=np.int64)
    np.cumsum(lengths, out=start[1:])
    if trials:
        raw = np.concatenate([t.blocks for t in trials], axis=0)
        blocks = normalizer.normalize(raw).astype(np.float32)
    else:
        blocks = np.zeros((0, block_size, 9), dtype=np.float32)
    return SplitData(
        blocks=blocks,
        trial_start=start,
        trial_id=np.array([t.trial_id for t in trials], dtype=str),
        trial_class=np.array([t.object_class for t in trials], dtype=str),
        trial_role=np.array([t.role for t in trials], dtype=str),
        trial_regime=np.array([t.regime for t in trials], dtype=str),
        trial_ka=np.array([t.ka for t in trials], dtype=np.float64).reshape(len(trials), 3),
    )


def _counts(trials: Sequence[TrialBlocks]) -> Dict:
    per_class: Dict[str, Dict[str, int]] = {}
    per_regime: Dict[str, Dict[str, int]] = {}
    for t in trials:
        for group in (per_class.setdefault(t.object_class, {"trials": 0, "blocks": 0}),
                      per_regime.setdefault(t.regime, {"trials": 0, "blocks": 0})):
            group["trials"] += 1
            group["blocks"] += int(t.blocks.shape[0])
    return {"trials": len(trials), "blocks": int(sum(t.blocks.shape[0] for t in trials)),
            "classes": dict(sorted(per_class.items())), "regimes": dict(sorted(per_regime.items()))}


def _replace_dir(tmp: Path, out_dir: Path) -> None:
    """Move the finished ``tmp`` onto ``out_dir`` (the old output is removed only after)."""
    old = None
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# --------------------------------------------------------------------------- the stage
@contextmanager
def staged_preprocess(params: Params, trials_dir: Path | str, out_dir: Path | str) -> Iterator[PreprocessResult]:
    """Trials -> ``out_dir`` block datasets, committed when the ``with`` block ends.

    Yields the result while the new files are still in a temporary sibling of ``out_dir``:
    the caller's own outputs (the stage's D1/D2 embedding) are made inside the block, and
    an exception there (or here) leaves ``out_dir`` as it was, with no new half of it.
    ``result.out_dir`` is the final directory.
    """
    pp = params.preprocess
    out_dir = Path(out_dir)
    trials, skipped = load_trial_blocks(params, trials_dir)

    by_split = {s: [t for t in trials if t.split == s] for s in SPLITS}
    train_raw = np.concatenate([t.blocks for t in by_split["train"]], axis=0)
    normalizer = Normalizer.fit(train_raw)  # train only: val/test must not leak into the stats
    splits = {s: build_split(by_split[s], normalizer, pp.block_size) for s in SPLITS}

    meta = {
        "block_size": pp.block_size,
        "history_blocks": pp.history_blocks,
        "max_horizon": pp.max_horizon,
        "step_s": 1.0 / params.sim.control_hz,
        "source": pp.source,
        "trials_dir": str(trials_dir),
        "features": ["dp_x", "dp_y", "dp_z", "fs_x", "fs_y", "fs_z", "fr_x", "fr_y", "fr_z"],
        "splits": {s: _counts(by_split[s]) for s in SPLITS},
        "roles": {s: sorted({t.role for t in by_split[s]}) for s in SPLITS},
        "skipped": skipped,
    }

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private (0700); the output is an ordinary directory
    try:
        for s in SPLITS:
            save_split(splits[s], tmp / f"{s}.npz")
        normalizer.save(tmp / "stats.json")
        atomic_write_json(tmp / "meta.json", meta)
        yield PreprocessResult(out_dir, meta, splits, normalizer, skipped)
        _replace_dir(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    log.info("preprocess: %s", {s: meta["splits"][s]["blocks"] for s in SPLITS})


def preprocess(params: Params, trials_dir: Path | str, out_dir: Path | str) -> PreprocessResult:
    """Trials -> ``out_dir`` block datasets (:func:`staged_preprocess` with nothing added)."""
    with staged_preprocess(params, trials_dir, out_dir) as result:
        pass
    return result
