"""The two objectives: what one Optuna trial runs and the number it returns.

Every trial loads the project's params (``params.yaml`` + profiles + ``--set`` + the
space's budget + the trial's values, as ``dotted.key=value`` overrides through
:func:`pipeline.config.load_params`) and calls the project's own code:

* ``train``: :func:`pipeline.models.train.train_variant` in a scratch directory, with the
  Lightning pruning callback reporting ``val_loss_h`` (the validation loss at
  H = ``train.horizon``, comparable across curriculum epochs) each epoch; the value is the
  final validation MSE at H (normalized units).
* ``mpc``: :func:`pipeline.evaluation.closed_loop.run_closed_loop` with the trained
  ``models/<name>`` on the *seen* classes only; the value is the mean over closed-loop
  trials of the time to cut, a failed trial counting ``mpc.timeout_s x failure_penalty``.
  The MPC's own cost is never the objective (it is what is being tuned).
* ``calibrate``: :func:`pipeline.data.replay.run_replay` of every recording of the class
  (``data/recordings/<object>/*.npz``, imported with ``python -m pipeline.recordings
  import``) with the trial's material constants; the value is the mean over recordings of
  the replay error over time, ``rmse_f_z / peak real f_z + rmse_p_z / real Z travel``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, List, Sequence

import optuna

from pipeline.config import Params, load_params
from pipeline.tune.spaces import Space, to_overrides

BLOCK_FILES = ("train.npz", "val.npz", "stats.json")
STATS_FILE = Path("data") / "blocks" / "stats.json"
PRUNE_MONITOR = "val_loss_h"  # DynamicsModule: the loss at train.horizon in every epoch


class PrerequisiteError(RuntimeError):
    """An input the study needs (blocks, a trained model) is missing."""


def blocks_dir_for(root: Path) -> Path:
    """``root/data/blocks``, checked: the train study needs the preprocess stage's outs."""
    blocks = Path(root) / "data" / "blocks"
    missing = [f for f in BLOCK_FILES if not (blocks / f).exists()]
    if missing:
        raise PrerequisiteError(
            f"{blocks}: missing {', '.join(missing)}; run `dvc repro preprocess` first")
    return blocks


def model_dir_for(root: Path, model: str) -> Path:
    """``root/models/<model>``, checked: the mpc study needs the trained model (a
    ``model.pt`` there or in a ``seed<s>/`` sub-directory, as :mod:`pipeline.models.io`)."""
    path = Path(root) / "models" / model
    if not (path / "model.pt").exists() and not list(path.glob("seed*/model.pt")):
        raise PrerequisiteError(
            f"{path}: no trained model; run `dvc repro train@{model}` first")
    stats = Path(root) / STATS_FILE
    if not stats.exists():
        raise PrerequisiteError(f"{stats}: missing (the MPC normalizes with it); run `dvc repro preprocess` first")
    return path


def trial_params(trial: optuna.Trial, space: Space, root: Path, base: Params,
                 base_overrides: Sequence[str], profiles: Sequence[str]) -> Params:
    """Suggest the space's values for ``trial`` and load the params they make."""
    values = {d.key: d.suggest(trial) for d in space.dimensions}
    overrides = list(base_overrides) + space.budget_overrides() + to_overrides(values, base)
    return load_params(root, overrides=overrides, profiles=list(profiles))


def make_train_objective(space: Space, root: Path, base: Params, base_overrides: Sequence[str],
                         profiles: Sequence[str]) -> Callable[[optuna.Trial], float]:
    """Validation MSE at H = ``train.horizon`` of variant ``space.model`` (minimize)."""
    blocks = blocks_dir_for(root)  # before the heavy imports: a missing input fails fast
    from optuna_integration import PyTorchLightningPruningCallback

    from pipeline.models.train import train_variant

    def objective(trial: optuna.Trial) -> float:
        params = trial_params(trial, space, root, base, base_overrides, profiles)
        pruning = PyTorchLightningPruningCallback(trial, monitor=PRUNE_MONITOR)
        with tempfile.TemporaryDirectory(prefix="tune-") as scratch:
            result = train_variant(params, space.model, blocks, Path(scratch) / "model",
                                   seed=params.train.seeds[0], callbacks=[pruning], resume=False,
                                   cache_dir=Path(scratch) / "cache")
        trial.set_user_attr("epochs", int(result["epochs"]))
        trial.set_user_attr("train_loss", float(result["train_loss"]))
        return float(result["val_loss"])

    return objective


def closed_loop_score(results: Sequence[Any], timeout_s: float, failure_penalty: float) -> Dict[str, Any]:
    """The task outcome of closed-loop trials: the mean over trials of the time to cut, a
    failed trial (timeout, torque limit, ...) counting ``timeout_s x failure_penalty``.

    ``results``: :class:`pipeline.evaluation.closed_loop.TrialResult` items.  Returns
    ``score`` and the closed loop's own :func:`summarize` ``overall`` metrics.
    """
    from pipeline.evaluation.closed_loop import summarize

    if not results:
        raise ValueError("closed loop: no trials ran")
    penalized = [float(r.time_to_cut_s) if r.success else timeout_s * failure_penalty for r in results]
    return {"score": sum(penalized) / len(penalized), **summarize(results)["overall"]}


def seen_classes(params: Params) -> List[str]:
    return [name for name, c in params.classes.items() if c.split == "seen"]


def make_mpc_objective(space: Space, root: Path, base: Params, base_overrides: Sequence[str],
                       profiles: Sequence[str]) -> Callable[[optuna.Trial], float]:
    """Closed-loop time to cut on seen classes with failures penalized (minimize)."""
    model_dir = model_dir_for(root, space.model)
    from pipeline.evaluation.closed_loop import run_closed_loop
    penalty = float(space.objective.get("failure_penalty", 2.0))
    classes = seen_classes(base)
    if not classes:
        raise PrerequisiteError("classes: no seen class to tune the MPC on")

    def objective(trial: optuna.Trial) -> float:
        params = trial_params(trial, space, root, base, base_overrides, profiles)
        results = run_closed_loop(params, "mpc", model_dir, classes=list(classes),
                                  trials_per_class=params.mpc.trials_per_class,
                                  workers=params.mpc.workers, stats_path=Path(root) / STATS_FILE)
        score = closed_loop_score(results, params.mpc.timeout_s, penalty)
        for key in ("success_rate", "time_to_cut_s", "mean_cost", "trials"):
            trial.set_user_attr(key, score[key])  # for the dashboard; not the objective
        return score["score"]

    return objective


def recordings_for(root: Path, obj: str, params: Params) -> List[Path]:
    """The imported recordings of class ``obj`` (``data/recordings/<obj>/*.npz``, the folder that
    ``preprocess.source: recordings`` reads), checked."""
    folder = Path(root) / "data" / "recordings"
    files = sorted((folder / obj).glob("*.npz"))
    if not files:
        raise PrerequisiteError(f"{folder / obj}: no recordings of '{obj}'; import them with "
                                f"`python -m pipeline.recordings import SRC {folder}`")
    return files


def replay_error(out: Dict[str, Any], real_travel_mm: float) -> float:
    """One replay's error over time: force RMSE / real peak + position RMSE / real Z travel."""
    return (float(out["rmse_f_z_n"]) / max(float(out["real"]["peak_force_z_n"]), 1.0)
            + float(out["rmse_p_z_mm"]) / max(real_travel_mm, 1.0))


def make_calibrate_objective(space: Space, root: Path, base: Params, base_overrides: Sequence[str],
                             profiles: Sequence[str]) -> Callable[[optuna.Trial], float]:
    """Mean replay error of the class's recordings with the trial's material constants (minimize)."""
    from pipeline.data.trial import load_trial
    from pipeline.sim.env import CuttingEnv
    from pipeline.data.replay import compare, run_replay

    obj = space.model
    recordings = [(str(f), load_trial(f)) for f in recordings_for(root, obj, base)]

    def objective(trial: optuna.Trial) -> float:
        params = trial_params(trial, space, root, base, base_overrides, profiles)
        errors, peaks, descents = [], [], []
        with CuttingEnv(params.sim) as env:
            for where, rec in recordings:
                out = compare(run_replay(params, rec, obj, where=where, env=env))
                travel = (out["real"]["mean_descent_mm_s"] * out["real"]["duration_s"])
                errors.append(replay_error(out, travel))
                peaks.append(out["sim"]["peak_force_z_n"] / max(out["real"]["peak_force_z_n"], 1e-9))
                descents.append(out["sim"]["mean_descent_mm_s"] / max(out["real"]["mean_descent_mm_s"], 1e-9))
        trial.set_user_attr("median_peak_ratio", float(sorted(peaks)[len(peaks) // 2]))
        trial.set_user_attr("median_descent_ratio", float(sorted(descents)[len(descents) // 2]))
        return float(sum(errors) / len(errors))

    return objective


OBJECTIVES = {"train": make_train_objective, "mpc": make_mpc_objective, "calibrate": make_calibrate_objective}
PREREQUISITES: Dict[str, Callable[[Path, str], Path]] = {
    "train": lambda root, model: blocks_dir_for(root),
    "mpc": model_dir_for,
    "calibrate": lambda root, obj: Path(root),  # the recordings are checked with the params, in the objective
}
