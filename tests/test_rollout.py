"""The one rollout: shapes, broadcasting, pairing of inputs, held f_s, causality."""

from typing import List, Optional, Tuple

import pytest
import torch

from pipeline.models import build_model, rollout
from pipeline.models.base import BlockDynamics

M = 4


class SpyModel(BlockDynamics):
    """Records its inputs; predicts Δp = the input's f_r + 1 (so feedback is visible)."""

    arch = "spy"

    def __init__(self, pairing: str = "next") -> None:
        super().__init__(M, pairing)
        self.calls: List[torch.Tensor] = []

    def forward(self, x: torch.Tensor, state: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        self.calls.append(x.clone())
        B, T, _ = x.shape
        out = x.reshape(B, T, M, 9)[..., 6:9] + 1.0
        steps = torch.full((1, B, 1), float(T)) if state is None else state + T
        return out.reshape(B, T, 3 * M), steps

    def sizes(self):
        return {}


def _inputs(B=2, L=3, K=None, H=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    history = torch.randn(B, L, M, 9, generator=g)
    future = torch.randn(K or B, H, M, 3, generator=g)
    return history, future


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
def test_shapes_and_broadcast(arch):
    torch.manual_seed(0)
    model = build_model(arch, M)
    history, future = _inputs(B=1, K=7)
    out = rollout(model, history, future)
    assert out.shape == (7, 4, M, 3)
    # B = 1 broadcast against K equals running the K copies of the history
    full = rollout(model, history.expand(7, -1, -1, -1), future)
    torch.testing.assert_close(out, full, rtol=1e-5, atol=1e-6)
    # row k only depends on candidate k
    single = rollout(model, history, future[3:4])
    torch.testing.assert_close(out[3:4], single, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
@pytest.mark.parametrize("pairing, lag", [("paper", 1), ("next", 0)])
def test_causal_and_inference_mode(arch, pairing, lag):
    torch.manual_seed(1)
    model = build_model(arch, M, pairing=pairing)
    history, future = _inputs(B=3, H=5)
    out = rollout(model, history, future)
    # a prefix of the horizon is the shorter rollout; changing a later f_r changes only later blocks
    torch.testing.assert_close(out[:, :2], rollout(model, history, future[:, :2]))
    changed = future.clone()
    changed[:, 3] += 5.0
    out2 = rollout(model, history, changed)
    torch.testing.assert_close(out[:, :3 + lag], out2[:, :3 + lag])
    assert not torch.allclose(out[:, 3 + lag:], out2[:, 3 + lag:])
    with torch.inference_mode():
        torch.testing.assert_close(rollout(model, history, future), out.detach())


def test_paper_pairing_feedback_and_held_force():
    model = SpyModel("paper")
    history, future = _inputs(B=2, L=3, H=3)
    out = rollout(model, history, future)
    x = torch.cat([c.reshape(2, -1, M, 9) for c in model.calls], dim=1)  # B x (L + H - 1) x M x 9
    assert x.shape[1] == 3 + 3 - 1
    # history blocks as they are: [Δp_k, f_s_k, f_r_k]; the last one predicts the first block
    torch.testing.assert_close(x[:, :3], history)
    torch.testing.assert_close(out[:, 0], history[:, -1, :, 6:] + 1.0)
    # predicted block h: own prediction, held f_s, the f_r of the block before it
    for h in range(1, 3):
        torch.testing.assert_close(x[:, 2 + h, :, :3], out[:, h - 1])
        torch.testing.assert_close(x[:, 2 + h, :, 3:6], history[:, -1, :, 3:6])
        torch.testing.assert_close(x[:, 2 + h, :, 6:], future[:, h - 1])
    # B = 1: the whole history (and first prediction) runs once at batch 1
    model = SpyModel("paper")
    rollout(model, history[:1], future[:1].expand(5, -1, -1, -1))
    assert [tuple(c.shape[:2]) for c in model.calls] == [(1, 3), (5, 1), (5, 1)]


def test_next_pairing_feedback_and_held_force():
    model = SpyModel()
    history, future = _inputs(B=2, L=3, H=3)
    out = rollout(model, history, future)
    x = torch.cat([c.reshape(2, -1, M, 9) for c in model.calls], dim=1)  # B x (L + H - 1) x M x 9
    assert x.shape[1] == 3 + 3 - 1
    # history: block i's [Δp, f_s] with block i+1's f_r; the last history block with future f_r 0
    torch.testing.assert_close(x[:, :3, :, :6], history[..., :6])
    torch.testing.assert_close(x[:, :2, :, 6:], history[:, 1:, :, 6:])
    torch.testing.assert_close(x[:, 2, :, 6:], future[:, 0])
    # predicted blocks: own prediction fed back, f_s held at the last history block, future f_r
    for h in range(1, 3):
        torch.testing.assert_close(x[:, 2 + h, :, :3], out[:, h - 1])
        torch.testing.assert_close(x[:, 2 + h, :, 3:6], history[:, -1, :, 3:6])
        torch.testing.assert_close(x[:, 2 + h, :, 6:], future[:, h])
    torch.testing.assert_close(out, future + 1.0)


def test_shared_history_runs_once_and_carries_state():
    model = SpyModel()
    history, future = _inputs(B=1, L=4, K=5, H=2)
    rollout(model, history, future)
    # the history prefix (L - 1 blocks) is run once with batch 1, then one call per block
    assert [tuple(c.shape[:2]) for c in model.calls] == [(1, 3), (5, 1), (5, 1)]


def test_single_history_block():
    torch.manual_seed(2)
    model = build_model("lstm", M)
    history, future = _inputs(B=2, L=1, H=3)
    assert rollout(model, history, future).shape == (2, 3, M, 3)


@pytest.mark.parametrize(
    "history_shape, future_shape, match",
    [((2, 3, M, 8), (2, 2, M, 3), "history"), ((2, 3, M, 9), (2, 2, M, 2), "future_f_r"),
     ((2, 3, M, 9), (3, 2, M, 3), "batch"), ((2, 3, M + 1, 9), (2, 2, M + 1, 3), "block size")],
)
def test_bad_shapes_raise(history_shape, future_shape, match):
    model = build_model("lstm", M)
    with pytest.raises(ValueError, match=match):
        rollout(model, torch.zeros(history_shape), torch.zeros(future_shape))


# The fast path regroups the same float32 arithmetic: its rounding differs from the autograd
# path's by a few ulps per block, and by how many depends on the CPU's BLAS kernels (seen: up to
# 3.3e-6 on outputs of ~1 on an AMD EPYC host); a wrong regrouping is off by 1e-3 or more.
FAST_PATH_TOL = dict(rtol=1e-5, atol=2e-6)


def _autograd_and_fast(model, history, future):
    """The rollout with autograd (the training path) and without (the fast path)."""
    with torch.enable_grad():
        ref = rollout(model, history, future).detach()
    with torch.inference_mode():
        fast = rollout(model, history, future)
    return ref, fast


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
@pytest.mark.parametrize("pairing", ["paper", "next"])
@pytest.mark.parametrize("B, K, L, H", [(1, 6, 4, 5), (3, 3, 3, 4), (1, 1, 1, 1), (2, 2, 1, 3), (1, 5, 2, 1)])
def test_fast_path_equals_autograd_path(arch, pairing, B, K, L, H):
    torch.manual_seed(3)
    model = build_model(arch, M, pairing=pairing)
    history, future = _inputs(B=B, L=L, K=K, H=H, seed=4)
    ref, fast = _autograd_and_fast(model, history, future)
    assert fast.shape == ref.shape == (K, H, M, 3)
    torch.testing.assert_close(fast, ref, **FAST_PATH_TOL)
    # a force held over each block (expanded over M, as the MPC's candidates) takes the
    # summed-weights branch and still computes the same function
    held = future[:, :, :1].expand(K, H, M, 3)
    ref, fast = _autograd_and_fast(model, history, held)
    torch.testing.assert_close(fast, ref, **FAST_PATH_TOL)
    with torch.no_grad():
        torch.testing.assert_close(rollout(model, history, held), ref, **FAST_PATH_TOL)


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
@pytest.mark.parametrize("pairing", ["paper", "next"])
def test_fast_path_follows_weight_and_history_changes(arch, pairing):
    torch.manual_seed(5)
    model = build_model(arch, M, pairing=pairing)
    history, future = _inputs(B=1, L=3, K=4, H=3, seed=6)
    _, before = _autograd_and_fast(model, history, future)
    with torch.no_grad():  # an optimizer step: in place
        for p in model.parameters():
            p.add_(0.05)
    ref, fast = _autograd_and_fast(model, history, future)
    assert not torch.allclose(fast, before)
    torch.testing.assert_close(fast, ref, **FAST_PATH_TOL)
    # the encoded history is reused only for the very same, unchanged history tensor
    history[0, 0, 0, 0] += 1.0
    ref2, fast2 = _autograd_and_fast(model, history, future)
    assert not torch.allclose(ref2, ref)
    torch.testing.assert_close(fast2, ref2, **FAST_PATH_TOL)


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
@pytest.mark.parametrize("pairing", ["paper", "next"])
def test_readout_is_the_predictions_mapped(arch, pairing):
    """``readout=(R, r)`` returns ``Δp̂ @ R + r``: on the fast path (folded into the last
    layer) and on the autograd path, for held and per-step forces."""
    torch.manual_seed(3)
    model = build_model(arch, M, pairing=pairing)
    history, future = _inputs(B=1, K=6, H=3, seed=4)
    held = future[:, :, :1].expand(-1, -1, M, -1)
    g = torch.Generator().manual_seed(5)
    R, r = torch.randn(3 * 3 * M, 7, generator=g), torch.randn(7, generator=g)
    for fut in (future, held):
        with torch.no_grad():
            ref = rollout(model, history, fut).reshape(6, -1) @ R + r
            fast = rollout(model, history, fut, readout=(R, r))
        slow = rollout(model, history, fut, readout=(R, r))  # autograd path
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(slow.detach(), ref, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="readout"):
        rollout(model, history, future, readout=(R[:-1], r))
