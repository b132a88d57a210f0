"""The damping-law predictor against hand-computed values, broadcasting and gains."""

import numpy as np
import pytest
import torch

from pipeline.data.normalize import Normalizer
from pipeline.models.damping_law import DampingLawPredictor, ka_tensor

DT = 0.005


def _identity() -> Normalizer:
    return Normalizer(mean=np.zeros(9), std=np.ones(9))


def _history(f_s, f_r):
    """1 x 1 x M x 9 history with the given per-step f_s, f_r (M x 3 each), Δp = 0."""
    M = len(f_s)
    h = torch.zeros(1, 1, M, 9, dtype=torch.float64)
    h[0, 0, :, 3:6] = torch.tensor(f_s, dtype=torch.float64)
    h[0, 0, :, 6:9] = torch.tensor(f_r, dtype=torch.float64)
    return h


def test_hand_computed_two_blocks():
    # M = 2; last history block: f_s = (0,0,2) then (0,0,4); f_r = (0,0,1) both steps
    hist = _history([[0, 0, 2], [0, 0, 4]], [[0, 0, 1], [0, 0, 1]])
    # predicted f_r (z): block 0: 6, 6; block 1: 0, 0
    fut = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    fut[0, 0, :, 2] = 6.0
    ka = 0.01
    out = DampingLawPredictor(_identity(), DT)(hist, fut, ka)
    # commands: last history step u = 0.01 * (4 - 1) = 0.03
    # block 0: u0 = 0.01 * (2 - 6) = -0.04, u1 = 0.01 * (4 - 6) = -0.02
    # block 1: u0 = 0.01 * 2 = 0.02, u1 = 0.04
    # Δp_0 = dt * [0.03, 0.03 - 0.04]; Δp_1 = dt * [-0.02, -0.02 + 0.02]
    expect_z = DT * np.array([[0.03, -0.01], [-0.02, 0.0]])
    np.testing.assert_allclose(out[0, :, :, 2].numpy(), expect_z, atol=1e-15)
    np.testing.assert_allclose(out[0, :, :, :2].numpy(), 0.0, atol=1e-15)


def test_normalized_units_round_trip():
    rng = np.random.default_rng(0)
    norm = Normalizer(mean=rng.normal(size=9), std=rng.uniform(0.5, 2.0, size=9))
    M, H = 3, 2
    f_s = rng.normal(size=(M, 3))
    f_r_hist = rng.normal(size=(M, 3))
    f_r = rng.normal(size=(H, M, 3))
    ka = [0.01, 0.02, 0.03]
    raw = np.zeros((1, 1, M, 9))
    raw[0, 0, :, 3:6], raw[0, 0, :, 6:9] = f_s, f_r_hist
    hist = torch.tensor(norm.normalize(raw))
    fut = torch.tensor(norm.normalize(f_r, "f_r")).unsqueeze(0)
    out = DampingLawPredictor(norm, DT)(hist, fut, ka)
    # by hand, step by step
    k = np.array(ka)
    prev = k * (f_s[-1] - f_r_hist[-1])
    expect = np.zeros((H, M, 3))
    for h in range(H):
        acc = prev.copy()
        for m in range(M):
            expect[h, m] = DT * acc
            acc = acc + k * (f_s[m] - f_r[h, m])
        prev = k * (f_s[-1] - f_r[h, -1])
    np.testing.assert_allclose(norm.denormalize(out[0].numpy(), "dp"), expect, rtol=1e-10, atol=1e-14)


def test_broadcast_and_per_sample_gain():
    torch.manual_seed(0)
    pred = DampingLawPredictor(_identity(), DT)
    hist = torch.randn(1, 3, 4, 9)
    fut = torch.randn(5, 2, 4, 3)
    ka = torch.tensor([0.01, 0.02, 0.03, 0.04, 0.05])
    out = pred(hist, fut, ka)
    assert out.shape == (5, 2, 4, 3) and out.dtype == torch.float32
    full = pred(hist.expand(5, -1, -1, -1), fut, ka)
    torch.testing.assert_close(out, full)
    for i in range(5):
        torch.testing.assert_close(out[i:i + 1], pred(hist, fut[i:i + 1], float(ka[i])))
    # per-axis gain as (1, 3) tensor and as a list agree
    torch.testing.assert_close(pred(hist, fut, torch.tensor([[0.01, 0.02, 0.03]])), pred(hist, fut, [0.01, 0.02, 0.03]))


@pytest.mark.parametrize("bad", [0.0, -1.0, [0.1, 0.2], torch.ones(4), torch.ones(2, 2)])
def test_bad_gains(bad):
    with pytest.raises(ValueError, match="ka"):
        ka_tensor(bad, (5, 1))
