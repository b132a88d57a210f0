"""The paper's LSTM dynamics model (Appendix): FC 9M -> 9M with tanh, 2 LSTM layers of
hidden size 9, a linear layer to 3M (the next block's M x 3 displacements)."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

from pipeline.models import native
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

    def fast_weights(self) -> "FastCells":
        """Per layer ``(W_ih: 4H x in, W_hh: 4H x H, b_ih + b_hh: 4H x 1)``, the gate rows
        reordered from ``nn.LSTM``'s (i, f, g, o) to (i, f, o, g): the three sigmoid gates
        are then one contiguous block of rows; with the cells' gate buffers
        (:class:`FastCells`)."""
        n = self.hidden_size
        order = torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])
        cells = []
        for layer in range(self.num_layers):
            w_ih, w_hh, b_ih, b_hh = (
                getattr(self.lstm, f"{name}_l{layer}").detach()
                for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
            )
            cells.append((w_ih[order].contiguous(), w_hh[order].contiguous(), (b_ih + b_hh)[order].unsqueeze(1)))
        return FastCells(cells, n)

    def fast_state(self, state: State, batch: int) -> FastState:
        if state is None:
            z = self.input_layer.weight.new_zeros(self.hidden_size, batch)
            return [(z, z)] * self.num_layers
        h, c = state  # layers x B x H each
        return [(h[layer].t(), c[layer].t()) for layer in range(self.num_layers)]

    def fast_step(self, weights: "FastCells", a: torch.Tensor, state: FastState,
                  out: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, FastState]:
        """``tanh`` then the stacked LSTM cells, feature-major (``a: 9M x K``, overwritten;
        state ``H x B``): ``nn.LSTM``'s cell equations with the gates computed as
        ``W_ih x + W_hh h + b``."""
        x = a.tanh_()
        K = x.shape[1]
        gates = weights.gates(K)
        new: FastState = []
        last = len(weights.cells) - 1
        for layer, ((w_ih, w_hh, b), (h, c)) in enumerate(zip(weights.cells, state)):
            if h.shape[1] == K:  # the same sums as addmm(addmm(b, W_hh h), W_ih x), in the buffer
                torch.addmm(gates.bias[layer], w_hh, h, out=gates.all).addmm_(w_ih, x)
            else:  # a batch-1 state broadcast against the K columns of x
                torch.addmm(torch.addmm(b, w_hh, h), w_ih, x, out=gates.all)
            x, c = gates.cell(c, out if layer == last else None)
            new.append((x, c))
        return x, new

    def fast_steps(self, weights: "FastCells", held: torch.Tensor, w_fb: torch.Tensor, slots: Sequence[torch.Tensor],
                   outs: Sequence[torch.Tensor], state: FastState, start: int, stop: int, in_off: int,
                   out_off: int, first: Optional[torch.Tensor] = None) -> FastState:
        """:meth:`BlockDynamics.fast_steps`, in C++ when it is built (:mod:`pipeline.models.native`:
        the same operations, the same numbers)."""
        ext = native.extension()
        if ext is None or stop <= start:
            return super().fast_steps(weights, held, w_fb, slots, outs, state, start, stop, in_off, out_off, first)
        gates = weights.gates(slots[0].shape[1])  # K columns
        w_ih, w_hh, b = weights.by_kind
        hs, cs = ext.lstm_fast_steps(first, held, w_fb, list(slots), list(outs), [h for h, _ in state],
                                     [c for _, c in state], start, stop, in_off, out_off, w_ih, w_hh, b,
                                     gates.all, gates.bias, weights.hidden)
        return list(zip(hs, cs))

    def fast_sequence(self, weights: "FastCells", a: torch.Tensor, n: int,
                      state: Optional[FastState] = None) -> Tuple[torch.Tensor, FastState]:
        """:meth:`fast_step` over ``n`` blocks, layer by layer: a layer's input part of the
        gates, ``W_ih x + b``, is one product for all ``n`` blocks (it does not depend on the
        recurrence), so each block's step is only ``W_hh h`` and the cell.  From the zero
        state (``state=None``) the first block's ``W_hh h`` and ``f c`` vanish and are skipped."""
        B = a.shape[1] // n
        if B == 1 and state is None and n > 1 and len(weights.cells) > 1:
            return self._wavefront(weights, a, n)
        x = torch.tanh(a)  # D x (n B)
        gates = weights.gates(B)
        new: FastState = []
        last = len(weights.cells) - 1
        for layer, (w_ih, w_hh, b) in enumerate(weights.cells):
            pre = torch.addmm(b, w_ih, x)  # 4H x (n B): every block's input gates
            hs = []
            for i, block in enumerate(pre.tensor_split(n, dim=1)):  # 4H x B each
                if state is None and i == 0:
                    gates.all.copy_(block)
                    h, c = gates.cell(None)
                else:
                    torch.addmm(block, w_hh, h if i else state[layer][0], out=gates.all)
                    h, c = gates.cell(c if i else state[layer][1])
                hs.append(h)
            new.append((h, c))
            if layer < last:
                x = torch.cat(hs, dim=1)  # H x (n B): the next layer's input
        return h, new

    def _wavefront(self, weights: "FastCells", a: torch.Tensor, n: int) -> Tuple[torch.Tensor, FastState]:
        """:meth:`fast_sequence` of one history (``a: D x n``, ``B = 1``, from the zero state)
        as a wavefront: at step ``s`` layer ``l`` runs block ``s - l``, so the layers' cell
        updates of a step are one set of operations on their stacked gates (``n + layers - 1``
        sets instead of ``n layers``; the MPC encodes its history this way every decision).
        The same function; layer ``l > 0``'s input part is one product per block.  The
        returned state is views of the :class:`WaveBuffer`, valid until the next call."""
        cells = weights.cells
        nl = len(cells)
        buf = weights.wave()
        ext = native.extension()
        if ext is not None:  # the same operations in C++ (pipeline.models.native)
            ext.lstm_wavefront(a, n, *weights.by_kind, buf.gates, buf.c, buf.h, weights.hidden)
            return buf.layer_h[nl - 1], [(buf.layer_h[layer], buf.layer_c[layer]) for layer in range(nl)]
        w_ih0, w_hh0, b0 = cells[0]
        blocks = torch.addmm(b0, w_ih0, torch.tanh(a)).tensor_split(n, dim=1)  # layer 0's input gates, 4H x 1 each
        G, Hs, Cs = buf.layer_gates, buf.layer_h, buf.layer_c
        buf.c.zero_()  # the zero state: f c vanishes in every layer's first update
        for s in range(n + nl - 1):
            lo, hi = max(0, s - n + 1), min(s, nl - 1)  # the layers running at this step
            for layer in range(lo, hi + 1):
                i = s - layer  # its block
                if layer == 0:
                    if i:
                        torch.addmm(blocks[i], w_hh0, Hs[0], out=G[0])
                    else:
                        G[0].copy_(blocks[0])
                else:  # the layer below's output of block i, from the previous step
                    w_ih, w_hh, b = cells[layer]
                    torch.addmm(b, w_ih, Hs[layer - 1], out=G[layer])
                    if i:
                        G[layer].addmm_(w_hh, Hs[layer])
            sig, g_i, g_f, g_o, g_g, c, h = buf.ranges[lo, hi]
            sig.sigmoid_()
            g_g.tanh_()
            c.mul_(g_f).addcmul_(g_i, g_g)
            torch.tanh(c, out=h).mul_(g_o)
        return Hs[nl - 1], [(Hs[layer], Cs[layer]) for layer in range(nl)]

    def sizes(self) -> Dict[str, Any]:
        return {"hidden_size": self.hidden_size, "num_layers": self.num_layers, "pairing": self.pairing}

    def param_groups(self) -> Dict[str, List[nn.Parameter]]:
        return {
            "encoder": list(self.input_layer.parameters()),
            "transition": list(self.lstm.parameters()),
            "decoder": list(self.output_layer.parameters()),
        }


class GateBuffer:
    """The pre-activation gates ``4H x K`` (rows (i, f, o, g)) of one cell update, written
    in place by the caller (``all``), and views of its parts made once: the cell update
    then costs no slicing."""

    def __init__(self, hidden: int, batch: int, biases: List[torch.Tensor]) -> None:
        self.all = torch.empty(4 * hidden, batch, dtype=biases[0].dtype)  # 4H x K
        # each layer's bias broadcast to the K columns once (addmm then copies it, no broadcast)
        self.bias = [b.expand(4 * hidden, batch).contiguous() for b in biases]  # 4H x K each
        self.sigmoid = self.all[: 3 * hidden]  # 3H x K: i, f, o
        self.i, self.f, self.o, self.g = self.all.tensor_split(4)  # H x K each

    def cell(self, c: Optional[torch.Tensor], out: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """The cell update from the gates in :attr:`all` and the cell state ``c: H x K``
        (or ``H x 1``; ``None``: zero) -> ``(h, c)``, each a new ``H x K`` tensor (``h``
        written into ``out`` when given)."""
        self.sigmoid.sigmoid_()
        g = self.g.tanh_()
        c = torch.mul(self.i, g) if c is None else torch.mul(self.f, c).addcmul_(self.i, g)
        return torch.tanh(c, out=out).mul_(self.o), c


class WaveBuffer:
    """:meth:`LSTMDynamics._wavefront`'s stacked per-layer gates ``layers x 4H x 1`` (rows
    (i, f, o, g)), cell states and outputs ``layers x H x 1``, with the views of every
    contiguous range of layers made once: ``ranges[lo, hi]`` = (the sigmoid rows, i, f, o,
    g, c, h) of layers ``lo..hi``."""

    def __init__(self, hidden: int, layers: int, dtype: torch.dtype) -> None:
        self.gates = torch.empty(layers, 4 * hidden, 1, dtype=dtype)
        self.c = torch.empty(layers, hidden, 1, dtype=dtype)
        self.h = torch.empty(layers, hidden, 1, dtype=dtype)
        self.layer_gates = list(self.gates.unbind(0))  # 4H x 1 each
        self.layer_c, self.layer_h = list(self.c.unbind(0)), list(self.h.unbind(0))  # H x 1 each
        n = hidden
        self.ranges: Dict[Tuple[int, int], Tuple[torch.Tensor, ...]] = {}
        for lo in range(layers):
            for hi in range(lo, layers):
                g = self.gates[lo : hi + 1]
                self.ranges[lo, hi] = (g[:, : 3 * n], g[:, :n], g[:, n : 2 * n], g[:, 2 * n : 3 * n], g[:, 3 * n :],
                                       self.c[lo : hi + 1], self.h[lo : hi + 1])


class FastCells:
    """:meth:`LSTMDynamics.fast_weights`: the reordered cell weights ``cells`` (per layer
    ``(W_ih, W_hh, b)``) and one :class:`GateBuffer` per batch width (and grad mode: a
    buffer made under ``torch.inference_mode()`` cannot be written outside it), reused by
    every cell update of every layer (each update reads its gates before the next writes)."""

    def __init__(self, cells: List[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]], hidden: int) -> None:
        self.cells = cells
        self.hidden = hidden
        # the same weights grouped by kind, (W_ih per layer, W_hh per layer, b per layer): the C++ loops' arguments
        self.by_kind: Tuple[List[torch.Tensor], ...] = tuple(list(t) for t in zip(*cells))
        self._buffers: Dict[Tuple[int, bool], GateBuffer] = {}
        self._waves: Dict[bool, WaveBuffer] = {}

    def wave(self) -> WaveBuffer:
        """The :class:`WaveBuffer` of the current grad mode."""
        key = torch.is_inference_mode_enabled()
        buf = self._waves.get(key)
        if buf is None:
            buf = self._waves[key] = WaveBuffer(self.hidden, len(self.cells), self.cells[0][0].dtype)
        return buf

    def gates(self, batch: int) -> GateBuffer:
        key = (batch, torch.is_inference_mode_enabled())
        buf = self._buffers.get(key)
        if buf is None:
            if len(self._buffers) >= 16:  # validation's last, smaller batches: keep it bounded
                self._buffers.clear()
            buf = self._buffers[key] = GateBuffer(self.hidden, batch, [b for _, _, b in self.cells])
        return buf
