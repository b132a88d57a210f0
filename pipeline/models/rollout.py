"""The one multi-step prediction of the learned dynamics, used by training, evaluation
and the MPC.

Pairing (``model.pairing``, :mod:`pipeline.models.base`): the model's input for predicting
block ``k+1`` is ``[Δp_k, f_s_k, v_k]``.

- ``paper`` (default): ``v_k = f_r_k``.  The L history blocks are run as they are (the last
  one predicts the first future block, which therefore does not depend on ``future_f_r``);
  predicted block ``h >= 1`` gets ``v = future_f_r[:, h-1]``; ``future_f_r[:, H-1]`` is not used.
- ``next``: ``v_k = f_r_{k+1}``.  History block ``i`` goes with the reference force of block
  ``i+1``, the last history block with ``future_f_r[:, 0]``, predicted block ``h`` with
  ``future_f_r[:, h]``.

Then the model's own prediction ``Δp̂`` is fed back for ``H`` blocks.

Structured models (``lstm_dl``, :mod:`pipeline.models.lstm_dl`) have a ``prior(history,
future_f_r) -> K x H x M x 3``, a known-physics prediction that the network's output corrects:
block ``h``'s prediction (returned and fed back) is ``prior[:, h]`` + the network's output.

Unknown future force: at decision time the sensed force of the predicted blocks is not
known, so the future ``f_s`` is **held at the last measured block's values** (the last
history block, all its M steps) for every predicted block -- the same choice in training,
evaluation and the MPC, so the models learn exactly the input they are used with.
"""

from __future__ import annotations

import torch

from pipeline.data.blocks import FEATURES
from pipeline.models.base import BlockDynamics

_DP, _FS, _FR = FEATURES["dp"], FEATURES["f_s"], FEATURES["f_r"]


def rollout(model: BlockDynamics, history: torch.Tensor, future_f_r: torch.Tensor) -> torch.Tensor:
    """Predict ``H`` blocks of normalised displacements recursively.

    Args:
        model: a :class:`BlockDynamics` (any arch), in the caller's grad mode
            (works under ``torch.inference_mode()`` / ``torch.no_grad()``).
        history: ``B x L x M x 9`` normalised blocks ``[Δp, f_s, f_r]``, ``L >= 1``.
            ``B`` may be 1 and is then broadcast against the ``K`` of ``future_f_r``
            (the history is run once, its recurrent state shared by the K candidates).
        future_f_r: ``K x H x M x 3`` normalised reference forces of the predicted blocks
            (``K == B`` or ``B == 1``).

    Returns:
        ``K x H x M x 3`` normalised predicted displacements ``Δp̂`` of the H blocks.
    """
    if history.dim() != 4 or history.shape[-1] != 9:
        raise ValueError(f"rollout: history must be B x L x M x 9, got {tuple(history.shape)}")
    if future_f_r.dim() != 4 or future_f_r.shape[-1] != 3:
        raise ValueError(f"rollout: future_f_r must be K x H x M x 3, got {tuple(future_f_r.shape)}")
    B, L, M, _ = history.shape
    K, H = future_f_r.shape[0], future_f_r.shape[1]
    if future_f_r.shape[2] != M or M != model.block_size:
        raise ValueError(
            f"rollout: block size mismatch: history M={M}, future_f_r M={future_f_r.shape[2]}, "
            f"model M={model.block_size}"
        )
    if B != K and B != 1:
        raise ValueError(f"rollout: history batch {B} must be 1 or equal the candidates K={K}")
    if L < 1 or H < 1:
        raise ValueError(f"rollout: need L >= 1 and H >= 1, got L={L}, H={H}")
    future_f_r = future_f_r.to(history.dtype)

    prior = model.prior(history, future_f_r).reshape(K, H, 1, 3 * M) if hasattr(model, "prior") else None
    last = history[:, -1]  # B x M x 9
    dp, f_s = last[..., _DP], last[..., _FS]  # B x M x 3 each: the held f_s
    f_s_k = f_s.expand(K, M, 3)
    paper = getattr(model, "pairing", "paper") == "paper"
    if paper:
        # v_k = f_r_k: the whole history, including the first prediction, is candidate-free
        y, state = model(history.reshape(B, L, 9 * M), None)
        y = y[:, -1:]
        if B != K:
            state = model.expand_state(state, K)
            y = y.expand(K, 1, 3 * M)
        f_r_of = lambda h: future_f_r[:, h - 1]  # noqa: E731  predicted block h's v
    else:
        first = torch.cat([dp.expand(K, M, 3), f_s_k, future_f_r[:, 0]], dim=-1)  # K x M x 9
        # History inputs: block i's [Δp, f_s] with block i+1's f_r, i = 0..L-2.
        state = None
        if L > 1:
            past = torch.cat([history[:, :-1, :, :6], history[:, 1:, :, _FR]], dim=-1)  # B x (L-1) x M x 9
            if B == K:
                # Same batch: run the history and the first prediction in one call.
                x = torch.cat([past, first.unsqueeze(1)], dim=1).reshape(K, L, 9 * M)
                y, state = model(x, None)
                y = y[:, -1:]
            else:
                _, state = model(past.reshape(B, L - 1, 9 * M), None)
                state = model.expand_state(state, K)
                y, state = model(first.reshape(K, 1, 9 * M), state)
        else:
            y, state = model(first.reshape(K, 1, 9 * M), None)
        f_r_of = lambda h: future_f_r[:, h]  # noqa: E731

    if prior is not None:
        y = y + prior[:, 0]
    preds = [y]  # each K x 1 x 3M
    for h in range(1, H):
        dp_hat = y.reshape(K, M, 3)
        x = torch.cat([dp_hat, f_s_k, f_r_of(h)], dim=-1).reshape(K, 1, 9 * M)
        y, state = model(x, state)
        if prior is not None:
            y = y + prior[:, h]
        preds.append(y)
    return torch.cat(preds, dim=1).reshape(K, H, M, 3)
