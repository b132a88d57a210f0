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

Inference fast path: without autograd (``torch.no_grad()`` / ``torch.inference_mode()``:
validation, evaluation, the MPC) and for a model that implements the fast step
(:meth:`BlockDynamics.fast_layers`, both of the paper's archs), the same function is
computed regrouped, feature-major (``features x K``, so the gate slices are contiguous):

- the first layer ``W x + b`` is split by the input's column groups,
  ``W_dp Δp + W_fs f_s + W_fr f_r + b``; the held ``f_s`` part is computed once;
- the fed-back ``Δp̂ = W_out u + b_out`` enters through the fused ``(W_dp W_out) u + W_dp b_out``,
  so a step is one ``D x (E + 3M)`` product with ``[u; f_r]`` instead of ``9M x 9M``; a
  force held over each block (the MPC's candidates) needs only ``Σ_m W_fr[m]``, ``D x 3``;
- the recurrent cells run on pre-transposed weights (the model's :meth:`fast_step`);
- the history's state of a batch-1 history is kept for the next call with the same
  history tensor (the CEM's iterations score one history several times).

It agrees with the autograd path to float rounding (``tests/test_rollout.py`` compares
them for both archs and every branch); training's gradients always take the autograd path.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import torch

from pipeline.data.blocks import FEATURES, N_FEATURES
from pipeline.models.base import BlockDynamics, FastState

_DP, _FS, _FR = FEATURES["dp"], FEATURES["f_s"], FEATURES["f_r"]


def rollout(model: BlockDynamics, history: torch.Tensor, future_f_r: torch.Tensor,
            prior: Optional[torch.Tensor] = None,
            readout: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
    """Predict ``H`` blocks of normalized displacements recursively.

    Args:
        model: a :class:`BlockDynamics` (any arch), in the caller's grad mode
            (works under ``torch.inference_mode()`` / ``torch.no_grad()``).
        history: ``B x L x M x 9`` normalized blocks ``[Δp, f_s, f_r]``, ``L >= 1``.
            ``B`` may be 1 and is then broadcast against the ``K`` of ``future_f_r``
            (the history is run once, its recurrent state shared by the K candidates).
        future_f_r: ``K x H x M x 3`` normalized reference forces of the predicted blocks
            (``K == B`` or ``B == 1``); when it is a ``K x H x 1 x 3`` tensor expanded
            over M (stride 0, a force held over each block) the fast path uses that.

        prior: a structured model's ``model.prior(history, future_f_r)`` when the caller
            has it already (``K x H' x M x 3``, ``H' >= H``, e.g. computed once per window);
            None computes it.
        readout: ``(R, r)``, ``R: (H 3M) x F``, ``r: F``: a linear read-out of the
            predictions, returned instead of them (the MPC's cost positions,
            :func:`pipeline.mpc.cost.offsets_readout`); the fast path folds it into the
            model's last layer.

    Returns:
        ``K x H x M x 3`` normalized predicted displacements ``Δp̂`` of the H blocks, or
        with ``readout`` ``Δp̂.reshape(K, H 3M) @ R + r`` (``K x F``).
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
    if readout is not None and (readout[0].dim() != 2 or readout[0].shape[0] != H * 3 * M
                                or readout[1].shape != readout[0].shape[1:]):
        raise ValueError(f"rollout: readout must be ((H 3M) x F, F) with H 3M = {H * 3 * M}, "
                         f"got {tuple(readout[0].shape)}, {tuple(readout[1].shape)}")
    if future_f_r.dtype != history.dtype:
        future_f_r = future_f_r.to(history.dtype)
    if not torch.is_grad_enabled() and model.fast_layers() is not None and not hasattr(model, "prior"):
        return _rollout_fast(model, history, future_f_r, readout)

    if hasattr(model, "prior"):
        prior = (model.prior(history, future_f_r) if prior is None else prior[:, :H]).reshape(K, H, 1, 3 * M)
    paper = getattr(model, "pairing", "paper") == "paper"
    if not paper and B == K:  # the same sequence, in the paper pairing's layout (one code path)
        history, future_f_r = as_paper_pairing(history, future_f_r)
        paper = True
    last = history[:, -1]  # B x M x 9
    dp, f_s = last[..., _DP], last[..., _FS]  # B x M x 3 each: the held f_s
    f_s_k = f_s.expand(K, M, 3)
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
        # B == 1 (B == K was re-paired above): the candidate-free history inputs, block i's
        # [Δp, f_s] with block i+1's f_r (i = 0..L-2), run once and broadcast
        state = None
        if L > 1:
            past = torch.cat([history[:, :-1, :, :6], history[:, 1:, :, _FR]], dim=-1)  # B x (L-1) x M x 9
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
    out = torch.cat(preds, dim=1)  # K x H x 3M
    if readout is not None:
        return torch.addmm(readout[1], out.reshape(K, H * 3 * M), readout[0])
    return out.reshape(K, H, M, 3)


def as_paper_pairing(history: torch.Tensor, future_f_r: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """The ``next`` pairing's inputs laid out for the ``paper`` pairing's rollout, which then
    feeds the model exactly the ``next`` sequence (history block ``i`` with block ``i+1``'s
    f_r, the last one with ``future_f_r[..., 0]``, predicted block ``h`` with
    ``future_f_r[..., h]``).  ``history: ... x L x M x 9``, ``future_f_r: ... x H x M x 3``
    with the same leading dims (``B == K``); the last block of the returned forces is a
    placeholder (the paper pairing does not use ``future_f_r[..., H-1]``)."""
    f_r = torch.cat([history[..., 1:, :, _FR], future_f_r[..., :1, :, :].to(history.dtype)], dim=-3)
    shifted = torch.cat([future_f_r[..., 1:, :, :], future_f_r[..., -1:, :, :]], dim=-3)
    return torch.cat([history[..., :6], f_r], dim=-1), shifted


@dataclass
class _FastWeights:
    """The rollout's regrouped weights (feature-major; ``D`` the first layer's width, ``E``
    the last layer's input width)."""

    params: List[torch.Tensor]  # the model's parameters they were built from
    key: Tuple[Any, ...]  # (data_ptr, version) of each
    w_first: torch.Tensor  # D x 9M: the first layer
    b_first: torch.Tensor  # D x 1: its bias
    w_dp: torch.Tensor  # D x 3M: its Δp columns
    w_fs: torch.Tensor  # D x 3M: its f_s columns
    w_fr: torch.Tensor  # D x 3M: its f_r columns
    w_fr_block: torch.Tensor  # D x 3: the f_r columns summed over the block's M steps
    b_in: torch.Tensor  # D x 1: its bias + W_dp b_out
    w_fb_fr: torch.Tensor  # D x (E + 3M): [W_dp W_out (the fed-back prediction), W_fr]
    w_fb_fr_block: torch.Tensor  # D x (E + 3): [W_dp W_out, the block-summed W_fr]
    w_out_t: torch.Tensor  # E x 3M: the last layer, transposed
    b_out: torch.Tensor  # 3M: its bias
    core: Any  # the model's fast_weights()
    steps: Dict[Tuple[Any, ...], "_StepInputs"] = field(default_factory=dict)  # by (K, H, F, inference mode)
    # the last readout folded into the last layer: (R, its version, inference mode, G, c)
    readout: Optional[Tuple[torch.Tensor, Any, bool, torch.Tensor, torch.Tensor]] = None


class _StepInputs:
    """The recursive steps' inputs, written in place: ``H + 1`` slots ``(E + F) x K``
    (``F`` = 3 for a block-held ``f_r``, else ``3M``), slot ``j`` = ``[u; f_r_j]``.  The
    block's ``f_r`` sits in slot ``j``'s lower rows for every ``j < H``; step ``h``'s output
    ``u_h`` goes into slot ``h + o`` (``o`` = 0 for the ``paper`` pairing, 1 for ``next``),
    so the product of a step reads its ``[u; f_r]`` as one slot (no concatenation) and
    ``u_0 .. u_{H-1}`` are one ``H x E x K`` block for the last layer."""

    def __init__(self, K: int, H: int, E: int, F: int, dtype: torch.dtype) -> None:
        self.all = torch.empty(H + 1, E + F, K, dtype=dtype)
        self.f_r = self.all[:H, E:]  # H x F x K
        self.slots = list(self.all.unbind(0))  # (E + F) x K each
        self.u = [slot[:E] for slot in self.slots]  # E x K each
        self.u_blocks = (self.all[:H, :E], self.all[1:, :E])  # H x E x K: u_h by pairing offset o


_WEIGHTS: "weakref.WeakKeyDictionary[BlockDynamics, _FastWeights]" = weakref.WeakKeyDictionary()
# the last batch-1 history encoded: (its weights, the history tensor, a copy of it, paper pairing?, (state, u))
_HISTORY: Optional[Tuple["_FastWeights", torch.Tensor, torch.Tensor, bool, Tuple[FastState, Optional[torch.Tensor]]]] = None


def _weights_key(params: List[torch.Tensor]) -> Optional[Tuple[Any, ...]]:
    try:
        return tuple((p.data_ptr(), p._version) for p in params)
    except RuntimeError:  # parameters created under inference_mode have no version counter
        return None


def _fast_weights(model: BlockDynamics) -> _FastWeights:
    """The model's regrouped weights, rebuilt when a parameter changed (an optimizer step,
    ``load_state_dict``)."""
    cached = _WEIGHTS.get(model)
    if cached is not None:
        key = _weights_key(cached.params)
        if key is not None and key == cached.key:
            return cached
    params = list(model.parameters())
    key = _weights_key(params)
    first, last = model.fast_layers()
    M = model.block_size
    w = first.weight.detach().reshape(first.out_features, M, N_FEATURES)
    w_dp, w_fs, w_fr = (w[:, :, part].reshape(first.out_features, 3 * M).contiguous() for part in (_DP, _FS, _FR))
    w_out, b_out = last.weight.detach(), last.bias.detach()
    w_fr_block = w[:, :, _FR].sum(dim=1)
    w_fb = w_dp @ w_out
    fw = _FastWeights(
        params=params, key=key or (),
        w_first=first.weight.detach(), b_first=first.bias.detach().unsqueeze(1),
        w_dp=w_dp, w_fs=w_fs, w_fr=w_fr, w_fr_block=w_fr_block,
        b_in=(first.bias.detach() + w_dp @ b_out).unsqueeze(1),
        w_fb_fr=torch.cat([w_fb, w_fr], dim=1), w_fb_fr_block=torch.cat([w_fb, w_fr_block], dim=1),
        w_out_t=w_out.t().contiguous(), b_out=b_out,
        core=model.fast_weights(),
    )
    if key is not None:
        _WEIGHTS[model] = fw
    return fw


def _step_inputs(fw: _FastWeights, K: int, H: int, E: int, F: int, dtype: torch.dtype) -> _StepInputs:
    """The cached :class:`_StepInputs` of this shape (a buffer made under
    ``torch.inference_mode()`` cannot be written outside it: the mode is in the key)."""
    key = (K, H, F, dtype, torch.is_inference_mode_enabled())
    x = fw.steps.get(key)
    if x is None:
        if len(fw.steps) >= 16:  # validation's last, smaller batches: keep it bounded
            fw.steps.clear()
        x = fw.steps[key] = _StepInputs(K, H, E, F, dtype)
    return x


def _encode_history(model: BlockDynamics, fw: "_FastWeights", history: torch.Tensor,
                    paper: bool) -> Tuple[FastState, Optional[torch.Tensor]]:
    """The recurrent state after the history (``B x L x M x 9``), feature-major, by the
    model's fast step, and for the ``paper`` pairing the last step's output ``u`` (``E x B``,
    the first predicted block before the last layer).

    ``paper``: the L blocks as they are (block ``i`` with its own ``f_r``); ``next``: blocks
    ``0..L-2``, block ``i`` paired with block ``i+1``'s ``f_r`` (no output: the last history
    block is run with the first candidate force)."""
    global _HISTORY
    B, L, M, _ = history.shape
    if not paper and L == 1:
        return model.fast_state(None, B), None
    if B == 1 and _HISTORY is not None:
        weights, tensor, copy, was_paper, cached = _HISTORY
        if weights is fw and tensor is history and was_paper == paper and torch.equal(copy, history):
            return cached
    if paper:
        blocks, n = history, L
    else:
        blocks, n = torch.cat([history[:, :-1, :, :6], history[:, 1:, :, _FR]], dim=-1), L - 1  # B x (L-1) x M x 9
    x_t = blocks.transpose(0, 1).reshape(n * B, N_FEATURES * M).t()  # 9M x (n B), block-major
    a_all = torch.addmm(fw.b_first, fw.w_first, x_t)  # D x (n B)
    u, state = model.fast_sequence(fw.core, a_all, n)  # from the zero state
    result = (state, u if paper else None)
    if B == 1:
        _HISTORY = (fw, history, history.clone(), paper, result)
    return result


def _folded_readout(fw: _FastWeights, R: torch.Tensor, H: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """A readout ``R: (H 3M) x F`` composed with the last layer: ``G: (H E) x F`` (block
    ``h``'s rows ``W_out^T R_h``) and ``c = Σ_h b_out R_h`` (``F``), in float64 then cast;
    kept for the next call with the same ``R``."""
    mode = torch.is_inference_mode_enabled()
    version = getattr(R, "_version", None) if not R.is_inference() else None
    cached = fw.readout
    if cached is not None and cached[0] is R and cached[1] == version and cached[2] == mode:
        return cached[3], cached[4]
    R_h = R.double().reshape(H, -1, R.shape[1])  # H x 3M x F
    G = torch.matmul(fw.w_out_t.double(), R_h).reshape(-1, R.shape[1]).to(R.dtype)  # (H E) x F
    c = torch.matmul(fw.b_out.double(), R_h).sum(dim=0).to(R.dtype)  # F
    fw.readout = (R, version, mode, G, c)
    return G, c


def _rollout_fast(model: BlockDynamics, history: torch.Tensor, future_f_r: torch.Tensor,
                  readout: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
    """:func:`rollout` without autograd, regrouped (module docstring); same arguments and result."""
    B, L, M, _ = history.shape
    K, H = future_f_r.shape[0], future_f_r.shape[1]
    fw = _fast_weights(model)
    paper = getattr(model, "pairing", "paper") == "paper"
    state, u_hist = _encode_history(model, fw, history, paper)
    last = history[:, -1]  # B x M x 9
    fs_t = last[..., _FS].reshape(B, 3 * M).t()  # 3M x B: the held f_s
    held = torch.addmm(fw.b_in, fw.w_fs, fs_t)  # D x B: bias + W_dp b_out + W_fs f_s
    if future_f_r.stride(2) == 0:
        # f_r held over each block (an expanded K x H x 1 x 3, the MPC's candidates): the
        # M steps share their f_r, so the first layer sees Σ_m W_fr[m] f_r
        fr = future_f_r[:, :, 0].permute(1, 2, 0)  # H x 3 x K
        w_fr, w_fb_fr = fw.w_fr_block, fw.w_fb_fr_block
    else:
        fr = future_f_r.reshape(K, H, 3 * M).permute(1, 2, 0)  # H x 3M x K
        w_fr, w_fb_fr = fw.w_fr, fw.w_fb_fr
    E = fw.w_out_t.shape[0]
    x = _step_inputs(fw, K, H, E, fr.shape[1], history.dtype)
    x.f_r.copy_(fr)
    slots, u_out = x.slots, x.u
    if paper:
        # the history's last step predicted block 0; predicted block h >= 1 gets f_r of block h-1
        u_out[0].copy_(u_hist)  # E x K (E x 1 broadcast)
        # block h's input [u_{h-1}; f_r_{h-1}] is slot h-1, its output u_h
        model.fast_steps(fw.core, held, w_fb_fr, slots, u_out, state, 1, H, -1, 0)
        u_blocks = x.u_blocks[0]
    else:
        # block 0 is fed the measured Δp: W_dp Δp = W_dp (Δp - b_out) + W_dp b_out (in held)
        dp_t = last[..., _DP].reshape(B, 3 * M).t()  # 3M x B
        a = torch.addmm(held + fw.w_dp @ (dp_t - fw.b_out.unsqueeze(1)), w_fr, x.f_r[0])  # D x K
        # then the fed-back prediction and the block's f_r in one product: [u_{h-1}; f_r_h] is slot h
        model.fast_steps(fw.core, held, w_fb_fr, slots, u_out, state, 0, H, 0, 1, first=a)
        u_blocks = x.u_blocks[1]
    if readout is not None:  # the last layer and the readout in one product
        G, c = _folded_readout(fw, readout[0], H)
        return torch.addmm(torch.add(c, readout[1]), u_blocks.permute(2, 0, 1).reshape(K, H * E), G)  # K x F
    u_all = u_blocks.permute(2, 0, 1).reshape(K * H, E)  # (K H) x E
    return torch.addmm(fw.b_out, u_all, fw.w_out_t).reshape(K, H, M, 3)
