"""The simulator's lean step (env.py/robot.py) against the straightforward reference kept
here: the same trial, bit for bit."""

import math

import numpy as np
import pybullet as pb
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.sim.env import CuttingEnv
from pipeline.sim.robot import DLS_DAMPING, JACOBIAN_REFRESH, ORIENTATION_GAIN, orientation_error
from pipeline.sim.knife import CUTTING_ORIENTATION
from pipeline.data.tracking import run_tracking_trial


def _reference_joint_velocities(robot, q, u, orientation):
    if robot._refresh <= 0 or robot._pinv is None:
        jl, ja = pb.calculateJacobian(robot.body, robot.knife_link, robot.edge_from_com, list(q),
                                      robot._zeros, robot._zeros, physicsClientId=robot.client)
        J = np.array(jl + ja)
        A = J @ J.T
        A[np.diag_indices(6)] += DLS_DAMPING
        robot._pinv = np.linalg.solve(A, J).T
        robot._refresh = JACOBIAN_REFRESH
    robot._refresh -= 1
    wx, wy, wz = orientation_error(orientation, CUTTING_ORIENTATION)
    k = ORIENTATION_GAIN
    return (robot._pinv @ np.array((u[0], u[1], u[2], k * wx, k * wy, k * wz))).tolist()


class ReferenceEnv(CuttingEnv):
    """The step as first written: keyword pybullet calls, ``edge_state()``, explicit loops."""

    def _read_joints(self):
        robot = self.robot
        states = pb.getJointStates(robot.body, robot.state_joints, physicsClientId=self.world.client)
        self._q = [s[0] for s in states[:7]]
        self._torques = [s[3] for s in states[:7]]
        self._reaction = states[7][2]
        self._edge = robot.edge_state()

    def step(self, u):
        if self._done:
            return super().step(u)
        robot, law, c = self.robot, self.law, self.world.client
        ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
        if not (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)):
            return self._finish("non_finite")
        if self._lag_c:  # the arm's velocity loop: u_k = c u_(k-1) + (1 - c) u_cmd
            lagged = self._lag_c * np.array(self._u) + (1.0 - self._lag_c) * np.array((ux, uy, uz))
            self._u = ux, uy, uz = tuple(float(v) for v in lagged)
        robot.command(_reference_joint_velocities(robot, self._q, (ux, uy, uz), self._edge[1]))
        pos, _, vel = self._edge
        x, y, z = pos
        for k in range(self.substeps):
            if k:
                x, y, z = x + vel[0] * self._dt_phys, y + vel[1] * self._dt_phys, z + vel[2] * self._dt_phys
            fy, fz = law(y, z, vel[1], vel[2])
            pb.applyExternalForce(robot.body, robot.knife_link, (0.0, fy, fz + self._weight), (x, y, z),
                                  pb.WORLD_FRAME, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
        self._read_joints()
        self._t += self.dt
        self._steps += 1
        obs = self._observe()
        ratio = 0.0
        for t, i in zip(self._torques, self.robot.inv_limits):
            r = t * i if t >= 0.0 else -t * i
            if r > ratio:
                ratio = r
        assert obs.torque_ratio == ratio
        return obs


@pytest.mark.parametrize("name, lag", [("cucumber", None), ("potato", None), ("potato", 0.0)])
def test_lean_step_gives_the_same_trial(name, lag):
    """With the default velocity lag, and without one (``lag`` 0)."""
    extra = [] if lag is None else [f"sim.command_lag_s={lag}"]
    params = load_params(PROJECT_ROOT, profiles=["test"], overrides=["sim.start_clearance=0.002"] + extra)
    assert params.sim.command_lag_s > 0 or lag == 0.0
    cls = params.classes[name]
    size = {k: float(np.mean(getattr(cls.size, k))) for k in ("width", "height", "length", "wall")}
    trials = []
    for env_cls in (CuttingEnv, ReferenceEnv):
        with env_cls(params.sim) as env:
            trials.append(run_tracking_trial(params, name, cls.gains.cls, size, 3, env=env, timeout_s=4.0))
    fast, ref = trials
    assert len(fast) == len(ref) > 300
    for key in ("t", "p", "f_s", "f_r", "p_d"):
        np.testing.assert_array_equal(getattr(fast, key), getattr(ref, key), err_msg=key)
    assert fast.meta == ref.meta
    assert np.abs(fast.f_s[:, 2]).max() > 0.5  # the knife did cut (the force law was engaged)


def test_gauss3_is_three_gauss_calls_bit_for_bit():
    import random

    from pipeline.sim.sensor import gauss3

    a, b = random.Random(5), random.Random(5)
    for k in range(1000):
        if k == 500:  # from an odd position of the Box-Muller pairs too
            a.gauss(0.0, 1.0), b.gauss(0.0, 1.0)
        assert gauss3(a, 0.05) == tuple(b.gauss(0.0, 0.05) for _ in range(3))
        assert a.getstate() == b.getstate()
