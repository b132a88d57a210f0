"""Simulator speed: real-time factor of a full tracking trial vs bare pybullet stepping.

Runs one whole tracking trial of a mid class (default cucumber, mid-range size, class
gains, sawing) on one core and measures its wall time (the env reused as ``collect`` does;
the trial's ``reset``, placing the object and the arm by IK, is in it: about 1 %), then
steps the same scene with ``stepSimulation`` only for the same number of physics steps.  ``realtime_factor`` = simulated time / wall time;
``ratio_to_bare_pybullet`` = trial wall time / bare stepping wall time.  ``--cpu-time``
times both with the thread's CPU clock (on a shared, loaded machine the wall clock also
counts the time other processes hold the core).  The trial and the bare stepping are timed
in turn ``--repeats`` times (the same trial each time) and the fastest of each is
reported, so that a load change on a shared machine hits both alike.

The ratio has two parts, which the output gives apart.  Each repeat also runs the trial once
more with ``stepSimulation`` timed call by call: ``trial_physics_s`` is the time pybullet's
steps take inside the trial (the fastest repeat's), against the same number of bare steps.
Bare stepping holds the arm at rest; in the trial the motors drive the arm against the
cutting force, and a step costs more the more pybullet's constraint solver has to do.
``overhead_us_per_control_step`` = (trial wall time - its physics) per control step: the
controller, force law, sensor and recording, i.e. this project's Python.
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager
from typing import Any, Dict, Iterator, List

import numpy as np
import pybullet as pb

from pipeline.config import PROJECT_ROOT, load_params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--object", default="cucumber", help="class to cut (default: cucumber)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="params override")
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with the thread's CPU clock instead of the wall clock (a shared, loaded machine)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="trial and bare stepping timed in turn this many times, the fastest of each kept")


@contextmanager
def physics_timed(clock: Any) -> Iterator[List[float]]:
    """Time every ``pb.stepSimulation`` call made inside the block: yields ``[seconds, calls]``.
    The env looks the function up on the module at each step, so the wrapper sees them all;
    the original is put back on exit."""
    step = pb.stepSimulation
    acc = [0.0, 0]

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        try:
            return step(*args, **kwargs)
        finally:
            acc[0] += clock() - t0
            acc[1] += 1

    pb.stepSimulation = timed
    try:
        yield acc
    finally:
        pb.stepSimulation = step


def run(args: argparse.Namespace) -> Dict[str, Any]:
    from pipeline.sim.env import CuttingEnv
    from pipeline.data.tracking import run_tracking_trial

    params = load_params(PROJECT_ROOT, overrides=getattr(args, "set", []))
    name = getattr(args, "object", "cucumber")
    cls = params.classes[name]
    size = {k: float(np.mean(getattr(cls.size, k))) for k in ("width", "height", "length", "wall")}
    cpu = bool(getattr(args, "cpu_time", False))
    clock = time.thread_time if cpu else time.perf_counter
    repeats = int(getattr(args, "repeats", 3))
    if repeats < 1:
        raise ValueError(f"--repeats: must be >= 1, got {repeats}")
    wall = bare = physics = float("inf")
    with CuttingEnv(params.sim) as env:
        run_tracking_trial(params, name, cls.gains.cls, size, 0, env=env, timeout_s=0.5)  # warm-up
        c = env.client
        for _ in range(repeats):
            t0 = clock()
            trial = run_tracking_trial(params, name, cls.gains.cls, size, 0, env=env)
            wall = min(wall, clock() - t0)
            with physics_timed(clock) as acc:
                run_tracking_trial(params, name, cls.gains.cls, size, 0, env=env)
            physics = min(physics, float(acc[0]))  # as the wall time, with the reset's one tare step
            physics_calls = int(acc[1])
            env.reset(name, cls, size, 0)
            physics_steps = (len(trial) - 1) * int(params.sim.substeps)
            t0 = clock()
            for _ in range(physics_steps):
                pb.stepSimulation(physicsClientId=c)
            bare = min(bare, clock() - t0)
    sim_time = float(trial.t[-1])
    control_steps = max(len(trial) - 1, 1)
    return {
        "object": name,
        "clock": "thread_cpu" if cpu else "wall",
        "repeats": repeats,
        "outcome": trial.meta["outcome"],
        "control_steps": len(trial) - 1,
        "physics_steps": physics_steps,
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "bare_wall_time_s": bare,
        "realtime_factor": sim_time / wall,
        "bare_realtime_factor": sim_time / bare,
        "ratio_to_bare_pybullet": wall / bare,
        "us_per_control_step": wall / control_steps * 1e6,
        "trial_physics_s": physics,
        "trial_physics_calls": physics_calls,
        "trial_physics_us_per_physics_step": physics / max(physics_steps, 1) * 1e6,
        "bare_us_per_physics_step": bare / max(physics_steps, 1) * 1e6,
        "trial_physics_to_bare": physics / bare,
        "overhead_us_per_control_step": (wall - physics) / control_steps * 1e6,
    }


def describe(result: Dict[str, Any]) -> str:
    r = result
    return "\n".join([
        f"tracking trial ({r['object']}, {r['outcome']}): {r['sim_time_s']:.1f} s simulated, "
        f"{r['control_steps']} control / {r['physics_steps']} physics steps",
        f"  {r['clock']} {r['wall_time_s']:.2f} s (fastest of {r['repeats']}) -> {r['realtime_factor']:.1f}x real time "
        f"({r['us_per_control_step']:.0f} us per control step)",
        f"  bare pybullet stepping: {r['bare_wall_time_s']:.2f} s ({r['bare_realtime_factor']:.1f}x real time); "
        f"trial / bare = {r['ratio_to_bare_pybullet']:.2f}",
        f"  of which pybullet's steps in the trial: {r['trial_physics_s']:.2f} s "
        f"({r['trial_physics_us_per_physics_step']:.1f} us each against {r['bare_us_per_physics_step']:.1f} bare: "
        f"x{r['trial_physics_to_bare']:.2f}: the arm under load); "
        f"the rest {r['overhead_us_per_control_step']:.0f} us per control step (controller, force law, sensor, recording)",
    ])
