"""The preprocess stage: block transform, train-only statistics, bad input, output round trip."""

import json
import logging
import runpy
import sys

import numpy as np
import pytest

from pipeline.bench.preprocess import synthetic_trial
from pipeline.config import PROJECT_ROOT, load_params, write_profiled_params
from pipeline.data.blocks import block_features
from pipeline.data.normalize import Normalizer
from pipeline.data.datasets import load_split
from pipeline.data.preprocess import PreprocessError, load_trial_blocks, preprocess, trials_dir_for
from pipeline.data.trial import save_trial


@pytest.fixture(scope="module")
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])


def _write(root, trials):
    for tr in trials:
        save_trial(tr, root / tr.object_class / f"{tr.trial_id}.npz")
    return root


def _standard_trials(n=400):
    """Two seen classes with train/val trials, one unseen class in test."""
    return [
        synthetic_trial("a0", "apple", n, 1, split="train"),
        synthetic_trial("a1", "apple", n + 37, 2, split="train"),
        synthetic_trial("a2", "apple", n, 3, split="val"),
        synthetic_trial("b0", "bread", n + 5, 4, split="train", stiffness=900.0),
        synthetic_trial("b1", "bread", n, 5, split="test"),
        synthetic_trial("c0", "cheese", n, 6, split="test", role="unseen"),
    ]


def test_block_features_hand_computed_example():
    # M = 2, N = 5: two blocks, the 5th step is a dropped partial block
    p = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 0.9], [0.3, 0.1, 0.8], [0.6, 0.1, 0.6], [9.0, 9.0, 9.0]])
    f_s = np.arange(15, dtype=float).reshape(5, 3)
    f_r = -np.arange(15, dtype=float).reshape(5, 3)
    b = block_features(p, f_s, f_r, 2)
    assert b.shape == (2, 2, 9)
    # block 0: relative to the first position; block 1: to block 0's last position p[1]
    want_dp = np.array([[[0.0, 0.0, 0.0], [0.1, 0.0, -0.1]],
                        [[0.2, 0.1, -0.1], [0.5, 0.1, -0.3]]])
    np.testing.assert_allclose(b[..., 0:3], want_dp, atol=1e-12)
    np.testing.assert_array_equal(b[..., 3:6], f_s[:4].reshape(2, 2, 3))
    np.testing.assert_array_equal(b[..., 6:9], f_r[:4].reshape(2, 2, 3))


def test_block_features_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="f_s"):
        block_features(np.zeros((20, 3)), np.zeros((19, 3)), np.zeros((20, 3)), 10)


def test_stats_come_from_the_training_split_only(params, tmp_path):
    trials = _standard_trials()
    for tr in trials:  # val/test data far away from train: any leak would move the stats
        if tr.split != "train":
            tr.f_s = tr.f_s + 500.0
            tr.f_r = tr.f_r - 300.0
            tr.p = tr.p + np.cumsum(np.full_like(tr.p, 0.01), axis=0)
    _write(tmp_path / "trials", trials)
    res = preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    train_raw = np.concatenate([block_features(t.p, t.f_s, t.f_r, params.preprocess.block_size)
                                for t in trials if t.split == "train"])
    want = Normalizer.fit(train_raw)
    got = Normalizer.load(tmp_path / "blocks" / "stats.json")
    np.testing.assert_allclose(got.mean, want.mean, rtol=1e-12)
    np.testing.assert_allclose(got.std, want.std, rtol=1e-12)
    # the normalized training blocks are zero-mean, unit-std per feature (where not constant)
    flat = res.splits["train"].blocks.reshape(-1, 9).astype(np.float64)
    np.testing.assert_allclose(flat.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(flat.std(0)[want.std != 1.0], 1.0, atol=1e-4)
    # and the shifted test data is visibly not normalized to zero mean
    assert load_split(tmp_path / "blocks" / "test.npz").blocks[..., 3:6].mean() > 10


def test_outputs_round_trip(params, tmp_path):
    trials = _standard_trials()
    _write(tmp_path / "trials", trials)
    res = preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    out = tmp_path / "blocks"
    assert sorted(p.name for p in out.iterdir()) == ["meta.json", "stats.json", "test.npz", "train.npz", "val.npz"]
    norm = Normalizer.load(out / "stats.json")
    M = params.preprocess.block_size
    by_id = {t.trial_id: t for t in trials}
    for split in ("train", "val", "test"):
        d = load_split(out / f"{split}.npz")
        assert d.blocks.dtype == np.float32 and d.blocks.shape[1:] == (M, 9)
        assert d.trial_start.dtype == np.int64 and d.trial_start[0] == 0
        assert d.trial_start[-1] == d.blocks.shape[0] and d.trial_start.shape == (d.n_trials + 1,)
        for i, tid in enumerate(d.trial_id):
            tr = by_id[str(tid)]
            assert tr.split == split and d.trial_class[i] == tr.object_class and d.trial_role[i] == tr.meta["role"]
            want = block_features(tr.p, tr.f_s, tr.f_r, M)
            np.testing.assert_allclose(norm.denormalize(d.trial_blocks(i).astype(np.float64)), want,
                                       rtol=1e-5, atol=1e-5 * np.abs(want).max())
        np.testing.assert_array_equal(d.blocks, res.splits[split].blocks)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["block_size"] == M and meta["history_blocks"] == params.preprocess.history_blocks
    assert meta["max_horizon"] == params.preprocess.max_horizon and meta["source"] == "trials"
    assert meta["splits"]["train"]["trials"] == 3
    assert meta["splits"]["train"]["classes"]["apple"] == {"trials": 2, "blocks": 40 + 43}
    assert meta["splits"]["test"]["classes"]["cheese"]["trials"] == 1
    assert meta["roles"]["test"] == ["seen", "unseen"]


def test_trial_shorter_than_one_block_is_an_error_naming_it(params, tmp_path):
    trials = _standard_trials()
    trials.append(synthetic_trial("tiny", "apple", params.preprocess.block_size - 1, 9))
    _write(tmp_path / "trials", trials)
    with pytest.raises(PreprocessError, match=r"tiny.*shorter than one block"):
        preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    assert not (tmp_path / "blocks").exists()


def test_trial_too_short_for_a_sample_is_skipped_with_a_warning(params, tmp_path, caplog):
    trials = _standard_trials()
    L, M = params.preprocess.history_blocks, params.preprocess.block_size
    trials.append(synthetic_trial("short", "apple", L * M + 3, 9))  # L blocks: no history + next block
    _write(tmp_path / "trials", trials)
    with caplog.at_level(logging.WARNING):
        res = preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    assert "short" in caplog.text
    assert "short" not in res.splits["train"].trial_id
    meta = json.loads((tmp_path / "blocks" / "meta.json").read_text())
    assert [s["trial_id"] for s in meta["skipped"]] == ["short"]


def test_nan_in_a_trial_is_an_error_naming_it(params, tmp_path):
    trials = _standard_trials()
    trials[3].f_s[123, 2] = np.nan
    _write(tmp_path / "trials", trials)
    (tmp_path / "blocks").mkdir()
    (tmp_path / "blocks" / "previous.txt").write_text("old output")
    with pytest.raises(PreprocessError, match=r"b0.*'f_s'.*NaN.*step 123"):
        preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    # the previous output is untouched
    assert [p.name for p in (tmp_path / "blocks").iterdir()] == ["previous.txt"]
    # a successful run replaces the whole directory (no stale files), leaving no temporaries
    trials[3].f_s[123, 2] = 0.0
    _write(tmp_path / "trials", trials)
    preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    assert "previous.txt" not in {p.name for p in (tmp_path / "blocks").iterdir()}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocks", "trials"]


def test_missing_or_unreadable_file_is_an_error_naming_it(params, tmp_path):
    root = _write(tmp_path / "trials", _standard_trials())
    missing = root / "apple" / "gone.npz"
    with pytest.raises(PreprocessError, match="gone.npz.*not found"):
        load_trial_blocks(params, root, paths=[root / "apple" / "a0.npz", missing])
    (root / "apple" / "broken.npz").write_bytes(b"not a zip file")
    with pytest.raises(PreprocessError, match="broken.npz.*not a readable trial"):
        preprocess(params, root, tmp_path / "blocks")
    with pytest.raises(PreprocessError, match="nowhere.*not found"):
        preprocess(params, tmp_path / "nowhere", tmp_path / "blocks")
    assert not (tmp_path / "blocks").exists()


def test_wrong_sampling_period_is_an_error(params, tmp_path):
    tr = synthetic_trial("slow", "apple", 400, 1, dt=0.004)
    _write(tmp_path / "trials", [tr])
    with pytest.raises(PreprocessError, match=r"slow.*4\.000 ms, expected 5\.000 ms"):
        preprocess(params, tmp_path / "trials", tmp_path / "blocks")


def test_recordings_source_assigns_roles_and_splits_from_params(tmp_path, caplog):
    p = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
        "preprocess.source=recordings", "models.lstm_next=null",  # recordings have no exploration trials
        "preprocess.recordings.val_fraction=0.3", "preprocess.recordings.roles={carrot: seen, potato: unseen}"])
    trials = [synthetic_trial(f"06_05_{k:02d}", "carrot", 300, k) for k in range(10)]
    trials += [synthetic_trial(f"12_05_{k:02d}", "potato", 300, 20 + k) for k in range(3)]
    trials += [synthetic_trial("12_05_25", "unknown", 300, 40)]
    for tr in trials:  # recordings carry no role/split: params decide
        tr.meta = {k: v for k, v in tr.meta.items() if k not in ("role", "split")} | {"source": "recording"}
    _write(tmp_path / "data" / "recordings", trials)
    assert trials_dir_for(p, tmp_path) == tmp_path / "data" / "recordings"
    with caplog.at_level(logging.WARNING):
        kept, _ = load_trial_blocks(p, trials_dir_for(p, tmp_path))
    assert "unknown" in caplog.text and all(t.object_class != "unknown" for t in kept)
    split = {t.trial_id: (t.role, t.split) for t in kept}
    carrot = [s for tid, s in split.items() if tid.startswith("06_05")]
    assert sorted(carrot).count(("seen", "val")) == 3 and sorted(carrot).count(("seen", "train")) == 7
    assert all(split[f"12_05_{k:02d}"] == ("unseen", "test") for k in range(3))
    again, _ = load_trial_blocks(p, trials_dir_for(p, tmp_path))
    assert {t.trial_id: t.split for t in again} == {t: s[1] for t, s in split.items()}  # deterministic


def test_sim_trial_without_split_is_an_error(params, tmp_path):
    tr = synthetic_trial("nosplit", "apple", 400, 1)
    del tr.meta["split"]
    _write(tmp_path / "trials", [tr])
    with pytest.raises(PreprocessError, match="nosplit.npz.*'split'"):
        preprocess(params, tmp_path / "trials", tmp_path / "blocks")


def _run_stage(root, monkeypatch) -> int:
    """``python stages/preprocess.py`` in ``root`` (in this process); its exit code."""
    monkeypatch.chdir(root)
    monkeypatch.setattr(sys, "argv", ["stages/preprocess.py"])
    try:
        runpy.run_path(str(PROJECT_ROOT / "stages" / "preprocess.py"), run_name="__main__")
    except SystemExit as exc:
        return exc.code
    return 0


def test_stage_failing_embedding_leaves_no_new_output(tmp_path, monkeypatch, capsys):
    """The stage makes the embedding before data/blocks is replaced: one class only (the
    t-SNE's silhouette needs two) fails it, and neither new blocks nor a plot are left."""
    write_profiled_params(PROJECT_ROOT, ["test"], tmp_path / "params.yaml")
    one_class = [t for t in _standard_trials() if t.object_class == "apple"]
    one_class.append(synthetic_trial("a9", "apple", 400, 9, split="test"))
    _write(tmp_path / "data" / "trials", one_class)
    old = tmp_path / "data" / "blocks"
    old.mkdir()
    (old / "previous.txt").write_text("old output")
    assert _run_stage(tmp_path, monkeypatch) == 2
    assert "two classes" in capsys.readouterr().err
    assert [p.name for p in old.iterdir()] == ["previous.txt"]
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["blocks", "trials"]  # no temporaries
    assert not (tmp_path / "plots").exists() and not (tmp_path / "metrics").exists()
    # with two classes the same stage writes the blocks, the plot and the metric
    _write(tmp_path / "data" / "trials", [synthetic_trial("b0", "bread", 400, 4, split="train", stiffness=900.0),
                                          synthetic_trial("b1", "bread", 400, 5, split="test")])
    assert _run_stage(tmp_path, monkeypatch) == 0
    assert sorted(p.name for p in old.iterdir()) == ["meta.json", "stats.json", "test.npz", "train.npz", "val.npz"]
    assert (tmp_path / "plots" / "embedding.png").exists()
    assert json.loads((tmp_path / "metrics" / "embedding.json").read_text())["classes"] == 2
