"""Early stopping on validation, as a Lightning callback: keep the best final-horizon epoch.

Training runs its whole schedule (so the curriculum, resuming and the epoch count stay as
they are), but the weights saved at the end are those of the epoch with the lowest
``val_loss_h`` (the validation loss at ``train.horizon``) among the epochs trained at the
schedule's final horizon -- an earlier horizon's epochs are not comparable candidates.  This
is early stopping's model selection without cutting the run short.  The best weights are
part of the callback's checkpoint state, so a resumed run selects the same epoch.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

import lightning.pytorch as pl

from pipeline.config import Params
from pipeline.models.curriculum import Curriculum


class BestValidation(pl.Callback):
    """Restore, at the end of training, each member's weights of its best final-horizon
    ``val_loss_h`` (the members of a :class:`~pipeline.models.ensemble.SeedEnsemble` choose
    their epochs independently, as separate runs would)."""

    def __init__(self, curriculum: Curriculum) -> None:
        super().__init__()
        self.curriculum = curriculum
        self.best_loss: List[float] = []
        self.best_epoch: List[int] = []
        self.best_state: List[Optional[Dict[str, Any]]] = []

    @property
    def state_key(self) -> str:
        return "BestValidation"

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # validation runs before the training epoch ends (check_val_every_n_epoch = 1)
        epoch = trainer.current_epoch
        if self.curriculum.phase_at(epoch).horizon != self.curriculum.max_horizon:
            return
        metrics = pl_module.member_metrics()
        if not self.best_loss:
            self.best_loss, self.best_epoch = [float("inf")] * len(metrics), [-1] * len(metrics)
            self.best_state = [None] * len(metrics)
        for e, m in enumerate(metrics):
            loss = m["val_loss_h"]
            if loss == loss and loss < self.best_loss[e]:  # not NaN
                self.best_loss[e], self.best_epoch[e] = float(loss), epoch
                self.best_state[e] = pl_module.model.member_state(e)

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        for e, state in enumerate(self.best_state):
            if state is not None:
                pl_module.model.load_member_state(e, state)

    def state_dict(self) -> Dict[str, Any]:
        return {"best_loss": self.best_loss, "best_epoch": self.best_epoch, "best_state": self.best_state}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.best_loss = list(state["best_loss"])
        self.best_epoch = list(state["best_epoch"])
        self.best_state = list(state["best_state"])


def early_stopping_callbacks(params: Params, curriculum: Curriculum) -> List[pl.Callback]:
    """``[BestValidation]`` when ``train.early_stopping`` is on, else nothing."""
    return [BestValidation(curriculum)] if params.train.early_stopping else []
