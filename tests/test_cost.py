"""The Appendix cost: hand-computed values, the sawing band, batching, the inverse block transform."""

import numpy as np
import pytest
import torch

from pipeline.config import CostConfig
from pipeline.mpc.cost import absolute_positions, cost_terms, cutting_cost, offsets_readout, position_offsets
from pipeline.data.blocks import block_features


def test_absolute_positions_inverts_the_block_transform():
    rng = np.random.default_rng(0)
    p = np.cumsum(rng.normal(0, 1e-3, (60, 3)), axis=0) + [0.1, -0.2, 0.9]
    blocks = block_features(p, np.zeros_like(p), np.zeros_like(p), 10)  # 6 x 10 x 9
    dp = torch.as_tensor(blocks[None, :, :, :3])
    rebuilt = absolute_positions(dp, torch.as_tensor(p[0]))
    np.testing.assert_allclose(rebuilt[0].reshape(-1, 3).numpy(), p, atol=1e-12)
    # a batch of origins K x 3
    two = absolute_positions(dp.expand(2, -1, -1, -1), torch.as_tensor(np.stack([p[0], p[0] + 1.0])))
    np.testing.assert_allclose((two[1] - two[0]).numpy(), 1.0, atol=1e-12)


def test_cost_matches_a_hand_computation():
    cfg = CostConfig(c_cut=2.0, c_cut_linear=7.0, c_saw=3.0, c_v=0.5, d=0.02, eps=0.005)
    # K=1, H=2, M=2; table at z=0.1, sawing centre y=0
    p = torch.tensor([[[[0.0, 0.010, 0.13], [0.0, 0.020, 0.12]],
                       [[0.0, -0.030, 0.11], [0.0, 0.000, 0.10]]]], dtype=torch.float64)
    f = torch.tensor([[[1.0, 2.0], [0.0, 3.0]]], dtype=torch.float64)
    terms = cost_terms(p, f, p_table=0.1, p_center=0.0, cfg=cfg)
    cut = 2.0 * ((0.03**2 + 0.02**2) / 2 + (0.01**2 + 0.0) / 2) + 7.0 * ((0.03 + 0.02) / 2 + (0.01 + 0.0) / 2)
    # band: |y| < d - eps = 0.015 is free; 0.02 -> 0.005 beyond, 0.03 -> 0.015 beyond
    saw = 3.0 * ((0.0 + 0.005**2) / 2 + (0.015**2 + 0.0) / 2)
    effort = 0.5 * (1 + 4 + 0 + 9)
    assert float(terms["cut"][0]) == pytest.approx(cut)
    assert float(terms["saw"][0]) == pytest.approx(saw)
    assert float(terms["effort"][0]) == pytest.approx(effort)
    assert float(cutting_cost(p, f, 0.1, 0.0, cfg)[0]) == pytest.approx(cut + saw + effort)


def test_sawing_inside_the_band_is_free_and_outside_grows_quadratically():
    cfg = CostConfig(c_cut=0.0, c_saw=1.0, c_v=0.0, d=0.02, eps=0.005)
    f = torch.zeros(3, 1, 2)
    y = torch.tensor([0.014, 0.025, 0.035], dtype=torch.float64)  # inside, 10 mm and 20 mm beyond
    p = torch.zeros(3, 1, 1, 3, dtype=torch.float64)
    p[:, 0, 0, 1] = y + 0.5  # centre at 0.5
    c = cutting_cost(p, f, p_table=0.0, p_center=0.5, cfg=cfg)
    assert float(c[0]) == 0.0
    assert float(c[2]) == pytest.approx(4 * float(c[1]), rel=1e-5)
    # symmetric about the centre
    p[:, 0, 0, 1] = 0.5 - y
    np.testing.assert_allclose(cutting_cost(p, f, 0.0, 0.5, cfg).numpy(), c.numpy(), rtol=1e-6)


def test_batched_cost_equals_one_candidate_at_a_time():
    cfg = CostConfig(c_cut=1e3, c_saw=1e4, c_v=1e-7, d=0.02, eps=0.005)
    g = torch.Generator().manual_seed(1)
    p = torch.rand(25, 5, 10, 3, generator=g) * 0.05
    f = torch.rand(25, 5, 2, generator=g) * 20
    batched = cutting_cost(p, f, 0.01, 0.02, cfg)
    single = torch.stack([cutting_cost(p[k : k + 1], f[k : k + 1], 0.01, 0.02, cfg)[0] for k in range(25)])
    assert batched.shape == (25,)
    torch.testing.assert_close(batched, single)


def test_lower_is_closer_to_the_board():
    cfg = CostConfig()
    p = torch.zeros(2, 3, 10, 3)
    p[0, ..., 2] = 0.03
    p[1, ..., 2] = 0.01
    c = cutting_cost(p, torch.zeros(2, 3, 2), 0.0, 0.0, cfg)
    assert float(c[1]) < float(c[0])


def test_the_cut_gradient_does_not_vanish_at_the_board():
    cfg = CostConfig(c_cut=1e3, c_cut_linear=30.0, c_saw=0.0, c_v=0.0)
    z = torch.tensor([0.0005, 0.03], dtype=torch.float64, requires_grad=True)  # 0.5 mm and 3 cm up
    p = torch.zeros(2, 1, 1, 3, dtype=torch.float64)
    p = p + torch.stack([torch.zeros(2), torch.zeros(2), z], dim=-1).reshape(2, 1, 1, 3)
    cutting_cost(p, torch.zeros(2, 1, 2, dtype=torch.float64), 0.0, 0.0, cfg).sum().backward()
    near, far = z.grad.tolist()
    assert near == pytest.approx(30.0 + 2e3 * 0.0005) and far == pytest.approx(30.0 + 2e3 * 0.03)
    assert near > 0.3 * far  # the quadratic alone: 1.7 %
    quadratic = CostConfig(c_cut=1e3, c_cut_linear=0.0, c_saw=0.0, c_v=0.0)
    paper = cutting_cost(p.detach(), torch.zeros(2, 1, 2, dtype=torch.float64), 0.0, 0.0, quadratic)
    assert paper.tolist() == pytest.approx([1e3 * 0.0005**2, 1e3 * 0.03**2])


def test_bad_shapes_are_refused():
    cfg = CostConfig()
    with pytest.raises(ValueError, match="K x H x M x 3"):
        cutting_cost(torch.zeros(2, 3, 3), torch.zeros(2, 3, 2), 0.0, 0.0, cfg)
    with pytest.raises(ValueError, match="f_r must be K x H x 2"):
        cutting_cost(torch.zeros(2, 3, 10, 3), torch.zeros(2, 4, 2), 0.0, 0.0, cfg)
    with pytest.raises(ValueError, match="dp must be"):
        absolute_positions(torch.zeros(3, 10, 3), torch.zeros(3))


def test_offsets_readout_is_the_denormalized_inverse_block_transform():
    g = torch.Generator().manual_seed(0)
    K, H, M = 4, 3, 5
    mean, std = torch.tensor([1e-5, -2e-5, -3e-5]), torch.tensor([1e-4, 2e-4, 3e-4])
    dp_n = torch.randn(K, H, M, 3, generator=g)
    R, r = offsets_readout(mean, std, H, M)
    assert R.shape == (H * M * 3, H * M * 2) and r.shape == (H * M * 2,)
    direct = position_offsets(absolute_positions(dp_n * std + mean, None), 0.0, 0.0)  # K x H x M x 2
    torch.testing.assert_close((dp_n.reshape(K, -1) @ R + r).reshape(K, H, M, 2), direct, rtol=1e-5, atol=1e-9)
