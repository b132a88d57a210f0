"""The report's figures (matplotlib Agg), drawn only from arrays read from the run's files.

PNG output is reproducible: no timestamp or software metadata, fixed size and dpi, so the
same inputs give byte-identical files.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.atomic import atomic_write_bytes  # noqa: E402

if TYPE_CHECKING:  # the report's figures need no simulator code
    from pipeline.data.replay import Replay

DPI = 120
# no "Software" (matplotlib version) chunk: the image depends on the data only
PNG_METADATA = {"Software": None}


@dataclass
class Curve:
    """One model's MSE against the horizon: ``horizon_s (H,)``, ``mse (H,)`` mm^2, optional
    ``std (H,)`` over seeds."""

    label: str
    horizon_s: np.ndarray
    mse: np.ndarray
    std: Optional[np.ndarray] = None
    dashed: bool = False  # baselines


@dataclass
class Trajectory:
    """One closed-loop trial of one model: ``t (N,)`` s, ``p_y (N,)`` and ``p_z (N,)`` m."""

    label: str
    t: np.ndarray
    p_y: np.ndarray
    p_z: np.ndarray
    dashed: bool = False  # baselines


def save_png(fig: plt.Figure, path: Path | str, dpi: int = DPI) -> Path:
    """The one way the project writes a figure: a PNG without version metadata, atomically;
    closes ``fig``."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata=PNG_METADATA)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


_save = save_png


def mse_vs_horizon(curves: Sequence[Curve], path: Path | str, unit: str = "mm$^2$") -> None:
    """The paper's Fig. 3: per-block MSE of the relative displacements against the horizon,
    one line per model (band: ± std over seeds), baselines dashed."""
    fig, ax = plt.subplots(figsize=(8.5, 4.0))
    for c in curves:
        style = "--" if c.dashed else "-"
        (line,) = ax.plot(c.horizon_s, c.mse, style, marker="o", markersize=3, label=c.label)
        if c.std is not None and np.any(c.std > 0):
            ax.fill_between(c.horizon_s, c.mse - c.std, c.mse + c.std, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel(f"MSE of relative displacements ({unit})")
    # errors span orders of magnitude (the baseline grows ~100x over 15 blocks): log scale
    # keeps the learned models apart; only when every value is positive
    if all(np.all(np.asarray(c.mse) > 0) for c in curves):
        ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the axes: the curves stay visible
    fig.tight_layout()
    _save(fig, Path(path))


def sawing_trajectories(class_name: str, trajectories: Sequence[Trajectory], path: Path | str) -> None:
    """The paper's Fig. 4: p_y (sawing, relative to the sawing centre) and p_z (height above
    the board) against time for one class, one line per model."""
    fig, (ax_y, ax_z) = plt.subplots(2, 1, figsize=(6.0, 5.0), sharex=True)
    for tr in trajectories:
        style = "--" if tr.dashed else "-"
        ax_y.plot(tr.t, tr.p_y * 1e3, style, label=tr.label, linewidth=1.0)
        ax_z.plot(tr.t, tr.p_z * 1e3, style, label=tr.label, linewidth=1.0)
    ax_y.set_ylabel("$p_y$ (mm)")
    ax_z.set_ylabel("$p_z$ above board (mm)")
    ax_z.set_xlabel("time (s)")
    ax_y.set_title(f"{class_name}: closed-loop trajectories")
    for ax in (ax_y, ax_z):
        ax.grid(True, alpha=0.3)
    ax_y.legend(fontsize="small")
    fig.tight_layout()
    _save(fig, Path(path))


def replay_figure(r: Replay, path: Path | str) -> None:
    """``p_z(t)`` and ``f_z(t)`` of a replay (:func:`pipeline.data.replay.run_replay`), real
    against simulated, in two panels (PNG)."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax1.plot(r.t, r.real_p_z * 1000, label="real")
    ax1.plot(r.t, r.sim_p_z * 1000, label="sim")
    ax1.set_ylabel("p_z - p_z(0) (mm)")
    ax1.legend()
    ax1.set_title(f"{r.real.trial_id}: {r.class_name}, Ka {r.ka:g}")
    ax2.plot(r.t, r.real_f_z, label="real")
    ax2.plot(r.t, r.sim_f_z, label="sim")
    ax2.set_ylabel("f_z (N)")
    ax2.set_xlabel("t (s)")
    fig.tight_layout()
    save_png(fig, path, dpi=100)
