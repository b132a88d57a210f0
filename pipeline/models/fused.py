"""The training rollout of the paper's archs with a hand-written backward pass, batched over
an ensemble of ``E`` models of the same sizes (the seeds of one variant).

Training spends its time in the multi-step loss: ``L`` history blocks and ``H - 1`` fed-back
blocks through the encoder, the stacked recurrent cells and the decoder, then
backpropagation through those ``T = L + H - 1`` steps.  At the paper's sizes (``9M = 90``
inputs, hidden sizes 9 and 30, batch 64) every tensor is tiny and autograd's per-operation
bookkeeping costs more than the arithmetic.  :class:`Rollout` computes the same function as
:func:`pipeline.models.rollout.rollout` (``paper`` pairing, ``B == K``) for ``E`` models at
once, in one :class:`torch.autograd.Function` (used by
:class:`pipeline.models.ensemble.SeedEnsemble`):

- the model as :class:`Layout`: an encoder of tanh layers, stacked ``lstm`` or ``rnn``
  (tanh) cells, a decoder of layers with tanh between them and a linear last one --
  :class:`~pipeline.models.lstm.LSTMDynamics` (1 / 2 LSTM / 1) and
  :class:`~pipeline.models.rnn.RNNDynamics` (3 / 2 RNN / 3);
- ``E`` models' weights stacked (``E x out x in``): every product is one ``bmm`` for all of
  them, so the per-operation cost is paid once per ensemble, not once per model; each
  model's slice is computed on its own (no arithmetic mixes the models);
- feature-major tensors (``E x features x B``); the LSTM gates reordered to (i, f, o, g) in
  the forward so the three sigmoid gates are one contiguous block of rows;
- the first encoder layer of the fed-back blocks split by column groups,
  ``W_dp Δp̂ + (W_fs f_s + W_fr f_r + b)``, the bracket computed for all blocks at once; the
  history's encoder runs for all ``L`` blocks at once;
- the backward runs BPTT by hand: the loop over steps carries only the recurrent chain and the
  feedback of each prediction into the next block; the history's encoder and every weight
  gradient are one product over all steps (``E x out x TB`` by ``E x TB x in``);
- an additive prior (``lstm_dl``'s damping law) enters each prediction and its feedback.

The values and gradients equal autograd's through :func:`rollout` to float rounding
(``tests/test_ensemble.py``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
from torch import nn

from pipeline.data.blocks import FEATURES
from pipeline.models import native

_FS = FEATURES["f_s"]


@dataclass(frozen=True)
class Layout:
    """The shape of a fusable model: ``encoder`` tanh layers, ``layers`` cells of kind
    ``cell`` (``lstm`` | ``rnn``), ``decoder`` layers (tanh between them, the last linear)."""

    encoder: int
    cell: str
    layers: int
    decoder: int


@functools.lru_cache(maxsize=None)
def _gate_order(n: int) -> torch.Tensor:
    """Rows of ``nn.LSTM``'s (i, f, g, o) gates reordered to (i, f, o, g)."""
    return torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])


@functools.lru_cache(maxsize=None)
def _identity_order(n: int) -> torch.Tensor:
    """An RNN's rows as they are (its cell has no gates to reorder)."""
    return torch.arange(n)


@functools.lru_cache(maxsize=None)
def _dp_cols(M: int) -> torch.Tensor:
    """Columns of a flattened ``M x 9`` block input that hold the displacements."""
    return torch.arange(9 * M).view(M, 9)[:, FEATURES["dp"]].reshape(-1)


def _one_minus_sq(x: torch.Tensor) -> torch.Tensor:
    """``1 - x²``: tanh's derivative from its output."""
    return torch.addcmul(torch.ones_like(x), x, x, value=-1.0)


def _t(w: torch.Tensor) -> torch.Tensor:
    return w.transpose(1, 2)


class Rollout(torch.autograd.Function):
    """``(layout, history E x B x L x M x 9, future_f_r E x B x H x M x 3, prior E x H x 3M x B
    | None, target E x H x 3M x B | None, *weights)`` -> the predictions ``E x H x 3M x B``
    (feature-major) or, with a ``target``, each member's MSE against it (``E``: the loss and
    its gradient without autograd's graph); gradients for the weights only.  ``weights``
    (stacked ``E x ...``): per encoder layer ``(W, b)``, per cell ``(W_ih, W_hh, b_ih, b_hh)``,
    per decoder layer ``(W, b)``."""

    @staticmethod
    def forward(ctx, layout: Layout, history: torch.Tensor, future_f_r: torch.Tensor,
                prior: Optional[torch.Tensor], target: Optional[torch.Tensor],
                *weights: torch.Tensor) -> torch.Tensor:
        E, B, L, M, _ = history.shape
        H = future_f_r.shape[2]
        T = L + H - 1
        ne, nd, layers, lstm = layout.encoder, layout.decoder, layout.layers, layout.cell == "lstm"
        ext = native.extension()
        ctx.cpp = None
        if ext is not None:  # the same operations in C++ (pipeline.models.native): the same numbers
            n = weights[2 * ne + 1].shape[-1]
            out, ctx.cpp = ext.forward(ne, layout.cell, layers, nd, history, future_f_r, prior, target,
                                       list(weights), _gate_order(n) if lstm else _identity_order(n),
                                       _dp_cols(M), _FS.start, _FS.stop)
            ctx.save_for_backward(*weights)
            return out
        enc = [(weights[2 * i], weights[2 * i + 1].unsqueeze(2)) for i in range(ne)]
        cells = [weights[2 * ne + 4 * k: 2 * ne + 4 * k + 4] for k in range(layers)]
        dec = [(weights[2 * ne + 4 * layers + 2 * i], weights[2 * ne + 4 * layers + 2 * i + 1].unsqueeze(2))
               for i in range(nd)]
        n = cells[0][1].shape[-1]
        order = _gate_order(n) if lstm else _identity_order(n)
        w_ih = [c[0][:, order] for c in cells]
        w_hh = [c[1][:, order] for c in cells]
        bias = [(c[2] + c[3])[:, order].unsqueeze(2) for c in cells]
        w_dp = enc[0][0][:, :, _dp_cols(M)]  # E x D x 3M

        # the history's encoder, all L blocks at once (columns t*B + b)
        x_hist = history.reshape(E, B, L, 9 * M).permute(0, 3, 2, 1).reshape(E, 9 * M, L * B)
        enc_hist = [x_hist]  # the input, then each layer's output
        for w, b in enc:
            enc_hist.append(torch.tanh(torch.baddbmm(b, w, enc_hist[-1])))
        # the first cell's input part of the history steps, time-major (slices contiguous)
        gx0 = torch.baddbmm(bias[0], w_ih[0], enc_hist[-1]).view(E, -1, L, B).permute(2, 0, 1, 3).contiguous()
        # the fed-back blocks' first-layer input without their Δp̂: [0, held f_s, f_r]
        x_fed = c_fed = None
        if H > 1:
            f_r = future_f_r[:, :, : H - 1].permute(0, 2, 3, 4, 1)  # E x (H-1) x M x 3 x B
            f_s = history[:, :, -1, :, _FS].permute(0, 2, 3, 1).unsqueeze(1).expand_as(f_r)
            x_fed = torch.cat([torch.zeros_like(f_r), f_s, f_r], dim=3)  # E x (H-1) x M x 9 x B
            x_fed = x_fed.reshape(E, H - 1, 9 * M, B).permute(0, 2, 1, 3).reshape(E, 9 * M, (H - 1) * B)
            c_fed = torch.baddbmm(enc[0][1], enc[0][0], x_fed).view(E, -1, H - 1, B).permute(2, 0, 1, 3).contiguous()

        hs = [history.new_zeros(E, n, B) for _ in range(layers)]
        cs = [history.new_zeros(E, n, B) for _ in range(layers)] if lstm else []
        enc_fed: List[List[torch.Tensor]] = [[] for _ in range(ne)]  # each layer's output, fed-back steps
        cell_in: List[List[torch.Tensor]] = [[] for _ in range(layers)]  # inputs of cells >= 1
        h_prev: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        c_prev: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        acts: List[List[torch.Tensor]] = [[] for _ in range(layers)]  # LSTM gates / RNN h
        tanh_c: List[List[torch.Tensor]] = [[] for _ in range(layers)]
        dec_io: List[List[torch.Tensor]] = [[] for _ in range(nd + 1)]  # decoder input, each layer's output
        preds: List[torch.Tensor] = []
        for t in range(T):
            if t >= L:
                j = t - L
                a = torch.tanh(torch.baddbmm(c_fed[j], w_dp, preds[-1]))
                enc_fed[0].append(a)
                for i in range(1, ne):
                    a = torch.tanh(torch.baddbmm(enc[i][1], enc[i][0], a))
                    enc_fed[i].append(a)
                inp = a
            for k in range(layers):
                h_prev[k].append(hs[k])
                if k == 0 and t < L:
                    pre = torch.baddbmm(gx0[t], w_hh[0], hs[0])
                else:
                    if k > 0:
                        cell_in[k].append(inp)
                    pre = torch.baddbmm(torch.baddbmm(bias[k], w_ih[k], inp), w_hh[k], hs[k])
                if lstm:
                    c_prev[k].append(cs[k])
                    pre[:, : 3 * n].sigmoid_()
                    pre[:, 3 * n:].tanh_()
                    i_, f_, o_, g_ = pre.view(E, 4, n, B).unbind(1)
                    c = torch.mul(f_, cs[k]).addcmul_(i_, g_)
                    tc = torch.tanh(c)
                    tanh_c[k].append(tc)
                    hs[k], cs[k] = torch.mul(o_, tc), c
                else:
                    hs[k] = pre.tanh_()
                acts[k].append(pre)
                inp = hs[k]
            if t >= L - 1:
                u = inp
                dec_io[0].append(u)
                for i, (w, b) in enumerate(dec):
                    u = torch.baddbmm(b, w, u)
                    if i < nd - 1:
                        u = u.tanh_()
                    dec_io[i + 1].append(u)
                if prior is not None:
                    u = u + prior[:, t - L + 1]
                preds.append(u)
        ctx.dims = (E, B, L, M, H, n, layout)
        ctx.save_for_backward(*weights)
        ctx.lists = (enc_hist, x_fed, enc_fed, cell_in, h_prev, c_prev, acts, tanh_c, dec_io, preds)
        out = torch.stack(preds, dim=1)  # E x H x 3M x B
        ctx.diff = None
        if target is None:
            return out
        ctx.diff = out.sub_(target)
        return ctx.diff.square().mean(dim=(1, 2, 3))

    @staticmethod
    def backward(ctx, grad_preds: torch.Tensor):
        if getattr(ctx, "cpp", None) is not None:
            grads = native.extension().backward(ctx.cpp, grad_preds, list(ctx.saved_tensors))
            ctx.cpp = None
            return (None, None, None, None, None, *grads)
        E, B, L, M, H, n, layout = ctx.dims
        ne, nd, layers, lstm = layout.encoder, layout.decoder, layout.layers, layout.cell == "lstm"
        weights = ctx.saved_tensors
        enc_hist, x_fed, enc_fed, cell_in, h_prev, c_prev, acts, tanh_c, dec_io, preds = ctx.lists
        ctx.lists = None
        T = L + H - 1
        if ctx.diff is not None:  # d mean(diff²) / d pred = 2 diff / N, per member
            grad_preds = ctx.diff.mul_((2.0 / ctx.diff[0].numel()) * grad_preds.view(E, 1, 1, 1))
            ctx.diff = None
        # the transposed weights made contiguous once (products with them run every step)
        enc_w_t = [_t(weights[2 * i]).contiguous() for i in range(ne)]
        w_ih_t = [_t(weights[2 * ne + 4 * k]).contiguous() for k in range(layers)]  # nn's own gate order
        w_hh_t = [_t(weights[2 * ne + 4 * k + 1]).contiguous() for k in range(layers)]
        dec_w_t = [_t(weights[2 * ne + 4 * layers + 2 * i]).contiguous() for i in range(nd)]
        w_dp_t = _t(weights[0][:, :, _dp_cols(M)]).contiguous()  # E x 3M x D
        grad_preds = grad_preds.contiguous()

        # per layer, all steps at once (T x E x rows x B), in nn.LSTM's (i, f, g, o) row order:
        # d pre = [dc (g, c_prev, i) (σ', σ', tanh'), dh tanh(c) σ'(o)],  dc += dh o tanh'(c)
        coef_c, coef_h, o_dtc, forget, dtanh = [], [], [], [], []
        for k in range(layers):
            a = torch.stack(acts[k])
            if lstm:
                i_, f_, o_, g_ = a.view(T, E, 4, n, B).unbind(2)
                tc = torch.stack(tanh_c[k])
                s = a[:, :, : 3 * n]
                ds = torch.addcmul(s, s, s, value=-1.0).view(T, E, 3, n, B)  # σ' = s - s²
                coef_c.append(torch.stack([g_ * ds[:, :, 0], torch.stack(c_prev[k]) * ds[:, :, 1],
                                           i_ * _one_minus_sq(g_)], dim=2))
                coef_h.append(tc * ds[:, :, 2])
                o_dtc.append(o_ * _one_minus_sq(tc))
                forget.append(f_)
            else:
                dtanh.append(_one_minus_sq(a))
        enc_fed_d = [_one_minus_sq(torch.stack(enc_fed[i])) for i in range(ne)] if H > 1 else []
        dec_d = [_one_minus_sq(torch.stack(dec_io[i + 1])) for i in range(nd - 1)]

        dh = [grad_preds.new_zeros(E, n, B) for _ in range(layers)]
        dc = [grad_preds.new_zeros(E, n, B) for _ in range(layers)]
        d_fb: Optional[torch.Tensor] = None  # what reaches a prediction through the next block's input
        d_dec: List[List[torch.Tensor]] = [[None] * H for _ in range(nd)]  # type: ignore[list-item]
        d_cell: List[List[torch.Tensor]] = [[None] * T for _ in range(layers)]  # type: ignore[list-item]
        d_enc_fed: List[List[torch.Tensor]] = [[None] * (H - 1) for _ in range(ne)]  # type: ignore[list-item]
        top = layers - 1
        for t in reversed(range(T)):
            if t >= L - 1:
                h_idx = t - L + 1
                d = grad_preds[:, h_idx] if d_fb is None else grad_preds[:, h_idx] + d_fb
                for i in reversed(range(nd)):
                    if i < nd - 1:
                        d = d * dec_d[i][h_idx]
                    d_dec[i][h_idx] = d
                    d = torch.bmm(dec_w_t[i], d)
                dh[top] = dh[top] + d
            for k in reversed(range(layers)):
                if lstm:
                    dck = torch.addcmul(dc[k], dh[k], o_dtc[k][t])
                    d_pre = torch.empty(E, 4, n, B, dtype=dck.dtype)
                    torch.mul(dck.unsqueeze(1), coef_c[k][t], out=d_pre[:, :3])
                    torch.mul(dh[k], coef_h[k][t], out=d_pre[:, 3])
                    d_pre = d_pre.view(E, 4 * n, B)
                    dc[k] = dck.mul_(forget[k][t])
                else:
                    d_pre = dh[k] * dtanh[k][t]
                d_cell[k][t] = d_pre
                dh[k] = torch.bmm(w_hh_t[k], d_pre)
                if k > 0:
                    dh[k - 1] = torch.baddbmm(dh[k - 1], w_ih_t[k], d_pre)
            d_fb = None
            if t >= L:  # back through the fed-back block's encoder to the previous prediction
                j = t - L
                d = torch.bmm(w_ih_t[0], d_cell[0][t])
                for i in reversed(range(ne)):
                    d = d.mul_(enc_fed_d[i][j])
                    d_enc_fed[i][j] = d
                    d = torch.bmm(enc_w_t[i] if i else w_dp_t, d)
                d_fb = d

        grads: List[Optional[torch.Tensor]] = []
        # encoder: the history's L steps at once, then the fed-back steps' gradients
        d = torch.bmm(w_ih_t[0], torch.cat(d_cell[0][:L], dim=2))
        d_enc_hist: List[torch.Tensor] = [None] * ne  # type: ignore[list-item]
        for i in reversed(range(ne)):
            d = d.mul_(_one_minus_sq(enc_hist[i + 1]))
            d_enc_hist[i] = d
            if i:
                d = torch.bmm(enc_w_t[i], d)
        if H > 1:
            # the fed-back blocks' full first-layer input: their Δp̂ rows are the previous predictions
            x_fed = x_fed.view(E, M, 9, (H - 1) * B).clone()
            x_fed[:, :, 0:3] = torch.cat(preds[:-1], dim=2).view(E, M, 3, (H - 1) * B)
            x_fed = x_fed.view(E, 9 * M, (H - 1) * B)
        for i in range(ne):
            d_all = torch.cat([d_enc_hist[i], *d_enc_fed[i]], dim=2)
            ins = [enc_hist[i]] + ([x_fed] if i == 0 else enc_fed[i - 1]) if H > 1 else [enc_hist[i]]
            grads += [torch.bmm(d_all, _t(torch.cat(ins, dim=2))), d_all.sum(2)]
        for k in range(layers):
            d_all = torch.cat(d_cell[k], dim=2)  # E x rows x TB
            if k == 0:
                in_all = torch.cat([enc_hist[-1], *enc_fed[-1]], dim=2) if H > 1 else enc_hist[-1]
            else:
                in_all = torch.cat(cell_in[k], dim=2)
            g_b = d_all.sum(2)
            grads += [torch.bmm(d_all, _t(in_all)), torch.bmm(d_all, _t(torch.cat(h_prev[k], dim=2))),
                      g_b, g_b.clone()]
        for i in range(nd):
            d_all = torch.cat(d_dec[i], dim=2)  # E x out x HB
            grads += [torch.bmm(d_all, _t(torch.cat(dec_io[i], dim=2))), d_all.sum(2)]
        return (None, None, None, None, None, *grads)


def _linears(seq: nn.Module) -> List[nn.Linear]:
    return [m for m in seq.modules() if isinstance(m, nn.Linear)]


def _activations_ok(seq: nn.Sequential, tanh_after_last: bool) -> bool:
    """``seq`` alternates Linear and Tanh (a Tanh after the last Linear iff ``tanh_after_last``)."""
    kinds = ["L" if isinstance(m, nn.Linear) else "T" if isinstance(m, nn.Tanh) else "?" for m in seq]
    n = kinds.count("L")
    return kinds == (["L", "T"] * n if tanh_after_last else ["L", "T"] * (n - 1) + ["L"])


def layout_of(model: nn.Module) -> Optional[Layout]:
    """The :class:`Layout` of a model the fused rollout computes, or None (then the ensemble
    uses autograd through :func:`~pipeline.models.rollout.rollout`): the LSTM layout
    (``input_layer``, ``lstm``, ``output_layer``) or the RNN's (``encoder``, ``rnn`` with tanh,
    ``decoder``).  :class:`Rollout` computes the ``paper`` pairing; a ``next`` model's
    inputs are re-paired first (:func:`~pipeline.models.rollout.as_paper_pairing`)."""
    if getattr(model, "pairing", None) not in ("paper", "next"):
        return None
    lstm, rnn = getattr(model, "lstm", None), getattr(model, "rnn", None)
    rec = lstm if isinstance(lstm, nn.LSTM) else rnn if isinstance(rnn, nn.RNN) else None
    if rec is None or not rec.batch_first or not rec.bias or rec.bidirectional or getattr(rec, "proj_size", 0):
        return None
    if isinstance(rec, nn.LSTM):
        if isinstance(getattr(model, "input_layer", None), nn.Linear) and \
                isinstance(getattr(model, "output_layer", None), nn.Linear):
            return Layout(1, "lstm", rec.num_layers, 1)
        return None
    enc, dec = getattr(model, "encoder", None), getattr(model, "decoder", None)
    if rec.nonlinearity == "tanh" and isinstance(enc, nn.Sequential) and isinstance(dec, nn.Sequential) \
            and _activations_ok(enc, True) and _activations_ok(dec, False):
        return Layout(len(_linears(enc)), "rnn", rec.num_layers, len(_linears(dec)))
    return None


def model_weights(model: nn.Module) -> Tuple[torch.Tensor, ...]:
    """The weights in :class:`Rollout`'s order (encoder, cells, decoder) of a model with a
    :func:`layout_of`."""
    rec = model.lstm if hasattr(model, "lstm") else model.rnn
    enc = [model.input_layer] if hasattr(model, "input_layer") else _linears(model.encoder)
    dec = [model.output_layer] if hasattr(model, "output_layer") else _linears(model.decoder)
    out: List[torch.Tensor] = []
    for lin in enc:
        out += [lin.weight, lin.bias]
    for k in range(rec.num_layers):
        out += [getattr(rec, f"{p}_l{k}") for p in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
    for lin in dec:
        out += [lin.weight, lin.bias]
    return tuple(out)
