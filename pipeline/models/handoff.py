"""Handing seeds from a training group to an idle worker, at an epoch end.

``train.seeds`` = 3 on ``train.workers`` = 2 makes a group of 2 seeds (one ensemble) and a
group of 1; the single seed finishes first and its core then idles (the 2-seed ensemble
costs ~1.6x one seed).  So when a worker is idle, the bigger group stops at its next epoch
end and splits: its checkpoint becomes one checkpoint per part (:func:`split_checkpoint`),
keyed like a group of those seeds, and each part resumes from its own, one in the idle
worker.  A member's arithmetic does not depend on the ensemble it is in (``ensemble.py``),
and resuming is exact, so the files are the same bytes whether and when the hand-off
happens: it changes only which process computes which epoch.

A hand-off leaves a note in the group's checkpoint directory (``HANDOFF_FILE``): a run
killed after it resumes each part from its own checkpoint instead of the whole group from
epoch 0.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Callable, Dict, List, Sequence

import lightning.pytorch as pl
import torch

from pipeline.atomic import atomic_write_text

HANDOFF_FILE = "handoff.json"


class HandedOff(Exception):
    """A group stopped at an epoch end and split: ``parts`` (lists of seeds) each resume from
    their own checkpoint; ``seconds`` the group trained before (0: split by an earlier run);
    ``group_dir`` the group's checkpoint directory (its note; delete it once the parts are
    done).  Raised by ``train_group``; ``train_seeds`` runs the parts."""

    def __init__(self, parts: Sequence[Sequence[int]], epoch: int, group_dir: Path, seconds: float = 0.0) -> None:
        super().__init__(f"seeds handed off after epoch {epoch + 1}: {' + '.join(map(str, map(list, parts)))}")
        self.parts = [list(p) for p in parts]
        self.epoch = epoch
        self.group_dir = group_dir
        self.seconds = seconds


def halves(seeds: Sequence[int]) -> List[List[int]]:
    """The two parts a group splits into: the first ``ceil(n / 2)`` seeds stay, the rest move."""
    k = (len(seeds) + 1) // 2
    return [list(seeds[:k]), list(seeds[k:])]


class HandOff(pl.Callback):
    """Stop the fit at the first epoch end at which ``idle()`` is true (a worker has nothing
    to do), unless it is the last epoch; :attr:`epoch` is that epoch (None: never).  The
    checkpoint of that epoch is saved after this hook (Lightning runs ``ModelCheckpoint``
    last), so the parts resume from it."""

    def __init__(self, idle: Callable[[], bool]) -> None:
        super().__init__()
        self.idle = idle
        self.epoch: int | None = None

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.current_epoch + 1 < trainer.max_epochs and self.idle():
            self.epoch = trainer.current_epoch
            trainer.should_stop = True


def _rows(x: Any, idx: List[int]) -> Any:
    return x[idx].clone() if torch.is_tensor(x) else [x[i] for i in idx]


def split_checkpoint(checkpoint: Dict[str, Any], members: int, idx: List[int], old_dir: Path,
                     new_dir: Path) -> Dict[str, Any]:
    """The Lightning checkpoint of a fused :class:`~pipeline.models.ensemble.SeedEnsemble`
    group of ``members`` reduced to the members ``idx``, as that group's own run would have
    saved it at the same epoch.

    Per member: the stacked weights' rows (``state_dict``), Adam's moments (``E x ...``; its
    ``step`` is shared), :class:`~pipeline.models.early_stopping.BestValidation`'s lists and
    the module's ``history``; the loops' progress is the group's.  The rows are copied into
    fresh tensors (aligned, as a group of those seeds has them).  ``ModelCheckpoint``'s paths
    move from ``old_dir`` to ``new_dir``."""
    for k, v in checkpoint["state_dict"].items():
        if not k.startswith("model.weights.") or v.shape[0] != members:
            raise ValueError(f"split_checkpoint: {k} is not a stacked weight of {members} members")
    out = dict(checkpoint)
    out["state_dict"] = {k: _rows(v, idx) for k, v in checkpoint["state_dict"].items()}
    opts = []
    for opt in checkpoint["optimizer_states"]:
        state = {}
        for i, s in opt["state"].items():
            for k, v in s.items():
                if torch.is_tensor(v) and v.dim() > 0 and v.shape[0] != members:
                    raise ValueError(f"split_checkpoint: optimizer state {k} of parameter {i} is not stacked")
            # a 0-d tensor (Adam's step) is shared by the members
            state[i] = {k: (_rows(v, idx) if torch.is_tensor(v) and v.dim() > 0 else v) for k, v in s.items()}
        opts.append({**opt, "state": state})
    out["optimizer_states"] = opts
    callbacks = {}
    for key, state in checkpoint.get("callbacks", {}).items():
        if key == "BestValidation":
            state = {k: (_rows(v, idx) if len(v) == members else v) for k, v in state.items()}
        elif key.startswith("ModelCheckpoint"):
            state = {k: (v.replace(str(old_dir), str(new_dir)) if isinstance(v, str) else v) for k, v in state.items()}
        callbacks[key] = state
    out["callbacks"] = callbacks
    out["history"] = _rows(checkpoint["history"], idx)
    return out


def hand_off(group_dir: Path, seeds: Sequence[int], parts: Sequence[Sequence[int]],
             part_dir: Callable[[Sequence[int]], Path], epoch: int) -> None:
    """Split ``group_dir/last.ckpt`` (the group of ``seeds``) into ``part_dir(part)/last.ckpt``
    for each part, with each seed's live directory; then note the parts in ``group_dir`` and
    delete its checkpoints (the parts hold all of it)."""
    last = group_dir / "last.ckpt"
    checkpoint = torch.load(last, map_location="cpu", weights_only=False)
    for part in parts:
        new_dir = part_dir(part)
        if new_dir.exists():
            shutil.rmtree(new_dir)
        new_dir.mkdir(parents=True)
        idx = [list(seeds).index(s) for s in part]
        tmp = new_dir / "last.ckpt.tmp"
        torch.save(split_checkpoint(checkpoint, len(seeds), idx, group_dir, new_dir), tmp)
        tmp.replace(new_dir / "last.ckpt")
        for s in part:
            live = group_dir / "live" / f"seed{s}"
            if live.exists():
                shutil.copytree(live, new_dir / "live" / f"seed{s}")
    atomic_write_text(group_dir / HANDOFF_FILE, json.dumps({"parts": [list(p) for p in parts], "epoch": epoch}))
    for f in group_dir.glob("*.ckpt"):
        f.unlink()


def handed_off_parts(group_dir: Path) -> tuple | None:
    """``(parts, epoch)`` of a group that handed off (its note), else None."""
    note = group_dir / HANDOFF_FILE
    if not note.exists():
        return None
    data = json.loads(note.read_text())
    return [list(p) for p in data["parts"]], int(data["epoch"])
