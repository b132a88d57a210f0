"""Training windows over the preprocessed blocks (``data/blocks/<split>.npz``).

A window is ``L + H`` consecutive blocks inside one trial: ``L`` history blocks and ``H``
future blocks.  Window starts are precomputed from ``trial_start``, and a batch of windows
is gathered with one fancy index, so a DataLoader with a batch sampler (and
:func:`identity_collate`) reads a whole batch without a Python loop over samples.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, Sampler, SequentialSampler

from pipeline.atomic import atomic_write_npz
from pipeline.data.blocks import N_FEATURES

REQUIRED_KEYS = ("blocks", "trial_start", "trial_class")
# every array of a split file, in the order preprocess writes them
SPLIT_ARRAYS = ("blocks", "trial_start", "trial_id", "trial_class", "trial_role", "trial_regime", "trial_ka")
REGIMES = ("tracking", "exploration")

Window = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class BlocksFormatError(ValueError):
    """A blocks file is missing or malformed; the message names the file."""


@dataclass
class SplitData:
    """The concatenated, normalized blocks of one split (the ``<split>.npz`` arrays).

    ``trial_id`` and ``trial_role`` are ``None`` when a file lacks them; ``trial_regime``
    defaults to ``tracking`` and ``trial_ka`` to NaN (files written before the exploration
    regime)."""

    blocks: np.ndarray  # NB x M x 9 float32
    trial_start: np.ndarray  # (NT+1,) int64
    trial_class: np.ndarray  # (NT,) str
    trial_id: Optional[np.ndarray] = None  # (NT,) str
    trial_role: Optional[np.ndarray] = None  # (NT,) str: seen | unseen
    trial_regime: Optional[np.ndarray] = None  # (NT,) str: tracking | exploration (default tracking)
    trial_ka: Optional[np.ndarray] = None  # (NT, 3) float64, NaN if unknown (the default)

    def __post_init__(self) -> None:
        n = len(self.trial_class)
        if self.trial_regime is None:
            self.trial_regime = np.array(["tracking"] * n, dtype=str)
        if self.trial_ka is None:
            self.trial_ka = np.full((n, 3), np.nan)

    @property
    def n_trials(self) -> int:
        return int(self.trial_class.shape[0])

    def trial_blocks(self, i: int) -> np.ndarray:
        """Blocks of trial ``i``: ``NB_i x M x 9``."""
        return self.blocks[self.trial_start[i]:self.trial_start[i + 1]]


def save_split(data: SplitData, path: Path | str) -> Path:
    """Write a split atomically (every array of :data:`SPLIT_ARRAYS`)."""
    return atomic_write_npz(path, {k: getattr(data, k) for k in SPLIT_ARRAYS})


def load_split(path: Path | str, required: Sequence[str] = REQUIRED_KEYS) -> SplitData:
    """Read and check a ``data/blocks/<split>.npz`` written by :func:`save_split`: the one
    reader of the split files.

    Checks existence, readability, the ``required`` arrays (always ``blocks``,
    ``trial_start``, ``trial_class``), ``blocks (NB, M, 9)``, ``trial_start`` offsets
    consistent with the trials, ``trial_regime`` / ``trial_ka`` shapes; raises
    :class:`BlocksFormatError` naming the file.  ``trial_start`` is returned as int64, the
    per-trial labels as ``str`` arrays.
    """
    path = Path(path)
    if not path.exists():
        raise BlocksFormatError(f"{path}: no blocks file (run the preprocess stage)")
    required = tuple(dict.fromkeys((*REQUIRED_KEYS, *required)))
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in required if k not in z.files]
            if missing:
                raise BlocksFormatError(f"{path}: missing {', '.join(missing)}")
            arrays = {k: np.array(z[k]) for k in SPLIT_ARRAYS if k in z.files}
    except BlocksFormatError:
        raise
    except Exception as exc:  # zip / npz errors
        raise BlocksFormatError(f"{path}: not a readable blocks file ({exc})") from exc
    blocks, trial_class = arrays["blocks"], arrays["trial_class"].astype(str)
    trial_start = arrays["trial_start"] = arrays["trial_start"].astype(np.int64)
    if blocks.ndim != 3 or blocks.shape[-1] != N_FEATURES:
        raise BlocksFormatError(f"{path}: blocks must be (NB, M, 9), got {blocks.shape}")
    if (trial_start.ndim != 1 or len(trial_start) != len(trial_class) + 1 or trial_start[0] != 0
            or trial_start[-1] != len(blocks) or np.any(np.diff(trial_start) < 0)):
        raise BlocksFormatError(
            f"{path}: trial_start must be non-decreasing offsets 0..{len(blocks)} with one more "
            f"entry than trial_class ({len(trial_class)})"
        )
    n = len(trial_class)
    for k in ("trial_class", "trial_id", "trial_role", "trial_regime"):
        if k in arrays:
            arrays[k] = arrays[k].astype(str)
            if arrays[k].shape != (n,):
                raise BlocksFormatError(f"{path}: {k} must be ({n},), got {arrays[k].shape}")
    bad = sorted(set(arrays.get("trial_regime", np.array([], str)).tolist()) - set(REGIMES))
    if bad:
        raise BlocksFormatError(f"{path}: trial_regime must be among {REGIMES}, got {bad}")
    if "trial_ka" in arrays:
        arrays["trial_ka"] = arrays["trial_ka"].astype(np.float64)
        if arrays["trial_ka"].shape != (n, 3):
            raise BlocksFormatError(f"{path}: trial_ka must be ({n}, 3), got {arrays['trial_ka'].shape}")
    return SplitData(**arrays)


def window_starts(trial_start: np.ndarray, length: int) -> Tuple[np.ndarray, np.ndarray]:
    """Start block of every window of ``length`` blocks inside one trial, and its trial.

    ``trial_start``: ``(NT+1,)`` offsets.  Returns ``(starts (NW,), trial (NW,))`` int64.
    """
    n = np.diff(trial_start)
    counts = np.maximum(n - length + 1, 0)
    trial = np.repeat(np.arange(len(n)), counts)
    # position inside the trial: 0..count-1, without a loop over trials
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return (trial_start[:-1][trial] + offset).astype(np.int64), trial.astype(np.int64)


class BlockWindows(Dataset):
    """Every ``history + horizon`` block window of one split.

    Item ``i``: ``(history L x M x 9, future H x M x 9, class index)`` float32/int64.
    ``dataset[[i, j, ...]]`` (or ``__getitems__``) returns the batch
    ``(B x L x M x 9, B x H x M x 9, B)`` in one gather.

    Args:
        npz_path: a ``{train,val,test}.npz`` written by ``preprocess``.
        history, horizon: ``L`` and ``H`` in blocks.
        max_samples: keep at most this many windows, evenly spaced over the split
            (deterministic; 0 = all).
        classes: the class names whose index is returned (default: the sorted classes
            of this file); pass the training classes to get comparable indices.
        regimes: keep only the windows of trials of these regimes (``tracking``,
            ``exploration``; default all).

    Per window: ``regime`` (NW,) str, ``role`` (NW,) str (None if the file has no
    ``trial_role``), ``ka`` (NW x 3) the trial's Ka (NaN if unknown),
    ``trial`` (NW,) the trial index in the file.
    """

    def __init__(
        self,
        npz_path: Path | str,
        history: int,
        horizon: int,
        max_samples: int = 0,
        classes: Optional[Sequence[str]] = None,
        regimes: Optional[Sequence[str]] = None,
    ) -> None:
        path = Path(npz_path)
        if history < 1 or horizon < 1:
            raise ValueError(f"BlockWindows: history and horizon must be >= 1, got {history}, {horizon}")
        if max_samples < 0:
            raise ValueError(f"BlockWindows: max_samples must be >= 0, got {max_samples}")
        data = load_split(path)
        blocks, trial_start, trial_class = data.blocks, data.trial_start, data.trial_class
        if regimes is not None and not set(regimes) <= set(REGIMES):
            raise ValueError(f"BlockWindows: regimes must be among {REGIMES}, got {list(regimes)}")
        self.path = path
        self.history, self.horizon = history, horizon
        self.block_size = blocks.shape[1]
        self.classes: List[str] = sorted(set(trial_class.tolist())) if classes is None else list(classes)
        index = {c: i for i, c in enumerate(self.classes)}
        unknown = sorted(set(trial_class.tolist()) - set(index))
        if unknown:
            raise BlocksFormatError(f"{path}: classes {unknown} not in the given class list {self.classes}")
        starts, trial = window_starts(trial_start, history + horizon)
        if regimes is not None:
            keep_regime = np.isin(data.trial_regime[trial], list(regimes))
            starts, trial = starts[keep_regime], trial[keep_regime]
        if max_samples and len(starts) > max_samples:
            keep = np.linspace(0, len(starts) - 1, max_samples).round().astype(np.int64)
            starts, trial = starts[keep], trial[keep]
        trial_index = np.array([index[c] for c in trial_class.tolist()], dtype=np.int64)
        self.blocks = torch.from_numpy(np.ascontiguousarray(blocks, dtype=np.float32))
        self.starts = torch.from_numpy(starts)
        self.trial = torch.from_numpy(trial)
        self.class_index = torch.from_numpy(trial_index[trial] if len(trial) else trial)
        self.regime = data.trial_regime[trial]  # (NW,) str
        self.role = None if data.trial_role is None else data.trial_role[trial]  # (NW,) str, None if the file has no roles
        self.ka = torch.from_numpy(data.trial_ka[trial].reshape(len(trial), 3))  # NW x 3 float64
        # every window as a row of one overlapping view (NB - L - H + 1) x (L+H) x M x 9: a
        # batch is one index_select of whole windows
        n_win, M = max(len(blocks) - history - horizon + 1, 0), self.block_size
        self._windows = self.blocks.as_strided((n_win, history + horizon, M, N_FEATURES),
                                               (M * N_FEATURES, M * N_FEATURES, N_FEATURES, 1))

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, idx: torch.Tensor) -> Window:
        """Windows ``idx (B,)`` -> ``(B x L x M x 9, B x H x M x 9, B)``; an ``E x B`` index
        (one batch per ensemble member) gives ``E x B x ...``."""
        w = self._windows.index_select(0, self.starts[idx].reshape(-1))
        w = w.view(*idx.shape, *w.shape[1:])  # ... x (L+H) x M x 9
        return w[..., : self.history, :, :], w[..., self.history :, :, :], self.class_index[idx]

    def __getitems__(self, indices: Sequence[int]) -> Window:
        return self.batch(torch.as_tensor(indices, dtype=torch.int64))

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, (list, tuple, np.ndarray, torch.Tensor)):
            return self.__getitems__(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range ({len(self)} windows)")
        h, f, c = self.batch(torch.tensor([i]))
        return h[0], f[0], c[0]


class AnnotatedWindows(Dataset):
    """:class:`BlockWindows` with one more tensor per window, gathered with each batch:
    ``extra NW x ...`` (e.g. a prediction prior that depends only on the window, computed once
    instead of every epoch).  ``dataset[idx]`` -> ``(history, future, class index, extra[idx])``."""

    def __init__(self, windows: BlockWindows, extra: torch.Tensor) -> None:
        if extra.shape[0] != len(windows):
            raise ValueError(f"AnnotatedWindows: {extra.shape[0]} rows for {len(windows)} windows of {windows.path}")
        self.windows, self.extra = windows, extra

    def __len__(self) -> int:
        return len(self.windows)

    def batch(self, idx: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`BlockWindows.batch` and the extra rows of ``idx`` (``B`` or ``E x B``)."""
        rows = self.extra.index_select(0, idx.reshape(-1))
        return (*self.windows.batch(idx), rows.view(*idx.shape, *rows.shape[1:]))

    def __getitems__(self, indices: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.batch(torch.as_tensor(indices, dtype=torch.int64))


def identity_collate(batch: Window) -> Window:
    """The DataLoader ``collate_fn`` for :class:`BlockWindows`: batches come ready."""
    return batch


class EpochShuffle(Sampler[int]):
    """A random permutation of ``range(n)`` that depends only on ``(seed, epoch)``.

    Lightning calls ``set_epoch`` at every epoch start (on ``batch_sampler.sampler``), so
    a run resumed from a checkpoint sees the same batches as an uninterrupted one, unlike a
    ``RandomSampler`` whose generator state is not checkpointed.
    """

    def __init__(self, n: int, seed: int) -> None:
        self.n, self.seed, self.epoch = n, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return iter(torch.randperm(self.n, generator=g).tolist())


class EnsembleShuffle(Sampler[torch.Tensor]):
    """The :class:`EpochShuffle` of each of ``seeds``, one row per member: iterating gives the
    ``E`` indices of each position (``orders()`` the whole ``E x n`` table)."""

    def __init__(self, n: int, seeds: Sequence[int]) -> None:
        self.shuffles = [EpochShuffle(n, s) for s in seeds]
        self.n = n

    def set_epoch(self, epoch: int) -> None:
        for s in self.shuffles:
            s.set_epoch(epoch)

    def __len__(self) -> int:
        return self.n

    def orders(self) -> torch.Tensor:
        """``E x n``: row ``e`` is the permutation of ``seeds[e]`` at the current epoch."""
        return torch.tensor([list(s) for s in self.shuffles], dtype=torch.int64)

    def __iter__(self) -> Iterator[torch.Tensor]:
        return iter(self.orders().t())


class EnsembleBatches(Sampler[torch.Tensor]):
    """Per step an ``E x B`` index: row ``e`` is the batch of :class:`EpochShuffle` with
    ``seeds[e]`` (the batches a single-seed run of that seed sees), so each member of a
    :class:`~pipeline.models.ensemble.SeedEnsemble` trains on its own shuffle.

    Lightning calls ``set_epoch`` at every epoch start on the DataLoader's
    ``batch_sampler.sampler`` (not on the batch sampler itself), hence :attr:`sampler`:
    without it every epoch would see epoch 0's batches."""

    def __init__(self, n: int, seeds: Sequence[int], batch_size: int) -> None:
        self.sampler = EnsembleShuffle(n, seeds)
        self.n, self.batch_size = n, batch_size

    def set_epoch(self, epoch: int) -> None:
        self.sampler.set_epoch(epoch)

    def __len__(self) -> int:
        return (self.n + self.batch_size - 1) // self.batch_size

    def __iter__(self) -> Iterator[torch.Tensor]:
        return iter(self.sampler.orders().split(self.batch_size, dim=1))


class StepChunks:
    """``steps`` consecutive batches of ``loader`` as one item, a list of ``steps`` batches
    (fewer at the end of an epoch): one Lightning batch for ``steps`` optimizer steps.

    Lightning's loop costs about 0.4 ms per batch (its hooks, the fetch, the progress
    tracking), a sixth of a paper-size step.  :meth:`DynamicsModule.training_step` takes one
    optimizer step per batch of the list, so the steps, their batches and their order are
    the loader's: the weights do not depend on ``steps``.  :attr:`sampler` and
    :attr:`batch_sampler` are the loader's, so Lightning's ``set_epoch`` at each epoch start
    reaches the shuffle."""

    def __init__(self, loader: DataLoader, steps: int) -> None:
        if steps < 1:
            raise ValueError(f"StepChunks: steps must be >= 1, got {steps}")
        self.loader, self.steps = loader, steps

    @property
    def sampler(self) -> Any:
        return self.loader.sampler

    @property
    def batch_sampler(self) -> Any:
        return self.loader.batch_sampler

    def __len__(self) -> int:
        return -(-len(self.loader) // self.steps)

    def __iter__(self) -> Iterator[List[Window]]:
        batches = iter(self.loader)
        while chunk := list(itertools.islice(batches, self.steps)):
            yield chunk


def window_loader(dataset: BlockWindows | AnnotatedWindows, batch_size: int, shuffle_seed: Optional[int] = None,
                  ensemble_seeds: Optional[Sequence[int]] = None, steps_per_batch: int = 0) -> DataLoader | StepChunks:
    """Batches of windows, gathered in one index per batch (no per-sample collation).

    ``shuffle_seed``: shuffle with :class:`EpochShuffle` (training); None keeps the order.
    ``ensemble_seeds``: ``E x B`` batches, one shuffle per seed (:class:`EnsembleBatches`).
    ``steps_per_batch`` > 0: lists of that many batches (:class:`StepChunks`, training).
    """
    if ensemble_seeds is not None:
        loader = DataLoader(dataset, batch_sampler=EnsembleBatches(len(dataset), ensemble_seeds, batch_size),
                            collate_fn=identity_collate, num_workers=0)
    else:
        order: Sampler[int] = (SequentialSampler(dataset) if shuffle_seed is None
                               else EpochShuffle(len(dataset), shuffle_seed))
        loader = DataLoader(dataset, batch_sampler=BatchSampler(order, batch_size, drop_last=False),
                            collate_fn=identity_collate, num_workers=0)
    return StepChunks(loader, steps_per_batch) if steps_per_batch else loader
