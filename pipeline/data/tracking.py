"""A data-collection trial: the damping controller tracking the descent + sawing trajectory.

``run_tracking_trial`` puts a sampled object under the knife, starts the knife
``sim.start_clearance`` above it (free-space motion first) and runs, each 5 ms control
step, ``f_r = Ka^-1 (Kp e - dp_d)`` and ``u = Ka (f_s - f_r)`` (pipeline.control.damping)
on the simulator's measurements until the trial's outcome.  It records ``t, p, f_s, f_r,
p_d`` per step and the trial's summary in ``meta``.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import numpy as np

from pipeline.config import GainSet, Params, to_dict
from pipeline.control.damping import damping_command_xyz, reference_force_xyz
from pipeline.control.trajectory import SawingTrajectory
from pipeline.data.trial import Trial
from pipeline.sim.env import CuttingEnv, Observation
from pipeline.sim.objects import sample_size

__all__ = ["run_reference_loop", "run_tracking_trial", "sample_size", "trial_summary"]

RATIO_WINDOW = 10  # control steps (50 ms) averaged in ``max_torque_ratio``


def trial_summary(t: np.ndarray, p: np.ndarray, f_s: np.ndarray, outcome: str, top_z: float) -> Dict[str, float]:
    """Summary figures of a trial: ``time_to_board_s`` (None unless success), ``peak_force_z_n``
    (max |f_s.z|), ``mean_descent_mm_s`` (mean downward speed while the edge is in the object)."""
    inside = p[:, 2] < top_z
    if inside.sum() >= 2:
        ti, zi = t[inside], p[inside, 2]
        dur = float(ti[-1] - ti[0])
        descent = float((zi[0] - zi[-1]) / dur * 1000.0) if dur > 0 else 0.0
    else:
        descent = 0.0
    return {
        "time_to_board_s": float(t[-1]) if outcome == "success" else None,
        "peak_force_z_n": float(np.max(np.abs(f_s[:, 2]))) if len(f_s) else 0.0,
        "mean_descent_mm_s": descent,
    }


def run_reference_loop(
    env: CuttingEnv,
    obs: Observation,
    reference: Callable[[Observation, int], tuple],
    ka: np.ndarray,
    n_max: int,
    on_step: Optional[Callable[[Observation], None]] = None,
) -> tuple:
    """The damping controller's control loop, shared by tracking and exploration trials.

    From ``obs`` (just after ``env.reset``), every step ``n``: ``f_r, p_d = reference(obs, n)``,
    record ``t, p, f_s, f_r, p_d``, command ``u = Ka (f_s - f_r)``, until the env ends the
    trial (board, torque stop, timeout).  Returns ``(t, p, f_s, f_r, p_d, outcome,
    max_torque_ratio)``: arrays cut to the finite steps before a non-finite state (so the
    recorded trial is clean data and the outcome says what happened), and the largest
    50 ms running mean of the torque ratio (the one-step spikes of a velocity jump are not a load).
    """
    T: list = []
    P: list = []
    F: list = []
    FR: list = []
    PD: list = []
    ka3 = tuple(float(k) for k in np.broadcast_to(np.asarray(ka, dtype=float), (3,)))
    ratios = [0.0] * RATIO_WINDOW
    ratio_sum = max_sum = 0.0
    n = 0
    step = env.step
    while True:
        f_r, p_d = reference(obs, n)
        T.append(obs.t)
        P.append(obs.p_xyz)  # plain floats (np.array below makes the same float64)
        F.append(obs.f_s_xyz)
        FR.append(f_r)
        PD.append(p_d)
        n += 1
        if on_step is not None:
            on_step(obs)
        if obs.done or n >= n_max:
            break
        obs = step(damping_command_xyz(obs.f_s_xyz, f_r, ka3))
        ratio_sum += obs.torque_ratio - ratios[n % RATIO_WINDOW]
        ratios[n % RATIO_WINDOW] = obs.torque_ratio
        if ratio_sum > max_sum:
            max_sum = ratio_sum
    outcome = obs.outcome or "timeout"
    t, P, F, FR, PD = np.array(T), np.array(P), np.array(F), np.array(FR, dtype=float), np.array(PD, dtype=float)
    bad = ~(np.isfinite(P).all(1) & np.isfinite(F).all(1) & np.isfinite(FR).all(1))
    if bad.any():
        k = int(np.argmax(bad))
        t, P, F, FR, PD = t[:k], P[:k], F[:k], FR[:k], PD[:k]
    return t, P, F, FR, PD, outcome, float(max_sum / RATIO_WINDOW)


def run_tracking_trial(
    params: Params,
    class_name: str,
    gains: GainSet,
    size: Dict[str, float],
    seed: int,
    saw: bool = True,
    timeout_s: Optional[float] = None,
    env: Optional[CuttingEnv] = None,
    on_step: Optional[Callable[[Observation], None]] = None,
) -> Trial:
    """One tracking trial of ``class_name`` with ``gains`` on an object of ``size``.

    ``timeout_s`` defaults to ``sim.collect_timeout_s``; ``env`` is reused if given (it is
    created and closed here otherwise); ``on_step`` sees every observation (e.g. to render).
    Returns a :class:`Trial` with ``N`` steps: ``t (N,)``,
    ``p, f_s, f_r, p_d (N x 3)`` and meta ``class, gains, size, seed, outcome,
    time_to_board_s, peak_force_z_n, mean_descent_mm_s, max_torque_ratio, source``.
    """
    if class_name not in params.classes:
        raise KeyError(f"classes.{class_name}: no such class (have {', '.join(params.classes)})")
    cls = params.classes[class_name]
    own = env is None
    env = env or CuttingEnv(params.sim)
    try:
        obs = env.reset(class_name, cls, size, seed, timeout_s=timeout_s)
        traj = SawingTrajectory.from_gains(gains, obs.p, env.object_center_y, saw=saw)
        kp = tuple(float(k) for k in np.broadcast_to(np.asarray(gains.kp, dtype=float), (3,)))
        ka = tuple(float(k) for k in np.broadcast_to(np.asarray(gains.ka, dtype=float), (3,)))

        def reference(obs: Observation, n: int) -> tuple:
            x_d, y_d, z_d, dx_d, dy_d, dz_d = traj.at(obs.t)
            p_d = (x_d, y_d, z_d)
            return reference_force_xyz(obs.p_xyz, p_d, (dx_d, dy_d, dz_d), kp, ka), p_d

        t, P, F, FR, PD, outcome, max_ratio = run_reference_loop(
            env, obs, reference, ka, int(round(env.timeout_s * params.sim.control_hz)) + 2, on_step)
        meta = {
            "class": class_name,
            "gains": to_dict(gains),
            "size": {k: float(v) for k, v in size.items()},
            "seed": int(seed),
            "saw": bool(saw),
            "outcome": outcome,
            "max_torque_ratio": max_ratio,
            "source": "sim",
            **trial_summary(t, P, F, outcome, env.object_top_z),
        }
        return Trial(t=t, p=P, f_s=F, f_r=FR, p_d=PD, meta=meta)
    finally:
        if own:
            env.close()
