"""The paper's LSTM dynamics model (Appendix): FC 9M -> 9M with tanh, 2 LSTM layers of
hidden size 9, a linear layer to 3M (the next block's M x 3 displacements)."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import nn

from pipeline.models.base import BlockDynamics, FastState, State


class LSTMDynamics(BlockDynamics):
    """``x: B x T x 9M -> (Δp̂: B x T x 3M, (h, c))``, ``h, c: layers x B x hidden``."""

    arch = "lstm"

    def __init__(self, block_size: int = 10, hidden_size: int = 9, num_layers: int = 2,
                 pairing: str = "paper") -> None:
        super().__init__(block_size, pairing)
        if hidden_size < 1 or num_layers < 1:
            raise ValueError(f"hidden_size and num_layers must be >= 1, got {hidden_size}, {num_layers}")
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        self.input_layer = nn.Linear(self.in_features, self.in_features)
        self.lstm = nn.LSTM(self.in_features, hidden_size, num_layers=num_layers, batch_first=True)
        self.output_layer = nn.Linear(hidden_size, self.out_features)

    def forward(self, x: torch.Tensor, state: Optional[State] = None) -> Tuple[torch.Tensor, State]:
        z = torch.tanh(self.input_layer(x))
        if x.shape[1] == 1 and state is not None:
            h, state = self._step(z[:, 0], state)
            return self.output_layer(h).unsqueeze(1), state
        h, state = self.lstm(z, state)
        return self.output_layer(h), state

    def _step(self, z: torch.Tensor, state: State) -> Tuple[torch.Tensor, State]:
        """One block through the stacked cells with ``nn.LSTM``'s own weights: ``z: B x 9M``.

        The rollout's recursive steps are T = 1 calls; ``torch.lstm_cell`` per layer costs
        about half of an ``nn.LSTM`` call at these sizes (its per-call overhead dominates),
        and computes the same function (equal to float rounding, tested).
        """
        h0, c0 = state
        hs, cs = [], []
        inp = z
        for layer in range(self.num_layers):
            h, c = torch.lstm_cell(
                inp, (h0[layer], c0[layer]),
                getattr(self.lstm, f"weight_ih_l{layer}"), getattr(self.lstm, f"weight_hh_l{layer}"),
                getattr(self.lstm, f"bias_ih_l{layer}"), getattr(self.lstm, f"bias_hh_l{layer}"),
            )
            hs.append(h)
            cs.append(c)
            inp = h
        return inp, (torch.stack(hs), torch.stack(cs))

    # ------------------------------------------------------------------ inference fast path
    def fast_layers(self) -> Tuple[nn.Linear, nn.Linear]:
        return self.input_layer, self.output_layer

    def fast_weights(self) -> List[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Per layer ``(W_ih: 4H x in, W_hh: 4H x H, b_ih + b_hh: 4H x 1)``, the gate rows
        reordered from ``nn.LSTM``'s (i, f, g, o) to (i, f, o, g): the three sigmoid gates
        are then one contiguous block of rows."""
        n = self.hidden_size
        order = torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])
        cells = []
        for layer in range(self.num_layers):
            w_ih, w_hh, b_ih, b_hh = (
                getattr(self.lstm, f"{name}_l{layer}").detach()
                for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
            )
            cells.append((w_ih[order].contiguous(), w_hh[order].contiguous(), (b_ih + b_hh)[order].unsqueeze(1)))
        return cells

    def fast_state(self, state: State, batch: int) -> FastState:
        if state is None:
            z = self.input_layer.weight.new_zeros(self.hidden_size, batch)
            return [(z, z)] * self.num_layers
        h, c = state  # layers x B x H each
        return [(h[layer].t(), c[layer].t()) for layer in range(self.num_layers)]

    def fast_step(self, weights, a: torch.Tensor, state: FastState) -> Tuple[torch.Tensor, FastState]:
        """``tanh`` then the stacked LSTM cells, feature-major (``a: 9M x K``, state ``H x B``):
        ``nn.LSTM``'s cell equations with the gates computed as ``W_ih x + W_hh h + b``."""
        x = torch.tanh(a)
        new: FastState = []
        for (w_ih, w_hh, b), (h, c) in zip(weights, state):
            x, c = self._cell(torch.addmm(torch.addmm(b, w_hh, h), w_ih, x), c)
            new.append((x, c))
        return x, new

    def fast_sequence(self, weights, a: torch.Tensor, n: int,
                      state: Optional[FastState] = None) -> Tuple[torch.Tensor, FastState]:
        """:meth:`fast_step` over ``n`` blocks, layer by layer: a layer's input part of the
        gates, ``W_ih x + b``, is one product for all ``n`` blocks (it does not depend on the
        recurrence), so each block's step is only ``W_hh h`` and the cell.  From the zero
        state (``state=None``) the first block's ``W_hh h`` and ``f c`` vanish and are skipped."""
        B = a.shape[1] // n
        x = torch.tanh(a)  # D x (n B)
        new: FastState = []
        last = len(weights) - 1
        for layer, (w_ih, w_hh, b) in enumerate(weights):
            pre = torch.addmm(b, w_ih, x)  # 4H x (n B): every block's input gates
            hs = []
            for i in range(n):
                gates = pre[:, i * B : (i + 1) * B]
                if state is None and i == 0:
                    h, c = self._cell(gates, None)
                else:
                    h, c = self._cell(torch.addmm(gates, w_hh, h if i else state[layer][0]),
                                      c if i else state[layer][1])
                hs.append(h)
            new.append((h, c))
            if layer < last:
                x = torch.cat(hs, dim=1)  # H x (n B): the next layer's input
        return h, new

    def _cell(self, gates: torch.Tensor, c: Optional[torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        """The cell update from the pre-activation gates ``4H x K`` (rows (i, f, o, g)) and
        the cell state ``c: H x K`` (or ``H x 1``; ``None``: zero) -> ``(h, c)``, each ``H x K``."""
        n = self.hidden_size
        gates[: 3 * n].sigmoid_()
        i, f, o, g = gates.tensor_split(4)
        c = torch.mul(i, g.tanh_()) if c is None else torch.mul(f, c).addcmul_(i, g.tanh_())
        return torch.tanh(c).mul_(o), c

    def sizes(self) -> Dict[str, Any]:
        return {"hidden_size": self.hidden_size, "num_layers": self.num_layers, "pairing": self.pairing}

    def param_groups(self) -> Dict[str, List[nn.Parameter]]:
        return {
            "encoder": list(self.input_layer.parameters()),
            "transition": list(self.lstm.parameters()),
            "decoder": list(self.output_layer.parameters()),
        }
