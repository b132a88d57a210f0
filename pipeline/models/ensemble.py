"""The seeds of one variant trained at once: ``E`` models of the same arch and sizes.

:class:`SeedEnsemble` holds one model per seed.  Each member is built exactly as a
single-seed run builds it (``seed_everything(seed)`` then the model), trains on its own
shuffle of the windows, and has its own loss; only the arithmetic is batched:

- the paper's archs (:func:`pipeline.models.fused.layout_of`): the members' weights are
  stacked into ``E x ...`` parameters and the multi-step rollout runs for all of them in one
  :class:`~pipeline.models.fused.Rollout` (one ``bmm`` per product, a hand-written
  backward).  Adam is elementwise, so one optimizer over the stacked parameters updates each
  member as its own optimizer would.  A ``next``-pairing model's inputs are re-paired into
  the paper layout first (:func:`~pipeline.models.rollout.as_paper_pairing`).
- other models: the members are kept as they are and rolled out one after the other,
  through autograd.

No arithmetic mixes the members, so a member's result is the same in any ensemble, of any
size (``tests/test_ensemble.py``): how the seeds are grouped into processes does not change
the files.  That needs one more rule: MKL's ``sgemm`` can round a product differently by
where its operands lie in memory, and member ``e``'s slice of a stacked ``E x rows x TB``
activation starts ``e rows T B`` floats in.  A batch of ``B`` windows with ``B`` a multiple
of :data:`ALIGNED_BATCH` keeps every slice on a 64-byte boundary, as a single seed's tensors
are; any other batch (an epoch's last, partial one) runs member by member.
"""

from __future__ import annotations

import copy
from typing import Dict, List, Optional, Sequence

import torch
from torch import nn

from pipeline.data.blocks import FEATURES
from pipeline.data.datasets import BlockWindows
from pipeline.models.base import BlockDynamics
from pipeline.models.fused import Rollout, layout_of, model_weights
from pipeline.models.rollout import as_paper_pairing, rollout

# windows per batch that keep each member's slice of the stacked activations 64-byte aligned
# (16 floats: the allocator's alignment); measured: an odd batch changed a member's bits
ALIGNED_BATCH = 16


class _DirectContext:
    """What :class:`Rollout`'s forward and backward use of autograd's context, for calling
    them directly."""

    def save_for_backward(self, *tensors: torch.Tensor) -> None:
        self.saved_tensors = tensors


class SeedEnsemble(nn.Module):
    """``E`` models (one per seed) of one arch and sizes; :meth:`rollout` is batched over them."""

    def __init__(self, members: Sequence[BlockDynamics]) -> None:
        super().__init__()
        if not members:
            raise ValueError("SeedEnsemble: needs at least one model")
        sizes = {(type(m), m.block_size, m.pairing, tuple(sorted(m.sizes().items()))) for m in members}
        if len(sizes) != 1:
            raise ValueError("SeedEnsemble: the models must have the same arch and sizes")
        self.size = len(members)
        buffers = [dict(m.named_buffers()) for m in members]
        if any(b.keys() != buffers[0].keys() or any(not torch.equal(b[k], buffers[0][k]) for k in b)
               for b in buffers[1:]):
            # the fused rollout computes a prior once, with the first member's buffers
            raise ValueError("SeedEnsemble: the models' buffers (e.g. the training statistics) differ")
        self.layout = layout_of(members[0])
        self.fused = self.layout is not None
        if self.fused:
            # the members stay as templates (their structure, buffers, prior), not as parameters
            self._templates: List[BlockDynamics] = list(members)
            self.weights = nn.ParameterList(
                nn.Parameter(torch.stack([w.detach() for w in ws])) for ws in zip(*(model_weights(m) for m in members))
            )
            self._stacked_of = {id(w): self.weights[i] for i, w in enumerate(model_weights(members[0]))}
        else:
            self.members_ = nn.ModuleList(members)

    def rollout(self, history: torch.Tensor, future_f_r: torch.Tensor) -> torch.Tensor:
        """``history: E x B x L x M x 9``, ``future_f_r: E x B x H x M x 3`` (normalized, member
        ``e`` on its own batch) -> ``E x B x H x M x 3`` predicted ``Δp̂``."""
        if not self.fused:
            self._check(history, future_f_r)
            return torch.stack([rollout(m, history[e], future_f_r[e]) for e, m in enumerate(self.members_)])
        E, B, _, M, _ = history.shape
        preds = self._fused(history, future_f_r, None)  # E x H x 3M x B
        return preds.permute(0, 3, 1, 2).reshape(E, B, -1, M, 3)

    def losses(self, history: torch.Tensor, future: torch.Tensor, prior: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Each member's multi-step MSE on its own batch: ``history E x B x L x M x 9``,
        ``future E x B x H x M x 9`` (its ``f_r`` drives the rollout, its ``Δp`` is the target)
        -> ``E``.  ``prior``: the members' :meth:`window_prior` rows of the batch
        (``E x B x H' x M x 3``, ``H' >= H``; its first ``H`` blocks are used), else computed."""
        f_r, dp = future[..., FEATURES["f_r"]], future[..., FEATURES["dp"]]
        if not self.fused:
            return ((self.rollout(history, f_r) - dp) ** 2).mean(dim=(1, 2, 3, 4))
        E, B, H, M, _ = future.shape
        return self._fused(history, f_r, dp.reshape(E, B, H, 3 * M).permute(0, 2, 3, 1), prior)

    def backward_losses(self, history: torch.Tensor, future: torch.Tensor,
                        prior: Optional[torch.Tensor] = None) -> torch.Tensor:
        """:meth:`losses` (detached) with the gradient of their sum added to the ``.grad`` of
        every trainable parameter: ``loss.sum().backward()`` without autograd's graph and
        engine for the fused rollout (its forward and hand-written backward called directly:
        the same numbers, bit for bit, ``tests/test_ensemble.py``); through autograd otherwise."""
        if not self.fused:
            losses = self.losses(history, future, prior)
            losses.sum().backward()
            return losses.detach()
        f_r, dp = future[..., FEATURES["f_r"]], future[..., FEATURES["dp"]]
        self._check(history, f_r)
        E, B, H, M, _ = future.shape
        target = dp.reshape(E, B, H, 3 * M).permute(0, 2, 3, 1)
        with torch.no_grad():
            if self._by_member(history):
                parts = [self._fused_backward(*c) for c in self._member_copies(history, f_r, target, prior)]
                losses = torch.cat([p[0] for p in parts])
                grads = tuple(torch.cat(gs) for gs in zip(*(p[1] for p in parts)))
            else:
                losses, grads = self._fused_backward(history, f_r, target, prior, self.stacked_weights())
            for w, g in zip(self.stacked_weights(), grads):
                if w.requires_grad:  # a frozen group (the RNN's stages) gets none, as with autograd
                    w.grad = g if w.grad is None else w.grad.add_(g)
        return losses

    def window_prior(self, windows: BlockWindows, chunk: int = 4096) -> Optional[torch.Tensor]:
        """The prior of every window (``NW x H x M x 3``, the windows' full horizon), or None
        for a model without a prior (or one the fused rollout does not cover).

        The prior (``lstm_dl``'s damping law) has no parameters and depends only on the
        window: computed once here instead of every step.  It is computed window by window
        (no arithmetic mixes windows), so its rows equal those computed on any batch, and its
        first ``h`` blocks those computed at a shorter horizon ``h``
        (``tests/test_ensemble.py``)."""
        if not self.fused or not hasattr(self._templates[0], "prior"):
            return None
        f_r = FEATURES["f_r"]
        parts = []
        with torch.no_grad():
            for start in range(0, len(windows), chunk):
                history, future, _ = windows.batch(torch.arange(start, min(start + chunk, len(windows))))
                parts.append(self._templates[0].prior(history, future[..., f_r].to(history.dtype)))
        return torch.cat(parts) if parts else None

    def _check(self, history: torch.Tensor, future_f_r: torch.Tensor) -> None:
        if history.shape[0] != self.size or future_f_r.shape[0] != self.size:
            raise ValueError(f"SeedEnsemble: {self.size} members, history {tuple(history.shape)}, "
                             f"future {tuple(future_f_r.shape)}")

    @staticmethod
    def _by_member(history: torch.Tensor) -> bool:
        """Whether a batch runs member by member, each on its own aligned copies
        (:meth:`_member_copies`): several members and ``B`` not a multiple of ``ALIGNED_BATCH``."""
        return history.shape[0] > 1 and history.shape[1] % ALIGNED_BATCH != 0

    def _member_copies(self, history: torch.Tensor, future_f_r: torch.Tensor, target: Optional[torch.Tensor],
                       prior: Optional[torch.Tensor]) -> List[tuple]:
        """Per member ``e``, its inputs and weights as fresh (64-byte aligned) ``1 x ...``
        tensors, as a single seed's run has them: ``(history, future_f_r, target, prior,
        weights)``.  The weights' copies keep autograd's path to the stacked parameters."""
        def one(x: Optional[torch.Tensor], e: int) -> Optional[torch.Tensor]:
            return None if x is None else x[e:e + 1].clone()

        return [(one(history, e), one(future_f_r, e), one(target, e), one(prior, e),
                 tuple(w[e:e + 1].clone() for w in self.stacked_weights())) for e in range(history.shape[0])]

    def _fused_backward(self, history: torch.Tensor, future_f_r: torch.Tensor, target: torch.Tensor,
                        prior: Optional[torch.Tensor], weights: tuple) -> tuple:
        """The members' losses and the gradients of their sum for ``weights`` (stacked, in
        :class:`Rollout`'s order): its forward and backward called directly."""
        ctx = _DirectContext()
        losses = self._fused(history, future_f_r, target, prior, ctx, weights)
        return losses, Rollout.backward(ctx, torch.ones_like(losses))[5:]

    def _fused(self, history: torch.Tensor, future_f_r: torch.Tensor, target: Optional[torch.Tensor],
               prior: Optional[torch.Tensor] = None, ctx: Optional["_DirectContext"] = None,
               weights: Optional[tuple] = None) -> torch.Tensor:
        """The fused rollout (:class:`Rollout`) with ``weights`` (default: the stacked
        parameters); with ``ctx`` its forward is called directly (no autograd node:
        :meth:`backward_losses` calls its backward)."""
        E, B, _, M, _ = history.shape
        if weights is None:
            self._check(history, future_f_r)
            if ctx is None and self._by_member(history):
                return torch.cat([self._fused(h, f, t, p, weights=w)
                                  for h, f, t, p, w in self._member_copies(history, future_f_r, target, prior)])
            weights = self.stacked_weights()
        H = future_f_r.shape[2]
        future_f_r = future_f_r.to(history.dtype)
        if self._templates[0].pairing == "next":  # the same inputs, in the paper pairing's layout
            history, future_f_r = as_paper_pairing(history, future_f_r)
        if prior is not None:  # E x B x H' x M x 3 precomputed rows
            prior = prior[:, :, :H].reshape(E, B, H, 3 * M).permute(0, 2, 3, 1).contiguous()  # E x H x 3M x B
        elif hasattr(self._templates[0], "prior"):
            # the prior has no parameters and the members share its buffers (the training
            # statistics): one call for all members' batches
            prior = self._templates[0].prior(history.reshape(E * B, *history.shape[2:]),
                                             future_f_r.reshape(E * B, *future_f_r.shape[2:]))
            prior = prior.reshape(E, B, H, 3 * M).permute(0, 2, 3, 1)  # E x H x 3M x B
        if ctx is not None:
            return Rollout.forward(ctx, self.layout, history, future_f_r, prior, target, *weights)
        return Rollout.apply(self.layout, history, future_f_r, prior, target, *weights)

    def stacked_weights(self) -> tuple:
        """The stacked parameters in :class:`Rollout`'s order (``self.weights`` without
        ``ParameterList``'s per-item indexing, which costs more than a step's Adam call)."""
        return tuple(self.weights._parameters.values())

    def members(self) -> List[BlockDynamics]:
        """The ``E`` models with the current weights (the fused case copies them out of the
        stacked parameters into the members)."""
        if not self.fused:
            return list(self.members_)
        with torch.no_grad():
            for e, m in enumerate(self._templates):
                for w, stacked in zip(model_weights(m), self.weights):
                    w.copy_(stacked[e])
        return list(self._templates)

    def param_groups(self) -> Dict[str, List[nn.Parameter]]:
        """The members' named parameter groups (:meth:`BlockDynamics.param_groups`), each
        group's parameters of every member (stacked: the stacked parameters)."""
        if self.fused:
            return {name: [self._stacked_of[id(p)] for p in params]
                    for name, params in self._templates[0].param_groups().items()}
        groups: Dict[str, List[nn.Parameter]] = {}
        for m in self.members_:
            for name, params in m.param_groups().items():
                groups.setdefault(name, []).extend(params)
        return groups

    def member_state(self, e: int) -> Dict[str, torch.Tensor]:
        """A copy of member ``e``'s trainable state (for keeping its best epoch)."""
        if self.fused:
            return {str(i): w[e].detach().clone() for i, w in enumerate(self.weights)}
        return copy.deepcopy(self.members_[e].state_dict())

    def load_member_state(self, e: int, state: Dict[str, torch.Tensor]) -> None:
        """Restore member ``e`` from :meth:`member_state`."""
        if self.fused:
            with torch.no_grad():
                for i, w in enumerate(self.weights):
                    w[e].copy_(state[str(i)])
        else:
            self.members_[e].load_state_dict(state)
