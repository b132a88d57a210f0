"""The Franka Panda (``pybullet_data/franka_panda/panda.urdf``) holding the knife.

The arm URDF is generated once per knife geometry: the stock Panda with absolute mesh
paths, the fingers locked (fixed joints: they hold the knife's tang) and the knife link on
a fixed joint (:mod:`pipeline.sim.knife`).  The arm is driven by joint-velocity motors whose
maximum force is the joint's published torque limit (x ``sim.torque_limit_scale``), so a
too-hard push saturates them as on the real robot.  The Cartesian command becomes joint
velocities through the Jacobian at the knife edge by damped least squares, with an
orientation-holding angular velocity.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import tempfile
from itertools import chain
from pathlib import Path
from typing import List, Sequence, Tuple

import numpy as np
import pybullet as pb
import pybullet_data

from pipeline.config import SimConfig
from pipeline.sim.knife import CUTTING_ORIENTATION, KNIFE_JOINT, KnifeGeometry

DLS_DAMPING = 1e-3  # lambda^2 of the damped least squares (m^2)
ORIENTATION_GAIN = 5.0  # 1/s, angular velocity per rad of orientation error
JACOBIAN_REFRESH = 4  # control steps (20 ms) between Jacobian / DLS-inverse updates
# A home posture near the cutting pose (elbow up, hand down) to seed the IK.
HOME_Q = (0.0, 0.2, 0.0, -2.2, 0.0, 2.4, 0.785)


def panda_urdf_text(knife: KnifeGeometry) -> str:
    """The stock Panda URDF with absolute meshes, locked fingers and the knife link."""
    src = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    text = src.read_text()
    text = text.replace("package://meshes/", f"{src.parent / 'meshes'}/")
    text = re.sub(r'(<joint name="panda_finger_joint[12]" type=)"prismatic"', r'\1"fixed"', text)
    return text.replace("</robot>", knife.urdf() + "</robot>")


def write_panda_urdf(knife: KnifeGeometry) -> Path:
    """Write the generated URDF to a temp file named by its content (reused if present)."""
    text = panda_urdf_text(knife)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir()) / f"cutting_panda_knife_{digest}.urdf"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")  # atomic: parallel collect stages race here
        tmp.write_text(text)
        tmp.replace(path)
    return path


class Robot:
    """The arm in one pybullet client: joint indices, limits and the velocity command."""

    def __init__(self, client: int, sim: SimConfig, base_position: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.client = client
        self.knife = KnifeGeometry.from_sim(sim)
        path = write_panda_urdf(self.knife)
        self.body = pb.loadURDF(str(path), basePosition=list(base_position), useFixedBase=True,
                                flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        self.arm_joints: List[int] = []
        limits: List[float] = []
        self.knife_joint = -1
        for j in range(pb.getNumJoints(self.body, physicsClientId=client)):
            info = pb.getJointInfo(self.body, j, physicsClientId=client)
            name = info[1].decode()
            if info[2] == pb.JOINT_REVOLUTE:
                self.arm_joints.append(j)
                limits.append(float(info[10]))
            if name == KNIFE_JOINT:
                self.knife_joint = j
            # The knife has no collision shape; the arm must not touch anything either.
            pb.setCollisionFilterGroupMask(self.body, j, 0, 0, physicsClientId=client)
        pb.setCollisionFilterGroupMask(self.body, -1, 0, 0, physicsClientId=client)
        if len(self.arm_joints) != 7 or self.knife_joint < 0:
            raise RuntimeError(f"{path}: expected 7 arm joints and '{KNIFE_JOINT}'")
        self.knife_link = self.knife_joint  # the child link index equals its joint index
        self.torque_limits = [lim * float(sim.torque_limit_scale) for lim in limits]
        self.inv_limits = [1.0 / t for t in self.torque_limits]
        # calculateJacobian's local position is relative to the link's centre of mass.
        com = self.knife.com_from_edge
        self.edge_from_com = [-com[0], -com[1], -com[2]]
        self.state_joints = self.arm_joints + [self.knife_joint]
        pb.enableJointForceTorqueSensor(self.body, self.knife_joint, True, physicsClientId=client)
        for j in range(-1, pb.getNumJoints(self.body, physicsClientId=client)):
            # No artificial damping: the motors and the force law are the only resistances.
            pb.changeDynamics(self.body, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
        self._zeros = [0.0] * 7
        self._ones = [1.0] * 7  # pybullet's default position and velocity gains
        self._pinv: np.ndarray | None = None
        self._A = np.empty((6, 6))  # J J^T + lambda^2 I, rewritten at every refresh
        self._A_diagonal = self._A.reshape(36)[::7]
        self._refresh = 0

    # ------------------------------------------------------------------ posture
    def reset_to(self, edge_position: Sequence[float], iterations: int = 60) -> None:
        """Put the arm (at rest) where the knife edge is at ``edge_position`` in the cutting orientation."""
        c = self.client
        for j, q in zip(self.arm_joints, HOME_Q):
            pb.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
        err = math.inf
        for _ in range(iterations):
            # IK on the knife link frame (= the edge): iterate from the current posture.
            q = pb.calculateInverseKinematics(self.body, self.knife_link, list(edge_position),
                                              list(CUTTING_ORIENTATION), restPoses=list(HOME_Q),
                                              maxNumIterations=100, residualThreshold=1e-7,
                                              physicsClientId=c)
            for j, qi in zip(self.arm_joints, q):
                pb.resetJointState(self.body, j, qi, 0.0, physicsClientId=c)
            pos, orn = self.edge_pose()
            err = math.dist(pos, edge_position)
            rot = math.sqrt(sum(w * w for w in orientation_error(orn, CUTTING_ORIENTATION)))
            if err < 1e-5 and rot < 1e-4:
                break
        if err > 1e-3:
            raise RuntimeError(f"sim: the knife cannot reach {list(edge_position)} (IK error {err:.4f} m)")
        self._pinv, self._refresh = None, 0
        self.hold()

    def hold(self) -> None:
        """Velocity motors at zero with the torque limits (also disables the default motors)."""
        pb.setJointMotorControlArray(self.body, self.arm_joints, pb.VELOCITY_CONTROL,
                                     targetVelocities=self._zeros, forces=self.torque_limits,
                                     physicsClientId=self.client)

    # ------------------------------------------------------------------ kinematics
    def edge_pose(self) -> Tuple[Tuple[float, float, float], Tuple[float, float, float, float]]:
        """Forward kinematics of the knife edge: world position and (x, y, z, w) orientation."""
        ls = pb.getLinkState(self.body, self.knife_link, computeForwardKinematics=True,
                             physicsClientId=self.client)
        return ls[4], ls[5]

    def edge_state(self) -> tuple:
        """``(position, orientation, linear velocity)`` of the knife edge (one pybullet call)."""
        ls = pb.getLinkState(self.body, self.knife_link, computeLinkVelocity=True,
                             computeForwardKinematics=True, physicsClientId=self.client)
        return ls[4], ls[5], ls[6]

    def joint_velocities(self, q: Sequence[float], u: Sequence[float], orientation: Sequence[float]) -> List[float]:
        """Joint velocities for the edge velocity ``u`` (3,) with the orientation held.

        Damped least squares on the 6 x 7 Jacobian at the edge:
        ``dq = J^T (J J^T + lambda^2 I)^-1 [u; w]`` with ``w`` the angular velocity that
        turns ``orientation`` back to the cutting orientation.  The 7 x 6 DLS inverse is
        recomputed every ``JACOBIAN_REFRESH`` control steps (the arm moves millimetres in
        between; the outer force/position loop and the orientation feedback correct the rest).
        """
        if self._refresh <= 0 or self._pinv is None:
            jl, ja = pb.calculateJacobian(self.body, self.knife_link, self.edge_from_com, list(q),
                                          self._zeros, self._zeros, self.client)
            J = np.fromiter(chain.from_iterable(jl + ja), float, 42).reshape(6, 7)  # = np.array(jl + ja)
            A = np.matmul(J, J.T, out=self._A)  # J J^T into the kept 6 x 6 buffer
            self._A_diagonal += DLS_DAMPING  # a view of A's diagonal
            self._pinv = _solve(A, J).T  # 7 x 6, J^T A^-1 (A symmetric)
            self._refresh = JACOBIAN_REFRESH
        self._refresh -= 1
        wx, wy, wz = orientation_error(orientation, CUTTING_ORIENTATION)
        k = ORIENTATION_GAIN
        return self._pinv.dot((u[0], u[1], u[2], k * wx, k * wy, k * wz)).tolist()

    def get_state(self) -> tuple:
        return (self._pinv, self._refresh)

    def set_state(self, token: tuple) -> None:
        self._pinv, self._refresh = token

    def command(self, dq: Sequence[float]) -> None:
        """The joint-velocity targets ``dq`` (7) with the torque limits as the motors' maximum
        force.  Positional arguments (pybullet's keyword parsing costs a third of the call);
        the target positions, which velocity control does not use, are zeros."""
        pb.setJointMotorControlArray(self.body, self.arm_joints, pb.VELOCITY_CONTROL, self._zeros, dq,
                                     self.torque_limits, self._ones, self._ones, self.client)


try:  # numpy's LAPACK gufunc behind np.linalg.solve (private: fall back to the public call)
    from numpy.linalg import _umath_linalg

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``np.linalg.solve(a, b)`` for the damped, positive definite ``J J^T + lambda^2 I``:
        the same LAPACK routine and result without the wrapper's checks and error-state
        handling, which cost twice the solve at this size."""
        return _umath_linalg.solve(a, b, signature="dd->d")
except ImportError:  # pragma: no cover
    _solve = np.linalg.solve


def orientation_error(q: Sequence[float], q_des: Sequence[float]) -> Tuple[float, float, float]:
    """Rotation vector (rad, world frame) from ``q`` to ``q_des`` ((x, y, z, w) quaternions)."""
    x1, y1, z1, w1 = q_des
    x2, y2, z2, w2 = -q[0], -q[1], -q[2], q[3]  # conjugate of q
    # q_err = q_des * conj(q)
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    s = 2.0 if w >= 0.0 else -2.0  # shortest way round
    return s * x, s * y, s * z
