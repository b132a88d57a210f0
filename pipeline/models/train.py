"""Training one model variant for one seed with Lightning (the ``train`` stage's function).

:func:`train_variant` builds the model of ``params.models[name]``, the windows of
``blocks_dir/{train,val}.npz`` (``L = preprocess.history_blocks``, ``H = train.horizon``)
and the variant's schedule (:mod:`pipeline.models.curriculum`), and fits a
:class:`~pipeline.models.module.DynamicsModule`.

Reproducible: ``seed_everything(seed)``, ``deterministic=True``, no worker processes,
``train.num_threads`` threads, and a shuffle that depends only on (seed, epoch).
Resumable: DVC deletes a stage's outs before it runs, so the checkpoint lives outside them,
in ``<cache_dir>/<name>/seed<s>-<hash>/last.ckpt`` (hash of the variant's and the train
params, L and the data's stats.json); an interrupted run resumes from it, a finished run
deletes it.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import logging
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from pipeline.atomic import atomic_write_text
from pipeline.config import Params, to_dict
from pipeline.data.datasets import BlockWindows, window_loader
from pipeline.data.normalise import Normalizer
from pipeline.models.early_stopping import early_stopping_callbacks
from pipeline.models.curriculum import Curriculum, phases_for
from pipeline.models.io import save_model
from pipeline.models.module import DynamicsModule
from pipeline.models.registry import build_model

CURVE_COLUMNS = ("epoch", "train_loss", "val_loss", "val_loss_h", "horizon", "lr")
CURVE_FILE = "curve.csv"
DEFAULT_CACHE = Path(".cache") / "train"
VAL_BATCH = 1024  # validation has no backward pass: larger batches, fewer LSTM calls


class TrainingInterrupted(RuntimeError):
    """Training stopped before the schedule's last epoch (a callback set ``should_stop``);
    the checkpoint is kept so the next call resumes."""


class CurveRecorder(pl.Callback):
    """Collects one row (from ``DynamicsModule.epoch_metrics``) of :data:`CURVE_COLUMNS` per epoch; its rows are saved in the
    checkpoint so a resumed run writes the whole curve."""

    def __init__(self, label: str = "", progress: bool = False) -> None:
        self.rows: List[Dict[str, float]] = []
        self.label, self.progress = label, progress

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # read from the module (exact floats; this hook runs before the module logs train_loss)
        row = {"epoch": trainer.current_epoch, **pl_module.epoch_metrics()}
        self.rows.append(row)
        if self.progress:  # Lightning's bar is off (it floods DVC logs); one line per epoch instead
            print(f"{self.label} epoch {row['epoch'] + 1}/{trainer.max_epochs}: H={row['horizon']} "
                  f"lr={row['lr']:.2e} train_loss={row['train_loss']:.4f} val_loss={row['val_loss']:.4f}",
                  file=sys.stderr, flush=True)

    def state_dict(self) -> Dict[str, Any]:
        return {"rows": self.rows}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        self.rows = list(state_dict["rows"])


def write_curve(path: Path | str, rows: Sequence[Dict[str, float]], extra: Optional[Dict[str, Any]] = None) -> None:
    """Write curve rows as CSV (``extra`` columns, e.g. ``seed``, first)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = extra or {}
    fh = io.StringIO(newline="")
    w = csv.DictWriter(fh, fieldnames=[*extra, *CURVE_COLUMNS])
    w.writeheader()
    for row in rows:
        w.writerow({**extra, **row})
    atomic_write_text(path, fh.getvalue())


def run_key(params: Params, name: str, blocks_dir: Path, seed: int) -> str:
    """Hash of everything a training run depends on (resume only from a matching run)."""
    train = {k: v for k, v in to_dict(params.train).items() if k != "seeds"}
    blob = json.dumps({
        "model": to_dict(params.models[name]), "train": train, "seed": seed,
        "history_blocks": params.preprocess.history_blocks,
        "stats": (blocks_dir / "stats.json").read_text(),
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@contextlib.contextmanager
def quiet_lightning() -> Iterator[None]:
    """Silence Lightning's start-up banners and the num_workers hint (num_workers=0 is
    deliberate: batches are gathered in one index, workers would only add IPC)."""
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            warnings.filterwarnings("ignore", message=".*Checkpoint directory.*exists and is not empty.*")
            warnings.filterwarnings("ignore", message=".*treespec, LeafSpec.*")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def make_trainer(curriculum: Curriculum, callbacks: Sequence[pl.Callback] = (),
                 ckpt_dir: Optional[Path] = None) -> pl.Trainer:
    """The Trainer of every training run: CPU, deterministic, quiet, ``curriculum.total_epochs``
    epochs, no sanity validation; with ``ckpt_dir`` a ``last.ckpt`` after every epoch."""
    extra: List[pl.Callback] = []
    if ckpt_dir is not None:
        # save_top_k=1 without a monitor keeps the newest epoch; Lightning only refreshes
        # last.ckpt when it saved a checkpoint that epoch (save_top_k=0 saves it only at the end)
        extra.append(ModelCheckpoint(dirpath=ckpt_dir, filename="newest", save_last=True, save_top_k=1,
                                     enable_version_counter=False))
    return pl.Trainer(
        max_epochs=curriculum.total_epochs, accelerator="cpu", devices=1, deterministic=True,
        logger=False, enable_progress_bar=False, enable_model_summary=False,
        enable_checkpointing=ckpt_dir is not None, num_sanity_val_steps=0,
        callbacks=[curriculum, *callbacks, *extra],
    )


def _check_inputs(params: Params, name: str, blocks_dir: Path) -> None:
    if name not in params.models:
        raise KeyError(f"models.{name}: no such model variant (have {', '.join(params.models)})")
    for f in ("train.npz", "val.npz", "stats.json"):
        if not (blocks_dir / f).exists():
            raise FileNotFoundError(f"{blocks_dir / f}: missing (run the preprocess stage)")


def train_variant(
    params: Params,
    name: str,
    blocks_dir: Path | str,
    out_dir: Path | str,
    seed: int,
    callbacks: Sequence[pl.Callback] = (),
    resume: bool = True,
    cache_dir: Path | str | None = None,
    progress: bool = False,
) -> Dict[str, Any]:
    """Train variant ``name`` for ``seed``; save ``out_dir/model.pt`` and ``out_dir/curve.csv``.

    ``progress`` prints one line per epoch to stderr (the stage; tuning keeps it off).
    ``callbacks`` are added to the Trainer (e.g. an Optuna pruning callback monitoring
    ``val_loss_h``).  ``resume``: continue from a matching checkpoint in ``cache_dir``
    (default ``.cache/train``); False starts afresh.

    Returns the last epoch's metrics: ``val_loss`` (at ``train.horizon``), ``train_loss``, ``epochs``,
    ``train_windows``, ``val_windows``, ``seconds``, ``resumed``, ``curve`` (the rows).
    Raises :class:`TrainingInterrupted` if a callback stops the run early.
    """
    blocks_dir, out_dir = Path(blocks_dir), Path(out_dir)
    _check_inputs(params, name, blocks_dir)
    cfg, tc = params.models[name], params.train
    L, H = params.preprocess.history_blocks, tc.horizon
    curriculum = Curriculum(phases_for(cfg, tc))
    train_set = BlockWindows(blocks_dir / "train.npz", L, H, max_samples=tc.max_train_samples)
    val_set = BlockWindows(blocks_dir / "val.npz", L, H)
    for split, ds in (("train", train_set), ("val", val_set)):
        if len(ds) == 0:
            raise ValueError(f"{ds.path}: no window of L+H = {L}+{H} blocks inside one trial ({split} split)")
    if train_set.block_size != params.preprocess.block_size:
        raise ValueError(f"preprocess.block_size: is {params.preprocess.block_size} but "
                         f"{train_set.path} has blocks of {train_set.block_size} steps")

    torch.set_num_threads(tc.num_threads)
    ckpt_dir = Path(cache_dir or DEFAULT_CACHE) / name / f"seed{seed}-{run_key(params, name, blocks_dir, seed)}"
    if not resume and ckpt_dir.exists():
        shutil.rmtree(ckpt_dir)
    last = ckpt_dir / "last.ckpt"
    resumed = resume and last.exists()

    start = time.perf_counter()
    with quiet_lightning():
        pl.seed_everything(seed, workers=True, verbose=False)
        model = build_model(cfg.arch, train_set.block_size, pairing="paper" if cfg.arch == "lstm_dl" else tc.pairing)
        if hasattr(model, "set_normalizer"):  # structured variants compute their prior in physical units
            model.set_normalizer(Normalizer.load(blocks_dir / "stats.json"), 1.0 / params.sim.control_hz)
        module = DynamicsModule(model, curriculum.phases[0].lr, curriculum.phases[0].weight_decay, H)
        recorder = CurveRecorder(f"{name} seed {seed}", progress=progress)
        trainer = make_trainer(curriculum, [recorder, *callbacks, *early_stopping_callbacks(params, curriculum)], ckpt_dir)
        trainer.fit(
            module,
            train_dataloaders=window_loader(train_set, tc.batch_size, shuffle_seed=seed),
            val_dataloaders=window_loader(val_set, VAL_BATCH),
            ckpt_path=str(last) if resumed else None,
        )
    if trainer.current_epoch < curriculum.total_epochs:
        raise TrainingInterrupted(
            f"models.{name} seed {seed}: stopped after epoch {trainer.current_epoch} of "
            f"{curriculum.total_epochs}; resume from {last}"
        )
    rows = recorder.rows
    final = rows[-1]
    metrics = {
        "val_loss": final["val_loss_h"],
        "train_loss": final["train_loss"], "epochs": curriculum.total_epochs,
        "train_windows": len(train_set), "val_windows": len(val_set),
        "seconds": time.perf_counter() - start, "resumed": resumed,
    }
    info = {
        "name": name, "label": cfg.label or name, "seed": seed, "M": train_set.block_size,
        "history_blocks": L, "horizon": H, "classes": train_set.classes,
        # no timing or resume flag: the same run gives the same file
        "metrics": {k: v for k, v in metrics.items() if k not in ("seconds", "resumed")},
    }
    save_model(out_dir, model, info)
    write_curve(out_dir / CURVE_FILE, rows)
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    return {**metrics, "curve": rows}


def train_seeds(
    params: Params, name: str, blocks_dir: Path | str, model_dir: Path | str, curve_path: Path | str,
) -> Dict[int, Dict[str, Any]]:
    """:func:`train_variant` for every seed of ``train.seeds`` into ``model_dir/seed<s>/``;
    the first seed's curve is also written to ``curve_path`` (the DVC plot)."""
    if name not in params.models:
        raise KeyError(f"models.{name}: no such model variant (have {', '.join(params.models)})")
    seeds = params.train.seeds
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"train.seeds: needs at least one seed and no duplicates, got {seeds}")
    results = {}
    for seed in params.train.seeds:
        results[seed] = train_variant(params, name, blocks_dir, Path(model_dir) / f"seed{seed}", seed,
                                      progress=True)
    write_curve(curve_path, results[params.train.seeds[0]]["curve"])
    return results
