"""Shared test helpers.

:func:`make_blocks_dir` writes a small synthetic ``data/blocks/`` in the format of the
``preprocess`` stage (docs/architecture.md "Blocks"): ``{train,val,test}.npz`` with
``blocks (NB, M, 9)`` float32 normalized, ``trial_start (NT+1,)`` int64, ``trial_id``,
``trial_class``, ``trial_role`` (NT,) strings, plus ``stats.json`` (the Normalizer fitted
on train) and ``meta.json``.  The trials follow a damping-controller-like law so that a
model can learn something: per step ``v = ka (f_s - f_r)`` with a spring-like contact
force ``f_s``, a sawing ``f_r.y`` and a pressing ``f_r.z``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict

import numpy as np
import pytest

from pipeline.data.blocks import block_features
from pipeline.data.normalize import Normalizer
from pipeline.data.trial import Trial, save_trial

DEFAULT_CLASSES = {"banana": "seen", "cake": "seen", "cheese": "unseen"}


def synthetic_trial(rng: np.random.Generator, n_steps: int, stiffness: float, dt: float = 0.005):
    """One synthetic trial: ``p, f_s, f_r`` each ``(n_steps, 3)`` float64."""
    t = np.arange(n_steps) * dt
    f_r = np.zeros((n_steps, 3))
    f_r[:, 1] = rng.uniform(5, 12) * np.sin(2 * np.pi * rng.uniform(0.3, 0.8) * t + rng.uniform(0, 6.3))
    f_r[:, 2] = rng.uniform(3, 15) + rng.normal(0, 0.5, n_steps)
    ka = rng.uniform(0.002, 0.006)
    p = np.zeros((n_steps, 3))
    f_s = np.zeros((n_steps, 3))
    p[0] = [0.0, 0.0, 0.02]
    for i in range(n_steps - 1):
        depth = max(0.0, 0.01 - p[i, 2])  # contact below 1 cm
        f_s[i, 2] = stiffness * depth + rng.normal(0, 0.05)
        f_s[i, 1] = -0.3 * f_s[i, 2] * np.tanh(50 * (p[i, 1] - p[max(i - 1, 0), 1]) / dt * 0.01)
        p[i + 1] = p[i] + dt * ka * (f_s[i] - f_r[i]) * np.array([1.0, 1.0, 1.0])
    f_s[-1] = f_s[-2]
    return p, f_s, f_r


def make_blocks_dir(
    root: Path,
    trials: Dict[str, int] | None = None,
    blocks_per_trial: int = 40,
    block_size: int = 10,
    classes: Dict[str, str] | None = None,
    seed: int = 0,
) -> Path:
    """Write ``root/blocks/`` (train/val/test .npz, stats.json, meta.json) and return it.

    ``trials``: trials per split (default train 4, val 2, test 3); ``classes``: name ->
    role (seen classes go to train/val, test has every class).  Each trial has
    ``blocks_per_trial`` blocks of ``block_size`` steps.
    """
    trials = trials or {"train": 4, "val": 2, "test": 3}
    classes = classes or DEFAULT_CLASSES
    seen = [c for c, r in classes.items() if r == "seen"]
    rng = np.random.default_rng(seed)
    raw = {}
    for split, n in trials.items():
        names = seen if split != "test" else list(classes)
        split_trials = []
        for i in range(n):
            cls = names[i % len(names)]
            stiffness = 200.0 + 300.0 * list(classes).index(cls)
            p, f_s, f_r = synthetic_trial(rng, blocks_per_trial * block_size, stiffness)
            split_trials.append((f"{cls}_{split}_{i:03d}", cls, classes[cls], block_features(p, f_s, f_r, block_size)))
        raw[split] = split_trials
    norm = Normalizer.fit(np.concatenate([b for *_, b in raw["train"]]))
    out = Path(root) / "blocks"
    out.mkdir(parents=True, exist_ok=True)
    norm.save(out / "stats.json")
    counts = {}
    for split, split_trials in raw.items():
        blocks = [b for *_, b in split_trials]
        lengths = [len(b) for b in blocks]
        np.savez(
            out / f"{split}.npz",
            blocks=norm.normalize(np.concatenate(blocks)).astype(np.float32),
            trial_start=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            trial_id=np.array([t[0] for t in split_trials]),
            trial_class=np.array([t[1] for t in split_trials]),
            trial_role=np.array([t[2] for t in split_trials]),
        )
        counts[split] = {"trials": len(split_trials), "blocks": int(sum(lengths)),
                         "classes": sorted({t[1] for t in split_trials})}
    (out / "meta.json").write_text(json.dumps({"block_size": block_size, "splits": counts}, indent=2))
    return out


@pytest.fixture
def blocks_dir(tmp_path: Path) -> Path:
    """A small synthetic ``blocks/`` directory (see :func:`make_blocks_dir`)."""
    return make_blocks_dir(tmp_path)


def write_recording(path: Path, ka: float | None = 0.005, n: int = 300, cls: str = "potato") -> Path:
    """A synthetic imported recording (the format of ``python -m pipeline.recordings import``)
    at ``path``: ``n`` steps at 200 Hz, the knife descending 2 mm/s, pressing up to 3 N and
    sawing 10 mm; ``meta.ka`` omitted when ``ka`` is None."""
    t = np.arange(n) * 0.005
    p = np.zeros((n, 3))
    p[:, 0], p[:, 1], p[:, 2] = 0.5, -0.18 + 0.01 * np.sin(2 * np.pi * 0.5 * t), 0.21 - 0.002 * t
    f_s = np.zeros((n, 3))
    f_s[:, 2] = np.minimum(3.0, 10.0 * t)
    f_r = np.zeros((n, 3))
    f_r[:, 1] = 8.0 * np.cos(2 * np.pi * 0.5 * t)
    f_r[:, 2] = f_s[:, 2] + 0.002 / (ka or 0.005)
    meta = {"trial_id": "synthetic_01", "class": cls, "source": "recording", "rate_hz": 200.0}
    if ka is not None:
        meta["ka"] = ka
    save_trial(Trial(t=t, p=p, f_s=f_s, f_r=f_r, p_d=np.full((n, 3), np.nan), meta=meta), path)
    return path
