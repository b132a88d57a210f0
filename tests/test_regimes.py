"""Regimes in the blocks, the leak test, the damping-law baseline on data, the ranking metric.

Synthetic trials obey the damping law exactly (``p_{n+1} = p_n + Ka (f_s - f_r) dt``, a spring
contact in Z).  Tracking trials use the tracking controller ``f_r = Ka^-1 (Kp (p - p_d) - ṗ_d)``,
whose reference force encodes the positions; exploration trials hold random forces per block.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.datasets import BlockWindows
from pipeline.data.normalize import Normalizer
from pipeline.data.preprocess import preprocess
from pipeline.data.trial import Trial, save_trial
from pipeline.evaluation import horizon as ev
from pipeline.evaluation.ranking import RankingStates, ranking_spearman, spearman

DT, M = 0.005, 10
KA, KP = 0.004, 2.0
V_D = np.array([0.0, 0.0, -0.004])  # the tracking trajectory: descent at 4 mm/s


def _contact(z: float) -> float:
    return 800.0 * max(0.0, 0.03 - z)  # N, pressing up once below 3 cm


def _trial(regime: str, rng: np.random.Generator, n: int = 400, ka: float = KA) -> tuple:
    p = np.zeros((n, 3))
    f_s = np.zeros((n, 3))
    f_r = np.zeros((n, 3))
    p[0] = (0.4, 0.0, 0.04)
    held = rng.uniform([-15, 0], [15, 20], size=(n // M + 1, 2))
    for i in range(n):
        f_s[i] = (0.0, 0.0, _contact(p[i, 2]))
        if regime == "tracking":
            p_d = p[0] + V_D * i * DT
            f_r[i] = (KP * (p[i] - p_d) - V_D) / ka
        else:
            f_r[i] = (0.0, *held[i // M])
        if i + 1 < n:
            p[i + 1] = p[i] + ka * (f_s[i] - f_r[i]) * DT
    return p, f_s, f_r


@pytest.fixture(scope="module")
def blocks(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("regimes")
    rng = np.random.default_rng(0)
    params = load_params(PROJECT_ROOT, profiles=["test"])
    for split, role, cls in (("train", "seen", "banana"), ("val", "seen", "banana"), ("test", "seen", "banana"),
                             ("test", "unseen", "cheese")):
        for regime in ("tracking", "exploration"):
            p, f_s, f_r = _trial(regime, rng)
            meta = {"trial_id": f"{split}_{regime}", "class": cls, "role": role, "split": split,
                    "regime": regime, "gains": {"ka": [KA] * 3}}
            save_trial(Trial(t=np.arange(len(p)) * DT, p=p, f_s=f_s, f_r=f_r, p_d=np.full_like(p, np.nan), meta=meta),
                       root / "trials" / cls / f"{split}_{regime}.npz")
    preprocess(params, root / "trials", root / "blocks")
    return root / "blocks"


def leaky_predictor(normalizer: Normalizer):
    """Reads the positions out of the tracking controller's f_r: p = p_d + (Ka f_r + ṗ_d) / Kp,
    so Δp = Δp_d + Ka/Kp Δf_r (it knows the controller's gains and descent rate)."""

    def predict(history, future_f_r, ka=None):
        f_hist = torch.as_tensor(normalizer.denormalize(history[:, -1, -1, 6:9].double().numpy(), "f_r"))  # B x 3
        f = torch.as_tensor(normalizer.denormalize(future_f_r.double().numpy(), "f_r"))  # B x H x M x 3
        B, H = f.shape[:2]
        flat = torch.cat([f_hist.unsqueeze(1), f.reshape(B, H * M, 3)], dim=1)  # B x (1 + HM) x 3
        p_rel = (KA / KP) * (flat - flat[:, :1]) + torch.as_tensor(V_D) * DT * torch.arange(H * M + 1).reshape(1, -1, 1)
        p_rel = p_rel[:, 1:].reshape(B, H, M, 3)
        prev = torch.cat([torch.zeros(B, 1, 1, 3, dtype=p_rel.dtype), p_rel[:, :-1, -1:]], dim=1)
        dp = p_rel - prev
        return torch.as_tensor(normalizer.normalize(dp.numpy(), "dp"), dtype=history.dtype)

    return predict


def test_preprocess_writes_regime_and_ka(blocks):
    with np.load(blocks / "test.npz") as z:
        assert sorted(z["trial_regime"].tolist()) == ["exploration", "exploration", "tracking", "tracking"]
        np.testing.assert_allclose(z["trial_ka"], KA)
    both = BlockWindows(blocks / "test.npz", 5, 2)
    only = BlockWindows(blocks / "test.npz", 5, 2, regimes=["exploration"])
    assert 0 < len(only) < len(both) and set(only.regime.tolist()) == {"exploration"}
    torch.testing.assert_close(only.ka, torch.full((len(only), 3), KA, dtype=torch.float64))


def test_evaluation_catches_a_leak(blocks):
    norm = Normalizer.load(blocks / "stats.json")
    leak = ev.regime_table(leaky_predictor(norm), blocks / "test.npz", norm, 5, 3, 64)["xyz"]
    law = ev.regime_table(ev.damping_law_predictor(norm, DT), blocks / "test.npz", norm, 5, 3, 64)["xyz"]
    cv = ev.regime_table(ev.const_velocity, blocks / "test.npz", norm, 5, 3, 64)["xyz"]
    for role in ("seen", "unseen", "total"):
        for h in ("h1", "h3"):
            # on tracking data the leak looks perfect: far better than the physics prior ...
            assert leak["tracking"][role][h] < 1e-3 * law["tracking"][role][h]
            # ... on exploration data, where f_r is not feedback, it is worse than both baselines
            assert leak["exploration"][role][h] > 10 * law["exploration"][role][h]
            assert leak["exploration"][role][h] > cv["exploration"][role][h]


def test_test_mse_per_trial_gain(tmp_path):
    """``by_ka`` splits each (regime, role) cell by the trials' Ka: a law that assumes one
    gain is exact on the trials run at it and off on the others, and the cells pooled over
    the gains give the regime table's cell back."""
    rng = np.random.default_rng(1)
    params = load_params(PROJECT_ROOT, profiles=["test"])
    for split, ka in (("train", KA), ("val", KA), ("test", KA), ("test", KA / 2)):
        for regime in ("tracking", "exploration"):
            p, f_s, f_r = _trial(regime, rng, ka=ka)
            tid = f"{split}_{regime}_{ka:g}"
            meta = {"trial_id": tid, "class": "banana", "role": "seen", "split": split, "regime": regime,
                    "gains": {"ka": [ka] * 3}}
            save_trial(Trial(t=np.arange(len(p)) * DT, p=p, f_s=f_s, f_r=f_r, p_d=np.full_like(p, np.nan),
                             meta=meta), tmp_path / "trials" / "banana" / f"{tid}.npz")
    preprocess(params, tmp_path / "trials", tmp_path / "blocks")
    test = tmp_path / "blocks" / "test.npz"
    norm = Normalizer.load(tmp_path / "blocks" / "stats.json")
    law = ev.damping_law_predictor(norm, DT)

    def one_gain(history, future_f_r, ka):  # the damping law, told every trial ran at KA
        return law(history, future_f_r, torch.full_like(ka, KA))

    right, wrong = ev.regime_table(law, test, norm, 5, 3, 64), ev.regime_table(one_gain, test, norm, 5, 3, 64)
    for regime in ("tracking", "exploration"):
        cells_right, cells_wrong = right["by_ka"][regime]["seen"], wrong["by_ka"][regime]["seen"]
        assert sorted(cells_right) == [f"ka={KA / 2:g}", f"ka={KA:g}"] == sorted(right["by_ka"][regime]["total"])
        assert right["by_ka"][regime]["unseen"] == {}
        at, off = f"ka={KA:g}", f"ka={KA / 2:g}"
        assert cells_wrong[at] == cells_right[at]  # the assumed gain is the trials' own
        for h in ("h1", "h3"):
            assert cells_wrong[off][h] > 10 * cells_right[off][h] + 1e-9
        windows = BlockWindows(test, 5, 3, regimes=[regime])
        n = {g: int((np.isclose(windows.ka[:, 1].numpy(), float(g[3:]))).sum()) for g in cells_right}
        pooled = sum(cells_right[g]["h1"] * n[g] for g in n) / sum(n.values())
        assert pooled == pytest.approx(right["xyz"][regime]["seen"]["h1"], rel=1e-9)


def _hand_integrated(f_s: np.ndarray, f_r: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The damping law step by step: ``f_s`` (M x 3) held, ``f_r`` (H x M x 3) per predicted
    block, ``u`` the command of the step before; returns the H x M x 3 relative displacements."""
    expect = np.zeros((len(f_r), M, 3))
    for h in range(len(f_r)):
        acc = u.copy()
        for m in range(M):
            expect[h, m] = acc * DT
            acc = acc + KA * (f_s[m] - f_r[h, m])
        u = KA * (f_s[-1] - f_r[h, -1])
    return expect


def test_damping_law_baseline_on_exact_damping_data(blocks):
    """Free-space exploration blocks follow the law exactly; in contact f_s is held, so the
    error grows with the horizon -- checked against the hand-written step loop."""
    norm = Normalizer.load(blocks / "stats.json")
    windows = BlockWindows(blocks / "test.npz", 5, 3, regimes=["exploration"])
    hist, fut, _ = windows.batch(torch.arange(len(windows)))
    pred = ev.damping_law_predictor(norm, DT)(hist, fut[..., 6:9], windows.ka)
    i = 0
    f_s = norm.denormalize(hist[i, -1, :, 3:6].double().numpy(), "f_s")
    f_r_prev = norm.denormalize(hist[i, -1, -1, 6:9].double().numpy(), "f_r")
    f_r = norm.denormalize(fut[i, :, :, 6:9].double().numpy(), "f_r")
    u = KA * (f_s[-1] - f_r_prev)
    expect = _hand_integrated(f_s, f_r, u)
    np.testing.assert_allclose(norm.denormalize(pred[i].double().numpy(), "dp"), expect, rtol=1e-4, atol=1e-9)
    # the trial's Ka is required
    with pytest.raises(ev.EvaluationError, match="Ka"):
        ev.damping_law_predictor(norm, DT)(hist, fut[..., 6:9], torch.full((len(windows), 3), float("nan")))


def test_lagged_damping_law_integrates_the_previous_blocks_force(blocks):
    """The information-matched baseline of the paper pairing: block h integrates block h-1's
    f_r (the last history block's for h = 1), checked against the hand-written step loop; the
    first predicted block does not depend on its own f_r, as the paper pairing's models."""
    norm = Normalizer.load(blocks / "stats.json")
    windows = BlockWindows(blocks / "test.npz", 5, 3, regimes=["exploration"])
    hist, fut, _ = windows.batch(torch.arange(len(windows)))
    lagged = ev.lagged_damping_law_predictor(norm, DT)
    pred = lagged(hist, fut[..., 6:9], windows.ka)
    i = 0
    f_s = norm.denormalize(hist[i, -1, :, 3:6].double().numpy(), "f_s")
    f_r_last = norm.denormalize(hist[i, -1, :, 6:9].double().numpy(), "f_r")
    f_r = np.concatenate([f_r_last[None], norm.denormalize(fut[i, :2, :, 6:9].double().numpy(), "f_r")])
    u = KA * (f_s[-1] - f_r_last[-1])
    expect = _hand_integrated(f_s, f_r, u)
    np.testing.assert_allclose(norm.denormalize(pred[i].double().numpy(), "dp"), expect, rtol=1e-4, atol=1e-9)
    other = fut[..., 6:9].clone()
    other[:, 0] += 1.0  # another force over the first predicted block
    assert torch.equal(lagged(hist, other, windows.ka)[:, 0], pred[:, 0])
    assert not torch.equal(ev.damping_law_predictor(norm, DT)(hist, other, windows.ka)[:, 0],
                           ev.damping_law_predictor(norm, DT)(hist, fut[..., 6:9], windows.ka)[:, 0])


# --------------------------------------------------------------------------- ranking
def test_spearman_ties_inf_and_constant():
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0, 30.0])) == pytest.approx(1.0)
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0])) == pytest.approx(-1.0)
    assert spearman(np.array([1.0, 2.0, np.inf]), np.array([1.0, 2.0, 1e9])) == pytest.approx(1.0)
    assert spearman(np.ones(4), np.arange(4.0)) is None


def _states(n: int = 4, K: int = 6, H: int = 3, L: int = 2) -> RankingStates:
    """Free-space states (f_s = 0) whose true cost falls with the Z push of the candidate."""
    rng = np.random.default_rng(1)
    cand = np.zeros((n, K, H, 2))
    cand[..., 1] = rng.uniform(0, 20, size=(n, K, 1))
    sim_cost = -cand[:, :, 0, 1]  # known order: the harder the push down, the cheaper
    hist = np.zeros((n, L, M, 9))
    return RankingStates(
        history=hist, p_last=np.tile([0.4, 0.0, 0.05], (n, 1)), f_r_x=np.zeros(n), p_table=np.zeros(n),
        p_center=np.zeros(n), ka=np.full(n, KA), candidates=cand, sim_cost=sim_cost,
        role=np.array(["seen", "seen", "unseen", "unseen"][:n]), trial_class=np.array(["a"] * n),
        trial_id=np.array(["t"] * n), block=np.zeros(n, dtype=np.int64))


def test_ranking_metric_on_a_known_order(tmp_path):
    params = load_params(PROJECT_ROOT, profiles=["test"], overrides=["mpc.cost.c_v=0.0"])
    norm = Normalizer(mean=np.zeros(9), std=np.ones(9))
    states = _states()
    states.save(tmp_path / "s.npz")
    states = RankingStates.load(tmp_path / "s.npz")
    law = ev.damping_law_predictor(norm, DT)
    res = ranking_spearman(law, states, norm, params)
    assert res["seen"] == pytest.approx(1.0) and res["unseen"] == pytest.approx(1.0) and res["skipped"] == 0

    def backwards(history, future_f_r, ka=None):  # moves up when pushed down
        return -law(history, future_f_r, ka)

    assert ranking_spearman(backwards, states, norm, params)["total"] == pytest.approx(-1.0)
    # a predictor blind to the candidates cannot rank: every state is skipped
    res = ranking_spearman(ev.const_velocity, states, norm, params)
    assert res["total"] is None and res["skipped"] == len(states)


def test_identified_damping_law_on_exact_law_data(blocks):
    """The identified baseline (LSTM-DL's prior alone) on exact damping-law data (no lag,
    one Ka): the lag fitted on the train windows is 0 and it predicts as the damping law
    given the trial's Ka, without being told Ka."""
    from pipeline.models.lstm_dl import fit_lag_on_windows, DampingResidualLSTM

    norm = Normalizer.load(blocks / "stats.json")
    train = BlockWindows(blocks / "train.npz", 5, 3)
    probe = DampingResidualLSTM(block_size=M)
    probe.set_normalizer(norm, DT)
    lag = fit_lag_on_windows([probe], train)
    assert lag == pytest.approx(0.0, abs=1e-3)
    identified = ev.identified_damping_law_predictor(norm, DT, lag, M)
    windows = BlockWindows(blocks / "test.npz", 5, 3)
    hist, fut, _ = windows.batch(torch.arange(len(windows)))
    with torch.inference_mode():
        got = identified(hist, fut[..., 6:9])
        law = ev.damping_law_predictor(norm, DT)(hist, fut[..., 6:9], windows.ka)
    torch.testing.assert_close(got, law, rtol=1e-3, atol=1e-3)


def test_lstm_dl_starts_as_the_damping_law_with_identified_ka(blocks):
    """Untrained (zero output layer) lstm_dl == the damping law with the trial's Ka: on exact
    damping-law data the Ka identified from the history is the true one."""
    from pipeline.models import build_model, rollout
    from pipeline.models.lstm_dl import identify_ka

    norm = Normalizer.load(blocks / "stats.json")
    model = build_model("lstm_dl", M)
    model.set_normalizer(norm, DT)
    windows = BlockWindows(blocks / "test.npz", 5, 3)
    hist, fut, _ = windows.batch(torch.arange(len(windows)))
    with torch.inference_mode():
        got = rollout(model, hist, fut[..., 6:9])
        law = ev.damping_law_predictor(norm, DT)(hist, fut[..., 6:9], windows.ka)
    torch.testing.assert_close(got, law, rtol=1e-3, atol=1e-3)
    phys = lambda part: torch.as_tensor(norm.denormalize(hist[..., FEAT[part]].double().numpy(), part))  # noqa: E731
    ka = identify_ka(phys("dp"), phys("f_s"), phys("f_r"), DT)
    torch.testing.assert_close(ka, torch.full_like(ka, KA), rtol=1e-3, atol=0)
    with pytest.raises(ValueError, match="pairing"):
        build_model("lstm_dl", M, pairing="next")


FEAT = {"dp": slice(0, 3), "f_s": slice(3, 6), "f_r": slice(6, 9)}


def test_a_variant_learns_from_its_regimes_only(blocks, tmp_path):
    """models.<name>.regimes: lstm_next (the next pairing) trains and validates on the
    exploration windows only, where the force of the predicted block is exogenous."""
    from pipeline.models import load_model
    from pipeline.models.train import train_variant

    params = load_params(PROJECT_ROOT, profiles=["test"])
    L, H = params.preprocess.history_blocks, params.train.horizon
    res = train_variant(params, "lstm_next", blocks, tmp_path / "next", seed=0, cache_dir=tmp_path / "cache")
    expl = {s: len(BlockWindows(blocks / f"{s}.npz", L, H, regimes=["exploration"])) for s in ("train", "val")}
    both = {s: len(BlockWindows(blocks / f"{s}.npz", L, H)) for s in ("train", "val")}
    assert (res["train_windows"], res["val_windows"]) == (expl["train"], expl["val"])
    assert expl["train"] < both["train"] and expl["val"] < both["val"]
    model, _ = load_model(tmp_path / "next")
    assert model.pairing == "next"


def test_evaluate_variant_predicts_each_window_once(blocks, tmp_path, monkeypatch):
    """A seed's val windows are predicted once (the curve and both regimes' curves read off
    those predictions) and its test windows once (the role means and the regime tables), and
    every metric equals the one computed on its own (a regime-filtered split, `regime_table`)."""
    params = load_params(PROJECT_ROOT, profiles=["test"])
    L, H, T = params.preprocess.history_blocks, params.evaluate.max_horizon, params.evaluate.test_horizon
    norm = Normalizer.load(blocks / "stats.json")
    law = ev.damping_law_predictor(norm, DT)
    predicted = []

    def counting(normalizer, dt):
        def predict(history, future_f_r, ka):
            predicted.append(len(history))
            return law(history, future_f_r, ka)
        return predict

    monkeypatch.setattr(ev, "damping_law_predictor", counting)
    metrics = ev.evaluate_variant(params, "damping_law", blocks, tmp_path / "none", tmp_path / "m.json", tmp_path / "p.csv")
    val, test = BlockWindows(blocks / "val.npz", L, H), BlockWindows(blocks / "test.npz", L, T)
    assert sum(predicted) == len(val) + len(test)
    for regime in ev.REGIMES:
        alone = ev.horizon_mse(law, blocks / "val.npz", norm, L, H, 7, regimes=[regime])
        np.testing.assert_allclose(metrics["val_mse_by_regime_mm2"][regime], alone, rtol=1e-9)
    np.testing.assert_allclose(metrics["val_mse_by_horizon_mm2"], ev.horizon_mse(law, blocks / "val.npz", norm, L, H, 7),
                               rtol=1e-9)
    table = ev.regime_table(law, blocks / "test.npz", norm, L, T, 64)
    for regime in ev.REGIMES:
        for role in ev.ROLES + ("total",):
            for h in ("h1", f"h{T}"):
                assert metrics["test_mse_mm2"][regime][role][h] == pytest.approx(table["xyz"][regime][role][h], rel=1e-9)
                assert metrics["test_mse_z_mm2"][regime][role][h] == pytest.approx(table["z"][regime][role][h], rel=1e-9)
    means = ev.test_mse(law, blocks / "test.npz", norm, L, T, 64)
    for role, value in metrics[f"test_mse_h{T}_mm2"].items():
        assert value == pytest.approx(means[role], rel=1e-9)
