"""The training schedule as a Lightning Callback: horizon curriculum, learning-rate decay
at each horizon change, and (for the RNN) which parameter groups each stage trains.

A schedule is a list of :class:`Phase` rows, each ``epochs`` long.  At the start of every
training epoch (``on_train_epoch_start``, like Lightning's ``GradientAccumulationScheduler``)
the callback looks up the phase of ``trainer.current_epoch`` and sets the module's
``horizon``, the optimizer's ``lr`` / ``weight_decay`` and ``requires_grad`` of the model's
parameter groups.  It is stateless (a function of the epoch), so a resumed run gets the
same schedule.

Variants (docs/models.md):
* ``LSTM`` (``curriculum: false``): one phase at ``train.horizon`` for the total epochs
  ``epochs_per_horizon x (H - 1) + final_epochs``.
* ``LSTM-c``: horizons 1..H, ``epochs_per_horizon`` each and ``final_epochs`` at H.
* ``LSTM-lr-c``: the same with ``lr x gamma`` at each horizon change.
* ``RNN``: three DeepMPC-style stages from ``models.rnn.stages``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import lightning.pytorch as pl

from pipeline.config import ModelConfig, TrainConfig

# The RNN's three stages: (horizon, trained parameter groups); horizon None = train.horizon.
RNN_STAGES: Tuple[Tuple[Optional[int], Optional[Tuple[str, ...]]], ...] = (
    (1, ("encoder", "decoder")),  # 1: the encoding/decoding on 1-block prediction, transition frozen
    (None, ("transition", "decoder")),  # 2: the transition on the multi-step loss, encoder frozen
    (None, None),  # 3: everything end to end on the multi-step loss
)


class ScheduleError(ValueError):
    """A training schedule is invalid; the message names the phase and field."""


@dataclass(frozen=True)
class Phase:
    """``epochs`` epochs at ``horizon`` blocks with Adam ``lr`` / ``weight_decay``;
    ``train`` names the parameter groups that learn (None = all)."""

    horizon: int
    epochs: int
    lr: float
    weight_decay: float = 0.0
    train: Optional[Tuple[str, ...]] = None


def curriculum_phases(
    horizon: int, epochs_per_horizon: int, final_epochs: int, lr: float,
    weight_decay: float = 0.0, gamma: float = 1.0,
) -> List[Phase]:
    """Horizons 1..``horizon``: ``epochs_per_horizon`` each, ``final_epochs`` at the last;
    the lr is multiplied by ``gamma`` at every horizon change (1 = no decay)."""
    if not 0 < gamma <= 1:
        raise ScheduleError(f"gamma: must be in (0, 1], got {gamma}")
    return [
        Phase(h, final_epochs if h == horizon else epochs_per_horizon, lr * gamma ** (h - 1), weight_decay)
        for h in range(1, horizon + 1)
    ]


def phases_for(model: ModelConfig, train: TrainConfig) -> List[Phase]:
    """The schedule of one variant (see the module docstring)."""
    H = train.horizon
    total = train.epochs_per_horizon * (H - 1) + train.final_epochs
    if model.arch == "rnn":
        if len(model.stages) != len(RNN_STAGES):
            raise ScheduleError(f"stages: the rnn needs {len(RNN_STAGES)} stages, got {len(model.stages)}")
        return [
            Phase(H if h is None else min(h, H), s.epochs, s.lr, s.weight_decay, groups)
            for s, (h, groups) in zip(model.stages, RNN_STAGES)
            if s.epochs > 0
        ]
    if model.curriculum:
        return curriculum_phases(H, train.epochs_per_horizon, train.final_epochs, model.lr,
                                 model.weight_decay, model.gamma if model.gamma is not None else 1.0)
    return [Phase(H, total, model.lr, model.weight_decay)]


class Curriculum(pl.Callback):
    """Applies a validated list of :class:`Phase` at each training epoch's start.

    The LightningModule must have an int attribute ``horizon``; if a phase names parameter
    groups, the module's ``model`` must provide ``param_groups()`` with those names.
    """

    def __init__(self, phases: Sequence[Phase]) -> None:
        super().__init__()
        self.phases = list(phases)
        self._validate()
        self.epoch_phase = [i for i, p in enumerate(self.phases) for _ in range(p.epochs)]

    def _validate(self) -> None:
        if not self.phases:
            raise ScheduleError("schedule: no phases")
        for i, p in enumerate(self.phases):
            if not isinstance(p.epochs, int) or p.epochs < 1:
                raise ScheduleError(f"phase {i}: epochs must be an integer >= 1, got {p.epochs}")
            if not isinstance(p.horizon, int) or p.horizon < 1:
                raise ScheduleError(f"phase {i}: horizon must be an integer >= 1, got {p.horizon}")
            if not p.lr > 0:
                raise ScheduleError(f"phase {i}: lr must be > 0, got {p.lr}")
            if p.weight_decay < 0:
                raise ScheduleError(f"phase {i}: weight_decay must be >= 0, got {p.weight_decay}")
            if i and p.horizon < self.phases[i - 1].horizon:
                raise ScheduleError(
                    f"phase {i}: horizon {p.horizon} is below the previous phase's "
                    f"{self.phases[i - 1].horizon}; a curriculum only increases the horizon"
                )

    @property
    def total_epochs(self) -> int:
        return len(self.epoch_phase)

    @property
    def max_horizon(self) -> int:
        return max(p.horizon for p in self.phases)

    def phase_at(self, epoch: int) -> Phase:
        """The phase of 0-based ``epoch`` (the last phase continues past the schedule)."""
        return self.phases[self.epoch_phase[min(epoch, self.total_epochs - 1)]]

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        groups = {n for p in self.phases if p.train for n in p.train}
        if groups:
            have = set(pl_module.model.param_groups())
            if groups - have:
                raise ScheduleError(f"schedule: parameter groups {sorted(groups - have)} not in the model's {sorted(have)}")

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        phase = self.phase_at(trainer.current_epoch)
        pl_module.horizon = phase.horizon
        for opt in trainer.optimizers:
            for group in opt.param_groups:
                group["lr"] = phase.lr
                group["weight_decay"] = phase.weight_decay
        if any(p.train for p in self.phases):
            for name, params in pl_module.model.param_groups().items():
                trainable = phase.train is None or name in phase.train
                for param in params:
                    param.requires_grad_(trainable)
