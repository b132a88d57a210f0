"""The RNN baseline (paper Appendix, after DeepMPC / Mitsioni et al. 2019): 6 fully
connected tanh layers around 2 recurrent layers of 30 units.

The six FC layers are split into an encoder (3 layers, 9M -> 9M -> 9M -> latent) and a
decoder (3 layers, latent -> latent -> latent -> 3M, the last one linear because the
normalized displacements are unbounded); the transition is ``nn.RNN`` (tanh) with 2
layers of ``hidden_size`` units over the latent.  The groups ``encoder``, ``transition``
and ``decoder`` are what the three training stages freeze and train (docs/models.md).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import nn

from pipeline.models.base import BlockDynamics, FastState, State, linear_params


def _mlp(sizes: List[int], last_activation: bool) -> nn.Sequential:
    layers: List[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if last_activation or i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class RNNDynamics(BlockDynamics):
    """``x: B x T x 9M -> (Δp̂: B x T x 3M, h)``, ``h: layers x B x hidden``."""

    arch = "rnn"

    def __init__(self, block_size: int = 10, hidden_size: int = 30, num_layers: int = 2,
                 pairing: str = "paper") -> None:
        super().__init__(block_size, pairing)
        if hidden_size < 1 or num_layers < 1:
            raise ValueError(f"hidden_size and num_layers must be >= 1, got {hidden_size}, {num_layers}")
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        d_in, d_out, d_h = self.in_features, self.out_features, hidden_size
        self.encoder = _mlp([d_in, d_in, d_in, d_h], last_activation=True)
        self.rnn = nn.RNN(d_h, d_h, num_layers=num_layers, nonlinearity="tanh", batch_first=True)
        self.decoder = _mlp([d_h, d_h, d_h, d_out], last_activation=False)

    def forward(self, x: torch.Tensor, state: Optional[State] = None) -> Tuple[torch.Tensor, State]:
        z = self.encoder(x)
        if x.shape[1] == 1 and state is not None:
            h, state = self._step(z[:, 0], state)
            return self.decoder(h).unsqueeze(1), state
        h, state = self.rnn(z, state)
        return self.decoder(h), state

    def _step(self, z: torch.Tensor, state: State) -> Tuple[torch.Tensor, State]:
        """One block through the stacked cells with ``nn.RNN``'s own weights (``z: B x d``):
        the rollout's T = 1 steps, at about half the per-call overhead of ``nn.RNN``."""
        hs = []
        inp = z
        for layer in range(self.num_layers):
            inp = torch.rnn_tanh_cell(
                inp, state[layer],
                getattr(self.rnn, f"weight_ih_l{layer}"), getattr(self.rnn, f"weight_hh_l{layer}"),
                getattr(self.rnn, f"bias_ih_l{layer}"), getattr(self.rnn, f"bias_hh_l{layer}"),
            )
            hs.append(inp)
        return inp, torch.stack(hs)

    # ------------------------------------------------------------------ inference fast path
    def fast_layers(self) -> Tuple[nn.Linear, nn.Linear]:
        return self.encoder[0], self.decoder[-1]

    def fast_weights(self) -> Dict[str, list]:
        """The inner encoder and decoder layers ``(W, b: out x 1)`` and per recurrent layer
        ``(W_ih, W_hh, b_ih + b_hh: H x 1)``."""
        linears = [m for m in list(self.encoder)[1:] if isinstance(m, nn.Linear)]
        cells = []
        for layer in range(self.num_layers):
            w_ih, w_hh, b_ih, b_hh = (
                getattr(self.rnn, f"{name}_l{layer}").detach()
                for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
            )
            cells.append((w_ih, w_hh, (b_ih + b_hh).unsqueeze(1)))
        dec = [m for m in list(self.decoder)[:-1] if isinstance(m, nn.Linear)]
        return {"encoder": linear_params(linears), "cells": cells, "decoder": linear_params(dec)}

    def fast_state(self, state: State, batch: int) -> FastState:
        if state is None:
            return [(self.encoder[0].weight.new_zeros(self.hidden_size, batch),)] * self.num_layers
        return [(state[layer].t(),) for layer in range(self.num_layers)]

    def fast_step(self, weights, a: torch.Tensor, state: FastState,
                  out: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, FastState]:
        """The encoder after its first layer, the tanh cells and the decoder before its last
        layer, feature-major (``a: 9M x K``, state ``H x B``)."""
        x = torch.tanh(a)
        for w, b in weights["encoder"]:
            x = torch.addmm(b, w, x).tanh_()
        new: FastState = []
        for (w_ih, w_hh, b), (h,) in zip(weights["cells"], state):
            x = torch.addmm(torch.addmm(b, w_hh, h), w_ih, x).tanh_()
            new.append((x,))
        for w, b in weights["decoder"]:
            x = torch.addmm(b, w, x).tanh_()
        return (x if out is None else out.copy_(x)), new

    def sizes(self) -> Dict[str, Any]:
        return {"hidden_size": self.hidden_size, "num_layers": self.num_layers, "pairing": self.pairing}

    def param_groups(self) -> Dict[str, List[nn.Parameter]]:
        return {
            "encoder": list(self.encoder.parameters()),
            "transition": list(self.rnn.parameters()),
            "decoder": list(self.decoder.parameters()),
        }
