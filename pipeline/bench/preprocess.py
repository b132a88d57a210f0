"""Preprocess throughput on paper-scale synthetic trials (~300k steps, ~100 trials).

The trials are generated in a temporary directory (not timed): a sawing + descent desired
trajectory, a knife that follows it with a first-order lag, a measured force that grows
with the depth in the object plus noise, and the controller's reference force
``f_r = Ka^-1 (Kp e - dp_d)`` from :func:`pipeline.control.damping.reference_force`.
Timed: the whole :func:`pipeline.data.preprocess.preprocess` call without the embedding
(load, check, blocks, normalize, write), and separately the embedding at default size.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Dict, Sequence

import numpy as np
from scipy.signal import lfilter

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.control.damping import reference_force
from pipeline.data.trial import Trial, save_trial


def synthetic_trial(trial_id: str, object_class: str, n_steps: int, seed: int, *, split: str = "train",
                    role: str = "seen", stiffness: float = 300.0, dt: float = 0.005) -> Trial:
    """A physically shaped tracking trial of ``n_steps`` steps at ``dt`` (arrays ``N x 3``).

    Desired: descent along Z at 4 mm/s from 2 cm above the object's top, sawing along Y
    (1.5 cm, 0.5 Hz).  The knife lags the desired path (time constant 50 ms); the object
    pushes back with ``stiffness`` (N/m) times the depth, +Z while pressing down.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) * dt
    amp, freq, rate = 0.015 * rng.uniform(0.8, 1.2), 0.5 * rng.uniform(0.8, 1.2), 0.004
    p0 = np.array([0.5, 0.0, 0.06])
    p_d = np.tile(p0, (n_steps, 1))
    p_d[:, 1] += amp * np.sin(2 * np.pi * freq * t)
    p_d[:, 2] -= rate * t
    dp_d = np.gradient(p_d, dt, axis=0)
    alpha = dt / 0.05  # first-order lag of the tracking controller
    p = lfilter([alpha], [1.0, alpha - 1.0], p_d - p0, axis=0, zi=np.zeros((1, 3)))[0] + p0
    p += rng.normal(0.0, 2e-5, p.shape)  # encoder / kinematics jitter
    depth = np.clip(p0[2] - 0.02 - p[:, 2], 0.0, None)
    f_s = np.zeros((n_steps, 3))
    f_s[:, 2] = stiffness * depth
    f_s[:, 1] = -0.3 * f_s[:, 2] * np.tanh(np.gradient(p[:, 1], dt) / 0.005)  # flank friction opposes sawing
    f_s += rng.normal(0.0, 0.05, f_s.shape)  # sensor noise
    f_r = reference_force(p, p_d, dp_d, kp=[2.0, 2.0, 2.0], ka=[0.004, 0.004, 0.004])
    meta = {"trial_id": trial_id, "class": object_class, "role": role, "split": split,
            "source": "sim", "seed": seed, "outcome": "success"}
    return Trial(t=t, p=p, f_s=f_s, f_r=f_r, p_d=p_d, meta=meta)


def write_synthetic_trials(root: Path, classes: Sequence[str], trials_per_class: int, n_steps: int,
                           seed: int = 0) -> int:
    """``trials_per_class`` trials per class in ``root/<class>/``, splits train/val/test in
    turn (2:1:1); returns the total number of steps written."""
    total = 0
    splits = ("train", "train", "val", "test")
    for ci, c in enumerate(classes):
        for k in range(trials_per_class):
            n = int(n_steps * (0.75 + 0.5 * ((k * 7 + ci) % 5) / 4))  # lengths vary +-25 %
            tr = synthetic_trial(f"{c}_{k:03d}", c, n, seed + 1000 * ci + k, split=splits[k % 4],
                                 stiffness=100.0 * (ci + 1))
            save_trial(tr, root / c / f"{tr.trial_id}.npz")
            total += n
    return total


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=108, help="trials in all (default 108 = 9 classes x 12)")
    parser.add_argument("--steps", type=int, default=3000, help="mean steps per trial (default 3000)")
    parser.add_argument("--no-embedding", action="store_true", help="skip timing the t-SNE embedding")


def run(args: argparse.Namespace) -> Dict:
    from pipeline.data.preprocess import preprocess

    params = load_params(PROJECT_ROOT)
    classes = list(params.classes)
    per_class = max(1, args.trials // len(classes))
    with tempfile.TemporaryDirectory(prefix="bench-preprocess-") as tmp:
        root = Path(tmp)
        steps = write_synthetic_trials(root / "trials", classes, per_class, args.steps)
        t0 = time.perf_counter()
        res = preprocess(params, root / "trials", root / "blocks")
        seconds = time.perf_counter() - t0
        out = {
            "trials": per_class * len(classes),
            "steps": steps,
            "blocks": int(sum(res.meta["splits"][s]["blocks"] for s in res.meta["splits"])),
            "seconds": seconds,
            "steps_per_s": steps / seconds,
        }
        if not args.no_embedding:
            from pipeline.evaluation.embedding import embed_d1_d2

            t0, c0 = time.perf_counter(), time.process_time()
            emb = embed_d1_d2(res.splits["train"], params.preprocess.embedding, params.seed, root / "emb.png")
            # CPU time too: on a busy machine the wall time mostly measures the other jobs
            out.update(embedding_seconds=time.perf_counter() - t0, embedding_cpu_s=time.process_time() - c0,
                       embedding_points=emb["points"],
                       d1_silhouette=emb["d1_silhouette"], d2_silhouette=emb["d2_silhouette"])
    return out


def describe(r: Dict) -> str:
    lines = [f"preprocess: {r['trials']} trials, {r['steps']} steps -> {r['blocks']} blocks in "
             f"{r['seconds']:.2f} s ({r['steps_per_s']:.0f} steps/s)"]
    if "embedding_seconds" in r:
        lines.append(f"embedding: {r['embedding_points']} sequences, D1 + D2 t-SNE in {r['embedding_seconds']:.1f} s "
                     f"({r['embedding_cpu_s']:.1f} s CPU) "
                     f"(silhouette D1 {r['d1_silhouette']:.3f}, D2 {r['d2_silhouette']:.3f})")
    return "\n".join(lines)
