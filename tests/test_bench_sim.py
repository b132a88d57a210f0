"""``bench sim`` splits the trial's time into pybullet's steps and the rest, on a short trial."""

from __future__ import annotations

import argparse

import pybullet as pb

from pipeline.bench import sim as bench_sim


def test_trial_time_splits_into_physics_and_overhead():
    step = pb.stepSimulation
    args = argparse.Namespace(object="cake", set=["sim.collect_timeout_s=0.3"], cpu_time=False, repeats=1)
    r = bench_sim.run(args)
    assert pb.stepSimulation is step  # the timing wrapper is taken off again
    assert r["outcome"] == "timeout" and r["control_steps"] == 60
    # every physics step of the trial went through the wrapper, plus the reset's tare step
    assert r["trial_physics_calls"] == r["physics_steps"] + 1 == 2 * 60 + 1
    assert 0.0 < r["trial_physics_s"] < r["wall_time_s"]
    assert r["overhead_us_per_control_step"] > 0.0
    text = bench_sim.describe(r)
    assert "pybullet's steps in the trial" in text and "per control step" in text


def test_wrapper_is_removed_when_the_block_raises():
    step = pb.stepSimulation
    try:
        with bench_sim.physics_timed(lambda: 0.0):
            assert pb.stepSimulation is not step
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    assert pb.stepSimulation is step
