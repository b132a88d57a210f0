"""Training speed: seconds per epoch at the paper's data size, Lightning vs a plain loop.

Synthetic normalized blocks of the paper's size (~210k train steps = ~21k blocks of M = 10
in 34 trials, ~9k validation blocks in 15 trials) are written to a temporary directory and
read through the real :class:`BlockWindows` / :func:`window_loader`.  The Lightning figure
is the real training path (:class:`DynamicsModule` + :class:`Curriculum` +
:func:`make_trainer` + per-epoch checkpoint) at ``H = train.horizon``; the plain loop runs
the same model, loss, optimizer and batches without Lightning, one epoch right after each
Lightning epoch.  Both include validation.  ``epoch_s`` is the fastest timed epoch (the
least disturbed by other processes); the overhead ratio is the median of adjacent pairs.

``--seeds N`` (default 3) then times :func:`train_seeds` of N seeds on the same data
(variant ``lstm``, ``train.horizon`` epochs each, validation, DVCLive logging and process
start-up included) with 1 worker (the N seeds as one ensemble) and with ``train.workers``:
the throughput is seeds x epochs x train windows per wall-clock second, and the cost is
core-seconds (wall x workers) per seed-epoch, the figure to compare with one seed's epoch.
With ``train.workers`` >= 2 it also times two variants trained side by side, each its N
seeds as one ensemble in its own process (two runs of ``lstm``, as two variants of one size):
``side_by_side_to_one_after_other`` is that wall time over twice the ``train.workers`` run's,
i.e. what one training stage for two variants would take against the two stages one after
the other (the default dvc.yaml: one stage per variant).  ``--seed-epochs`` lengthens these
runs so that process start-up weighs as little as in the real stage.

``plain_epoch_s_torch_adam``: the plain loop's epoch with torch's Adam step, timed right after
each plain epoch (``adam_loop_epoch_speedup`` = it over ``plain_epoch_s``).
``adam_step_ms_e1`` / ``_e3``: one optimizer step on the stacked weights of 1 and 3 members
with :class:`~pipeline.models.optimizer.Adam` (csrc/adam.cpp's loop), timed in turn with
torch's own step on the same tensors (``*_torch``, the same bits; ``adam_loop_speedup_*``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import multiprocessing
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import lightning.pytorch as pl
import numpy as np
import torch

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.datasets import BlockWindows, window_loader
from pipeline.models.curriculum import Curriculum, Phase
from pipeline.models.ensemble import SeedEnsemble
from pipeline.models.module import DynamicsModule, multistep_loss
from pipeline.models.optimizer import Adam, kernel_exact as adam_kernel_exact, torch_adam
from pipeline.models.registry import build_model
from pipeline.models.train import VAL_BATCH, make_trainer, quiet_lightning, train_seeds

PAPER_TRAIN_BLOCKS, PAPER_TRAIN_TRIALS = 21_000, 34
PAPER_VAL_BLOCKS, PAPER_VAL_TRIALS = 9_000, 15


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arch", default="lstm", choices=("lstm", "rnn"))
    parser.add_argument("--epochs", type=int, default=3, help="timed epochs per loop (after one warm-up)")
    parser.add_argument("--batch-size", type=int, default=0, help="0 = train.batch_size of params.yaml")
    parser.add_argument("--steps-per-batch", type=int, default=0,
                        help="optimizer steps per Lightning batch; 0 = train.steps_per_batch of params.yaml")
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of the paper's data size")
    parser.add_argument("--seeds", type=int, default=3, help="seeds trained together (0 = skip that part)")
    parser.add_argument("--seed-epochs", type=int, default=0,
                        help="epochs of each seeds run (0 = train.horizon: one per horizon, as in the test profile)")


def _write_split(path: Path, n_blocks: int, n_trials: int, M: int, rng: np.random.Generator) -> None:
    cuts = np.linspace(0, n_blocks, n_trials + 1).round().astype(np.int64)
    np.savez(path, blocks=rng.standard_normal((n_blocks, M, 9)).astype(np.float32), trial_start=cuts,
             trial_id=np.array([f"t{i}" for i in range(n_trials)]),
             trial_class=np.array(["synthetic"] * n_trials), trial_role=np.array(["seen"] * n_trials))


class _InterleavedTimer(pl.Callback):
    """Times each Lightning epoch, from its start to the next one's (or the end of training):
    the steps, validation, the checkpoint saved at the epoch's end and the loggers' writes.
    Right after it, one plain-loop epoch, and one more with torch's Adam step instead of
    csrc/adam.cpp's loop, so each triple sees the same machine load."""

    def __init__(self, plain_epoch: Callable[[int], float]) -> None:
        self.plain_epoch = plain_epoch
        self.lightning_s: List[float] = []
        self.plain_s: List[float] = []
        self.plain_torch_adam_s: List[float] = []
        self._t: Optional[float] = None

    def _epoch_done(self, epoch: int) -> None:
        if self._t is not None:
            self.lightning_s.append(time.perf_counter() - self._t)
            self.plain_s.append(self.plain_epoch(epoch))
            with torch_adam():
                self.plain_torch_adam_s.append(self.plain_epoch(epoch))

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._epoch_done(trainer.current_epoch - 1)
        self._t = time.perf_counter()

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._epoch_done(trainer.current_epoch - 1)
        self._t = None


def _plain_loop(model, opt, train_loader, val_loader) -> Callable[[int], float]:
    """One epoch (train + validation) of a plain PyTorch loop; returns its seconds."""

    def epoch(e: int) -> float:
        t = time.perf_counter()
        train_loader.batch_sampler.sampler.set_epoch(e)
        model.train()
        for history, future, _ in train_loader:
            opt.zero_grad(set_to_none=True)
            model.backward_losses(history.unsqueeze(0), future.unsqueeze(0))  # the module's loss and gradients
            opt.step()
        model.eval()
        with torch.no_grad():
            member = model.members()[0]
            for history, future, _ in val_loader:
                multistep_loss(member, history, future)
        return time.perf_counter() - t

    return epoch


def run(args: argparse.Namespace) -> Dict[str, Any]:
    params = load_params(PROJECT_ROOT)
    tc, L, H, M = params.train, params.preprocess.history_blocks, params.train.horizon, params.preprocess.block_size
    batch = args.batch_size or tc.batch_size
    steps_per_batch = args.steps_per_batch or tc.steps_per_batch
    torch.set_num_threads(tc.num_threads)
    cfg = next(m for m in params.models.values() if m.arch == args.arch)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        _write_split(d / "train.npz", int(PAPER_TRAIN_BLOCKS * args.scale), PAPER_TRAIN_TRIALS, M, rng)
        _write_split(d / "val.npz", int(PAPER_VAL_BLOCKS * args.scale), PAPER_VAL_TRIALS, M, rng)
        train_set, val_set = BlockWindows(d / "train.npz", L, H), BlockWindows(d / "val.npz", L, H)
        epochs = args.epochs + 1  # the first pair warms up and is not counted

        torch.manual_seed(0)
        plain_model = SeedEnsemble([build_model(args.arch, M)])
        opt = Adam(plain_model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
        timer = _InterleavedTimer(_plain_loop(plain_model, opt, window_loader(train_set, batch, shuffle_seed=0),
                                              window_loader(val_set, VAL_BATCH)))
        with quiet_lightning():
            pl.seed_everything(0, verbose=False)
            module = DynamicsModule(SeedEnsemble([build_model(args.arch, M)]), cfg.lr, cfg.weight_decay, H)
            trainer = make_trainer(Curriculum([Phase(H, epochs, cfg.lr, cfg.weight_decay)]), [timer], d / "ckpt")
            trainer.fit(module, window_loader(train_set, batch, shuffle_seed=0, steps_per_batch=steps_per_batch),
                        window_loader(val_set, VAL_BATCH))
        # min over epochs: the least disturbed by other load; the ratio pairs adjacent epochs
        lightning_s, plain_s = min(timer.lightning_s[1:]), min(timer.plain_s[1:])
        plain_torch_adam_s = min(timer.plain_torch_adam_s[1:])
        ratio = float(np.median(np.array(timer.lightning_s[1:]) / np.array(timer.plain_s[1:])))
        seeds = _seeds_throughput(args, d, len(train_set)) if args.seeds > 0 else {}
    adam = _adam_ab(args.arch, M, cfg.lr, cfg.weight_decay)
    steps = -(-len(train_set) // batch)
    return {
        "arch": args.arch, "batch_size": batch, "train_windows": len(train_set), "val_windows": len(val_set),
        "steps_per_epoch": steps, "horizon": H, "history_blocks": L, "threads": tc.num_threads,
        "epoch_s": lightning_s, "plain_epoch_s": plain_s, "plain_epoch_s_torch_adam": plain_torch_adam_s,
        "adam_loop_epoch_speedup": plain_torch_adam_s / plain_s,
        "lightning_overhead_ratio": ratio,
        "ms_per_step": 1e3 * lightning_s / steps,
        "paper_training_min": lightning_s * (tc.epochs_per_horizon * (H - 1) + tc.final_epochs) / 60,
        **adam,
        **seeds,
    }


def _adam_ab(arch: str, M: int, lr: float, weight_decay: float, steps: int = 200, repeats: int = 5) -> Dict[str, Any]:
    """One optimizer step on the stacked weights of 1 and 3 members: :class:`Adam` with
    csrc/adam.cpp's loop against torch's step (:func:`torch_adam`, the same bits), timed in
    turn (the fastest of ``repeats`` runs of ``steps`` steps each)."""
    out: Dict[str, Any] = {"adam_loop": adam_kernel_exact()}
    for E in (1, 3):
        torch.manual_seed(0)
        ens = SeedEnsemble([build_model(arch, M) for _ in range(E)])
        opt = Adam(ens.parameters(), lr=lr, weight_decay=weight_decay, foreach=True)
        gen = torch.Generator().manual_seed(0)
        for p in ens.parameters():
            p.grad = torch.randn(p.shape, generator=gen)
        best = {"loop": float("inf"), "torch": float("inf")}
        for _ in range(repeats + 1):  # the first round warms up
            for kind in best:
                with torch_adam() if kind == "torch" else contextlib.nullcontext():
                    t = time.perf_counter()
                    for _ in range(steps):
                        opt.step()
                    best[kind] = min(best[kind], (time.perf_counter() - t) / steps)
        out[f"adam_step_ms_e{E}"] = 1e3 * best["loop"]
        out[f"adam_step_ms_e{E}_torch"] = 1e3 * best["torch"]
        out[f"adam_loop_speedup_e{E}"] = best["torch"] / best["loop"]
    return out


def _train_lstm(params: Any, blocks: Path, root: Path, workers: int) -> None:
    """Variant ``lstm``'s seeds under ``root`` (a module-level function: a spawned worker runs it)."""
    train_seeds(params, "lstm", blocks, root / "models", root / "live", workers=workers, cache_dir=root / "cache",
                progress=False)


def _seeds_throughput(args: argparse.Namespace, blocks: Path, train_windows: int) -> Dict[str, Any]:
    """Wall-clock seconds of :func:`train_seeds` for ``args.seeds`` seeds with 1 worker and
    with ``train.workers``, as seeds x windows per second."""
    (blocks / "stats.json").write_text("{}")
    # variant lstm: one phase at H of (H - 1) x epochs_per_horizon + final_epochs epochs
    H = load_params(PROJECT_ROOT).train.horizon
    final = max(1, args.seed_epochs - (H - 1)) if args.seed_epochs else 1  # lstm: one phase, all epochs at H
    params = load_params(PROJECT_ROOT, overrides=[
        f"train.seeds=[{','.join(str(s) for s in range(args.seeds))}]",
        "train.epochs_per_horizon=1", f"train.final_epochs={final}",
    ] + ([f"train.batch_size={args.batch_size}"] if args.batch_size else []))
    epochs = params.train.epochs_per_horizon * (params.train.horizon - 1) + params.train.final_epochs
    out: Dict[str, Any] = {"seeds": args.seeds, "seed_epochs": epochs, "workers": params.train.workers}
    for workers in sorted({1, params.train.workers}):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            _train_lstm(params, blocks, Path(tmp) / "a", workers)
            wall = time.perf_counter() - t
        out[f"seeds_wall_s_w{workers}"] = wall
        out[f"seed_windows_per_s_w{workers}"] = args.seeds * epochs * train_windows / wall
        out[f"seed_epoch_s_w{workers}"] = wall * workers / (args.seeds * epochs)  # CPU-seconds per seed-epoch
    if params.train.workers >= 2:
        with tempfile.TemporaryDirectory() as tmp:
            # spawn, as train_seeds does; the other variant starts first, this one trains meanwhile
            ctx = multiprocessing.get_context("spawn")
            t = time.perf_counter()
            with concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx) as pool:
                other = pool.submit(_train_lstm, params, blocks, Path(tmp) / "b", 1)
                _train_lstm(params, blocks, Path(tmp) / "a", 1)
                other.result()
            wall = time.perf_counter() - t
        out["side_by_side_wall_s"] = wall
        out["side_by_side_to_one_after_other"] = wall / (2 * out[f"seeds_wall_s_w{params.train.workers}"])
    return out


def describe(r: Dict[str, Any]) -> str:
    return "\n".join([
        f"train ({r['arch']}, L={r['history_blocks']}, H={r['horizon']}, batch {r['batch_size']}, "
        f"{r['threads']} thread(s)): {r['train_windows']} train / {r['val_windows']} val windows, "
        f"{r['steps_per_epoch']} steps per epoch",
        f"  Lightning epoch (train + val): {r['epoch_s']:.2f} s ({r['ms_per_step']:.2f} ms/step)",
        f"  plain PyTorch loop:            {r['plain_epoch_s']:.2f} s (with torch's Adam step: "
        f"{r['plain_epoch_s_torch_adam']:.2f} s, x{r['adam_loop_epoch_speedup']:.2f})",
        f"  Lightning overhead ratio:      {r['lightning_overhead_ratio']:.2f}",
        f"  one variant at the paper's 60 epochs: ~{r['paper_training_min']:.1f} min",
        f"  optimizer step, 1 / 3 members: {r['adam_step_ms_e1']:.3f} / {r['adam_step_ms_e3']:.3f} ms"
        + (f" (csrc/adam.cpp's loop; torch's step {r['adam_step_ms_e1_torch']:.3f} / {r['adam_step_ms_e3_torch']:.3f} ms: "
           f"x{r['adam_loop_speedup_e1']:.1f} / x{r['adam_loop_speedup_e3']:.1f})" if r["adam_loop"] else
           " (torch's step: csrc/adam.cpp's loop does not give its bits here)"),
        *([f"  {r['seeds']} seeds x {r['seed_epochs']} epochs (train_seeds, lstm, incl. validation, logging, start-up):"]
          + [f"    {w} worker(s): {r[f'seeds_wall_s_w{w}']:.1f} s wall = {r[f'seed_windows_per_s_w{w}']:.0f} "
             f"seeds x windows/s, {r[f'seed_epoch_s_w{w}']:.2f} core-s per seed-epoch"
             for w in sorted({1, r['workers']})] if r.get("seeds") else []),
        *([f"  two variants side by side (each's {r['seeds']} seeds as one ensemble, one process each): "
           f"{r['side_by_side_wall_s']:.1f} s wall = {r['side_by_side_to_one_after_other']:.2f} x the two "
           f"one after the other with {r['workers']} workers"] if "side_by_side_wall_s" in r else []),
    ])
