"""The paper's Fig. 2: t-SNE of D1 = {p, f_s} vs D2 = {p, f_s, f_r} multi-step sequences.

Both datasets are the *same* normalized blocks (the preprocess output, Eq. "block" and
"relative displacement"); D1 drops the reference-force features.  A sample is a sequence
of ``sequence_blocks`` consecutive blocks of one trial, flattened (``S x M x 6`` or
``S x M x 9`` -> one vector).  Default data as in the paper: ``trials`` training trials
of the seen classes, the same number per class, chosen deterministically from ``seed``.

Besides the picture, each embedding gets the silhouette score of its 2-D points grouped
by class (in [-1, 1], higher = more coherent class clusters), so "D2 clusters better" is
a number, not only a figure.
"""

from __future__ import annotations

import concurrent.futures
import logging
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Dict, List, Sequence

import numpy as np
from tqdm import tqdm

from pipeline.config import EmbeddingConfig
from pipeline.data.blocks import FEATURES
from pipeline.seeding import stable_seed

log = logging.getLogger(__name__)

D1 = ("dp", "f_s")
D2 = ("dp", "f_s", "f_r")


class EmbeddingError(ValueError):
    """Not enough data for the embedding; the message says what is missing."""


def select_trials(trial_class: np.ndarray, trial_id: np.ndarray, n_trials: int, seed: int) -> np.ndarray:
    """Indices of ``n_trials`` trials, ``n_trials // n_classes`` per class (fewer if a class has
    fewer), chosen by a seeded permutation of each class's trials sorted by id."""
    classes = sorted(set(trial_class.tolist()))
    if not classes:
        raise EmbeddingError("no training trials to embed")
    per_class = max(1, n_trials // len(classes))
    chosen: List[int] = []
    for c in classes:
        idx = np.flatnonzero(trial_class == c)
        idx = idx[np.argsort(trial_id[idx], kind="stable")]
        rng = np.random.default_rng(stable_seed(seed, "embedding", c))
        chosen += sorted(idx[rng.permutation(len(idx))[:per_class]].tolist())
    return np.array(sorted(chosen), dtype=np.int64)


def sequences(blocks: np.ndarray, trial_start: np.ndarray, trials: np.ndarray,
              sequence_blocks: int, parts: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Every window of ``S = sequence_blocks`` consecutive blocks inside each chosen trial.

    ``blocks``: ``NB x M x 9``; returns (``W x (S*M*F)`` float64 samples, ``W`` trial indices),
    ``F`` = number of features in ``parts`` (6 for D1, 9 for D2).
    """
    cols = np.concatenate([np.arange(9)[FEATURES[p]] for p in parts])
    xs, owner = [], []
    for i in trials:
        b = blocks[trial_start[i]:trial_start[i + 1]][..., cols]  # NB_i x M x F
        n = b.shape[0] - sequence_blocks + 1
        if n <= 0:
            continue
        # windows as a strided view: n x S x M x F, then flattened per window
        w = np.lib.stride_tricks.sliding_window_view(b, sequence_blocks, axis=0)  # n x M x F x S
        xs.append(np.moveaxis(w, -1, 1).reshape(n, -1))
        owner.append(np.full(n, i, dtype=np.int64))
    if not xs:
        raise EmbeddingError(f"no trial has {sequence_blocks} blocks (preprocess.embedding.sequence_blocks)")
    return np.concatenate(xs).astype(np.float64), np.concatenate(owner)


def tsne_2d(x: np.ndarray, perplexity: float, n_iter: int, seed: int) -> np.ndarray:
    """``W x D`` -> ``W x 2`` t-SNE (Barnes-Hut, PCA init, one thread)."""
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    # perplexity must stay below the number of points (sklearn refuses otherwise)
    perp = min(perplexity, max(1.0, (x.shape[0] - 1) / 3.0))
    tsne = TSNE(n_components=2, perplexity=perp, max_iter=n_iter, init="pca",
                learning_rate="auto", random_state=seed, n_jobs=1)
    # one BLAS/OpenMP thread: on a shared 2-core machine extra spinning threads made
    # the small per-iteration work up to 10x slower, and one thread keeps it reproducible
    with threadpool_limits(limits=1):
        return tsne.fit_transform(x)


def tsne_pair(xs: Dict[str, np.ndarray], perplexity: float, n_iter: int, seed: int,
              on_done: Callable[[], None] = lambda: None) -> Dict[str, np.ndarray]:
    """:func:`tsne_2d` of each of ``xs`` (D1 and D2), in one thread each.

    Why threads: sklearn's Barnes-Hut gradient runs without the GIL, so two t-SNEs take
    little more than one on two cores (preprocess: ~13 s against ~22 s).  Each runs on one
    OpenMP and one BLAS thread, as alone, so the points are the same bits for any number of
    cores (``tests/test_embedding.py``)."""
    from threadpoolctl import threadpool_limits

    def one(x: np.ndarray) -> np.ndarray:
        out = tsne_2d(x, perplexity, n_iter, seed)
        on_done()
        return out

    # BLAS's limit is the process's, OpenMP's each thread's own (tsne_2d sets it in the
    # thread): set BLAS's here once, so no thread restores it while the other still runs
    with threadpool_limits(limits=1, user_api="blas"), \
            concurrent.futures.ThreadPoolExecutor(max(1, min(len(xs), os.cpu_count() or 1))) as pool:
        futures = {k: pool.submit(one, x) for k, x in xs.items()}
        return {k: f.result() for k, f in futures.items()}


def silhouette(points: np.ndarray, labels: np.ndarray) -> float:
    from sklearn.metrics import silhouette_score

    if len(set(labels.tolist())) < 2:
        raise EmbeddingError("the silhouette score needs at least two classes")
    return float(silhouette_score(points, labels))


def plot_embeddings(emb: Dict[str, np.ndarray], labels: np.ndarray, scores: Dict[str, float],
                    path: Path) -> None:
    """Side-by-side scatter plots of the D1 and D2 embeddings, colored by class."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    classes = sorted(set(labels.tolist()))
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    titles = {"d1": "D1 = {p, f_s}", "d2": "D2 = {p, f_s, f_r}"}
    for ax, key in zip(axes, ("d1", "d2")):
        for k, c in enumerate(classes):
            m = labels == c
            ax.scatter(emb[key][m, 0], emb[key][m, 1], s=4, alpha=0.6, color=cmap(k % 10), label=c)
        ax.set_title(f"t-SNE of {titles[key]}  (silhouette {scores[key]:.3f})")
        ax.set_xticks([])
        ax.set_yticks([])
    axes[1].legend(markerscale=3, fontsize=8, loc="best")
    fig.tight_layout()
    from pipeline.evaluation.figures import save_png

    save_png(fig, path, dpi=120)


def _merge(parts: Sequence) -> SimpleNamespace:
    """Concatenate ``SplitData`` (:mod:`pipeline.data.datasets`) objects (blocks, offsets, per-trial labels)."""
    starts, off = [np.zeros(1, dtype=np.int64)], 0
    for p in parts:
        starts.append(p.trial_start[1:] + off)
        off += int(p.trial_start[-1])
    return SimpleNamespace(
        blocks=np.concatenate([p.blocks for p in parts]),
        trial_start=np.concatenate(starts),
        trial_id=np.concatenate([p.trial_id for p in parts]),
        trial_class=np.concatenate([p.trial_class for p in parts]),
    )


def embed_d1_d2(train, cfg: EmbeddingConfig, seed: int, plot_path: Path, others: Sequence = ()) -> Dict:
    """t-SNE of D1 and D2 on the same sequences of ``train`` (a ``SplitData`` (:mod:`pipeline.data.datasets`)).

    If the training split has fewer than two classes (e.g. recordings with one seen
    object) there is no class structure to compare, so the trials of ``others`` (the
    val/test splits) are added; ``data`` in the result says which were used.
    Writes the PNG to ``plot_path``; returns the metrics dict
    (``d1_silhouette``, ``d2_silhouette``, ``points``, ``trials``, ``classes``, ...).
    """
    t0 = time.perf_counter()
    data = "train"
    if len(set(train.trial_class.tolist())) < 2 and others:
        train, data = _merge([train, *others]), "all splits"
    chosen = select_trials(train.trial_class, train.trial_id, cfg.trials, seed)
    x2, owner = sequences(train.blocks, train.trial_start, chosen, cfg.sequence_blocks, D2)
    x1, _ = sequences(train.blocks, train.trial_start, chosen, cfg.sequence_blocks, D1)
    if x2.shape[0] > cfg.max_points:  # the same deterministic subsample for both datasets
        keep = np.sort(np.random.default_rng(seed).choice(x2.shape[0], cfg.max_points, replace=False))
        x1, x2, owner = x1[keep], x2[keep], owner[keep]
    labels = train.trial_class[owner]
    # sklearn's TSNE has no progress callback: a bar over the phases (stderr)
    with tqdm(total=3, desc="embedding", unit="phase", file=sys.stderr, leave=False) as bar:
        bar.set_postfix_str(f"t-SNE of D1 and D2: {len(x1)} points, {cfg.n_iter} iterations")
        emb = tsne_pair({"d1": x1, "d2": x2}, cfg.perplexity, cfg.n_iter, seed, on_done=lambda: bar.update())
        bar.set_postfix_str("silhouette, plot")
        scores = {k: silhouette(v, labels) for k, v in emb.items()}
        plot_embeddings(emb, labels, scores, Path(plot_path))
        bar.update()
    result = {
        "d1_silhouette": scores["d1"],
        "d2_silhouette": scores["d2"],
        "points": int(x2.shape[0]),
        "trials": int(len(np.unique(owner))),
        "classes": len(set(labels.tolist())),
        "sequence_blocks": cfg.sequence_blocks,
        "data": data,
    }
    # the run time is logged, not a metric: metrics must repeat exactly for the same params
    log.info("embedding: %s in %.1f s", result, time.perf_counter() - t0)
    return result
