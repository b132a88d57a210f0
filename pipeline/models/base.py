"""The common interface of the learned block dynamics.

A model maps a sequence of block inputs ``x: B x T x 9M`` -- per block ``k`` the M steps
of ``[Δp_k, f_s_k, v_k]`` flattened step-major (``M x 9`` -> ``9M``) -- to the
normalized displacements of the next blocks ``B x T x 3M`` (``M x 3`` flattened), carrying
a recurrent state between calls so that :func:`pipeline.models.rollout.rollout` can feed
its own predictions back one block at a time.

``pairing`` (a constructor argument, saved with the sizes) says which reference force
``v_k`` goes with block ``k`` to predict block ``k+1`` (:mod:`pipeline.models.rollout`):

- ``paper`` (default, the paper's ``p̂_{b+1} = f(X_b, v_b)``): ``v_k = f_r_k``, the reference
  force of block ``k`` itself;
- ``next``: ``v_k = f_r_{k+1}``, the reference force applied over the predicted block.  In
  tracking data ``f_r_{k+1}`` is the controller's feedback of the positions of block
  ``k+1``: a model can read the target from it.  Only meaningful on exogenous forces
  (exploration trials, the MPC).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch
from torch import nn

from pipeline.data.blocks import N_FEATURES

# Recurrent state: a tensor (nn.RNN) or a tuple of tensors (nn.LSTM), batch on dim 1.
State = Any
PAIRINGS = ("paper", "next")
# The inference fast path's state: per layer a tuple of feature-major tensors ``hidden x B``.
FastState = List[Tuple[torch.Tensor, ...]]


class BlockDynamics(nn.Module):
    """Base class: ``forward(x: B x T x 9M, state=None) -> (B x T x 3M, state)``.

    Subclasses set ``arch`` and implement :meth:`forward`, :meth:`sizes` (the constructor
    keyword arguments, saved with the weights) and :meth:`param_groups` (named parameter
    groups that a training stage may freeze, e.g. the RNN's encoder).
    """

    arch: str = ""

    def __init__(self, block_size: int, pairing: str = "paper") -> None:
        super().__init__()
        if block_size < 1:
            raise ValueError(f"block_size: must be >= 1, got {block_size}")
        if pairing not in PAIRINGS:
            raise ValueError(f"pairing: '{pairing}' is not one of {', '.join(PAIRINGS)}")
        self.block_size = block_size
        self.pairing = pairing
        self.in_features = N_FEATURES * block_size  # 9M
        self.out_features = 3 * block_size  # 3M

    def forward(self, x: torch.Tensor, state: Optional[State] = None) -> Tuple[torch.Tensor, State]:
        raise NotImplementedError

    def sizes(self) -> Dict[str, int]:
        """Constructor kwargs (besides ``block_size``) that rebuild this model."""
        raise NotImplementedError

    def param_groups(self) -> Dict[str, List[nn.Parameter]]:
        """Named groups of parameters; the default is one group ``all``."""
        return {"all": list(self.parameters())}

    @staticmethod
    def expand_state(state: State, batch: int) -> State:
        """Broadcast a batch-1 recurrent state (batch on dim 1) to ``batch`` rows.

        ``contiguous`` because ``nn.LSTM``/``nn.RNN`` require contiguous hidden states;
        the copy is ``layers x batch x hidden`` floats, negligible next to the forward pass.
        """
        if state is None:
            return None
        if isinstance(state, torch.Tensor):
            return state.expand(state.shape[0], batch, *state.shape[2:]).contiguous()
        return type(state)(BlockDynamics.expand_state(s, batch) for s in state)

    # ------------------------------------------------------------------ inference fast path
    # Optional (see pipeline.models.rollout): a model that implements these four gets the
    # rollout's no-grad fast path; the math is the model's forward, regrouped.
    def fast_layers(self) -> Optional[Tuple[nn.Linear, nn.Linear]]:
        """``(first, last)``: the linear layer on the ``9M`` block input and the linear
        layer that outputs the ``3M`` displacements, with ``forward(x) = last(core(first(x)))``;
        ``None`` when the model has no fast step (the rollout then calls :meth:`forward`)."""
        return None

    def fast_weights(self) -> Any:
        """The weights :meth:`fast_step` needs, prepared once (transposed, gates reordered);
        the rollout rebuilds them when a parameter changes."""
        raise NotImplementedError

    def fast_state(self, state: State, batch: int) -> FastState:
        """:meth:`forward`'s recurrent state (``None``: zeros of ``batch`` rows) as the
        fast step's feature-major state, per layer ``hidden x B``."""
        raise NotImplementedError

    def fast_step(self, weights: Any, a: torch.Tensor, state: FastState,
                  out: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, FastState]:
        """One block of ``core``, feature-major: ``a: D x K`` the first layer's output
        (before its activation; the step may overwrite it) -> ``(u: E x K`` the last
        layer's input, the new state).
        A state of batch 1 broadcasts against ``K``.  ``out`` (``E x K``): write ``u`` there
        (the rollout's step buffer) and return it."""
        raise NotImplementedError

    def fast_steps(self, weights: Any, held: torch.Tensor, w_fb: torch.Tensor, slots: Sequence[torch.Tensor],
                   outs: Sequence[torch.Tensor], state: FastState, start: int, stop: int, in_off: int,
                   out_off: int, first: Optional[torch.Tensor] = None) -> FastState:
        """The rollout's recursive steps ``j = start .. stop-1``: ``a_j = held + w_fb
        slots[j + in_off]`` (``D x K``; ``first``: ``a_start`` given), then :meth:`fast_step`
        with its output written into ``outs[j + out_off]`` (``E x K``) -> the last state.
        A subclass may run the loop elsewhere (the LSTM's C++ build)."""
        for j in range(start, stop):
            a = first if j == start and first is not None else torch.addmm(held, w_fb, slots[j + in_off])
            _, state = self.fast_step(weights, a, state, out=outs[j + out_off])
        return state

    def fast_sequence(self, weights: Any, a: torch.Tensor, n: int,
                      state: Optional[FastState] = None) -> Tuple[torch.Tensor, FastState]:
        """:meth:`fast_step` over ``n`` blocks in order: ``a: D x (n B)`` block-major (block
        ``i``'s ``B`` columns at ``i B``), from ``state`` (``None``: the zero state) ->
        ``(u: E x B`` of the last block, the state after it).  A subclass may regroup it
        (one product for every block where the recurrence allows: the history's encoding)."""
        B = a.shape[1] // n
        state = self.fast_state(None, B) if state is None else state
        u = a
        for i in range(n):
            u, state = self.fast_step(weights, a[:, i * B : (i + 1) * B], state)
        return u, state


def linear_params(layers: Sequence[nn.Linear]) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """``(W: out x in, b: out x 1)`` of each layer, detached, for feature-major ``addmm(b, W, x)``."""
    return [(lin.weight.detach(), lin.bias.detach().unsqueeze(1)) for lin in layers]
