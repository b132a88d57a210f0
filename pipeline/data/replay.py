"""Replay of a real recording in the simulator: the recording's own f_r(t) and Ka, driven
through ``u = Ka (f_s - f_r)`` on a simulated object of the recording's class.

A recording imported with ``python -m pipeline.recordings import`` holds ``t, p, f_s, f_r``
on the 200 Hz control grid and ``meta.ka`` / ``meta.class``.  The replay places an object
of the class (its mid size from ``classes.<c>.size``, its height raised to the recording's
descent + :data:`HEIGHT_MARGIN` if that is larger: the knife never left the real object),
starts the knife edge on the object's top at rest (the recordings start in touch; their f_s is compared as recorded, the sensor was tared before the trial), and at
each control step applies the recorded reference force of that instant.  The comparison
(:func:`compare`) uses one definition for both sides: p_z relative to its start, the force
on the knife, "in contact" = ``f_z`` above :data:`CONTACT_N`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np

from pipeline.config import Params
from pipeline.control.damping import damping_command
from pipeline.data.trial import Trial

CONTACT_N = 0.5  # N: f_z above this counts as "in contact" (real and sim alike)
HEIGHT_MARGIN = 0.005  # m of object left under the knife after the recording's descent
REAL_OUTCOME = "end_of_recording"  # a recording ends with the knife still in the object


@dataclass
class Replay:
    """A real trial and its simulated replay on the same time grid ``t (N,)`` (s):
    ``p_z`` (m, relative to the start) and ``f_z`` (N) of each, the sim's outcome."""

    real: Trial
    t: np.ndarray
    real_p_z: np.ndarray
    real_f_z: np.ndarray
    sim_p_z: np.ndarray
    sim_f_z: np.ndarray
    sim_outcome: str
    class_name: str
    ka: float
    size: Dict[str, float]


def recording_ka(trial: Trial, where: str) -> float:
    """The recording's admittance gain ``meta.ka`` (> 0), or a ValueError naming ``where``."""
    ka = trial.meta.get("ka")
    try:
        ka = float(ka)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: meta.ka missing or not a number ({ka!r}); the replay needs the recording's Ka")
    if not ka > 0:
        raise ValueError(f"{where}: meta.ka must be > 0, got {ka}")
    return ka


def replay_size(params: Params, class_name: str, descent_m: float) -> Dict[str, float]:
    """The simulated object: the class's mid size, at least ``descent + HEIGHT_MARGIN`` tall (m)."""
    s = params.classes[class_name].size
    size = {k: float(np.mean(getattr(s, k))) for k in ("width", "height", "length", "wall")}
    size["height"] = max(size["height"], float(descent_m) + HEIGHT_MARGIN)
    return size


def run_replay(params: Params, trial: Trial, class_name: Optional[str] = None, where: str = "recording",
               env=None) -> Replay:
    """Replay ``trial`` (a recording, ``N`` steps at ``sim.control_hz``) on class
    ``class_name`` (default ``meta.class``).  ``env`` (a CuttingEnv) is reused if given."""
    from pipeline.sim.env import CuttingEnv

    name = class_name or trial.object_class
    if name not in params.classes:
        raise KeyError(f"classes.{name}: no such class for {where} (have {', '.join(params.classes)}); use --object")
    ka = recording_ka(trial, where)
    ok = np.isfinite(trial.p).all(1) & np.isfinite(trial.f_s).all(1) & np.isfinite(trial.f_r).all(1)
    if ok.sum() < 2:
        raise ValueError(f"{where}: fewer than 2 finite steps of p, f_s, f_r")
    t, p, f_s, f_r = trial.t[ok] - trial.t[ok][0], trial.p[ok], trial.f_s[ok], trial.f_r[ok]
    descent = float(p[0, 2] - p[:, 2].min())
    size = replay_size(params, name, descent)
    n = len(t)
    dt = 1.0 / float(params.sim.control_hz)
    own = env is None
    env = env or CuttingEnv(params.sim)
    try:
        obs = env.reset(name, params.classes[name], size, seed=0, start_clearance=0.0, timeout_s=n * dt + 1.0)
        z0 = float(obs.p[2])
        sim_z, sim_f = np.full(n, np.nan), np.full(n, np.nan)
        gains = np.full(3, ka)
        for i in range(n):
            sim_z[i], sim_f[i] = float(obs.p[2]) - z0, float(obs.f_s[2])
            if obs.done or i == n - 1:
                break
            # The recording's reference force at this step's time (its own grid: one step = dt).
            obs = env.step(damping_command(obs.f_s, f_r[min(int(round(obs.t / dt)), n - 1)], gains))
        outcome = obs.outcome if obs.done else REAL_OUTCOME
    finally:
        if own:
            env.close()
    return Replay(trial, t, p[:, 2] - p[0, 2], f_s[:, 2].copy(), sim_z, sim_f, str(outcome), name, ka, size)


def side_summary(t: np.ndarray, p_z: np.ndarray, f_z: np.ndarray, outcome: str) -> Dict[str, object]:
    """``peak_force_z_n``, ``mean_force_z_n`` (over ``f_z > CONTACT_N``), ``mean_descent_mm_s``
    (Z travelled / duration), ``duration_s``, ``outcome`` of one side (finite steps only)."""
    ok = np.isfinite(p_z) & np.isfinite(f_z)
    t, p_z, f_z = t[ok], p_z[ok], f_z[ok]
    dur = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    contact = f_z > CONTACT_N
    return {
        "peak_force_z_n": float(np.max(f_z)) if len(f_z) else 0.0,
        "mean_force_z_n": float(np.mean(f_z[contact])) if contact.any() else 0.0,
        "mean_descent_mm_s": float((p_z[0] - p_z.min()) / dur * 1000.0) if dur > 0 else 0.0,
        "duration_s": dur,
        "outcome": outcome,
    }


def compare(r: Replay) -> Dict[str, object]:
    """The replay's JSON: ``real``/``sim`` summaries, RMSEs of p_z (mm) and f_z (N) over the
    common time (the sim's steps before it ended), ``class``, ``ka``, ``size``."""
    common = np.isfinite(r.sim_p_z) & np.isfinite(r.sim_f_z)
    rmse_z = float(np.sqrt(np.mean((r.sim_p_z[common] - r.real_p_z[common]) ** 2)) * 1000.0)
    rmse_f = float(np.sqrt(np.mean((r.sim_f_z[common] - r.real_f_z[common]) ** 2)))
    return {
        "trial_id": r.real.trial_id,
        "class": r.class_name,
        "ka": r.ka,
        "size": r.size,
        "real": side_summary(r.t, r.real_p_z, r.real_f_z, str(r.real.meta.get("outcome", REAL_OUTCOME))),
        "sim": side_summary(r.t, r.sim_p_z, r.sim_f_z, r.sim_outcome),
        "rmse_p_z_mm": rmse_z,
        "rmse_f_z_n": rmse_f,
    }

