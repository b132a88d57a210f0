"""Training one model variant with Lightning (the ``train`` stage's function).

:func:`train_group` builds the models of ``params.models[name]`` for a group of seeds, the
windows of ``blocks_dir/{train,val}.npz`` (``L = preprocess.history_blocks``,
``H = train.horizon``) and the variant's schedule (:mod:`pipeline.models.curriculum`), and
fits a :class:`~pipeline.models.module.DynamicsModule` over their
:class:`~pipeline.models.ensemble.SeedEnsemble`: the seeds train at once, each on its own
shuffle, with its own loss and best epoch.  :func:`train_variant` is one seed (tuning);
:func:`train_seeds` splits ``train.seeds`` over ``train.workers`` processes (the stage).

Logged with DVCLive's Lightning logger (:func:`live_loggers`): one DVCLive directory per
seed (``metrics.json`` = the last epoch, ``plots/metrics/<name>.tsv`` = one row per epoch,
``step`` = optimizer steps), which ``dvc exp show`` / ``dvc plots show`` read.

Reproducible: ``seed_everything(seed)`` before each member is built, ``deterministic=True``,
no DataLoader workers, ``train.num_threads`` threads, and a shuffle that depends only on
(seed, epoch); no arithmetic mixes the members, so a seed's files are the same in any group
and process: results do not depend on ``train.workers``.
Resumable: DVC deletes a stage's outs before it runs, so the checkpoint lives outside them,
in ``<cache_dir>/<name>/seed<s...>-<hash>/last.ckpt`` (hash of the variant's and the train
params, L, the data's stats.json and the group's seeds); an interrupted run resumes from it,
a finished run deletes it.  The DVCLive directories live next to the checkpoint while
training (the live view; a resumed run appends to them); the ``live_dirs`` are written at the
end from the per-epoch history the module keeps in its checkpoint (:func:`write_live`), so a
kill at any instant leaves no torn or doubled epoch in them."""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import hashlib
import io
import json
import logging
import multiprocessing
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence

import lightning.pytorch as pl
import torch
from dvclive import Live
from dvclive.lightning import DVCLiveLogger
from lightning.pytorch.callbacks import ModelCheckpoint
from tqdm import tqdm

from pipeline.atomic import atomic_write_text
from pipeline.config import Params, to_dict, variant_pairing
from pipeline.data.datasets import AnnotatedWindows, BlockWindows, window_loader
from pipeline.data.normalize import Normalizer
from pipeline.models.early_stopping import early_stopping_callbacks
from pipeline.models.curriculum import Curriculum, phases_for
from pipeline.models.io import save_model
from pipeline.models.lstm_dl import fit_lag_on_windows
from pipeline.models.ensemble import SeedEnsemble
from pipeline.models.handoff import HandOff, HandedOff, hand_off, handed_off_parts, halves
from pipeline.models.module import DynamicsModule
from pipeline.models.registry import build_model

CURVE_COLUMNS = ("epoch", "train_loss", "val_loss", "val_loss_h", "horizon", "lr")
CURVE_FILE = "curve.csv"
DEFAULT_CACHE = Path(".cache") / "train"
VAL_BATCH = 1024  # validation has no backward pass: larger batches, fewer LSTM calls


class TrainingInterrupted(RuntimeError):
    """Training stopped before the schedule's last epoch (a callback set ``should_stop``);
    the checkpoint is kept so the next call resumes."""


class EpochBar(pl.Callback):
    """A tqdm bar over the epochs of one run (stderr, one bar per process ``position``),
    its postfix the last epoch's horizon, lr and losses.  Lightning's own bar (per step)
    is off: it floods DVC's logs."""

    def __init__(self, label: str, position: int = 0) -> None:
        self.label, self.position = label, position
        self.bar: Optional[tqdm] = None

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.bar = tqdm(total=trainer.max_epochs, initial=trainer.current_epoch, desc=self.label,
                        unit="epoch", position=self.position, leave=True, file=sys.stderr, dynamic_ncols=True)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.bar is not None:
            ms = pl_module.member_metrics()
            train = "/".join(f"{m['train_loss']:.4f}" for m in ms)
            val = "/".join(f"{m['val_loss']:.4f}" for m in ms)
            self.bar.set_postfix_str(f"H={ms[0]['horizon']} lr={ms[0]['lr']:.1e} train={train} val={val}",
                                     refresh=False)
            self.bar.update(1)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.bar is not None:
            self.bar.close()


class StageLive(Live):
    """DVCLive's ``Live`` without its git/DVC integration.  In a pipeline stage dvc.yaml
    declares the files and ``dvc exp run`` records the experiment; DVCLive's own
    integration only opens the repository (slow, once per seed) and fails in a git repository
    without commits (``SCMError: Empty git repo``)."""

    def _init_dvc(self) -> None:
        self._dvc_file = "dvc.yaml"  # not written: dvcyaml=None


class EpochLogger(DVCLiveLogger):
    """DVCLive's Lightning logger for the module's per-epoch metrics.  The module logs the
    axis itself (``step`` = the epoch's last optimizer step, ``epoch``): Lightning's default
    step counts its batches, several optimizer steps each with
    :class:`~pipeline.data.datasets.StepChunks`.  ``epoch`` arrives as a float (every logged
    value does) and is written as the integer it is."""

    def log_metrics(self, metrics: Dict[str, Any], step: Optional[int] = None) -> None:
        if "epoch" in metrics:
            metrics = {**metrics, "epoch": int(metrics["epoch"])}
        super().log_metrics(metrics, step)


def live_logger(live_dir: Path, resume: bool) -> DVCLiveLogger:
    """DVCLive's Lightning logger writing only into ``live_dir``: no ``dvc.yaml`` of its own,
    no experiment commit, no report; ``resume`` appends to an interrupted run's files."""
    return EpochLogger(experiment=StageLive(dir=str(live_dir), resume=resume, save_dvc_exp=False,
                                            dvcyaml=None, report=None))


# DVCLive's names of the module's metrics (it turns ``val_loss`` into ``val/loss``)
LIVE_NAMES = {"epoch": "epoch", "train_loss": "train/loss", "val_loss": "val/loss", "val_loss_h": "val/loss_h",
              "horizon": "horizon", "lr": "lr"}


def read_curve(live_dir: Path | str) -> List[Dict[str, float]]:
    """One row of :data:`CURVE_COLUMNS` per epoch from a DVCLive directory's
    ``plots/metrics/*.tsv`` (joined on DVCLive's ``step``, the optimizer step)."""
    metrics = Path(live_dir) / "plots" / "metrics"
    by_step: Dict[int, Dict[str, float]] = {}
    for column in CURVE_COLUMNS:
        live_name = LIVE_NAMES[column]
        with open(metrics / f"{live_name}.tsv", newline="") as fh:
            for rec in csv.DictReader(fh, delimiter="\t"):
                by_step.setdefault(int(rec["step"]), {})[column] = float(rec[live_name.rsplit("/", 1)[-1]])
    return [{c: int(by_step[s][c]) if c in ("epoch", "horizon") else by_step[s][c] for c in CURVE_COLUMNS}
            for s in sorted(by_step)]


def write_live(live_dir: Path | str, history: Sequence[Dict[str, float]]) -> None:
    """A run's DVCLive directory (``metrics.json`` and ``plots/metrics/*.tsv``, one row per
    epoch at its ``step``) written from the module's checkpointed history, not copied from
    the files logged during training: a SIGKILL between the validation's and the training's
    writes of an epoch leaves those torn, and the checkpoint already holds that epoch."""
    live_dir = Path(live_dir)
    shutil.rmtree(live_dir, ignore_errors=True)
    live = StageLive(dir=str(live_dir), resume=False, save_dvc_exp=False, dvcyaml=None, report=None)
    for row in history:
        live.step = int(row["step"])
        for column in CURVE_COLUMNS:  # as the loggers write them: every value a float but the epoch
            live.log_metric(LIVE_NAMES[column], int(row[column]) if column == "epoch" else float(row[column]))
    live.make_summary()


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


def checkpoint_dir(params: Params, name: str, blocks_dir: Path, seeds: Sequence[int],
                   cache_dir: Path | str | None = None, velocity_lag: Optional[float] = None) -> Path:
    """The resume directory of a group of ``seeds``: ``<cache_dir>/<name>/seed<s_...>-<hash>``
    (hash of the seeds' :func:`run_key` and a given velocity lag)."""
    keys = "-".join(run_key(params, name, blocks_dir, s) for s in seeds)
    if params.models[name].velocity_lag and velocity_lag is not None:  # a given lag is an input of the run too
        keys += f"-lag{velocity_lag!r}"
    tag = "_".join(str(s) for s in seeds)
    return Path(cache_dir or DEFAULT_CACHE) / name / f"seed{tag}-{hashlib.sha256(keys.encode()).hexdigest()[:16]}"


def run_key(params: Params, name: str, blocks_dir: Path, seed: int) -> str:
    """Hash of everything a training run depends on (resume only from a matching run)."""
    train = {k: v for k, v in to_dict(params.train).items() if k not in ("seeds", "workers")}
    blob = json.dumps({
        "model": to_dict(params.models[name]), "train": train, "seed": seed,
        "history_blocks": params.preprocess.history_blocks,
        "stats": (blocks_dir / "stats.json").read_text(),
    }, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@contextlib.contextmanager
def quiet_lightning() -> Iterator[None]:
    """Silence Lightning's start-up banners, DVCLive's info lines and the num_workers hint (num_workers=0 is
    deliberate: batches are gathered in one index, workers would only add IPC)."""
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "dvclive")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            warnings.filterwarnings("ignore", message=".*Checkpoint directory.*exists and is not empty.*")
            warnings.filterwarnings("ignore", message=".*treespec, LeafSpec.*")
            warnings.filterwarnings("ignore", message=".*smaller than the logging interval.*")
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def make_trainer(curriculum: Curriculum, callbacks: Sequence[pl.Callback] = (),
                 ckpt_dir: Optional[Path] = None, logger: Optional[DVCLiveLogger] = None) -> pl.Trainer:
    """The Trainer of every training run: CPU, deterministic, quiet, ``curriculum.total_epochs``
    epochs, no sanity validation; with ``ckpt_dir`` a ``last.ckpt`` after every epoch; metrics
    (logged once per epoch by the module) to ``logger``."""
    extra: List[pl.Callback] = []
    if ckpt_dir is not None:
        # save_top_k=1 without a monitor keeps the newest epoch; Lightning only refreshes
        # last.ckpt when it saved a checkpoint that epoch (save_top_k=0 saves it only at the end)
        # saved at the train epoch's end, after the module recorded the epoch in its history
        # (at validation's end, the default, the epoch's training loss is not yet known)
        extra.append(ModelCheckpoint(dirpath=ckpt_dir, filename="newest", save_last=True, save_top_k=1,
                                     enable_version_counter=False, save_on_train_epoch_end=True))
    return pl.Trainer(
        max_epochs=curriculum.total_epochs, accelerator="cpu", devices=1, deterministic=True,
        logger=logger if logger is not None else False, enable_progress_bar=False, enable_model_summary=False,
        enable_checkpointing=ckpt_dir is not None, num_sanity_val_steps=0,
        callbacks=[curriculum, *callbacks, *extra],
    )


def resumable(last: Path, members: int) -> bool:
    """Whether ``last`` is a checkpoint this code resumes: it loads, and it holds the
    module's history of ``members`` members (a checkpoint of an older version does not).
    If not, it is deleted with a warning on stderr and the run starts from epoch 0."""
    try:
        history = torch.load(last, map_location="cpu", weights_only=False).get("history")
        reason = None if isinstance(history, list) and len(history) == members else "no per-epoch history"
    except Exception as exc:  # a torn or foreign file: any unpickling error
        reason = f"unreadable ({type(exc).__name__}: {exc})"
    if reason is None:
        return True
    print(f"{last}: cannot resume from it, {reason}; training from epoch 0", file=sys.stderr)
    last.unlink()
    return False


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
    live_dir: Path | str | None = None,
    position: int = 0,
) -> Dict[str, Any]:
    """Train variant ``name`` for ``seed``; save ``out_dir/model.pt`` and ``out_dir/curve.csv``.

    ``progress`` shows a tqdm bar over the epochs on stderr (at ``position``; the stage;
    tuning keeps it off).  ``live_dir`` receives the run's DVCLive directory (None: not kept).
    ``callbacks`` are added to the Trainer (e.g. an Optuna pruning callback monitoring
    ``val_loss_h``).  ``resume``: continue from a matching checkpoint in ``cache_dir``
    (default ``.cache/train``); False starts afresh.

    Returns the last epoch's metrics: ``val_loss`` (at ``train.horizon``), ``train_loss``, ``epochs``,
    ``train_windows``, ``val_windows``, ``seconds``, ``resumed``, ``curve`` (the rows).
    Raises :class:`TrainingInterrupted` if a callback stops the run early.
    """
    return train_group(params, name, blocks_dir, {seed: out_dir}, {seed: live_dir}, callbacks=callbacks,
                       resume=resume, cache_dir=cache_dir, progress=progress, position=position)[seed]


class SeedLogger(EpochLogger):
    """DVCLive's Lightning logger for one seed of an ensemble run: it keeps the metrics named
    ``seed<s>/...`` (prefix removed) and the shared ones (no ``seed`` prefix), drops the
    other seeds'."""

    def __init__(self, seed: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.prefix = f"seed{seed}/"

    def log_metrics(self, metrics: Dict[str, Any], step: Optional[int] = None) -> None:
        mine = {(k[len(self.prefix):] if k.startswith(self.prefix) else k): v for k, v in metrics.items()
                if k.startswith(self.prefix) or not k.startswith("seed")}
        super().log_metrics(mine, step)


def live_loggers(live_dirs: Sequence[Path], seeds: Sequence[int], resume: bool) -> List[DVCLiveLogger]:
    """One DVCLive logger per seed (:func:`live_logger`; :class:`SeedLogger` for several)."""
    if len(seeds) == 1:
        return [live_logger(live_dirs[0], resume)]
    return [SeedLogger(seed, experiment=StageLive(dir=str(d), resume=resume, save_dvc_exp=False, dvcyaml=None,
                                                  report=None))
            for seed, d in zip(seeds, live_dirs)]


def train_group(
    params: Params,
    name: str,
    blocks_dir: Path | str,
    out_dirs: Dict[int, Path | str],
    live_dirs: Optional[Dict[int, Optional[Path | str]]] = None,
    callbacks: Sequence[pl.Callback] = (),
    resume: bool = True,
    cache_dir: Path | str | None = None,
    progress: bool = False,
    position: int = 0,
    velocity_lag: Optional[float] = None,
    idle: Optional[Callable[[], bool]] = None,
) -> Dict[int, Dict[str, Any]]:
    """Train variant ``name`` for the seeds of ``out_dirs`` at once, as one
    :class:`~pipeline.models.ensemble.SeedEnsemble` (each seed's model, batches, losses and
    chosen epoch its own; the same files as separate runs of each seed).

    Per seed ``s``: ``out_dirs[s]/model.pt`` and ``curve.csv``, its DVCLive directory into
    ``live_dirs[s]`` (None: not kept).  ``velocity_lag``: the prior's lag of a variant with
    ``velocity_lag: true`` (the ``velocity_lag`` stage's, fitted on the whole training split);
    None fits it here on the variant's training windows.  The other arguments and the results
    (per seed) are those of :func:`train_variant`.

    ``idle``: polled at each epoch end; once true (a worker has nothing to do), a group of
    several seeds stops there and splits in two (:mod:`pipeline.models.handoff`) and this
    raises :class:`~pipeline.models.handoff.HandedOff` with the parts, each to be resumed as
    its own group (:func:`train_seeds` does).  So it does, at once, for a group an
    interrupted run had split.
    """
    blocks_dir = Path(blocks_dir)
    _check_inputs(params, name, blocks_dir)
    seeds = list(out_dirs)
    live_dirs = live_dirs or {}
    cfg, tc = params.models[name], params.train
    L, H = params.preprocess.history_blocks, tc.horizon
    curriculum = Curriculum(phases_for(cfg, tc))
    # a variant may learn from some regimes only (models.<name>.regimes: the next pairing on exploration)
    train_set = BlockWindows(blocks_dir / "train.npz", L, H, max_samples=tc.max_train_samples, regimes=cfg.regimes)
    val_set = BlockWindows(blocks_dir / "val.npz", L, H, regimes=cfg.regimes)
    for split, ds in (("train", train_set), ("val", val_set)):
        if len(ds) == 0:
            raise ValueError(f"{ds.path}: no window of L+H = {L}+{H} blocks inside one trial ({split} split)")
    if train_set.block_size != params.preprocess.block_size:
        raise ValueError(f"preprocess.block_size: is {params.preprocess.block_size} but "
                         f"{train_set.path} has blocks of {train_set.block_size} steps")

    torch.set_num_threads(tc.num_threads)

    def group_dir(group: Sequence[int]) -> Path:
        return checkpoint_dir(params, name, blocks_dir, group, cache_dir, velocity_lag)

    ckpt_dir = group_dir(seeds)
    if not resume and ckpt_dir.exists():
        shutil.rmtree(ckpt_dir)
    if resume and (noted := handed_off_parts(ckpt_dir)) is not None:
        raise HandedOff(*noted, ckpt_dir)  # an earlier run split this group: each part resumes from its own
    last = ckpt_dir / "last.ckpt"
    resumed = resume and last.exists() and resumable(last, len(seeds))
    run_lives = [ckpt_dir / "live" / f"seed{s}" for s in seeds]

    start = time.perf_counter()
    with quiet_lightning():
        members = []
        for seed in seeds:  # each member initialized exactly as a single-seed run of its seed
            pl.seed_everything(seed, workers=True, verbose=False)
            model = build_model(cfg.arch, train_set.block_size, pairing=variant_pairing(params, name))
            if hasattr(model, "set_normalizer"):  # structured variants compute their prior in physical units
                model.set_normalizer(Normalizer.load(blocks_dir / "stats.json"), 1.0 / params.sim.control_hz)
            members.append(model)
        lag = None
        if cfg.velocity_lag:
            lag = velocity_lag if velocity_lag is not None else fit_lag_on_windows(members, train_set)
            for m in members:
                m.set_lag(lag)
        pl.seed_everything(seeds[0], workers=True, verbose=False)
        ensemble = SeedEnsemble(members)
        module = DynamicsModule(ensemble, curriculum.phases[0].lr, curriculum.phases[0].weight_decay, H, seeds)
        label = f"{name} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"
        bar = [EpochBar(label, position)] if progress else []
        # only a fused ensemble's checkpoint splits into its members' (handoff.split_checkpoint)
        handoff = [HandOff(idle)] if idle is not None and len(seeds) > 1 and ensemble.fused else []
        trainer = make_trainer(curriculum, [*bar, *callbacks, *early_stopping_callbacks(params, curriculum), *handoff],
                               ckpt_dir, live_loggers(run_lives, seeds, resumed))
        # lstm_dl's damping law: once per window, not at every step and every validation
        train_prior, val_prior = ensemble.window_prior(train_set), ensemble.window_prior(val_set)
        train_data = train_set if train_prior is None else AnnotatedWindows(train_set, train_prior)
        val_data = val_set if val_prior is None else AnnotatedWindows(val_set, val_prior)
        trainer.fit(
            module,
            train_dataloaders=window_loader(train_data, tc.batch_size, ensemble_seeds=seeds,
                                            steps_per_batch=tc.steps_per_batch),
            val_dataloaders=window_loader(val_data, VAL_BATCH),
            ckpt_path=str(last) if resumed else None,
        )
    if handoff and handoff[0].epoch is not None:
        parts = halves(seeds)
        hand_off(ckpt_dir, seeds, parts, group_dir, handoff[0].epoch)
        raise HandedOff(parts, handoff[0].epoch, ckpt_dir, time.perf_counter() - start)
    if trainer.current_epoch < curriculum.total_epochs:
        raise TrainingInterrupted(
            f"models.{name} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}: stopped after epoch "
            f"{trainer.current_epoch} of {curriculum.total_epochs}; resume from {last}"
        )
    seconds = time.perf_counter() - start
    results: Dict[int, Dict[str, Any]] = {}
    for seed, model, final, history in zip(seeds, ensemble.members(), module.member_metrics(), module.history):
        rows = [{c: row[c] for c in CURVE_COLUMNS} for row in history]
        metrics = {  # exact floats (DVCLive's files hold the logged float32)
            "val_loss": final["val_loss_h"],
            "train_loss": final["train_loss"], "epochs": curriculum.total_epochs,
            "train_windows": len(train_set), "val_windows": len(val_set),
            "seconds": seconds, "resumed": resumed,
            **({"velocity_lag": lag} if lag is not None else {}),
        }
        info = {
            "name": name, "label": cfg.label or name, "seed": seed, "M": train_set.block_size,
            "history_blocks": L, "horizon": H, "classes": train_set.classes,
            # no timing or resume flag: the same run gives the same file
            "metrics": {k: v for k, v in metrics.items() if k not in ("seconds", "resumed")},
        }
        out_dir = Path(out_dirs[seed])
        save_model(out_dir, model, info)
        write_curve(out_dir / CURVE_FILE, rows)
        live_dir = live_dirs.get(seed)
        if live_dir is not None:
            write_live(live_dir, history)
        results[seed] = {**metrics, "curve": rows}
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    return results


def _part(job: Dict[str, Any], seeds: Sequence[int]) -> Dict[str, Any]:
    """The :func:`train_group` job of some of ``job``'s seeds (a part of a split group)."""
    return {**job, "out_dirs": {s: job["out_dirs"][s] for s in seeds},
            "live_dirs": {s: job["live_dirs"][s] for s in seeds}}


def _with_split_seconds(results: Dict[int, Dict[str, Any]], seconds: float) -> Dict[int, Dict[str, Any]]:
    return {s: {**r, "seconds": r["seconds"] + seconds} for s, r in results.items()}


def _train_group(job: Dict[str, Any]) -> Dict[int, Dict[str, Any]]:
    """One group of seeds' :func:`train_group` in a worker process (``train.num_threads``
    threads); a group an interrupted run had split trains its parts one after the other."""
    try:
        return train_group(**job)
    except HandedOff as h:
        results: Dict[int, Dict[str, Any]] = {}
        for part in h.parts:
            results.update(_with_split_seconds(_train_group(_part(job, part)), h.seconds))
        shutil.rmtree(h.group_dir, ignore_errors=True)
        return results


def train_seeds(
    params: Params, name: str, blocks_dir: Path | str, model_dir: Path | str, live_root: Path | str,
    workers: Optional[int] = None, cache_dir: Path | str | None = None, progress: bool = True,
    velocity_lag: Optional[float] = None,
) -> Dict[int, Dict[str, Any]]:
    """Every seed of ``train.seeds`` into ``model_dir/seed<s>/``, its DVCLive directory into
    ``live_root/seed<s>/`` (the DVC metrics and plots); ``velocity_lag`` as in :func:`train_group`.

    The seeds are split over ``workers`` (default ``train.workers``) processes of
    ``train.num_threads`` threads each, seed ``i`` to worker ``i % workers``; a worker trains
    its seeds as one ensemble (:func:`train_group`).  When a worker has finished while the
    first (this process's) group still has several seeds, that group hands half of them to
    the idle worker at its next epoch end (:mod:`pipeline.models.handoff`: with 3 seeds on
    2 workers, both cores work to the end).  A seed's result does not depend on the ensemble
    it is trained in nor on where its epochs ran, so every worker count gives the same files.
    """
    if name not in params.models:
        raise KeyError(f"models.{name}: no such model variant (have {', '.join(params.models)})")
    seeds = params.train.seeds
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"train.seeds: needs at least one seed and no duplicates, got {seeds}")
    workers = min(params.train.workers if workers is None else workers, len(seeds))
    if workers < 1:
        raise ValueError(f"train.workers: must be >= 1, got {workers}")
    jobs = [dict(params=params, name=name, blocks_dir=blocks_dir,
                 out_dirs={s: Path(model_dir) / f"seed{s}" for s in seeds[w::workers]},
                 live_dirs={s: Path(live_root) / f"seed{s}" for s in seeds[w::workers]},
                 progress=progress, position=w, cache_dir=cache_dir, velocity_lag=velocity_lag)
            for w in range(workers)]
    # worker 0 is this process (already imported: a spawned worker spends seconds importing
    # torch and Lightning while this one trains)
    if workers == 1:
        results = _train_group(jobs[0])
    else:
        # spawn, not fork: a forked OpenMP/torch thread pool can deadlock the child
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers - 1, mp_context=ctx) as pool:
            # (a group's job, the seconds its seeds trained before a split)
            running = [(pool.submit(_train_group, job), 0.0) for job in jobs[1:]]
            results = {}
            job, before, split = jobs[0], 0.0, []
            while True:
                try:
                    idle = _idle_worker([f for f, _ in running], workers - 1)
                    results.update(_with_split_seconds(train_group(**job, idle=idle), before))
                    break
                except HandedOff as h:  # a part to the idle worker, this process resumes the other
                    kept, *moved = h.parts
                    before += h.seconds
                    split.append(h.group_dir)
                    running += [(pool.submit(_train_group, _part(job, part)), before) for part in moved]
                    job = _part(job, kept)
            for f, seconds in running:
                results.update(_with_split_seconds(f.result(), seconds))
        for d in split:  # every part is done: the split group's note goes
            shutil.rmtree(d, ignore_errors=True)
    return {seed: results[seed] for seed in seeds}


def _idle_worker(running: Sequence[concurrent.futures.Future], pool_size: int) -> Callable[[], bool]:
    """Whether one of the pool's ``pool_size`` processes has no job left among ``running``."""
    return lambda: sum(not f.done() for f in running) < pool_size
