"""Open-loop prediction error of a dynamics model against the horizon (the paper's Fig. 3
and Table II), and the constant-velocity baseline every learned model must beat.

A *predictor* has the call signature of :func:`pipeline.models.rollout.rollout` with the
model bound, plus the trials' gain: ``predictor(history, future_f_r, ka) -> dp_hat`` with
``history`` ``B x L x M x 9`` normalized blocks, ``future_f_r`` ``B x H x M x 3`` normalized
reference forces, ``ka`` ``B x 3`` the windows' trial Ka and ``dp_hat`` ``B x H x M x 3``
normalized predicted displacements.  A learned model is :func:`model_predictor` (the
rollout; it ignores ``ka``); the baselines are :func:`const_velocity` and the damping law
(:class:`pipeline.models.damping_law.DampingLawPredictor` with each trial's Ka), also with the
reference forces one block late (:func:`lagged_damping_law_predictor`, the ``paper``
pairing's information).  One evaluation function serves all.

Regimes: every metric is also given per regime of the trials (``trial_regime`` of the
blocks): ``tracking`` (the paper's tracking controller, whose ``f_r`` is feedback of the
positions) and ``exploration`` (reference forces held per block, the MPC's regime; see
:mod:`pipeline.data.exploration`).  A predictor that reads the positions from the tracking
controller's feedback scores well on tracking and badly on exploration windows.

Error definition (``horizon_error: per block`` in every metrics file):

* The error is computed on the *relative displacements* of the blocks (the model's target),
  denormalized with the training :class:`~pipeline.data.normalize.Normalizer` and expressed
  in mm^2.
* ``MSE(h)`` is **per block**, not cumulative: the mean over windows and the M x 3 entries of
  the h-th predicted block of a recursive rollout of ``max_horizon`` blocks.  All horizons use
  the same windows (those with ``L + max_horizon`` blocks inside one trial), so the curve is
  comparable across h.
* The test MSE at ``H`` is the mean over windows of ``L + H`` blocks, the H predicted blocks
  and their M x 3 entries; *seen* / *unseen* group the windows by the trial's ``trial_role``,
  *total* pools all windows (it is not the mean of the two group means).
* ``test_mse_mm2.<regime>.<role>.h1`` / ``.h<H>``: on the same windows of ``L + H`` blocks
  (``H = evaluate.test_horizon``), the first predicted block alone / the mean over the H
  blocks; ``test_mse_z_mm2`` the same on the Z entries alone (M per block).
* ``test_mse_by_ka_mm2.<regime>.<role>.ka=<Ka>.h1`` / ``.h<H>``: the same (all axes), for
  the windows of the trials run at each admittance gain (the test split's ``collect.test_ka``;
  a trial's Y gain, 3 significant digits).  It shows whether a model generalizes over the
  gain, which the damping law is given.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from pipeline.atomic import atomic_write_text
from pipeline.config import Params
from pipeline.data.blocks import FEATURES
from pipeline.data.datasets import BlocksFormatError, BlockWindows, load_split
from pipeline.data.normalize import Normalizer
from pipeline.models.damping_law import DampingLawPredictor
from pipeline.models.io import list_seeds, load_model
from pipeline.models.lstm_dl import fit_split_velocity_lag, identified_damping_law
from pipeline.models.rollout import rollout  # the one multi-step prediction

# m^2 -> mm^2
MM2_PER_M2 = 1.0e6
MAX_KA_GROUPS = 12  # test_mse_by_ka_mm2 is left out when the split has more distinct gains
UNIT = "mm^2"
BASELINES = ("const_velocity", "damping_law", "damping_law_lagged", "damping_law_identified")
ROLES = ("seen", "unseen")
REGIMES = ("tracking", "exploration")
SPLIT_ARRAYS = ("blocks", "trial_start", "trial_id", "trial_class", "trial_role")
# short, so `dvc metrics show` stays readable; the module docstring has the full definition
DEFINITION = "per block"

Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class EvaluationError(ValueError):
    """An input of the evaluation is missing or unusable; the message names the file."""


# --------------------------------------------------------------------------- predictors
def const_velocity(history: torch.Tensor, future_f_r: torch.Tensor, ka: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Constant-velocity extrapolation: every future block repeats the displacements of the
    last history block (the knife keeps moving as it just did, whatever the reference force).

    history ``B x L x M x 9`` and future_f_r ``B x H x M x 3`` (normalized) ->
    ``B x H x M x 3`` normalized displacements.  Repeating in normalized units equals
    repeating in physical units: the normalization is affine per feature.
    """
    last_dp = history[:, -1:, :, FEATURES["dp"]]  # B x 1 x M x 3
    horizon = future_f_r.shape[1]
    return last_dp.expand(-1, horizon, -1, -1).clone()


def model_predictor(model: torch.nn.Module) -> Predictor:
    """The learned model as a predictor: the shared rollout with ``model`` bound (``ka`` is
    not a model input; it is ignored)."""
    model.eval()
    bound = functools.partial(rollout, model)

    def predict(history: torch.Tensor, future_f_r: torch.Tensor, ka: Optional[torch.Tensor] = None) -> torch.Tensor:
        return bound(history, future_f_r)

    return predict


def damping_law_predictor(normalizer: Normalizer, dt: float) -> Predictor:
    """The damping-law baseline: ``u = Ka (f_s - f_r)`` integrated with each window's trial
    Ka and ``f_s`` held at the last history block (:mod:`pipeline.models.damping_law`)."""
    law = DampingLawPredictor(normalizer, dt)

    def predict(history: torch.Tensor, future_f_r: torch.Tensor, ka: Optional[torch.Tensor] = None) -> torch.Tensor:
        if ka is None or not bool(torch.all(torch.isfinite(ka))):
            raise EvaluationError("damping_law: a window's trial has no Ka (trial_ka NaN in the blocks file; "
                                  "re-run preprocess on trials whose meta has gains.ka or ka)")
        return law(history, future_f_r, ka)

    return predict


def lagged_damping_law_predictor(normalizer: Normalizer, dt: float) -> Predictor:
    """The damping law given only the reference forces the ``paper`` pairing gives a model
    (:mod:`pipeline.models.rollout`): predicted block ``h`` integrates the f_r of block
    ``h - 1`` (the last history block's for ``h = 1``), not its own.  The information
    -matched physics prior of the paper's variants: the gap between it and
    :func:`damping_law_predictor` is what the one block of f_r the pairing withholds is worth."""
    law = damping_law_predictor(normalizer, dt)

    def predict(history: torch.Tensor, future_f_r: torch.Tensor, ka: Optional[torch.Tensor] = None) -> torch.Tensor:
        lagged = torch.cat([history[:, -1:, :, FEATURES["f_r"]].expand(future_f_r.shape[0], 1, -1, -1),
                            future_f_r[:, :-1]], dim=1)  # K x H x M x 3
        return law(history, lagged, ka)

    return predict


def identified_damping_law_predictor(normalizer: Normalizer, dt: float, lag: float, block_size: int) -> Predictor:
    """The damping law with Ka identified per window from its history and the arm's velocity
    lag ``lag`` (:func:`pipeline.models.lstm_dl.identified_damping_law`): LSTM-DL's prior
    alone, i.e. its untrained model.  The physics a learned residual has to improve on; it
    needs no trial Ka (the recordings' commanded Ka is not what the arm does)."""
    return model_predictor(identified_damping_law(normalizer, dt, lag=lag, block_size=block_size))


# --------------------------------------------------------------------------- split files
def check_split(path: Path | str) -> int:
    """Fail early, naming the file, if a ``data/blocks/<split>.npz`` is missing or malformed
    (:func:`~pipeline.data.datasets.load_split`, with every array evaluation reads); returns
    the file's block size ``M``."""
    try:
        return int(load_split(path, SPLIT_ARRAYS).blocks.shape[1])
    except BlocksFormatError as exc:
        raise EvaluationError(str(exc)) from exc


def _window_roles(windows: BlockWindows) -> np.ndarray:
    """``(NW,)`` role (seen | unseen) of each window's trial."""
    if windows.role is None:
        raise EvaluationError(f"{windows.path}: missing trial_role (re-run the preprocess stage)")
    return windows.role


# --------------------------------------------------------------------------- the error
def window_errors(
    predictor: Predictor,
    windows: BlockWindows,
    normalizer: Normalizer,
    batch_size: int,
) -> np.ndarray:
    """Squared error of every window, predicted block and axis, summed over its M steps.

    Each batch of windows (:class:`pipeline.data.datasets.BlockWindows`) gives the predictor
    the ``B x L x M x 9`` history, the future ``B x H x M x 3`` reference forces and the
    windows' trial Ka ``B x 3``; its ``B x H x M x 3`` prediction is compared with the true
    displacements after denormalization.  Returns ``(NW, H, 3)`` float64 in mm^2.
    """
    # denormalizing a difference only scales it: (a*s + m) - (b*s + m) = (a - b)*s
    scale = torch.as_tensor(normalizer.std[FEATURES["dp"]], dtype=torch.float64)
    out = np.empty((len(windows), windows.horizon, 3), dtype=np.float64)
    with torch.inference_mode():
        for start in range(0, len(windows), batch_size):
            idx = torch.arange(start, min(start + batch_size, len(windows)))
            hist, future, _ = windows.batch(idx)
            true_dp = future[..., FEATURES["dp"]]
            pred = predictor(hist, future[..., FEATURES["f_r"]], windows.ka[idx])
            if pred.shape != true_dp.shape:
                raise EvaluationError(
                    f"predictor returned shape {tuple(pred.shape)}, expected {tuple(true_dp.shape)} (B x H x M x 3)"
                )
            err = (pred.double() - true_dp.double()) * scale
            out[start:start + len(idx)] = (err.square() * MM2_PER_M2).sum(dim=2).numpy()
    return out


def _windows(split_npz: Path | str, history: int, horizon: int,
             regimes: Optional[Sequence[str]] = None) -> BlockWindows:
    windows = BlockWindows(split_npz, history=history, horizon=horizon, regimes=regimes)
    if len(windows) == 0:
        which = f" of regime {'/'.join(regimes)}" if regimes else ""
        raise EvaluationError(
            f"{split_npz}: no trial{which} has {history} + {horizon} blocks (history + horizon); "
            "lower evaluate.max_horizon / evaluate.test_horizon or collect longer trials"
        )
    return windows


def _curve(errors: np.ndarray, block_size: int, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """``(H,)`` per-block MSE (mm^2) from the ``NW x H x 3`` errors of :func:`window_errors`
    (only the windows of ``mask``, ``(NW,)`` bool, when given)."""
    errors = errors.sum(axis=2)  # NW x H
    if mask is not None:
        errors = errors[mask]
    return errors.mean(axis=0) / (block_size * 3)


def horizon_mse(
    predictor: Predictor,
    split_npz: Path | str,
    normalizer: Normalizer,
    history: int,
    max_horizon: int,
    batch_size: int,
    regimes: Optional[Sequence[str]] = None,
) -> np.ndarray:
    """(max_horizon,) per-block MSE in mm^2 of a recursive rollout of ``max_horizon`` blocks
    over every window of the split (entry h-1 is the error of the h-th predicted block);
    ``regimes``: only the windows of trials of these regimes."""
    windows = _windows(split_npz, history, max_horizon, regimes)
    return _curve(window_errors(predictor, windows, normalizer, batch_size), windows.block_size)


def _regime_curve(errors: np.ndarray, windows: BlockWindows, regime: str) -> Optional[np.ndarray]:
    """:func:`horizon_mse` of one regime from the split's window errors (the same windows a
    ``regimes=[regime]`` split gives, in the same order), None if it has no such window."""
    mask = windows.regime == regime
    return _curve(errors, windows.block_size, mask) if mask.any() else None


def test_mse(
    predictor: Predictor,
    split_npz: Path | str,
    normalizer: Normalizer,
    history: int,
    horizon: int,
    batch_size: int,
) -> Dict[str, Optional[float]]:
    """Mean MSE (mm^2) over the ``horizon`` predicted blocks on the split, for the windows of
    seen-class trials, unseen-class trials and all of them (pooled): ``{seen, unseen, total}``.
    A role without a window (no trial, or none long enough) is ``None``."""
    windows = _windows(split_npz, history, horizon)
    return _test_mse(windows, window_errors(predictor, windows, normalizer, batch_size))


def _test_mse(windows: BlockWindows, errors: np.ndarray) -> Dict[str, Optional[float]]:
    """:func:`test_mse` from the split's ``NW x H x 3`` window errors."""
    roles = _window_roles(windows)
    per_window = errors.sum(axis=2).mean(axis=1) / (windows.block_size * 3)  # every window has H x M x 3 entries
    out: Dict[str, Optional[float]] = {}
    for role in ROLES:
        mask = roles == role
        out[role] = float(per_window[mask].mean()) if mask.any() else None
    out["total"] = float(per_window.mean())
    return out


def regime_table(
    predictor: Predictor,
    split_npz: Path | str,
    normalizer: Normalizer,
    history: int,
    horizon: int,
    batch_size: int,
) -> Dict[str, dict]:
    """Test MSE per regime, role and horizon, all axes and Z alone, and per trial gain.

    Returns ``{"xyz": T, "z": T, "by_ka": K}`` with ``T[regime][role] = {"h1": .., "h<H>": ..}``
    (mm^2; regime ``tracking`` | ``exploration``, role ``seen`` | ``unseen`` | ``total``; None
    without a window), on the windows of ``L + horizon`` blocks (see the module docstring);
    ``K[regime][role]["ka=<Ka>"]`` the same on all axes for the windows of each trial Ka
    (``{}`` without Ka or with more than ``MAX_KA_GROUPS`` of them)."""
    windows = _windows(split_npz, history, horizon)
    return _regime_table(windows, window_errors(predictor, windows, normalizer, batch_size), horizon)


def _regime_table(windows: BlockWindows, errors: np.ndarray, horizon: int) -> Dict[str, dict]:
    """:func:`regime_table` from the split's ``NW x H x 3`` window errors."""
    roles = _window_roles(windows)
    regimes = windows.regime
    M = windows.block_size
    per_axes = {"xyz": (errors.sum(axis=2), 3 * M), "z": (errors[..., 2], M)}  # NW x H, entries per block
    out: Dict[str, dict] = {}
    for name, (err, entries) in per_axes.items():
        table: Dict[str, dict] = {}
        for regime in REGIMES:
            table[regime] = {}
            for role in ROLES + ("total",):
                mask = (regimes == regime) & ((roles == role) if role != "total" else True)
                if not np.any(mask):
                    table[regime][role] = {"h1": None, f"h{horizon}": None}
                    continue
                table[regime][role] = {"h1": float(err[mask, 0].mean() / entries),
                                       f"h{horizon}": float(err[mask].mean() / entries)}
        out[name] = table
    out["by_ka"] = _gain_table(per_axes["xyz"][0] / per_axes["xyz"][1], windows, roles, horizon)
    return out


def _gain_table(err: np.ndarray, windows: BlockWindows, roles: np.ndarray, horizon: int) -> Dict[str, dict]:
    """``{regime: {role: {"ka=<Ka>": {"h1", "h<H>"}}}}`` from the ``NW x H`` per-entry errors."""
    ka = windows.ka[:, 1].numpy()  # one gain per trial (the Y axis', the sawing direction)
    rounded = np.array([float(f"{k:.3g}") if np.isfinite(k) else np.nan for k in ka])
    gains = np.unique(rounded[np.isfinite(rounded)])
    if not len(gains) or len(gains) > MAX_KA_GROUPS:
        return {}
    table: Dict[str, dict] = {}
    for regime in REGIMES:
        table[regime] = {}
        for role in ROLES + ("total",):
            cells = {}
            for g in gains:
                mask = (windows.regime == regime) & (rounded == g) & ((roles == role) if role != "total" else True)
                if np.any(mask):
                    cells[f"ka={g:g}"] = {"h1": float(err[mask, 0].mean()), f"h{horizon}": float(err[mask].mean())}
            table[regime][role] = cells
    return table


test_mse.__test__ = False  # type: ignore[attr-defined]  # not a pytest test despite its name


# --------------------------------------------------------------------------- one variant
def _seed_dirs(params: Params, name: str, models_dir: Path) -> Dict[int, Path]:
    """``{seed: models/<name>/seed<s>}`` for every seed in ``train.seeds``; fails naming the
    missing directory before any evaluation runs."""
    model_dir = models_dir / name
    found = set(int(s) for s in list_seeds(model_dir))
    missing = [s for s in params.train.seeds if int(s) not in found]
    if missing:
        raise EvaluationError(
            f"{model_dir}: no trained model for train.seeds {missing} (found seeds {sorted(found)}); "
            "run the train stage"
        )
    return {int(s): model_dir / f"seed{int(s)}" for s in params.train.seeds}


def _mean_std(values: Sequence[Optional[float]]) -> tuple[Optional[float], Optional[float]]:
    """Mean and sample std (ddof=1) over seeds; None where a value is missing."""
    if any(v is None for v in values):
        return None, None
    arr = np.asarray(values, dtype=np.float64)
    std = float(arr.std(ddof=1)) if arr.size > 1 else 0.0
    return float(arr.mean()), std


def _round(x: Optional[float]) -> Optional[float]:
    # 10 significant digits: stable JSON across platforms, far below any real difference
    return None if x is None or not math.isfinite(x) else float(f"{x:.10g}")


_write_atomic = atomic_write_text


def _nested_mean_std(values: Sequence[Any]) -> tuple[Any, Any]:
    """Mean and sample std over seeds of equally shaped nested dicts of numbers / None."""
    first = values[0]
    if isinstance(first, dict):
        pairs = {k: _nested_mean_std([v[k] for v in values]) for k in first}
        return {k: m for k, (m, _) in pairs.items()}, {k: sd for k, (_, sd) in pairs.items()}
    if isinstance(first, (int, np.integer)) and not isinstance(first, bool):
        return int(first), None  # counts (e.g. ranking states skipped) are the same for every seed
    m, sd = _mean_std(values)
    return _round(m), _round(sd)


def summarize(
    per_seed_horizon: Dict[int, np.ndarray],
    per_seed_test: Dict[int, Dict[str, Optional[float]]],
    test_horizon: int,
    block_s: float,
    per_seed_regime_curves: Optional[Dict[int, Dict[str, Optional[np.ndarray]]]] = None,
    per_seed_tables: Optional[Dict[int, Dict[str, dict]]] = None,
    per_seed_ranking: Optional[Dict[int, Dict[str, Any]]] = None,
) -> tuple[dict, List[dict]]:
    """Metrics dict and CSV rows from the per-seed results (mean and std over seeds when there
    are several; per-seed values are kept)."""
    seeds = sorted(per_seed_horizon)
    several = len(seeds) > 1
    curves = np.stack([per_seed_horizon[s] for s in seeds])  # S x max_horizon
    mean_curve = curves.mean(axis=0)
    std_curve = curves.std(axis=0, ddof=1) if several else np.zeros_like(mean_curve)
    key = f"test_mse_h{test_horizon}_mm2"
    test_mean: Dict[str, Optional[float]] = {}
    test_std: Dict[str, Optional[float]] = {}
    for part in ROLES + ("total",):
        m, s = _mean_std([per_seed_test[seed][part] for seed in seeds])
        test_mean[part], test_std[part] = _round(m), _round(s)
    metrics: dict = {
        key: test_mean,
        "val_mse_by_horizon_mm2": [_round(v) for v in mean_curve],
        # the same curve keyed by horizon so `dvc metrics show` lists it (it skips lists)
        "val_mse_mm2": {f"h{h}": _round(v) for h, v in enumerate(mean_curve, start=1)},
        "unit": UNIT,
        "seeds": seeds,
        "horizon_error": DEFINITION,
    }
    regime_curves: Dict[str, Optional[np.ndarray]] = {}
    if per_seed_regime_curves:
        for regime in REGIMES:
            got = [per_seed_regime_curves[s].get(regime) for s in seeds]
            regime_curves[regime] = None if any(g is None for g in got) else np.stack(got)  # S x max_horizon
        metrics["val_mse_by_regime_mm2"] = {
            r: (None if c is None else [_round(v) for v in c.mean(axis=0)]) for r, c in regime_curves.items()}
    if per_seed_tables:
        tables_mean, tables_std = _nested_mean_std([per_seed_tables[s] for s in seeds])
        metrics["test_mse_mm2"], metrics["test_mse_z_mm2"] = tables_mean["xyz"], tables_mean["z"]
        if tables_mean.get("by_ka"):
            metrics["test_mse_by_ka_mm2"] = tables_mean["by_ka"]
        if several:
            metrics["test_mse_mm2_std"], metrics["test_mse_z_mm2_std"] = tables_std["xyz"], tables_std["z"]
            if tables_mean.get("by_ka"):
                metrics["test_mse_by_ka_mm2_std"] = tables_std["by_ka"]
    if per_seed_ranking:
        rank_mean, rank_std = _nested_mean_std([per_seed_ranking[s] for s in seeds])
        metrics["ranking_spearman"] = rank_mean
        if several:
            metrics["ranking_spearman_std"] = {k: v for k, v in rank_std.items() if k != "skipped"}
    if several:
        metrics[f"{key}_std"] = test_std
        metrics["val_mse_by_horizon_mm2_std"] = [_round(v) for v in std_curve]
        metrics["per_seed"] = {
            f"seed{s}": {key: {k: _round(v) for k, v in per_seed_test[s].items()},
                         "val_mse_by_horizon_mm2": [_round(v) for v in per_seed_horizon[s]]}
            for s in seeds
        }
        for s in seeds:
            if per_seed_tables:
                metrics["per_seed"][f"seed{s}"]["test_mse_mm2"] = _nested_mean_std([per_seed_tables[s]["xyz"]])[0]
            if per_seed_ranking:
                metrics["per_seed"][f"seed{s}"]["ranking_spearman"] = _nested_mean_std([per_seed_ranking[s]])[0]
    rows = []
    for h in range(1, len(mean_curve) + 1):
        row = {"horizon": h, "horizon_s": _round(h * block_s), "mse_mm2": _round(mean_curve[h - 1])}
        if several:
            row["mse_mm2_std"] = _round(std_curve[h - 1])
            for s in seeds:
                row[f"mse_mm2_seed{s}"] = _round(float(per_seed_horizon[s][h - 1]))
        for regime, c in regime_curves.items():
            # "nan" (not empty) keeps the column numeric when a regime has no validation window
            row[f"mse_mm2_{regime}"] = "nan" if c is None else _round(float(c[:, h - 1].mean()))
            if several:
                row[f"mse_mm2_{regime}_std"] = "nan" if c is None else _round(float(c[:, h - 1].std(ddof=1)))
        rows.append(row)
    return metrics, rows


def _csv_text(rows: List[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def evaluate_variant(
    params: Params,
    name: str,
    blocks_dir: Path | str,
    models_dir: Path | str,
    out_metrics: Path | str,
    out_plot: Path | str,
    ranking_states: Path | str | None = None,
    velocity_lag: Optional[float] = None,
) -> dict:
    """Evaluate model variant ``name`` (every seed of ``train.seeds``) or a baseline
    (``const_velocity``, ``damping_law``): the per-block validation MSE curve to
    ``evaluate.max_horizon`` (all windows and per regime), the test MSE at
    ``evaluate.test_horizon`` (seen / unseen / total; per regime, role, h1 / hH, all axes and
    Z) and, with ``ranking_states`` (``data/ranking/states.npz``), the ranking Spearman.
    ``velocity_lag``: the identified law's lag (the ``velocity_lag`` stage's); None fits it on
    the training split.  Writes the metrics JSON and the MSE-vs-horizon CSV; returns the
    metrics dict."""
    blocks_dir, models_dir = Path(blocks_dir), Path(models_dir)
    ev = params.evaluate
    history = params.preprocess.history_blocks
    if name not in BASELINES and name not in params.models:
        raise EvaluationError(
            f"models.{name}: no such model variant (configured: {sorted(params.models)}; "
            f"baselines: {list(BASELINES)})"
        )
    stats = blocks_dir / "stats.json"
    if not stats.exists():
        raise EvaluationError(f"{stats}: normalizer statistics not found (run the preprocess stage)")
    val_npz, test_npz = blocks_dir / "val.npz", blocks_dir / "test.npz"
    block_size = check_split(val_npz)
    check_split(test_npz)
    normalizer = Normalizer.load(stats)
    if block_size != params.preprocess.block_size:
        raise EvaluationError(
            f"{val_npz}: blocks of {block_size} steps but preprocess.block_size is "
            f"{params.preprocess.block_size}; re-run the preprocess stage"
        )
    # the data's own sampling period (preprocess writes it to meta.json), else the params'
    meta_path = blocks_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    step_s = float(meta.get("step_s", 1.0 / params.sim.control_hz))
    block_s = block_size * step_s
    states = None
    if ranking_states is not None:
        from pipeline.evaluation.ranking import RankingError, RankingStates

        try:
            states = RankingStates.load(ranking_states)
        except RankingError as exc:
            raise EvaluationError(str(exc)) from exc

    if name == "const_velocity":
        predictors: Dict[int, Predictor] = {-1: const_velocity}
    elif name == "damping_law":
        predictors = {-1: damping_law_predictor(normalizer, step_s)}
    elif name == "damping_law_lagged":
        predictors = {-1: lagged_damping_law_predictor(normalizer, step_s)}
    elif name == "damping_law_identified":
        if velocity_lag is None:  # the velocity_lag stage's fit, here
            _windows(blocks_dir / "train.npz", history, params.train.horizon)  # a clear error if there are none
            velocity_lag = fit_split_velocity_lag(blocks_dir, history, params.train.horizon, step_s)["velocity_lag"]
        predictors = {-1: identified_damping_law_predictor(normalizer, step_s, velocity_lag, block_size)}
    else:
        predictors = {}
        for seed, d in _seed_dirs(params, name, models_dir).items():
            model, info = load_model(d)
            if int(info["history_blocks"]) != history or int(info["M"]) != block_size:
                raise EvaluationError(
                    f"{d}: model trained with L={info['history_blocks']}, M={info['M']} but the data / "
                    f"params have L={history}, M={block_size}; re-run the train stage"
                )
            predictors[seed] = model_predictor(model)

    per_seed_horizon: Dict[int, np.ndarray] = {}
    per_seed_test: Dict[int, Dict[str, Optional[float]]] = {}
    per_seed_curves: Dict[int, Dict[str, Optional[np.ndarray]]] = {}
    per_seed_tables: Dict[int, Dict[str, dict]] = {}
    per_seed_ranking: Dict[int, Dict[str, Any]] = {}
    # each split's windows are predicted once per seed; every metric of the split is read off
    # those errors (the regimes' curves are the same windows as a regime-filtered split)
    val_windows = _windows(val_npz, history, ev.max_horizon)
    test_windows = _windows(test_npz, history, ev.test_horizon)
    for seed, predictor in tqdm(predictors.items(), desc=f"evaluate {name}", unit="seed", file=sys.stderr,
                                leave=False):
        val_errors = window_errors(predictor, val_windows, normalizer, ev.batch_size)
        per_seed_horizon[seed] = _curve(val_errors, block_size)
        per_seed_curves[seed] = {r: _regime_curve(val_errors, val_windows, r) for r in REGIMES}
        test_errors = window_errors(predictor, test_windows, normalizer, ev.batch_size)
        per_seed_test[seed] = _test_mse(test_windows, test_errors)
        per_seed_tables[seed] = _regime_table(test_windows, test_errors, ev.test_horizon)
        if states is not None:
            from pipeline.evaluation.ranking import ranking_spearman

            per_seed_ranking[seed] = ranking_spearman(predictor, states, normalizer, params)

    metrics, rows = summarize(per_seed_horizon, per_seed_test, ev.test_horizon, block_s,
                              per_seed_curves, per_seed_tables, per_seed_ranking or None)
    if name in BASELINES:
        metrics["seeds"] = []  # deterministic: no training seed
    _write_atomic(Path(out_metrics), json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    _write_atomic(Path(out_plot), _csv_text(rows))
    return metrics
