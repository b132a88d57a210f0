"""Physics on the real simulator: free space, restore, and the sawing consequences of DESIGN §4."""

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.control.damping import damping_command
from pipeline.sim.env import CuttingEnv
from pipeline.data.tracking import run_tracking_trial, sample_size


@pytest.fixture(scope="module")
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])


@pytest.fixture(scope="module")
def env(params):
    with CuttingEnv(params.sim) as e:
        yield e


def _mid_size(cls):
    return {k: float(np.mean(getattr(cls.size, k))) for k in ("width", "height", "length", "wall")}


def test_free_space_reads_noise_only(params, env):
    cls = params.classes["cucumber"]
    obs = env.reset("cucumber", cls, _mid_size(cls), seed=0, start_clearance=0.03)
    start = obs.p.copy()
    forces = []
    for k in range(300):  # 1.5 s: down at 5 mm/s while sawing along Y at 3 cm/s peak
        u = np.array([0.0, 0.03 * np.sin(2 * np.pi * k / 200), -0.005 * min(1.0, k / 20)])
        obs = env.step(u)
        forces.append(obs.f_s)
        assert not obs.done
    f = np.array(forces)
    noise = params.sim.sensor_noise_n
    assert np.abs(f).max() < 8 * noise + 0.1  # weight tared, inertia tiny
    assert abs(f[:, 2].mean()) < 3 * noise
    assert start[2] - obs.p[2] == pytest.approx(0.0075 - 0.005 * 0.05, abs=5e-4)  # the arm follows the command
    assert obs.p[2] > env.object_top_z


def test_restored_state_reproduces_the_next_observations(params, env):
    cls = params.classes["potato"]
    obs = env.reset("potato", cls, _mid_size(cls), seed=3, start_clearance=0.002)
    for k in range(300):  # into the potato: force law state is non-trivial
        obs = env.step(np.array([0.0, 0.02 * np.sin(k / 30), -0.004]))
    assert obs.f_s[2] > 0.5
    token = env.save_state()

    def roll():
        out = []
        o = obs
        for k in range(60):
            o = env.step(damping_command(o.f_s, np.array([0.0, 3.0 * np.cos(k / 10), 4.0]), 0.004))
            out.append(np.concatenate([o.p, o.f_s, [o.torque_ratio]]))
        return np.array(out)

    first = roll()
    env.restore_state(token)
    second = roll()
    env.discard_state(token)
    np.testing.assert_allclose(second, first, rtol=0, atol=1e-9)


def test_a_failure_is_an_outcome(params, env):
    cls = params.classes["cake"]
    trial = run_tracking_trial(params, "cake", cls.gains.cls, _mid_size(cls), seed=0, timeout_s=0.5, env=env)
    assert trial.meta["outcome"] == "timeout" and trial.meta["time_to_board_s"] is None
    assert len(trial) == 101 and trial.t[-1] == pytest.approx(0.5)
    env.reset("cake", cls, _mid_size(cls), seed=0)
    assert env.step(np.array([np.nan, 0.0, 0.0])).outcome == "non_finite"


def _trial(params, env, name, saw, seed=0):
    cls = params.classes[name]
    size = sample_size(cls, np.random.default_rng(seed))
    return run_tracking_trial(params, name, cls.gains.cls, size, seed, saw=saw, timeout_s=60.0, env=env).meta


@pytest.mark.slow
def test_stiff_class_needs_sawing(params, env):
    sawing = _trial(params, env, "eggplant", saw=True)
    pushing = _trial(params, env, "eggplant", saw=False)
    assert sawing["outcome"] == "success"
    assert pushing["outcome"] in ("timeout", "torque_limit")
    assert pushing["peak_force_z_n"] > sawing["peak_force_z_n"]


@pytest.mark.slow
def test_soft_class_sawing_makes_little_difference(params, env):
    sawing = _trial(params, env, "cake", saw=True)
    pushing = _trial(params, env, "cake", saw=False)
    assert sawing["outcome"] == pushing["outcome"] == "success"
    assert abs(sawing["time_to_board_s"] - pushing["time_to_board_s"]) < 0.25 * pushing["time_to_board_s"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["banana", "pepper", "cucumber", "cake", "eggplant", "zucchini", "carrot",
                                  "cheese", "potato", "lemon"])
def test_every_class_is_cuttable_with_its_gains(params, env, name):
    meta = _trial(params, env, name, saw=True, seed=1)
    assert meta["outcome"] == "success", meta
    assert 1.0 < meta["peak_force_z_n"] < 15.0 or name in ("cake", "banana")


@pytest.mark.slow
def test_a_constant_push_fails_on_a_stiff_class_and_sawing_cuts_it():
    """The push baseline's trial 0 of eggplant (the MPC's object and seed): no constant push
    of 12 N (below the wrist's torque limit) or 20 N (above it) gets through in 60 s (12 N
    stalls and the baseline ends it after ``mpc.push.stall_s``; 20 N saturates the wrist),
    while the tracking controller with sawing at the class gains cuts the same object."""
    from pipeline.evaluation.closed_loop import TrialRunner, plan_trials

    params = load_params(PROJECT_ROOT, profiles=["test"], overrides=["mpc.timeout_s=60.0"])
    spec = plan_trials(params, ["eggplant"], 1)[0]
    outcomes = {}
    for force in (12.0, 20.0):
        runner = TrialRunner(params, "push", None, push_force=force)
        try:
            outcomes[force] = runner.run(spec).outcome
        finally:
            runner.close()
    assert outcomes[12.0] == "stalled"  # the resistance exceeds 12 N: the knife stops descending
    assert outcomes[20.0] == "torque_limit"  # the arm saturates and the protective stop ends it
    cls = params.classes["eggplant"]
    meta = run_tracking_trial(params, "eggplant", cls.gains.cls, spec.size, spec.seed, saw=True, timeout_s=60.0).meta
    assert meta["outcome"] == "success", meta
