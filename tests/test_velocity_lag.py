"""The velocity lag of lstm_dl's damping law: hand-computed steps, exact identification on
lagged data, the fit of the lag, and its parameter's validation."""

import numpy as np
import pytest
import torch

from pipeline.config import PROJECT_ROOT, ParamsError, load_params
from pipeline.data.normalize import Normalizer
from pipeline.models.damping_law import damping_law_dp, lagged_steps
from pipeline.models.lstm_dl import DampingResidualLSTM, fit_velocity_lag, identify_ka

DT, M, L, H = 0.005, 4, 5, 3


def test_lagged_steps_hand_computed():
    # c = 0.5; s_-1 = 2; commanded d = 4, 0 | 8, 2 (one axis, H = 2 blocks of M = 2 steps)
    d = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    d[0, :, :, 0] = torch.tensor([[4.0, 0.0], [8.0, 2.0]])
    prev = torch.tensor([[2.0, 0.0, 0.0]], dtype=torch.float64)
    got = lagged_steps(d, prev, 0.5)[0, :, :, 0]
    # s0 = 0.5 * 2 + 0.5 * 4 = 3; s1 = 1.5 + 0 = 1.5; s2 = 0.75 + 4 = 4.75; s3 = 2.375 + 1 = 3.375
    torch.testing.assert_close(got, torch.tensor([[3.0, 1.5], [4.75, 3.375]], dtype=torch.float64))
    assert torch.all(lagged_steps(d, prev, 0.5)[..., 1:] == 0)


def test_no_lag_is_the_law():
    g = torch.Generator().manual_seed(0)
    f_s, f_r = torch.randn(2, M, 3, generator=g, dtype=torch.float64), torch.randn(2, H, M, 3, generator=g, dtype=torch.float64)
    u_prev, ka = torch.randn(2, 3, generator=g, dtype=torch.float64), torch.full((2, 3), 0.003, dtype=torch.float64)
    base = damping_law_dp(f_s, u_prev, f_r, ka, DT)
    assert torch.equal(damping_law_dp(f_s, u_prev, f_r, ka, DT, 0.0, torch.ones(2, 3, dtype=torch.float64)), base)
    with pytest.raises(ValueError, match="step_prev"):
        damping_law_dp(f_s, u_prev, f_r, ka, DT, 0.5)


def _lagged_windows(n: int, lag: float, seed: int = 0):
    """``n`` windows of a knife following ``s_n = c s_{n-1} + (1 - c) dt Ka (f_s - f_r)_{n-1}``
    (Ka drawn per window), with an f_s that repeats each block (the prior's held f_s is then
    exact) and random f_r: ``(history n x L x M x 9, future n x H x M x 9, Ka n)``."""
    rng = np.random.default_rng(seed)
    N = (L + H) * M
    ka = rng.uniform(0.002, 0.006, size=n)
    f_s = np.tile(rng.normal(3.0, 1.0, size=(n, 1, M, 3)), (1, L + H, 1, 1)).reshape(n, N, 3)
    f_r = rng.normal(0.0, 2.0, size=(n, N, 3))
    u = ka[:, None, None] * (f_s - f_r)
    s = np.zeros((n, N, 3))
    s_prev, u_prev = rng.normal(0.0, 1e-5, size=(n, 3)), np.zeros((n, 3))
    for i in range(N):
        s[:, i] = lag * s_prev + (1 - lag) * DT * u_prev
        s_prev, u_prev = s[:, i], u[:, i]
    dp = np.cumsum(s.reshape(n, L + H, M, 3), axis=2)  # relative to the previous block's last position
    blocks = np.concatenate([dp, f_s.reshape(n, L + H, M, 3), f_r.reshape(n, L + H, M, 3)], axis=-1)
    t = torch.as_tensor(blocks)
    return t[:, :L], t[:, L:], torch.as_tensor(ka)


def _model() -> DampingResidualLSTM:
    model = DampingResidualLSTM(block_size=M)
    model.set_normalizer(Normalizer(mean=np.zeros(9), std=np.ones(9)), DT)
    return model


def test_identification_and_prior_exact_on_lagged_data():
    hist, fut, ka = _lagged_windows(8, lag=0.6)
    got = identify_ka(hist[..., 0:3], hist[..., 3:6], hist[..., 6:9], DT, lag=0.6)
    torch.testing.assert_close(got, ka, rtol=1e-9, atol=0)
    # without the lag the estimate is biased
    assert not torch.allclose(identify_ka(hist[..., 0:3], hist[..., 3:6], hist[..., 6:9], DT), ka, rtol=1e-2)
    model = _model()
    model.set_lag(0.6)
    torch.testing.assert_close(model.prior(hist, fut[..., 6:9]), fut[..., 0:3], rtol=1e-9, atol=1e-18)


def test_fit_recovers_the_lag():
    hist, fut, _ = _lagged_windows(64, lag=0.35, seed=1)
    model = _model()
    assert fit_velocity_lag(model, hist, fut) == pytest.approx(0.35, abs=2e-4)
    assert float(model.lag) == pytest.approx(0.35, abs=2e-4)
    hist, fut, _ = _lagged_windows(64, lag=0.0, seed=2)
    assert fit_velocity_lag(model, hist, fut) == pytest.approx(0.0, abs=2e-4)
    with pytest.raises(ValueError, match="velocity lag"):
        model.set_lag(1.0)


def test_velocity_lag_only_for_lstm_dl():
    with pytest.raises(ParamsError, match="models.lstm.velocity_lag: only lstm_dl"):
        load_params(PROJECT_ROOT, profiles=["test"], overrides=["models.lstm.velocity_lag=true"])
    assert load_params(PROJECT_ROOT).models["lstm_dl"].velocity_lag is True


def test_the_stage_fits_the_lag_once_as_every_consumer_would(tmp_path):
    """The velocity_lag stage's record is the lag each consumer fitted on its own (the
    evaluation's and the MPC's train windows), and a law given that lag predicts the same
    bits as one that fits it; tau = -dt / ln c."""
    from conftest import make_blocks_dir

    from pipeline.data.datasets import BlockWindows
    from pipeline.models.lstm_dl import fit_split_velocity_lag, identified_damping_law

    blocks = make_blocks_dir(tmp_path)
    record = fit_split_velocity_lag(blocks, L, H, DT)
    windows = BlockWindows(blocks / "train.npz", L, H)
    norm = Normalizer.load(blocks / "stats.json")
    fitted = identified_damping_law(norm, DT, windows)
    given = identified_damping_law(norm, DT, lag=record["velocity_lag"], block_size=windows.block_size)
    assert record["velocity_lag"] == float(fitted.lag) and record["fit_windows"] == len(windows)
    c = record["velocity_lag"]
    assert record["time_constant_ms"] == pytest.approx(-DT / np.log(c) * 1000.0 if c > 0 else 0.0, abs=1e-3)
    history, future, _ = windows.batch(torch.arange(len(windows)))
    f_r = future[..., 6:9]
    assert torch.equal(given.prior(history, f_r), fitted.prior(history, f_r))
    with pytest.raises(ValueError, match="needs the velocity lag or the training windows"):
        identified_damping_law(norm, DT)


def test_a_bad_lag_file_is_named(tmp_path):
    from pipeline.models.lstm_dl import read_velocity_lag, velocity_lag_record

    path = tmp_path / "velocity_lag.json"
    with pytest.raises(FileNotFoundError, match=r"velocity_lag.json: no fitted velocity lag \(run the velocity_lag stage"):
        read_velocity_lag(path)
    path.write_text('{"lag": 0.3}')
    with pytest.raises(ValueError, match="velocity_lag.json: not a velocity-lag file"):
        read_velocity_lag(path)
    path.write_text('{"velocity_lag": 1.5}')
    with pytest.raises(ValueError, match=r"velocity_lag.json: velocity_lag must be in \[0, 0.95\], got 1.5"):
        read_velocity_lag(path)
    import json

    path.write_text(json.dumps(velocity_lag_record(0.2851, 0.005, 100)))
    assert read_velocity_lag(path) == 0.2851
    assert velocity_lag_record(0.2851, 0.005, 100)["time_constant_ms"] == 3.984  # the fit without the arm's lag (sim.command_lag_s 0)
    assert velocity_lag_record(0.0, 0.005, 100)["time_constant_ms"] == 0.0


def test_the_evaluation_given_the_stage_lag_writes_the_same_files(tmp_path):
    from conftest import make_blocks_dir

    from pipeline.evaluation.horizon import evaluate_variant
    from pipeline.models.lstm_dl import fit_split_velocity_lag

    params = load_params(PROJECT_ROOT, profiles=["test"])
    blocks = make_blocks_dir(tmp_path)
    lag = fit_split_velocity_lag(blocks, params.preprocess.history_blocks, params.train.horizon,
                                 1.0 / params.sim.control_hz)["velocity_lag"]
    outs = {}
    for key, given in (("fitted", None), ("given", lag)):
        m, c = tmp_path / f"{key}.json", tmp_path / f"{key}.csv"
        evaluate_variant(params, "damping_law_identified", blocks, tmp_path / "models", m, c, velocity_lag=given)
        outs[key] = (m.read_bytes(), c.read_bytes())
    assert outs["given"] == outs["fitted"]
