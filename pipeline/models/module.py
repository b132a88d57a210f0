"""The LightningModule: the recursive multi-step loss over :func:`rollout`.

Loss: MSE between the rolled-out ``Δp̂`` and the measured ``Δp`` of the first ``horizon``
future blocks, in normalised units.  ``horizon`` is set each epoch by the
:class:`~pipeline.models.curriculum.Curriculum` callback.  Validation rolls out to
``max_horizon`` (``train.horizon``) once and reports both the loss at the current horizon
(``val_loss``) and at ``max_horizon`` (``val_loss_h``, comparable across epochs: monitor it
for pruning/early stopping).  ``train_loss``, ``horizon`` and ``lr`` are logged per epoch.
"""

from __future__ import annotations

from typing import Dict, Tuple

import lightning.pytorch as pl
import torch

from pipeline.data.blocks import FEATURES
from pipeline.models.base import BlockDynamics
from pipeline.models.rollout import rollout

Batch = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def multistep_loss(model: BlockDynamics, history: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """MSE of ``rollout`` over all blocks of ``future`` (``B x H x M x 9``), normalised units."""
    pred = rollout(model, history, future[..., FEATURES["f_r"]])
    return torch.mean((pred - future[..., FEATURES["dp"]]) ** 2)


class DynamicsModule(pl.LightningModule):
    """Trains a :class:`BlockDynamics` with Adam on the recursive multi-step loss."""

    def __init__(self, model: BlockDynamics, lr: float, weight_decay: float, max_horizon: int) -> None:
        super().__init__()
        self.model = model
        self.lr, self.weight_decay = lr, weight_decay
        self.max_horizon = max_horizon
        self.horizon = max_horizon  # the Curriculum callback sets it each epoch
        self._val_sums: Dict[str, torch.Tensor] = {}
        self._train_sum, self._train_n = torch.zeros(()), 0

    def configure_optimizers(self) -> torch.optim.Optimizer:
        # foreach: one multi-tensor update instead of a Python loop over the parameters (the
        # same numbers, bit for bit; ~20% of a step at these small sizes)
        return torch.optim.Adam(self.model.parameters(), lr=self.lr, weight_decay=self.weight_decay, foreach=True)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        history, future, _ = batch
        loss = multistep_loss(self.model, history, future[:, : self.horizon])
        # accumulated by hand: a per-step self.log costs ~1.7 ms, a third of a step
        self._train_sum += loss.detach() * len(history)
        self._train_n += len(history)
        return loss

    def on_train_epoch_start(self) -> None:
        self._train_sum, self._train_n = torch.zeros(()), 0
        self.log("horizon", float(self.horizon), on_step=False, on_epoch=True)
        self.log("lr", self.current_lr(), on_step=False, on_epoch=True)

    def on_train_epoch_end(self) -> None:
        self.log("train_loss", self.epoch_metrics()["train_loss"])

    def on_validation_epoch_start(self) -> None:
        self._val_sums = {"n": torch.zeros(()), "cur": torch.zeros(()), "max": torch.zeros(())}

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        history, future, _ = batch
        pred = rollout(self.model, history, future[..., FEATURES["f_r"]])
        # per-window mean over its M x 3 entries of each block: B x H
        err = ((pred - future[..., FEATURES["dp"]]) ** 2).mean(dim=(-1, -2))
        s = self._val_sums
        s["n"] += len(history)
        s["cur"] += err[:, : self.horizon].mean(dim=1).sum()
        s["max"] += err[:, : self.max_horizon].mean(dim=1).sum()

    def on_validation_epoch_end(self) -> None:
        m = self.epoch_metrics()
        self.log("val_loss", m["val_loss"])
        self.log("val_loss_h", m["val_loss_h"])

    def current_lr(self) -> float:
        return float(self.optimizers(use_pl_optimizer=False).param_groups[0]["lr"])

    def epoch_metrics(self) -> Dict[str, float]:
        """The current epoch's ``train_loss`` (mean over its windows so far), the last
        validation's ``val_loss`` / ``val_loss_h``, ``horizon`` and ``lr`` (exact floats)."""
        nan = float("nan")
        s = self._val_sums
        val_n = float(s["n"]) if s else 0.0
        return {
            "train_loss": float(self._train_sum) / self._train_n if self._train_n else nan,
            "val_loss": float(s["cur"]) / val_n if val_n else nan,
            "val_loss_h": float(s["max"]) / val_n if val_n else nan,
            "horizon": int(self.horizon),
            "lr": self.current_lr(),
        }
