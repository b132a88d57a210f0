"""The curriculum Callback: horizon and learning rate epoch by epoch, validation, and the
variants' schedules from params."""

import dataclasses

import lightning.pytorch as pl
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.models.curriculum import Curriculum, Phase, ScheduleError, curriculum_phases, phases_for

# Lightning 2.6 itself triggers a torch deprecation warning inside fit
pytestmark = pytest.mark.filterwarnings("ignore:.*LeafSpec")


class Groups(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Parameter(torch.ones(1))
        self.b = torch.nn.Parameter(torch.ones(1))

    def param_groups(self):
        return {"a": [self.a], "b": [self.b]}


class Trivial(pl.LightningModule):
    """A 2-parameter module that records what the schedule set at each epoch."""

    def __init__(self) -> None:
        super().__init__()
        self.model = Groups()
        self.horizon = 0
        self.seen = []

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=123.0)

    def on_train_epoch_start(self) -> None:
        g = self.optimizers(use_pl_optimizer=False).param_groups[0]
        self.seen.append((self.horizon, g["lr"], g["weight_decay"],
                          self.model.a.requires_grad, self.model.b.requires_grad))

    def training_step(self, batch, batch_idx):
        return ((self.model.a + self.model.b) * batch[0]).pow(2).mean()


def _fit(phases, max_epochs=None):
    module = Trivial()
    cb = Curriculum(phases)
    trainer = pl.Trainer(max_epochs=max_epochs or cb.total_epochs, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, callbacks=[cb])
    trainer.fit(module, DataLoader(TensorDataset(torch.ones(4, 1)), batch_size=2))
    return module.seen


def test_curriculum_with_decay_epoch_by_epoch():
    phases = curriculum_phases(horizon=3, epochs_per_horizon=2, final_epochs=3, lr=0.1, weight_decay=0.01, gamma=0.5)
    seen = _fit(phases)
    assert [s[0] for s in seen] == [1, 1, 2, 2, 3, 3, 3]
    assert [s[1] for s in seen] == pytest.approx([0.1, 0.1, 0.05, 0.05, 0.025, 0.025, 0.025])
    assert all(s[2] == 0.01 for s in seen)


def test_stages_freeze_parameter_groups():
    phases = [Phase(1, 1, 1e-3, 0.0, ("a",)), Phase(2, 1, 2e-3, 0.1, ("b",)), Phase(2, 1, 3e-3, 0.2)]
    seen = _fit(phases)
    assert seen == [(1, 1e-3, 0.0, True, False), (2, 2e-3, 0.1, False, True), (2, 3e-3, 0.2, True, True)]


def test_unknown_group_is_an_error():
    with pytest.raises(ScheduleError, match="'c'"):
        _fit([Phase(1, 1, 1e-3, 0.0, ("c",))])


@pytest.mark.parametrize(
    "phases, match",
    [([], "no phases"), ([Phase(2, 1, 1e-3), Phase(1, 1, 1e-3)], "phase 1: horizon 1 is below"),
     ([Phase(1, 0, 1e-3)], "phase 0: epochs"), ([Phase(0, 1, 1e-3)], "phase 0: horizon"),
     ([Phase(1, 1, 0.0)], "phase 0: lr"), ([Phase(1, 1, 1e-3, -1.0)], "weight_decay")],
)
def test_bad_schedules_raise_at_construction(phases, match):
    with pytest.raises(ScheduleError, match=match):
        Curriculum(phases)


@pytest.mark.parametrize("gamma", [0.0, 1.5, -0.5])
def test_bad_gamma(gamma):
    with pytest.raises(ScheduleError, match="gamma"):
        curriculum_phases(3, 1, 1, 1e-3, gamma=gamma)


def test_variant_schedules_from_params():
    p = load_params(PROJECT_ROOT)  # the paper's schedule: 10 epochs per horizon, 20 at H = 5
    tc = p.train
    lstm, lstm_c, lstm_lr_c = (Curriculum(phases_for(p.models[n], tc)) for n in ("lstm", "lstm_c", "lstm_lr_c"))
    assert lstm.total_epochs == lstm_c.total_epochs == lstm_lr_c.total_epochs == 60
    assert {lstm.phase_at(e).horizon for e in range(60)} == {5}
    assert [lstm_c.phase_at(e).horizon for e in (0, 9, 10, 39, 40, 59)] == [1, 1, 2, 4, 5, 5]
    assert {lstm_c.phase_at(e).lr for e in range(60)} == {p.models["lstm_c"].lr}
    lr0, g = p.models["lstm_lr_c"].lr, p.models["lstm_lr_c"].gamma
    assert [lstm_lr_c.phase_at(e).lr for e in (0, 10, 20, 30, 40, 59)] == pytest.approx(
        [lr0, lr0 * g, lr0 * g ** 2, lr0 * g ** 3, lr0 * g ** 4, lr0 * g ** 4])
    paper = load_params(PROJECT_ROOT, profiles=["paper"])  # the paper's row: halved at each horizon change
    paper_lr_c = Curriculum(phases_for(paper.models["lstm_lr_c"], paper.train))
    assert [paper_lr_c.phase_at(e).lr for e in (0, 10, 20, 30, 40, 59)] == pytest.approx(
        [1e-4, 5e-5, 2.5e-5, 1.25e-5, 6.25e-6, 6.25e-6])
    rnn = Curriculum(phases_for(p.models["rnn"], tc))
    assert rnn.total_epochs == 60
    assert [(ph.horizon, ph.train) for ph in rnn.phases] == [
        (1, ("encoder", "decoder")), (5, ("transition", "decoder")), (5, None)]
    assert rnn.phases[2].weight_decay == 3e-4
    bad = dataclasses.replace(p.models["rnn"], stages=p.models["rnn"].stages[:2])
    with pytest.raises(ScheduleError, match="stages"):
        phases_for(bad, tc)


def test_params_reject_bad_rnn_stages():
    from pipeline.config import ParamsError

    with pytest.raises(ParamsError, match="models.rnn.stages: an rnn needs its 3 training stages"):
        load_params(PROJECT_ROOT, overrides=["models.rnn.stages=[]"])
    from omegaconf import OmegaConf

    from pipeline.config import params_from_layers

    zero = {"models": {"rnn": {"stages": [{"lr": 1e-4, "weight_decay": 0.0, "epochs": 0}] * 3}}}
    with pytest.raises(ParamsError, match="models.rnn.stages: every stage has 0 epochs"):
        params_from_layers([OmegaConf.load(PROJECT_ROOT / "params.yaml"), zero])
