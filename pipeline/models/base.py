"""The common interface of the learned block dynamics.

A model maps a sequence of block inputs ``x: B x T x 9M`` -- per block ``k`` the M steps
of ``[Δp_k, f_s_k, v_k]`` flattened step-major (``M x 9`` -> ``9M``) -- to the
normalised displacements of the next blocks ``B x T x 3M`` (``M x 3`` flattened), carrying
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

from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import nn

from pipeline.data.blocks import N_FEATURES

# Recurrent state: a tensor (nn.RNN) or a tuple of tensors (nn.LSTM), batch on dim 1.
State = Any
PAIRINGS = ("paper", "next")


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
