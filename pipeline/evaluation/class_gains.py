"""The tracking controller at each class's own gains (``classes.<c>.gains.cls``) on the
closed loop's objects (:func:`~pipeline.evaluation.closed_loop.plan_trials`: the same sizes
and seeds the MPC meets), summarized per class: docs/materials.md's "Tracking with sawing"
table, printed by ``python -m pipeline.sim tracking``.

Unlike the ``mpc_baseline`` stage (the tracking controller at the general gains that must
do for every class, ``collect.general_gains``, within ``mpc.timeout_s``), this is the
simulator's check that every class can be cut by a controller tuned for it.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from pipeline.config import Params
from pipeline.evaluation.closed_loop import plan_trials

COLUMNS = ("class", "success", "time to board (s)", "peak F_z (N)", "descent (mm/s)", "max 50 ms torque ratio")


def class_gain_summary(params: Params, classes: Optional[Sequence[str]] = None, saw: bool = True,
                       timeout_s: float = 60.0) -> Dict[str, Dict[str, Any]]:
    """Per class: ``trials``, ``successes``, ``time_to_board_s`` ``[min, max]`` of the
    successes (None if none), ``peak_force_z_n`` ``[min, max]``, ``mean_descent_mm_s`` (mean)
    and ``max_torque_ratio`` (max) over its ``mpc.trials_per_class`` trials."""
    from pipeline.data.tracking import run_tracking_trial  # pybullet only where trials are run

    if timeout_s <= 0:
        raise ValueError(f"timeout_s: must be > 0, got {timeout_s}")
    by_class: Dict[str, List[Dict[str, Any]]] = {}
    for spec in plan_trials(params, classes):  # checks the class names before any trial runs
        trial = run_tracking_trial(params, spec.class_name, params.classes[spec.class_name].gains.cls, spec.size,
                                   spec.seed, saw=saw, timeout_s=timeout_s)
        by_class.setdefault(spec.class_name, []).append(trial.meta)
    out: Dict[str, Dict[str, Any]] = {}
    for name, metas in by_class.items():
        board = [m["time_to_board_s"] for m in metas if m["outcome"] == "success"]
        force = [m["peak_force_z_n"] for m in metas]
        out[name] = {
            "trials": len(metas), "successes": len(board),
            "time_to_board_s": [min(board), max(board)] if board else None,
            "peak_force_z_n": [min(force), max(force)],
            "mean_descent_mm_s": float(np.mean([m["mean_descent_mm_s"] for m in metas])),
            "max_torque_ratio": max(m["max_torque_ratio"] for m in metas),
        }
    return out


def markdown_table(summary: Dict[str, Dict[str, Any]]) -> str:
    """:func:`class_gain_summary` as docs/materials.md's table (ranges as ``min–max``)."""
    def span(v: Optional[List[float]]) -> str:
        return "—" if v is None else f"{v[0]:.1f}–{v[1]:.1f}"

    lines = ["| " + " | ".join(COLUMNS) + " |", "| " + " | ".join("---" for _ in COLUMNS) + " |"]
    for name, s in summary.items():
        lines.append(f"| {name} | {s['successes']}/{s['trials']} | {span(s['time_to_board_s'])} | "
                     f"{span(s['peak_force_z_n'])} | {s['mean_descent_mm_s']:.2f} | {s['max_torque_ratio']:.2f} |")
    return "\n".join(lines) + "\n"
