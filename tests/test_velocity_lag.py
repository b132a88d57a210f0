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
