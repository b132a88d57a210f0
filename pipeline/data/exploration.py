"""Exploration trials: exogenous reference forces held per block, the MPC's regime.

In the tracking trials ``f_r = Ka^-1 (Kp (p_d - p) - ṗ_d)`` is the controller's feedback, so a
block's ``f_r`` carries that block's position.  The MPC instead applies a reference force that
it chose, held constant over a block.  An exploration trial does the same: every M steps
(one block) the Y and Z reference forces jump to the next values of a sequence drawn before
the trial, inside the MPC's sampling box (``mpc.sampling.fy`` x ``mpc.sampling.fz``); X is held
by the MPC's set-point stiffness ``f_r,x = Ka^-1 kp_x (p_x - p_x0)`` (``mpc.kp_x``); the
command is the damping law ``u = Ka (f_s - f_r)``.  The simulator's safety is the same as for
tracking trials (torque stop, ``sim.collect_timeout_s`` timeout, board = success).

Sequences (``style``, cycled over a class's exploration trials so every split mixes them):

- ``push``: Y held near 0 (uniform in the middle fifth of the box), Z held for 1-20 blocks
  then redrawn uniform in the box: long pushes of random strength;
- ``saw``: Y alternates sign every 2-20 blocks with an amplitude redrawn at each reversal
  (up to the box edge); Z a random walk (steps N(0, 10 % of the box), clipped to the box);
- ``random``: Y and Z uniform in the box independently every block (the shooting
  planner's ``per_block`` candidates).

Ka: the trial's admittance gain (the same on the three axes), log-uniform between the
smallest and largest ``collect.test_ka`` for train / val trials, cycled over
``collect.test_ka`` for test trials.  Everything is drawn from the trial's own seed.
"""

from __future__ import annotations

from typing import Callable, List, Optional

import numpy as np

from pipeline.config import Params, to_dict
from pipeline.control.damping import reference_force_xyz
from pipeline.data.trial import Trial

STYLES = ("push", "saw", "random")
SPLITS = ("train", "val", "test")


def exploration_count(n_tracking: int, share: float) -> int:
    """Exploration trials next to ``n_tracking`` tracking trials: ``round(share x n)``,
    halves rounded up (``collect.exploration`` is a fraction on top of the tracking trials)."""
    return int(np.floor(share * n_tracking + 0.5))


def trial_ka(params: Params, split: str, index: int, rng: np.random.Generator) -> float:
    """Ka of exploration trial ``index`` of ``split`` (see the module docstring)."""
    kas = [float(k) for k in params.collect.test_ka]
    if split == "test":
        return kas[index % len(kas)]
    lo, hi = min(kas), max(kas)
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else lo


def force_sequence(style: str, n_blocks: int, fy: List[float], fz: List[float],
                   rng: np.random.Generator) -> np.ndarray:
    """``n_blocks x 2`` reference forces (Y, Z in N), one per block, inside the box."""
    if style not in STYLES:
        raise ValueError(f"exploration style: '{style}' is not one of {', '.join(STYLES)}")
    (y0, y1), (z0, z1) = fy, fz
    out = np.empty((n_blocks, 2))
    if style == "random":
        out[:, 0] = rng.uniform(y0, y1, n_blocks)
        out[:, 1] = rng.uniform(z0, z1, n_blocks)
        return out
    if style == "push":
        mid, half = (y0 + y1) / 2, (y1 - y0) / 10
        b = 0
        while b < n_blocks:
            n = int(rng.integers(1, 21))
            out[b:b + n, 0] = rng.uniform(mid - half, mid + half)
            out[b:b + n, 1] = rng.uniform(z0, z1)
            b += n
        return out
    # saw: alternating Y, random-walk Z
    mid, reach = (y0 + y1) / 2, (y1 - y0) / 2
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    b = 0
    while b < n_blocks:
        n = int(rng.integers(2, 21))
        out[b:b + n, 0] = mid + sign * reach * rng.uniform(0.1, 1.0)
        sign = -sign
        b += n
    z = rng.uniform(z0, z1)
    steps = rng.normal(0.0, 0.1 * (z1 - z0), n_blocks)
    for b in range(n_blocks):
        out[b, 1] = z
        z = float(np.clip(z + steps[b], z0, z1))
    return out


def run_exploration_trial(
    params: Params,
    class_name: str,
    ka: float,
    style: str,
    size: dict,
    seed: int,
    env=None,
    timeout_s: Optional[float] = None,
    on_step: Optional[Callable] = None,
) -> Trial:
    """One exploration trial of ``class_name`` (see the module docstring).

    ``env`` (a :class:`pipeline.sim.env.CuttingEnv`) is reused if given.  Returns a
    :class:`Trial` like a tracking trial's (``p_d`` is the X set-point, NaN on Y and Z) with
    meta ``regime: exploration``, ``style``, ``gains`` (``ka`` on every axis, ``kp`` the
    set-point stiffness on X), ``outcome``, ``time_to_board_s`` and the summary figures.
    """
    from pipeline.sim.env import CuttingEnv
    from pipeline.data.tracking import run_reference_loop, trial_summary

    cls = params.classes[class_name]
    M = params.preprocess.block_size
    own = env is None
    env = env or CuttingEnv(params.sim)
    try:
        obs = env.reset(class_name, cls, size, seed, timeout_s=timeout_s)
        n_max = int(round(env.timeout_s * params.sim.control_hz)) + 2
        rng = np.random.default_rng([seed, 7])  # the force sequence, independent of the sim's noise
        s = params.mpc.sampling
        forces = force_sequence(style, n_max // M + 1, list(s.fy), list(s.fz), rng)
        ka3 = np.full(3, float(ka))
        kp = np.array([params.mpc.kp_x, 0.0, 0.0])
        p_x0 = float(obs.p[0])

        kp_t, ka_t, block_forces = tuple(kp.tolist()), tuple(ka3.tolist()), forces.tolist()

        def reference(obs, n: int) -> tuple:
            p = obs.p_xyz  # plain floats: reference_force's numbers, bit for bit
            f_x = reference_force_xyz(p, (p_x0, p[1], p[2]), (0.0, 0.0, 0.0), kp_t, ka_t)[0]
            f_y, f_z = block_forces[n // M]
            return (f_x, f_y, f_z), (p_x0, np.nan, np.nan)

        t, P, F, FR, PD, outcome, max_ratio = run_reference_loop(env, obs, reference, ka3, n_max, on_step)
        gains = {"kp": kp.tolist(), "ka": ka3.tolist()}
        meta = {
            "class": class_name,
            "regime": "exploration",
            "style": style,
            "gains": gains,
            "size": {k: float(v) for k, v in size.items()},
            "seed": int(seed),
            "outcome": outcome,
            "max_torque_ratio": max_ratio,
            "source": "sim",
            "sampling": to_dict(s),
            **trial_summary(t, P, F, outcome, env.object_top_z),
        }
        return Trial(t=t, p=P, f_s=F, f_r=FR, p_d=PD, meta=meta)
    finally:
        if own:
            env.close()
