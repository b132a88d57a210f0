"""The evaluate stage: per-block MSE vs horizon, test MSE by role, the constant-velocity
baseline, and a whole variant (several seeds) on synthetic blocks."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_blocks_dir
from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.normalize import Normalizer
from pipeline.evaluation import horizon as ev
from pipeline.models import build_model, rollout, save_model

STD = np.array([0.001, 0.002, 0.0005, 1, 1, 1, 1, 1, 1], dtype=np.float64)


def write_split(path: Path, trials, roles, classes=None) -> Path:
    """A split npz (preprocess format) from a list of (NB, M, 9) normalized trials."""
    lengths = [len(t) for t in trials]
    np.savez(
        path,
        blocks=np.concatenate(trials).astype(np.float32),
        trial_start=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        trial_id=np.array([f"t{i}" for i in range(len(trials))]),
        trial_class=np.array(classes or [f"c{i}" for i in range(len(trials))]),
        trial_role=np.array(roles),
    )
    return path


def tied_trial(rng, n_blocks: int, m: int) -> np.ndarray:
    """Blocks whose displacement equals their reference force (normalized): Δp_k = f_r_k."""
    b = rng.normal(size=(n_blocks, m, 9))
    b[..., 0:3] = b[..., 6:9]
    return b


def oracle(history: torch.Tensor, future_f_r: torch.Tensor, ka=None) -> torch.Tensor:
    """Perfect on tied trials: the displacement of a block is its reference force."""
    return future_f_r.clone()


NORM = Normalizer(mean=np.zeros(9), std=STD)


def test_perfect_predictor_has_zero_mse(tmp_path):
    rng = np.random.default_rng(0)
    split = write_split(tmp_path / "val.npz", [tied_trial(rng, 12, 4), tied_trial(rng, 9, 4)], ["seen", "unseen"])
    curve = ev.horizon_mse(oracle, split, NORM, history=2, max_horizon=5, batch_size=3)
    assert curve.shape == (5,)
    np.testing.assert_allclose(curve, 0.0, atol=1e-12)
    test = ev.test_mse(oracle, split, NORM, history=2, horizon=3, batch_size=4)
    assert test == {"seen": pytest.approx(0.0, abs=1e-12), "unseen": pytest.approx(0.0, abs=1e-12),
                    "total": pytest.approx(0.0, abs=1e-12)}
    # and a wrong predictor is not zero: the test can fail
    assert ev.horizon_mse(ev.const_velocity, split, NORM, 2, 5, 3).min() > 0


def test_const_velocity_matches_hand_computation(tmp_path):
    rng = np.random.default_rng(1)
    m, L, H = 2, 2, 3
    trial = rng.normal(size=(L + H + 1, m, 9))  # two windows
    split = write_split(tmp_path / "val.npz", [trial], ["seen"])
    mean = rng.normal(size=9)
    norm = Normalizer(mean=mean, std=STD)
    got = ev.horizon_mse(ev.const_velocity, split, norm, history=L, max_horizon=H, batch_size=1)
    trial32 = trial.astype(np.float32).astype(np.float64)
    expect = np.zeros(H)
    for w in range(2):  # window start
        last = trial32[w + L - 1, :, 0:3] * STD[0:3] + mean[0:3]  # metres
        for h in range(1, H + 1):
            true = trial32[w + L - 1 + h, :, 0:3] * STD[0:3] + mean[0:3]
            expect[h - 1] += ((last - true) ** 2).sum() * 1e6 / (2 * m * 3)
    np.testing.assert_allclose(got, expect, rtol=1e-6)
    # the test MSE at H is the mean of the per-block curve over the same windows
    test = ev.test_mse(ev.const_velocity, split, norm, history=L, horizon=H, batch_size=5)
    assert test["total"] == pytest.approx(expect.mean(), rel=1e-6)
    assert test["seen"] == pytest.approx(expect.mean(), rel=1e-6)
    assert test["unseen"] is None  # no unseen trial: no number, not a zero


def test_test_mse_groups_windows_by_role_and_pools_the_total(tmp_path):
    rng = np.random.default_rng(2)
    trials = [rng.normal(size=(n, 3, 9)) for n in (8, 6, 10)]
    split = write_split(tmp_path / "test.npz", trials, ["seen", "unseen", "seen"])
    L, H = 2, 2
    res = ev.test_mse(ev.const_velocity, split, NORM, history=L, horizon=H, batch_size=2)
    per_trial = []
    for t in trials:  # each trial alone, as its own split
        single = write_split(tmp_path / "one.npz", [t], ["seen"])
        per_trial.append(ev.test_mse(ev.const_velocity, single, NORM, L, H, 7)["total"])
    n_windows = [len(t) - L - H + 1 for t in trials]
    seen = (per_trial[0] * n_windows[0] + per_trial[2] * n_windows[2]) / (n_windows[0] + n_windows[2])
    assert res["seen"] == pytest.approx(seen, rel=1e-9)
    assert res["unseen"] == pytest.approx(per_trial[1], rel=1e-9)
    assert res["total"] == pytest.approx(np.dot(per_trial, n_windows) / sum(n_windows), rel=1e-9)
    assert res["total"] != pytest.approx((res["seen"] + res["unseen"]) / 2, rel=1e-6)  # pooled, not averaged


def test_results_do_not_depend_on_the_batch_size(tmp_path):
    blocks = make_blocks_dir(tmp_path, trials={"train": 2, "val": 2, "test": 3}, blocks_per_trial=12)
    norm = Normalizer.load(blocks / "stats.json")
    torch.manual_seed(0)
    model = build_model("lstm", 10)
    pred = ev.model_predictor(model)
    a = ev.horizon_mse(pred, blocks / "val.npz", norm, 3, 4, batch_size=3)  # ragged last batch
    b = ev.horizon_mse(pred, blocks / "val.npz", norm, 3, 4, batch_size=1000)
    np.testing.assert_allclose(a, b, rtol=1e-5)


def test_too_long_horizon_is_refused_naming_the_file(tmp_path):
    rng = np.random.default_rng(3)
    split = write_split(tmp_path / "val.npz", [tied_trial(rng, 5, 2)], ["seen"])
    with pytest.raises(ev.EvaluationError, match="val.npz"):
        ev.horizon_mse(oracle, split, NORM, history=3, max_horizon=3, batch_size=4)


@pytest.fixture
def params():
    return load_params(PROJECT_ROOT, profiles=["test"], overrides=["train.seeds=[0,1]"])


def _train_free_models(models_dir: Path, name: str, params, seeds) -> None:
    """Untrained but distinct LSTMs saved as the train stage does (one per seed)."""
    for s in seeds:
        torch.manual_seed(100 + s)
        model = build_model("lstm", params.preprocess.block_size)
        save_model(models_dir / name / f"seed{s}", model,
                   {"name": name, "label": params.models[name].label, "seed": s,
                    "history_blocks": params.preprocess.history_blocks})


def test_evaluate_variant_writes_metrics_and_curve_for_every_seed(tmp_path, params):
    blocks = make_blocks_dir(tmp_path, blocks_per_trial=20)
    models = tmp_path / "models"
    _train_free_models(models, "lstm", params, [0, 1])
    out_m, out_p = tmp_path / "metrics" / "lstm.json", tmp_path / "plots" / "lstm.csv"
    metrics = ev.evaluate_variant(params, "lstm", blocks, models, out_m, out_p)
    H, T = params.evaluate.max_horizon, params.evaluate.test_horizon
    assert json.loads(out_m.read_text()) == metrics
    assert metrics["unit"] == "mm^2" and metrics["seeds"] == [0, 1]
    key = f"test_mse_h{T}_mm2"
    assert set(metrics[key]) == {"seen", "unseen", "total"} and set(metrics[f"{key}_std"]) == {"seen", "unseen", "total"}
    assert len(metrics["val_mse_by_horizon_mm2"]) == H

    # per seed: the same numbers as the shared rollout of that seed's model
    norm = Normalizer.load(blocks / "stats.json")
    L = params.preprocess.history_blocks
    from pipeline.models.io import load_model

    curves = []
    for s in (0, 1):
        model, _ = load_model(models / "lstm" / f"seed{s}")
        curves.append(ev.horizon_mse(lambda h, f, ka: rollout(model, h, f), blocks / "val.npz", norm, L, H, 64))
    np.testing.assert_allclose(metrics["per_seed"]["seed1"]["val_mse_by_horizon_mm2"], curves[1], rtol=1e-8)
    np.testing.assert_allclose(metrics["val_mse_by_horizon_mm2"], np.mean(curves, axis=0), rtol=1e-8)
    np.testing.assert_allclose(metrics["val_mse_by_horizon_mm2_std"], np.std(curves, axis=0, ddof=1), rtol=1e-6)
    assert metrics["val_mse_mm2"]["h1"] == metrics["val_mse_by_horizon_mm2"][0]

    with out_p.open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["horizon", "horizon_s", "mse_mm2", "mse_mm2_std", "mse_mm2_seed0", "mse_mm2_seed1",
                            "mse_mm2_tracking", "mse_mm2_tracking_std", "mse_mm2_exploration", "mse_mm2_exploration_std"]
    assert [int(r["horizon"]) for r in rows] == list(range(1, H + 1))
    block_s = params.preprocess.block_size / params.sim.control_hz
    assert float(rows[-1]["horizon_s"]) == pytest.approx(H * block_s)
    assert float(rows[2]["mse_mm2_seed0"]) == pytest.approx(curves[0][2], rel=1e-8)


def test_baseline_uses_the_same_code_path(tmp_path, params):
    blocks = make_blocks_dir(tmp_path, blocks_per_trial=20)
    out_m, out_p = tmp_path / "cv.json", tmp_path / "cv.csv"
    metrics = ev.evaluate_variant(params, "const_velocity", blocks, tmp_path / "none", out_m, out_p)
    norm = Normalizer.load(blocks / "stats.json")
    L, H = params.preprocess.history_blocks, params.evaluate.max_horizon
    direct = ev.horizon_mse(ev.const_velocity, blocks / "val.npz", norm, L, H, 7)
    np.testing.assert_allclose(metrics["val_mse_by_horizon_mm2"], direct, rtol=1e-8)
    assert metrics["seeds"] == [] and "per_seed" not in metrics
    assert out_p.read_text().splitlines()[0] == "horizon,horizon_s,mse_mm2,mse_mm2_tracking,mse_mm2_exploration"
    # horizon in seconds from the data's own sampling period when meta.json states it
    meta = json.loads((blocks / "meta.json").read_text())
    (blocks / "meta.json").write_text(json.dumps(dict(meta, step_s=0.01)))
    ev.evaluate_variant(params, "const_velocity", blocks, tmp_path / "none", out_m, out_p)
    assert float(out_p.read_text().splitlines()[2].split(",")[1]) == pytest.approx(2 * 10 * 0.01)
    # deterministic: a second run writes the same bytes
    first = out_m.read_bytes(), out_p.read_bytes()
    ev.evaluate_variant(params, "const_velocity", blocks, tmp_path / "none", out_m, out_p)
    assert (out_m.read_bytes(), out_p.read_bytes()) == first


def test_missing_seed_or_data_is_refused_before_work(tmp_path, params):
    blocks = make_blocks_dir(tmp_path, blocks_per_trial=20)
    models = tmp_path / "models"
    _train_free_models(models, "lstm", params, [0])  # seed 1 missing
    out_m = tmp_path / "m.json"
    with pytest.raises(ev.EvaluationError, match=r"models/lstm.*\[1\]"):
        ev.evaluate_variant(params, "lstm", blocks, models, out_m, tmp_path / "p.csv")
    assert not out_m.exists()
    with pytest.raises(ev.EvaluationError, match="models.nope"):
        ev.evaluate_variant(params, "nope", blocks, models, out_m, tmp_path / "p.csv")
    (blocks / "test.npz").unlink()
    with pytest.raises(ev.EvaluationError, match="test.npz"):
        ev.evaluate_variant(params, "const_velocity", blocks, models, out_m, tmp_path / "p.csv")
