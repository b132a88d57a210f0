"""An animated GIF of one closed-loop trial from its recorded trajectory.

The view is the blade's plane (Y along the blade, the sawing axis; Z up, the board at 0):
the object's cross-section (an ellipse for ``cylinder``/``shell``, a rectangle for
``box``, of the trial's sampled ``width`` x ``height``), shaded above the deepest edge
position reached so far (the cut part), the knife (a blade of ``sim.knife_length`` x
``sim.knife_height`` with its edge at ``(p_y, p_z)``), the reference force ``f_r`` as an
arrow at the edge, and below the force against time with a cursor.

Drawn with matplotlib's Agg backend (the static part once, the moving artists blitted on
it per frame) and written with Pillow: the same trajectory gives the same bytes.  The ``mpc`` stage writes ``plots/mpc/<name>/<class>.gif`` for the first trial
of every class of ``report.sawing_classes`` (:func:`write_trial_gifs`).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import List, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402
from PIL import Image  # noqa: E402

from pipeline.atomic import atomic_write_bytes  # noqa: E402
from pipeline.config import Params  # noqa: E402

FRAMES = 40  # frames per GIF, evenly spaced over the trial
FPS = 10
DPI = 60
FORCE_SCALE = 2.0e-3  # m of arrow per N


def _object_patch(shape: str, width: float, height: float, **style) -> patches.Patch:
    if shape == "box":
        return patches.Rectangle((-width / 2, 0.0), width, height, **style)
    return patches.Ellipse((0.0, height / 2), width, height, **style)


def frame_indices(n: int, frames: int = FRAMES) -> np.ndarray:
    """``frames`` sample indices evenly spaced over ``n`` samples (fewer if ``n`` is small)."""
    return np.unique(np.linspace(0, n - 1, min(frames, n)).round().astype(np.int64))


def trial_gif(result, shape: str, knife_length: float, knife_height: float, path: Path | str,
              frames: int = FRAMES) -> Path:
    """Write the GIF of one :class:`~pipeline.evaluation.closed_loop.TrialResult` to ``path``."""
    t, p_y, p_z = np.asarray(result.t), np.asarray(result.p_y), np.asarray(result.p_z)
    f_y, f_z = np.asarray(result.f_r_y), np.asarray(result.f_r_z)
    if len(t) == 0:
        raise ValueError(f"{result.class_name} trial {result.trial}: no recorded trajectory to animate")
    width, height = float(result.size["width"]), float(result.size["height"])
    idx = frame_indices(len(t), frames)
    deepest = np.minimum.accumulate(p_z)

    fig, (ax, ax_f) = plt.subplots(2, 1, figsize=(4.0, 4.6), dpi=DPI, gridspec_kw={"height_ratios": [3, 1.3]})
    half = max(width, 0.04)
    ax.set_xlim(-half, half)
    ax.set_ylim(-0.01, height + knife_height + 0.02)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m)", fontsize="small")
    ax.set_ylabel("z above board (m)", fontsize="small")
    ax.tick_params(labelsize="x-small")
    ax.set_title(f"{result.class_name} #{result.trial} ({result.controller}): {result.outcome}", fontsize="small")
    ax.axhspan(-0.01, 0.0, color="0.55")  # the board
    body = _object_patch(shape, width, height, facecolor="#e8b04a", edgecolor="#8a5a00", linewidth=1.0)
    ax.add_patch(body)
    # the moving artists (animated: left out of the background, drawn per frame)
    cut = patches.Rectangle((-width, 0.0), 2 * width, 0.0, facecolor="#fff3d6", edgecolor="none", animated=True)
    ax.add_patch(cut)
    cut.set_clip_path(body)
    blade = patches.Rectangle((0.0, 0.0), knife_length, knife_height, facecolor="#9aa7b5", edgecolor="#39424c",
                              alpha=0.9, animated=True)
    ax.add_patch(blade)
    arrow = ax.annotate("", xy=(0, 0), xytext=(0, 0), animated=True,
                        arrowprops={"arrowstyle": "->", "color": "#c0392b", "lw": 1.5})
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize="x-small", animated=True)

    ax_f.plot(t, f_z, color="#c0392b", linewidth=0.8, label="$f_{r,z}$")
    ax_f.plot(t, f_y, color="#2c7fb8", linewidth=0.8, label="$f_{r,y}$")
    ax_f.set_xlabel("time (s)", fontsize="small")
    ax_f.set_ylabel("N", fontsize="small")
    ax_f.tick_params(labelsize="x-small")
    ax_f.legend(fontsize="x-small", loc="upper right")
    cursor = ax_f.axvline(t[0], color="k", linewidth=0.8, animated=True)
    fig.tight_layout()
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)

    images = []
    for i in idx:
        fig.canvas.restore_region(background)
        low = max(float(deepest[i]), 0.0)
        cut.set_y(low)
        cut.set_height(max(height + 0.01 - low, 0.0))
        blade.set_xy((p_y[i] - knife_length / 2, p_z[i]))
        arrow.xy = (p_y[i], p_z[i])
        arrow.set_position((p_y[i] - FORCE_SCALE * f_y[i], p_z[i] + FORCE_SCALE * f_z[i]))
        clock.set_text(f"t = {t[i]:.1f} s   f_r = ({f_y[i]:+.1f}, {f_z[i]:+.1f}) N")
        cursor.set_xdata([t[i], t[i]])
        for artist in (cut, blade, arrow, clock):
            ax.draw_artist(artist)
        ax_f.draw_artist(cursor)
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        images.append(Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=64))
    plt.close(fig)

    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / FPS), loop=0)
    return atomic_write_bytes(path, buf.getvalue())


def write_trial_gifs(results: Sequence, params: Params, out_dir: Path | str) -> List[Path]:
    """``out_dir/<class>.gif`` of the first trial (lowest index) of every class of
    ``report.sawing_classes`` that has one among ``results``."""
    written = []
    for cls in params.report.sawing_classes:
        mine = [r for r in results if r.class_name == cls and len(r.t)]
        if not mine:
            continue
        first = min(mine, key=lambda r: r.trial)
        written.append(trial_gif(first, params.classes[cls].shape, params.sim.knife_length,
                                 params.sim.knife_height, Path(out_dir) / f"{cls}.gif"))
    return written
