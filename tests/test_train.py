"""train_variant: outputs, determinism, resume from the cache checkpoint, learning, and the
``train`` stage script."""

import csv
import json
import os
import subprocess
import sys

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from conftest import make_blocks_dir
from pipeline.config import PROJECT_ROOT, load_params, write_profiled_params
from pipeline.models import list_seeds, load_model, rollout
from pipeline.models.train import CURVE_COLUMNS, TrainingInterrupted, read_curve, train_seeds, train_variant
from pipeline.data.datasets import BlockWindows


@pytest.fixture
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])  # horizon 2: 2 epochs per variant


class StopAfter(pl.Callback):
    def __init__(self, epochs: int) -> None:
        self.epochs = epochs

    def on_train_epoch_end(self, trainer, pl_module):
        if trainer.current_epoch + 1 >= self.epochs:
            trainer.should_stop = True


class Kill(pl.Callback):
    """A hard interruption (like a killed process) at the start of epoch ``epoch``: Lightning
    saves nothing on an exception, so only the per-epoch checkpoint can survive."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch == self.epoch:
            raise RuntimeError("killed")


def _curve(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_outputs_and_determinism(tmp_path, blocks_dir, params):
    a = train_variant(params, "lstm_lr_c", blocks_dir, tmp_path / "a", seed=0, cache_dir=tmp_path / "cache")
    b = train_variant(params, "lstm_lr_c", blocks_dir, tmp_path / "b", seed=0, cache_dir=tmp_path / "cache")
    assert a["curve"] == b["curve"] and a["val_loss"] == b["val_loss"]
    c = train_variant(params, "lstm_lr_c", blocks_dir, tmp_path / "c", seed=1, cache_dir=tmp_path / "cache")
    assert c["val_loss"] != a["val_loss"]
    rows = _curve(tmp_path / "a" / "curve.csv")
    assert tuple(rows[0]) == CURVE_COLUMNS
    assert [int(r["horizon"]) for r in rows] == [1, 2]
    lr, gamma = params.models["lstm_lr_c"].lr, params.models["lstm_lr_c"].gamma
    assert [float(r["lr"]) for r in rows] == pytest.approx([lr, lr * gamma], rel=1e-6)  # float32 as logged
    assert a["epochs"] == 2 and a["val_loss"] == pytest.approx(float(rows[-1]["val_loss_h"]))
    model, info = load_model(tmp_path / "a")
    assert (info["name"], info["label"], info["seed"], info["arch"], info["history_blocks"]) == (
        "lstm_lr_c", "LSTM-lr-c", 0, "lstm", params.preprocess.history_blocks)
    # the saved model reproduces the reported validation loss at train.horizon
    val = BlockWindows(blocks_dir / "val.npz", params.preprocess.history_blocks, params.train.horizon)
    h, f, _ = val[list(range(len(val)))]
    with torch.inference_mode():
        mse = ((rollout(model, h, f[..., 6:9]) - f[..., :3]) ** 2).mean()
    assert float(mse) == pytest.approx(a["val_loss"], rel=1e-4)
    assert not list((tmp_path / "cache").rglob("*.ckpt"))  # finished runs clean their checkpoint


def test_resume_matches_uninterrupted(tmp_path, blocks_dir, params):
    cache = tmp_path / "cache"
    full = train_variant(params, "rnn", blocks_dir, tmp_path / "full", seed=0, cache_dir=cache)
    with pytest.raises(RuntimeError, match="killed"):
        train_variant(params, "rnn", blocks_dir, tmp_path / "part", seed=0, callbacks=[Kill(2)], cache_dir=cache)
    assert len(list(cache.rglob("last.ckpt"))) == 1 and not (tmp_path / "part" / "model.pt").exists()
    assert torch.load(next(cache.rglob("last.ckpt")), weights_only=False)["epoch"] == 1  # epochs 0, 1 done
    resumed = train_variant(params, "rnn", blocks_dir, tmp_path / "part", seed=0, cache_dir=cache)
    assert resumed["resumed"] and not full["resumed"]
    assert resumed["curve"] == full["curve"]
    a, _ = load_model(tmp_path / "full")
    b, _ = load_model(tmp_path / "part")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(va, vb, msg=k)


@pytest.mark.parametrize("metric", ["val_loss", "train_loss"])
def test_kill_between_an_epochs_log_writes_resumes_whole(tmp_path, blocks_dir, params, monkeypatch, metric):
    """A SIGKILL lands between the files of one epoch: validation's metrics are written when it
    ends, the training loss after the epoch's checkpoint.  Killed while epoch 1's ``metric``
    is being logged, the resumed run still gives the uninterrupted run's curve, model and
    DVCLive directory, with one row per epoch (they come from the checkpoint's history)."""
    from pipeline.models.train import EpochLogger

    cache = tmp_path / "cache"
    full = train_variant(params, "rnn", blocks_dir, tmp_path / "full", seed=0, live_dir=tmp_path / "full_live",
                         cache_dir=cache)
    log_metrics = EpochLogger.log_metrics

    def killed(self, metrics, step=None):
        if metric in metrics and int(metrics["epoch"]) == 1:
            raise RuntimeError("killed")
        log_metrics(self, metrics, step)

    monkeypatch.setattr(EpochLogger, "log_metrics", killed)
    with pytest.raises(RuntimeError, match="killed"):
        train_variant(params, "rnn", blocks_dir, tmp_path / "part", seed=0, live_dir=tmp_path / "part_live",
                      cache_dir=cache)
    monkeypatch.setattr(EpochLogger, "log_metrics", log_metrics)
    # the epoch-1 checkpoint exists only once its training loss is known (the kill at val_loss
    # resumes from epoch 0's)
    done = torch.load(next(cache.rglob("last.ckpt")), weights_only=False)["epoch"]
    assert done == {"val_loss": 0, "train_loss": 1}[metric]
    resumed = train_variant(params, "rnn", blocks_dir, tmp_path / "part", seed=0, live_dir=tmp_path / "part_live",
                            cache_dir=cache)
    assert resumed["resumed"] and resumed["curve"] == full["curve"]
    assert [r["epoch"] for r in read_curve(tmp_path / "part_live")] == list(range(full["epochs"]))
    assert _digest(tmp_path / "part_live") == _digest(tmp_path / "full_live")
    for name in ("model.pt", "curve.csv"):
        assert (tmp_path / "part" / name).read_bytes() == (tmp_path / "full" / name).read_bytes()


@pytest.mark.parametrize("damage", ["torn", "no history"])
def test_a_checkpoint_it_cannot_resume_is_trained_over(tmp_path, blocks_dir, params, capsys, damage):
    """A torn ``last.ckpt`` or one of an older version (no per-epoch history) is not resumed:
    the run says so and trains from epoch 0, to the uninterrupted run's files."""
    cache = tmp_path / "cache"
    full = train_variant(params, "rnn", blocks_dir, tmp_path / "full", seed=0, cache_dir=cache)
    with pytest.raises(RuntimeError, match="killed"):
        train_variant(params, "rnn", blocks_dir, tmp_path / "part", seed=0, callbacks=[Kill(2)], cache_dir=cache)
    last = next(cache.rglob("last.ckpt"))
    if damage == "torn":
        last.write_bytes(last.read_bytes()[:1000])
    else:
        ckpt = torch.load(last, weights_only=False)
        del ckpt["history"]
        torch.save(ckpt, last)
    capsys.readouterr()
    again = train_variant(params, "rnn", blocks_dir, tmp_path / "part", seed=0, cache_dir=cache)
    assert not again["resumed"] and again["curve"] == full["curve"]
    assert "cannot resume" in capsys.readouterr().err
    assert (tmp_path / "part" / "model.pt").read_bytes() == (tmp_path / "full" / "model.pt").read_bytes()


def test_ensemble_resume_matches_uninterrupted(tmp_path, blocks_dir, params):
    """Two seeds trained together, killed mid-run and resumed: the same files as one run."""
    from pipeline.models.train import train_group

    cache = tmp_path / "cache"

    def dirs(tag):
        return ({s: tmp_path / tag / f"m{s}" for s in (3, 1)}, {s: tmp_path / tag / f"live{s}" for s in (3, 1)})

    full = train_group(params, "lstm_dl", blocks_dir, *dirs("full"), cache_dir=cache)
    with pytest.raises(RuntimeError, match="killed"):
        train_group(params, "lstm_dl", blocks_dir, *dirs("part"), callbacks=[Kill(1)], cache_dir=cache)
    resumed = train_group(params, "lstm_dl", blocks_dir, *dirs("part"), cache_dir=cache)
    assert all(resumed[s]["resumed"] for s in (3, 1)) and list(resumed) == [3, 1]
    for s in (3, 1):
        assert resumed[s]["curve"] == full[s]["curve"]
        for name in ("model.pt", "curve.csv"):
            assert (tmp_path / "part" / f"m{s}" / name).read_bytes() == (tmp_path / "full" / f"m{s}" / name).read_bytes()
        assert read_curve(tmp_path / "part" / f"live{s}") == read_curve(tmp_path / "full" / f"live{s}")
    assert full[3]["curve"] != full[1]["curve"]  # two different members
    # the prior's velocity lag: one number for the data set, the same in every member and run
    lags = {full[s]["velocity_lag"] for s in (3, 1)} | {resumed[s]["velocity_lag"] for s in (3, 1)}
    assert len(lags) == 1 and 0.0 <= lags.pop() <= 0.95
    model, info = load_model(tmp_path / "full" / "m3")
    assert float(model.lag) == info["metrics"]["velocity_lag"] == full[3]["velocity_lag"]


def test_early_stop_keeps_the_checkpoint(tmp_path, blocks_dir, params):
    cache = tmp_path / "cache"
    with pytest.raises(TrainingInterrupted, match="epoch 1 of 3"):
        train_variant(params, "rnn", blocks_dir, tmp_path / "m", seed=0, callbacks=[StopAfter(1)], cache_dir=cache)
    assert len(list(cache.rglob("last.ckpt"))) == 1 and not (tmp_path / "m" / "model.pt").exists()
    assert train_variant(params, "rnn", blocks_dir, tmp_path / "m", seed=0, cache_dir=cache)["resumed"]


def test_changed_params_do_not_resume(tmp_path, blocks_dir, params):
    cache = tmp_path / "cache"
    with pytest.raises(TrainingInterrupted):
        train_variant(params, "lstm", blocks_dir, tmp_path / "m", seed=0, callbacks=[StopAfter(1)], cache_dir=cache)
    other = load_params(PROJECT_ROOT, profiles=["test"], overrides=["models.lstm.lr=0.001"])
    assert not train_variant(other, "lstm", blocks_dir, tmp_path / "m", seed=0, cache_dir=cache)["resumed"]
    assert not train_variant(params, "lstm", blocks_dir, tmp_path / "m", seed=0, cache_dir=cache,
                             resume=False)["resumed"]


def test_training_reduces_the_multistep_error(tmp_path, blocks_dir):
    p = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
        "models.lstm.lr=0.003", "train.final_epochs=8", "train.batch_size=16"])
    r = train_variant(p, "lstm", blocks_dir, tmp_path / "m", seed=0, cache_dir=tmp_path / "cache")
    curve = r["curve"]
    assert curve[-1]["train_loss"] < 0.5 * curve[0]["train_loss"], curve
    # better than predicting the mean displacement (0 in normalized units)
    val = np.load(blocks_dir / "val.npz")["blocks"]
    assert min(row["val_loss_h"] for row in curve) < 0.6 * float((val[..., :3] ** 2).mean()), curve


def test_bad_inputs_name_the_key_or_file(tmp_path, blocks_dir, params):
    with pytest.raises(KeyError, match="models.gru"):
        train_variant(params, "gru", blocks_dir, tmp_path / "m", seed=0)
    with pytest.raises(FileNotFoundError, match="train.npz"):
        train_variant(params, "lstm", tmp_path / "nothing", tmp_path / "m", seed=0)
    short = make_blocks_dir(tmp_path / "short", blocks_per_trial=4, block_size=10)
    with pytest.raises(ValueError, match="no window"):
        train_variant(params, "lstm", short, tmp_path / "m", seed=0, cache_dir=tmp_path / "cache")


def _digest(root):
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}


def test_train_seeds_layout_and_workers(tmp_path, blocks_dir):
    # 135 windows: each epoch ends on a batch of 7, the odd partial batch at which MKL once
    # rounded a member of the 2-seed ensemble differently from the same seed alone
    p = load_params(PROJECT_ROOT, profiles=["test"], overrides=["train.seeds=[2,0,1]", "train.max_train_samples=135"])
    assert p.train.batch_size == 32
    one = train_seeds(p, "lstm", blocks_dir, tmp_path / "w1" / "models", tmp_path / "w1" / "live", workers=1)
    assert list(one) == [2, 0, 1]
    assert list_seeds(tmp_path / "w1" / "models") == [0, 1, 2]
    # every seed's DVCLive dir: summary + one tsv row per epoch, the curve read back from it
    for seed in (0, 1, 2):
        live = tmp_path / "w1" / "live" / f"seed{seed}"
        summary = json.loads((live / "metrics.json").read_text())
        assert summary["val"]["loss_h"] == pytest.approx(one[seed]["val_loss"], rel=1e-6)
        assert read_curve(live) == _curve_rows(tmp_path / "w1" / "models" / f"seed{seed}" / "curve.csv")
    # two processes give the same bytes as one
    two = train_seeds(p, "lstm", blocks_dir, tmp_path / "w2" / "models", tmp_path / "w2" / "live", workers=2)
    assert {s: r["val_loss"] for s, r in two.items()} == {s: r["val_loss"] for s, r in one.items()}
    for sub in ("models", "live"):
        assert _digest(tmp_path / "w1" / sub) == _digest(tmp_path / "w2" / sub), sub
    with pytest.raises(ValueError, match="train.seeds"):
        train_seeds(load_params(PROJECT_ROOT, profiles=["test"], overrides=["train.seeds=[1,1]"]),
                    "lstm", blocks_dir, tmp_path / "x", tmp_path / "xl")


def _true_from_call(n):
    """A predicate false on its first ``n - 1`` calls, true from call ``n`` on."""
    calls = []

    def idle():
        calls.append(1)
        return len(calls) >= n
    return idle


def test_a_group_hands_seeds_to_an_idle_worker_with_the_same_files(tmp_path, blocks_dir, monkeypatch):
    """3 seeds on 2 workers: the 2-seed group splits at an epoch end once the other worker is
    idle (here: forced at the end of epoch 2 of 3, at the final horizon, so each member's best
    epoch so far moves too), and the files are those of one process training all 3 at once."""
    import pipeline.models.train as train

    p = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
        "train.seeds=[2,0,1]", "train.max_train_samples=135", "train.final_epochs=2"])
    cache = tmp_path / "cache"
    one = train_seeds(p, "lstm", blocks_dir, tmp_path / "w1" / "models", tmp_path / "w1" / "live", workers=1,
                      cache_dir=cache)
    splits = []
    real = train.hand_off
    monkeypatch.setattr(train, "hand_off", lambda *a: splits.append((list(a[1]), a[2], a[4])) or real(*a))
    monkeypatch.setattr(train, "_idle_worker", lambda running, size: _true_from_call(2))
    two = train_seeds(p, "lstm", blocks_dir, tmp_path / "w2" / "models", tmp_path / "w2" / "live", workers=2,
                      cache_dir=cache)
    assert splits == [([2, 1], [[2], [1]], 1)]  # seeds 2 and 1 (worker 0's), after epoch 2 (index 1)
    assert {s: r["val_loss"] for s, r in two.items()} == {s: r["val_loss"] for s, r in one.items()}
    for sub in ("models", "live"):
        assert _digest(tmp_path / "w1" / sub) == _digest(tmp_path / "w2" / sub), sub
    assert not any(f.is_file() for f in cache.rglob("*"))  # no checkpoint and no note left behind


def test_a_run_killed_after_a_hand_off_resumes_the_parts(tmp_path, blocks_dir):
    """A group that split is noted in its checkpoint directory: the next run resumes each part
    from its own checkpoint (not the group from epoch 0), with the same files."""
    from pipeline.models.handoff import HANDOFF_FILE, HandedOff
    from pipeline.models.train import checkpoint_dir, train_group

    p = load_params(PROJECT_ROOT, profiles=["test"], overrides=["train.seeds=[2,0,1]", "train.max_train_samples=135"])
    cache = tmp_path / "cache"
    one = train_seeds(p, "lstm", blocks_dir, tmp_path / "w1" / "models", tmp_path / "w1" / "live", workers=1,
                      cache_dir=cache)
    assert not any(f.is_file() for f in cache.rglob("*"))  # a finished run keeps no checkpoint
    group = {2: tmp_path / "x" / "seed2", 1: tmp_path / "x" / "seed1"}
    with pytest.raises(HandedOff) as raised:
        train_group(p, "lstm", blocks_dir, group, cache_dir=cache, idle=lambda: True)
    assert raised.value.parts == [[2], [1]] and raised.value.epoch == 0
    group_dir = checkpoint_dir(p, "lstm", blocks_dir, [2, 1], cache)
    assert (group_dir / HANDOFF_FILE).exists() and not list(group_dir.glob("*.ckpt"))
    for s in (2, 1):  # each part's checkpoint after epoch 1, with its live directory
        part = checkpoint_dir(p, "lstm", blocks_dir, [s], cache)
        assert torch.load(part / "last.ckpt", weights_only=False)["epoch"] == 0
        assert (part / "live" / f"seed{s}" / "metrics.json").exists()
    assert not any(d.exists() for d in group.values())  # nothing written as finished
    two = train_seeds(p, "lstm", blocks_dir, tmp_path / "w2" / "models", tmp_path / "w2" / "live", workers=2,
                      cache_dir=cache)
    assert all(r["resumed"] for s, r in two.items() if s in (2, 1))
    assert {s: r["val_loss"] for s, r in two.items()} == {s: r["val_loss"] for s, r in one.items()}
    for sub in ("models", "live"):
        assert _digest(tmp_path / "w1" / sub) == _digest(tmp_path / "w2" / sub), sub
    assert not group_dir.exists()


class FirstBatches(pl.Callback):
    """The first optimizer step's history batch of every epoch."""

    def __init__(self) -> None:
        self.seen = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if batch_idx == 0:
            self.seen.append(batch[0][0].clone())  # a StepChunks item: its first batch


def test_every_epoch_reshuffles_and_steps_per_batch_changes_nothing(tmp_path, blocks_dir):
    """Lightning's per-epoch set_epoch reaches the members' shuffles (each epoch its own
    batches, those of EpochShuffle(seed, epoch)), and grouping the optimizer steps into
    Lightning batches (train.steps_per_batch) gives the same files, the DVCLive step still
    counting optimizer steps."""
    from pipeline.data.datasets import EnsembleBatches

    runs = {}
    for k in (1, 3):
        p = load_params(PROJECT_ROOT, profiles=["test"], overrides=["train.seeds=[4]", f"train.steps_per_batch={k}"])
        first = FirstBatches()
        root = tmp_path / f"k{k}"
        train_variant(p, "lstm", blocks_dir, root / "m", seed=4, callbacks=[first], live_dir=root / "live",
                      cache_dir=tmp_path / "cache")
        runs[k] = first.seen
    windows = BlockWindows(blocks_dir / "train.npz", p.preprocess.history_blocks, p.train.horizon)
    order = EnsembleBatches(len(windows), [4], p.train.batch_size)
    expected = []
    for epoch in (0, 1):
        order.set_epoch(epoch)
        expected.append(windows.batch(next(iter(order)))[0])
    assert not torch.equal(expected[0], expected[1])
    for k, seen in runs.items():
        assert len(seen) == 2 and all(torch.equal(a, b) for a, b in zip(seen, expected)), k
    assert _digest(tmp_path / "k1") == _digest(tmp_path / "k3")
    steps_per_epoch = -(-len(windows) // p.train.batch_size)
    assert steps_per_epoch > 3  # several Lightning batches of k = 3 per epoch
    loss = (tmp_path / "k3" / "live" / "plots" / "metrics" / "train" / "loss.tsv").read_text().splitlines()
    assert [int(r.split("\t")[0]) for r in loss[1:]] == [steps_per_epoch - 1, 2 * steps_per_epoch - 1]
    assert [r["epoch"] for r in read_curve(tmp_path / "k3" / "live")] == [0, 1]


def _curve_rows(path):
    return [{k: (int(v) if k in ("epoch", "horizon") else float(v)) for k, v in row.items()} for row in _curve(path)]


@pytest.mark.slow
def test_stage_script(tmp_path):
    write_profiled_params(PROJECT_ROOT, ["test"], tmp_path / "params.yaml")
    make_blocks_dir(tmp_path / "data")
    env = dict(os.environ, PYTHONPATH=str(PROJECT_ROOT))
    proc = subprocess.run([sys.executable, str(PROJECT_ROOT / "stages" / "train.py"), "lstm_c"],
                          cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "models" / "lstm_c" / "seed0" / "model.pt").exists()
    rows = read_curve(tmp_path / "plots" / "train" / "lstm_c" / "seed0")
    assert [r["epoch"] for r in rows] == [0, 1]
    assert "val_loss" in proc.stdout and not list((tmp_path / ".cache").rglob("*.ckpt"))
