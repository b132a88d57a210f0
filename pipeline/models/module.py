"""The LightningModule: the recursive multi-step loss over :func:`rollout`, for the seeds of
one variant at once (a :class:`~pipeline.models.ensemble.SeedEnsemble` of ``E`` members).

Loss: MSE between the rolled-out ``Δp̂`` and the measured ``Δp`` of the first ``horizon``
future blocks, in normalized units, per member; the optimized loss is the members' sum, so
each member gets the gradient of its own loss.  ``horizon`` is set each epoch by the
:class:`~pipeline.models.curriculum.Curriculum` callback.  Validation rolls out to
``max_horizon`` (``train.horizon``) once and reports both the loss at the current horizon
(``val_loss``) and at ``max_horizon`` (``val_loss_h``, comparable across epochs: monitor it
for pruning/early stopping).  ``train_loss``, ``horizon`` and ``lr`` are logged per epoch,
with ``step`` (the epoch's last optimizer step) and ``epoch`` as the loggers' axis.

Metric names: one member logs ``train_loss``, ``val_loss``, ``val_loss_h``; with several, each
is prefixed by its seed (``seed3/val_loss``) and :class:`~pipeline.models.train.SeedLogger`
routes it to that seed's DVCLive directory.  ``horizon`` and ``lr`` are shared.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import lightning.pytorch as pl
import torch
from lightning.pytorch.core.optimizer import LightningOptimizer

from pipeline.data.blocks import FEATURES
from pipeline.models.base import BlockDynamics
from pipeline.models.ensemble import SeedEnsemble
from pipeline.models.optimizer import Adam
from pipeline.models.rollout import rollout

Batch = Tuple[torch.Tensor, ...]  # (history, future, class index[, prior])


def multistep_loss(model: BlockDynamics, history: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """MSE of ``rollout`` over all blocks of ``future`` (``B x H x M x 9``), normalized units."""
    pred = rollout(model, history, future[..., FEATURES["f_r"]])
    return torch.mean((pred - future[..., FEATURES["dp"]]) ** 2)


def member_losses(ensemble: SeedEnsemble, history: torch.Tensor, future: torch.Tensor,
                  prior: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Each member's :func:`multistep_loss` on its own batch: ``E x B x L x M x 9`` history,
    ``E x B x H x M x 9`` future (``prior``: precomputed ``E x B x H' x M x 3``) -> ``E``
    (:meth:`SeedEnsemble.losses`)."""
    return ensemble.losses(history, future, prior)


class DynamicsModule(pl.LightningModule):
    """Trains the members of a :class:`SeedEnsemble` with Adam on the recursive multi-step loss."""

    def __init__(self, model: SeedEnsemble, lr: float, weight_decay: float, max_horizon: int,
                 seeds: Optional[Sequence[int]] = None) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.model = model
        self.seeds = list(seeds) if seeds is not None else list(range(model.size))
        if len(self.seeds) != model.size:
            raise ValueError(f"DynamicsModule: {model.size} members but seeds {self.seeds}")
        self.lr, self.weight_decay = lr, weight_decay
        self.max_horizon = max_horizon
        self.horizon = max_horizon  # the Curriculum callback sets it each epoch
        self._val_sums: Dict[str, torch.Tensor] = {}
        self._train_sum, self._train_n = torch.zeros(model.size), 0
        # per member, one row per finished epoch, as logged; in the checkpoint, so a resumed
        # run has the whole curve whatever a kill left in the loggers' files
        self.history: List[List[Dict[str, float]]] = [[] for _ in range(model.size)]

    def metric_name(self, name: str, e: int) -> str:
        """``name`` of member ``e``: as is for a single member, else ``seed<s>/name``."""
        return name if self.model.size == 1 else f"seed{self.seeds[e]}/{name}"

    def configure_optimizers(self) -> torch.optim.Optimizer:
        # foreach: one multi-tensor update instead of a Python loop over the parameters.  Not
        # fused=True: it does not bump the parameters' versions (the rollout's cached inference
        # weights would go stale), and its vectorized tail rounds a stacked member's entries
        # differently by their position, so the ensemble's grouping would change the files.
        # Adam: torch's, its update in one C++ loop per parameter (the same bits, optimizer.py)
        return Adam(self.model.parameters(), lr=self.lr, weight_decay=self.weight_decay, foreach=True)

    def training_step(self, batch: Batch | List[Batch], batch_idx: int) -> torch.Tensor:
        """One optimizer step per batch; a list of batches (a
        :class:`~pipeline.data.datasets.StepChunks` item) takes them in order."""
        opt = self.optimizers()
        for step_batch in (batch if isinstance(batch, list) else [batch]):
            loss = self._optimizer_step(opt, step_batch)
        return loss

    def _optimizer_step(self, opt: LightningOptimizer, batch: Batch) -> torch.Tensor:
        history, future = batch[0], batch[1]
        prior = batch[3] if len(batch) > 3 else None  # AnnotatedWindows: the window_prior rows
        if history.dim() == 4:  # a single member's B x ... batch
            history, future = history.unsqueeze(0), future.unsqueeze(0)
            prior = prior.unsqueeze(0) if prior is not None else None
        # manual optimization: the same zero_grad / backward / step as Lightning's automatic
        # loop, without its closure and hook machinery (a third of a step at these sizes)
        opt.zero_grad()
        # the gradients of the members' summed loss without autograd's engine (the fused
        # rollout's backward called directly; the same numbers)
        losses = self.model.backward_losses(history, future[:, :, : self.horizon], prior)
        opt.step()
        # accumulated by hand: a per-step self.log costs ~1.7 ms, a third of a step
        self._train_sum += losses * history.shape[1]
        self._train_n += history.shape[1]
        return losses.sum()

    def on_train_epoch_start(self) -> None:
        self._train_sum, self._train_n = torch.zeros(self.model.size), 0
        self.log("horizon", float(self.horizon), on_step=False, on_epoch=True)
        self.log("lr", self.current_lr(), on_step=False, on_epoch=True)

    def on_train_epoch_end(self) -> None:
        for e, m in enumerate(self.member_metrics()):
            self.log(self.metric_name("train_loss", e), m["train_loss"])
            self.history[e].append(self.history_row(m))
        self._log_axis()

    def history_row(self, metrics: Dict[str, float]) -> Dict[str, float]:
        """The epoch's row of :attr:`history`: ``step``, ``epoch`` and the member's metrics with
        the values the loggers get (``self.log`` stores a float32 tensor)."""
        logged = {k: float(torch.tensor(float(v), dtype=torch.float32)) for k, v in metrics.items()}
        return {"step": int(self.trainer.global_step - 1), "epoch": int(self.current_epoch),
                **logged, "horizon": int(metrics["horizon"])}

    def on_save_checkpoint(self, checkpoint: Dict[str, object]) -> None:
        checkpoint["history"] = self.history

    def on_load_checkpoint(self, checkpoint: Dict[str, object]) -> None:
        self.history = [list(rows) for rows in checkpoint["history"]]

    def _log_axis(self) -> None:
        """The loggers' x axis: ``step`` = the epoch's last optimizer step (0-based; Lightning
        uses a logged ``step`` as the logger's step instead of its count of batches, which are
        several optimizer steps each with StepChunks), and ``epoch``."""
        self.log("step", float(self.trainer.global_step - 1))
        self.log("epoch", float(self.current_epoch))

    def on_validation_epoch_start(self) -> None:
        E = self.model.size
        self._val_sums = {"n": torch.zeros(()), "cur": torch.zeros(E), "max": torch.zeros(E)}
        self._val_members = self.model.members()

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        history, future = batch[0], batch[1]
        prior = batch[3] if len(batch) > 3 else None  # AnnotatedWindows: the window_prior rows
        s = self._val_sums
        s["n"] += len(history)
        for e, member in enumerate(self._val_members):
            pred = rollout(member, history, future[..., FEATURES["f_r"]], prior)
            # per-window mean over its M x 3 entries of each block: B x H
            err = ((pred - future[..., FEATURES["dp"]]) ** 2).mean(dim=(-1, -2))
            s["cur"][e] += err[:, : self.horizon].mean(dim=1).sum()
            s["max"][e] += err[:, : self.max_horizon].mean(dim=1).sum()

    def on_validation_epoch_end(self) -> None:
        for e, m in enumerate(self.member_metrics()):
            self.log(self.metric_name("val_loss", e), m["val_loss"])
            self.log(self.metric_name("val_loss_h", e), m["val_loss_h"])
        self._log_axis()

    def current_lr(self) -> float:
        return float(self.optimizers(use_pl_optimizer=False).param_groups[0]["lr"])

    def member_metrics(self) -> List[Dict[str, float]]:
        """Per member: the current epoch's ``train_loss`` (mean over its windows so far), the
        last validation's ``val_loss`` / ``val_loss_h``, ``horizon`` and ``lr`` (exact floats)."""
        nan = float("nan")
        s = self._val_sums
        val_n = float(s["n"]) if s else 0.0
        lr = self.current_lr()
        return [{
            "train_loss": float(self._train_sum[e]) / self._train_n if self._train_n else nan,
            "val_loss": float(s["cur"][e]) / val_n if val_n else nan,
            "val_loss_h": float(s["max"][e]) / val_n if val_n else nan,
            "horizon": int(self.horizon),
            "lr": lr,
        } for e in range(self.model.size)]

    def epoch_metrics(self, member: int = 0) -> Dict[str, float]:
        """:meth:`member_metrics` of one member (the first by default)."""
        return self.member_metrics()[member]
