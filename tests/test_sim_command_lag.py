"""``sim.command_lag_s``: the arm's velocity loop follows the command through a first-order lag."""

import math

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, ParamsError, load_params
from pipeline.sim.env import CuttingEnv
from pipeline.sim.objects import sample_size

STEPS = 20  # 0.1 s at 200 Hz: three time constants of the lag below


def _descent(lag_s: float, u_z: float = -0.01) -> np.ndarray:
    """Knife edge Z travel (m) after each of ``STEPS`` steps of a constant command from rest,
    in free air (the knife starts 2 cm above a cake)."""
    params = load_params(PROJECT_ROOT, overrides=[f"sim.command_lag_s={lag_s}"])
    cls = params.classes["cake"]
    size = sample_size(cls, np.random.default_rng(0))
    with CuttingEnv(params.sim) as env:
        z0 = env.reset("cake", cls, size, seed=0).p[2]
        return np.array([env.step(np.array([0.0, 0.0, u_z])).p[2] - z0 for _ in range(STEPS)])


def test_a_lagged_command_moves_the_knife_as_the_first_order_response():
    tau, u, dt = 0.03, -0.01, 0.005
    fast, lagged = _descent(0.0, u), _descent(tau, u)
    c = math.exp(-dt / tau)
    k = np.arange(1, STEPS + 1)
    # what the filter holds back of the command, u c^k in step k, accumulated; the arm realizes
    # a steady command at the unlagged run's steady rate, and its motors' own ~4 ms lag delays
    # the first steps of both runs, so the first 4 steps are left out
    realized = (fast[-1] - fast[-2]) / (u * dt)
    assert 0.9 < realized <= 1.0
    expected_gap = -u * dt * realized * np.cumsum(c ** k)
    np.testing.assert_allclose((lagged - fast)[4:], expected_gap[4:], rtol=0.1)
    # after 3.3 time constants the knife moves at the commanded rate again: a delay, not a loss
    assert (lagged[-1] - lagged[-2]) == pytest.approx(fast[-1] - fast[-2], rel=0.05)


def test_the_lag_is_part_of_the_snapshot():
    params = load_params(PROJECT_ROOT, overrides=["sim.command_lag_s=0.03"])
    cls = params.classes["cake"]
    size = sample_size(cls, np.random.default_rng(0))
    with CuttingEnv(params.sim) as env:
        env.reset("cake", cls, size, seed=0)
        for _ in range(5):
            env.step(np.array([0.0, 0.0, -0.01]))
        token = env.save_state()
        after = [env.step(np.zeros(3)).p for _ in range(5)]  # the held-back command still moves it
        env.restore_state(token)
        again = [env.step(np.zeros(3)).p for _ in range(5)]
        env.discard_state(token)
    np.testing.assert_array_equal(np.array(after), np.array(again))
    assert after[-1][2] < after[0][2]


def test_a_negative_lag_is_refused_with_its_key():
    with pytest.raises(ParamsError, match="sim.command_lag_s"):
        load_params(PROJECT_ROOT, overrides=["sim.command_lag_s=-0.01"])
