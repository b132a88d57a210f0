"""The training rollout of the LSTM archs with a hand-written backward pass, batched over an
ensemble of ``E`` models of the same sizes (the seeds of one variant).

Training spends its time in the multi-step loss: ``L`` history blocks and ``H - 1`` fed-back
blocks through the input layer, the stacked LSTM cells and the output layer, then
backpropagation through those ``T = L + H - 1`` steps.  At the paper's sizes (``9M = 90``
inputs, hidden size 9, batch 64) every tensor is tiny and autograd's per-operation
bookkeeping costs more than the arithmetic.  :class:`LSTMRollout` computes the same function
as :func:`pipeline.models.rollout.rollout` (``paper`` pairing, ``B == K``) for ``E`` models at
once, in one :class:`torch.autograd.Function` (used by
:class:`pipeline.models.ensemble.SeedEnsemble`):

- ``E`` models' weights stacked (``E x out x in``): every product is one ``bmm`` for all of
  them, so the per-operation cost is paid once per ensemble, not once per model; each
  model's slice is computed on its own (no arithmetic mixes the models);
- feature-major tensors (``E x features x B``), the gates reordered to (i, f, o, g) in the
  forward so the three sigmoid gates are one contiguous block of rows;
- the input layer of the fed-back blocks split by column groups, ``W_dp Δp̂ + (W_fs f_s +
  W_fr f_r + b)``, the bracket computed for all blocks at once;
- the backward runs BPTT by hand: the activations' derivatives are formed for all steps at
  once, the loop over steps carries only the recurrent chain, and every weight gradient is
  one product over all steps (``E x 4n x TB`` by ``E x TB x in``);
- an additive prior (``lstm_dl``'s damping law) enters each prediction and its feedback.

The values and gradients equal autograd's through :func:`rollout` to float rounding
(``tests/test_fused.py``).
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
from torch import nn

from pipeline.data.blocks import FEATURES

_FS, _FR = FEATURES["f_s"], FEATURES["f_r"]


def _gate_order(n: int) -> torch.Tensor:
    """Rows of ``nn.LSTM``'s (i, f, g, o) gates reordered to (i, f, o, g)."""
    return torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])


def _cols(M: int, part: slice) -> torch.Tensor:
    """Columns of a flattened ``M x 9`` block input that hold feature group ``part``."""
    return torch.arange(9 * M).view(M, 9)[:, part].reshape(-1)


class LSTMRollout(torch.autograd.Function):
    """``(history E x B x L x M x 9, future_f_r E x B x H x M x 3, prior E x H x 3M x B | None,
    W0, b0, [W_ih, W_hh, b_ih, b_hh] x layers, W_out, b_out)`` (weights stacked ``E x ...``)
    ``-> E x H x 3M x B`` predictions (feature-major); gradients for the weights only."""

    @staticmethod
    def forward(ctx, history: torch.Tensor, future_f_r: torch.Tensor, prior: Optional[torch.Tensor],
                *weights: torch.Tensor) -> torch.Tensor:
        E, B, L, M, _ = history.shape
        H = future_f_r.shape[2]
        w0, b0, w_out, b_out = weights[0], weights[1], weights[-2], weights[-1]
        layers = (len(weights) - 4) // 4
        cells = [weights[2 + 4 * k: 6 + 4 * k] for k in range(layers)]
        n = cells[0][1].shape[-1]
        order = _gate_order(n)
        w_ih = [c[0][:, order] for c in cells]
        w_hh = [c[1][:, order] for c in cells]
        bias = [(c[2] + c[3])[:, order].unsqueeze(2) for c in cells]
        dp_cols = _cols(M, FEATURES["dp"])
        w0_dp = w0[:, :, dp_cols]  # E x 9M x 3M
        b_outc = b_out.unsqueeze(2)
        T = L + H - 1

        # feature-major inputs: the L history blocks, then per fed-back block [0, held f_s, its f_r]
        x_hist = history.reshape(E, B, L, 9 * M).permute(0, 3, 2, 1).reshape(E, 9 * M, L * B)
        z_hist = torch.tanh(torch.baddbmm(b0.unsqueeze(2), w0, x_hist))  # E x 9M x LB
        gx0 = torch.baddbmm(bias[0], w_ih[0], z_hist)  # layer 0's input part of the history steps
        f_s = history[:, :, -1, :, _FS].permute(0, 2, 3, 1)  # E x M x 3 x B
        x_fed = None
        c_fed = None
        if H > 1:
            f_r = future_f_r[:, :, : H - 1].permute(0, 2, 3, 4, 1)  # E x (H-1) x M x 3 x B
            zeros = f_r.new_zeros(f_r.shape)
            x_fed = torch.cat([zeros, f_s.unsqueeze(1).expand_as(f_r), f_r], dim=3)  # E x (H-1) x M x 9 x B
            x_fed = x_fed.reshape(E, H - 1, 9 * M, B).permute(0, 2, 1, 3).reshape(E, 9 * M, (H - 1) * B)
            c_fed = torch.baddbmm(b0.unsqueeze(2), w0, x_fed)  # E x 9M x (H-1)B: all but the Δp̂ part
        hs = [w0.new_zeros(E, n, B) for _ in range(layers)]
        cs = [w0.new_zeros(E, n, B) for _ in range(layers)]
        zs: List[torch.Tensor] = []  # the fed-back steps' tanh outputs
        ins: List[List[torch.Tensor]] = [[] for _ in range(layers)]  # inputs of layers >= 1
        h_prev: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        c_prev: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        acts: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        tanh_c: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        tops: List[torch.Tensor] = []
        preds: List[torch.Tensor] = []
        for t in range(T):
            inp = None
            if t >= L:
                j = t - L
                inp = torch.tanh(torch.baddbmm(c_fed[:, :, j * B:(j + 1) * B], w0_dp, preds[-1]))
                zs.append(inp)
            for k in range(layers):
                h_prev[k].append(hs[k])
                c_prev[k].append(cs[k])
                if k == 0 and t < L:
                    gates = torch.baddbmm(gx0[:, :, t * B:(t + 1) * B], w_hh[0], hs[0])
                else:
                    if k > 0:
                        ins[k].append(inp)
                    gates = torch.baddbmm(torch.baddbmm(bias[k], w_ih[k], inp), w_hh[k], hs[k])
                gates[:, : 3 * n].sigmoid_()
                gates[:, 3 * n:].tanh_()
                i, f, o, g = gates.view(E, 4, n, B).unbind(1)
                c = torch.mul(f, cs[k]).addcmul_(i, g)
                tc = torch.tanh(c)
                acts[k].append(gates)
                tanh_c[k].append(tc)
                hs[k], cs[k] = torch.mul(o, tc), c
                inp = hs[k]
            if t >= L - 1:
                y = torch.baddbmm(b_outc, w_out, inp)
                if prior is not None:
                    y = y + prior[:, t - L + 1]
                tops.append(inp)
                preds.append(y)
        ctx.dims = (E, B, L, M, H, n, layers)
        ctx.save_for_backward(w0, w_out, *[c[0] for c in cells], *[c[1] for c in cells])
        ctx.lists = (x_hist, z_hist, x_fed, zs, ins, h_prev, c_prev, acts, tanh_c, tops, preds, order)
        return torch.stack(preds, dim=1)  # E x H x 3M x B

    @staticmethod
    def backward(ctx, grad_preds: torch.Tensor):
        E, B, L, M, H, n, layers = ctx.dims
        w0, w_out, *rest = ctx.saved_tensors
        w_ih, w_hh = rest[:layers], rest[layers:]  # nn.LSTM's own (i, f, g, o) order
        x_hist, z_hist, x_fed, zs, ins, h_prev, c_prev, acts, tanh_c, tops, preds, order = ctx.lists
        ctx.lists = None
        T = L + H - 1
        grad_preds = grad_preds.contiguous()
        # per layer, all steps at once (T x E x rows x B), in nn.LSTM's (i, f, g, o) row order:
        # d gates_pre = [dc * (g, c_prev, i) * (σ', σ', tanh'),  dh * tanh(c) σ'(o)] and dc += dh o tanh'(c)
        coef_c, coef_h, o_dtc, forget = [], [], [], []
        for k in range(layers):
            a = torch.stack(acts[k])  # T x E x 4n x B, (i, f, o, g)
            i, f, o, g = a.view(T, E, 4, n, B).unbind(2)
            tc = torch.stack(tanh_c[k])
            s = a[:, :, : 3 * n]
            ds = torch.addcmul(s, s, s, value=-1.0).view(T, E, 3, n, B)  # σ' = s - s²
            dg = torch.addcmul(torch.ones_like(g), g, g, value=-1.0)  # tanh' = 1 - g²
            coef_c.append(torch.stack([g * ds[:, :, 0], torch.stack(c_prev[k]) * ds[:, :, 1], i * dg], dim=2))
            coef_h.append(tc * ds[:, :, 2])
            o_dtc.append(o * torch.addcmul(torch.ones_like(tc), tc, tc, value=-1.0))
            forget.append(f)
        z_fed = torch.stack(zs) if zs else None
        dz_fed = None if z_fed is None else torch.addcmul(torch.ones_like(z_fed), z_fed, z_fed, value=-1.0)
        w_ih_t = [w.transpose(1, 2) for w in w_ih]
        w_hh_t = [w.transpose(1, 2) for w in w_hh]
        w_out_t = w_out.transpose(1, 2)
        w0_dp_t = w0[:, :, _cols(M, FEATURES["dp"])].transpose(1, 2)  # E x 3M x 9M

        dh = [w0.new_zeros(E, n, B) for _ in range(layers)]
        dc = [w0.new_zeros(E, n, B) for _ in range(layers)]
        d_fb: Optional[torch.Tensor] = None  # gradient reaching prediction h through the next block's input
        dys: List[torch.Tensor] = [None] * H  # type: ignore[list-item]
        dgates: List[List[torch.Tensor]] = [[None] * T for _ in range(layers)]  # type: ignore[list-item]
        da_fed: List[torch.Tensor] = []  # the fed-back steps' input-layer gradients, last step first
        top = layers - 1
        for t in reversed(range(T)):
            if t >= L - 1:
                h_idx = t - L + 1
                dy = grad_preds[:, h_idx] if d_fb is None else grad_preds[:, h_idx] + d_fb
                dys[h_idx] = dy
                dh[top] = torch.baddbmm(dh[top], w_out_t, dy)
            for k in reversed(range(layers)):
                dck = torch.addcmul(dc[k], dh[k], o_dtc[k][t])
                d_pre = torch.empty(E, 4, n, B, dtype=dck.dtype)
                torch.mul(dck.unsqueeze(1), coef_c[k][t], out=d_pre[:, :3])
                torch.mul(dh[k], coef_h[k][t], out=d_pre[:, 3])
                d_pre = d_pre.view(E, 4 * n, B)
                dgates[k][t] = d_pre
                dc[k] = dck.mul_(forget[k][t])
                dh[k] = torch.bmm(w_hh_t[k], d_pre)
                if k > 0:
                    dh[k - 1] = torch.baddbmm(dh[k - 1], w_ih_t[k], d_pre)
            if t >= L:  # through the fed-back input to the previous prediction
                da = torch.bmm(w_ih_t[0], dgates[0][t]).mul_(dz_fed[t - L])
                da_fed.append(da)
                d_fb = torch.bmm(w0_dp_t, da)
            else:
                d_fb = None
        dg0 = [torch.cat(dgates[k], dim=2) for k in range(layers)]  # per layer E x 4n x TB
        # the history steps' input-layer gradient in one product: dz = W_ih0ᵀ d_pre, da = dz tanh'(z)
        tanh_z = torch.addcmul(torch.ones_like(z_hist), z_hist, z_hist, value=-1.0)
        das = [torch.bmm(w_ih_t[0], dg0[0][:, :, : L * B]).mul_(tanh_z)]
        x_all = [x_hist]
        if H > 1:
            das.append(torch.cat(da_fed[::-1], dim=2))
            # the fed-back blocks' full inputs: their Δp̂ rows are the previous predictions
            x_fed = x_fed.view(E, M, 9, (H - 1) * B).clone()
            x_fed[:, :, 0:3] = torch.cat(preds[:-1], dim=2).view(E, M, 3, (H - 1) * B)
            x_all.append(x_fed.view(E, 9 * M, (H - 1) * B))
        da_all, x_all_t = torch.cat(das, dim=2), torch.cat(x_all, dim=2)
        grads: List[torch.Tensor] = [torch.bmm(da_all, x_all_t.transpose(1, 2)), da_all.sum(2)]
        for k in range(layers):
            dg_all = dg0[k]
            if k == 0:
                in_all = torch.cat([z_hist, *([z_fed.permute(1, 2, 0, 3).reshape(E, -1, (H - 1) * B)] if H > 1 else [])], dim=2)
            else:
                in_all = torch.cat(ins[k], dim=2)
            g_b = dg_all.sum(2)
            grads += [torch.bmm(dg_all, in_all.transpose(1, 2)),
                      torch.bmm(dg_all, torch.cat(h_prev[k], dim=2).transpose(1, 2)), g_b, g_b.clone()]
        dy_all = torch.cat(dys, dim=2)  # E x 3M x HB
        grads += [torch.bmm(dy_all, torch.cat(tops, dim=2).transpose(1, 2)), dy_all.sum(2)]
        return (None, None, None, *grads)


def lstm_weights(model: nn.Module) -> Tuple[torch.Tensor, ...]:
    """``(W0, b0, [W_ih, W_hh, b_ih, b_hh] per layer, W_out, b_out)`` of an LSTM-arch model."""
    lstm = model.lstm
    cells: List[torch.Tensor] = []
    for k in range(lstm.num_layers):
        cells += [getattr(lstm, f"{p}_l{k}") for p in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
    return (model.input_layer.weight, model.input_layer.bias, *cells,
            model.output_layer.weight, model.output_layer.bias)


def supports_fused(model: nn.Module) -> bool:
    """The fused training rollout applies: an LSTM-arch model (``lstm``, ``lstm_dl``) with the
    paper pairing and the layout of :class:`pipeline.models.lstm.LSTMDynamics`."""
    lstm = getattr(model, "lstm", None)
    return (getattr(model, "pairing", None) == "paper" and isinstance(lstm, nn.LSTM)
            and lstm.batch_first and lstm.bias and not lstm.bidirectional and lstm.proj_size == 0
            and isinstance(getattr(model, "input_layer", None), nn.Linear)
            and isinstance(getattr(model, "output_layer", None), nn.Linear))

