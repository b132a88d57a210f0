"""The D1 vs D2 t-SNE embedding: trial choice, sequences, silhouette, the figure."""

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.datasets import SplitData
from pipeline.evaluation.embedding import (D1, D2, EmbeddingError, embed_d1_d2, select_trials, sequences, tsne_2d,
                                          tsne_pair)


@pytest.fixture(scope="module")
def cfg():
    return load_params(PROJECT_ROOT, profiles=["test"]).preprocess.embedding


def _split(n_classes=3, trials_per_class=4, n_blocks=12, M=10, fr_separation=3.0, seed=0, names=None):
    """Normalized-looking blocks where only f_r tells the classes apart: D1 (dp, f_s) has the
    same distribution in every class, D2 adds a class-dependent reference force."""
    rng = np.random.default_rng(seed)
    names = names or [f"class{c}" for c in range(n_classes)]
    blocks, ids, cls = [], [], []
    for c, name in enumerate(names):
        for k in range(trials_per_class):
            b = rng.normal(size=(n_blocks, M, 9))
            b[..., 6:9] += fr_separation * np.array([np.cos(2 * np.pi * c / len(names)),
                                                     np.sin(2 * np.pi * c / len(names)), 0.0])
            blocks.append(b)
            ids.append(f"{name}_{k}")
            cls.append(name)
    start = np.concatenate([[0], np.cumsum([b.shape[0] for b in blocks])]).astype(np.int64)
    return SplitData(blocks=np.concatenate(blocks).astype(np.float32), trial_start=start,
                     trial_id=np.array(ids), trial_class=np.array(cls),
                     trial_role=np.array(["seen"] * len(ids)))


def test_select_trials_is_balanced_and_deterministic():
    d = _split(n_classes=3, trials_per_class=5)
    a = select_trials(d.trial_class, d.trial_id, 6, seed=0)
    assert len(a) == 6 and sorted(d.trial_class[a].tolist()) == ["class0"] * 2 + ["class1"] * 2 + ["class2"] * 2
    np.testing.assert_array_equal(a, select_trials(d.trial_class, d.trial_id, 6, seed=0))
    # a different seed picks (with overwhelming probability) other trials of the same classes
    assert any(not np.array_equal(a, select_trials(d.trial_class, d.trial_id, 6, seed=s)) for s in (1, 2, 3))


def test_sequences_are_consecutive_blocks_of_one_trial_flattened():
    d = _split(n_classes=2, trials_per_class=2, n_blocks=7)
    S = 3
    x, owner = sequences(d.blocks, d.trial_start, np.array([0, 3]), S, D2)
    assert x.shape == (2 * (7 - S + 1), S * 10 * 9)
    np.testing.assert_array_equal(owner, [0] * 5 + [3] * 5)
    np.testing.assert_allclose(x[1], d.blocks[1:1 + S].reshape(-1))
    np.testing.assert_allclose(x[5], d.trial_blocks(3)[0:S].reshape(-1))
    x1, _ = sequences(d.blocks, d.trial_start, np.array([0]), S, D1)
    assert x1.shape == (5, S * 10 * 6)
    np.testing.assert_allclose(x1[0], d.blocks[0:S, :, 0:6].reshape(-1))
    with pytest.raises(EmbeddingError, match="sequence_blocks"):
        sequences(d.blocks, d.trial_start, np.array([0]), 8, D2)


def test_reference_force_makes_d2_cluster_better(cfg, tmp_path):
    d = _split(n_classes=3, trials_per_class=2, n_blocks=14)
    png = tmp_path / "embedding.png"
    m = embed_d1_d2(d, cfg, seed=0, plot_path=png)
    assert png.exists() and png.stat().st_size > 10_000
    assert set(m) >= {"d1_silhouette", "d2_silhouette", "points", "trials"}
    assert m["trials"] == 6 and m["classes"] == 3 and m["data"] == "train"
    assert m["points"] == min(cfg.max_points, 6 * (14 - cfg.sequence_blocks + 1))
    assert -1.0 <= m["d1_silhouette"] <= 1.0 and -1.0 <= m["d2_silhouette"] <= 1.0
    # only f_r separates the classes: D1 has no class structure, D2 clear clusters
    assert m["d1_silhouette"] < 0.1
    assert m["d2_silhouette"] > m["d1_silhouette"] + 0.3


def test_one_training_class_falls_back_to_all_splits(cfg, tmp_path):
    train = _split(names=["carrot"], trials_per_class=3)
    test = _split(names=["potato"], trials_per_class=3, seed=1)
    m = embed_d1_d2(train, cfg, seed=0, plot_path=tmp_path / "e.png", others=[test])
    assert m["data"] == "all splits" and m["classes"] == 2
    # the same data and seed give the same metrics (a DVC metric must repeat exactly)
    assert embed_d1_d2(train, cfg, seed=0, plot_path=tmp_path / "e2.png", others=[test]) == m
    with pytest.raises(EmbeddingError, match="two classes"):
        embed_d1_d2(train, cfg, seed=0, plot_path=tmp_path / "f.png")


def test_tsne_pair_gives_each_embedding_as_alone_on_one_thread():
    """The two t-SNEs run in threads: each must be the same bits as tsne_2d run alone
    (one thread each), and each reports when it is done."""
    rng = np.random.default_rng(3)
    xs = {"d1": rng.normal(size=(120, 12)), "d2": rng.normal(size=(120, 18))}
    done = []
    pair = tsne_pair(xs, perplexity=10.0, n_iter=250, seed=0, on_done=lambda: done.append(1))
    assert list(pair) == ["d1", "d2"] and len(done) == 2
    for key, x in xs.items():
        alone = tsne_2d(x, 10.0, 250, 0)
        assert pair[key].shape == (120, 2)
        assert np.array_equal(pair[key], alone), key
    assert not np.array_equal(pair["d1"], pair["d2"])
