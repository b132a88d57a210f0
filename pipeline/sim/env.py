"""``CuttingEnv``: the pybullet cutting scene behind one control-step interface.

``reset`` builds (once) the world and the arm and places a new object; ``step(u)`` runs
one control period (``1 / sim.control_hz``) with the Cartesian velocity command ``u`` and
``sim.substeps`` physics steps, applying the force law to the knife before each.  What an
observation holds is what the real robot measures: the knife edge from forward
kinematics, the tared, noisy wrist F/T reading in the world frame, and the joint torques
(as a ratio to their limits).  Outcomes: ``success`` (edge on the board), ``timeout``,
``torque_limit`` (a joint at its limit for longer than ``sim.torque_stop_s``: the
protective stop) and ``non_finite``; a failure is an outcome, never an exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import mul
from typing import Dict, Optional, Sequence

import numpy as np
import pybullet as pb

from pipeline.config import ClassConfig, SimConfig
from pipeline.sim.force_law import ForceLaw
from pipeline.sim.objects import CrossSection, create_object_body
from pipeline.sim.robot import Robot
from pipeline.sim.sensor import ForceSensor
from pipeline.sim.world import World

GRAVITY = 9.81


class Observation:
    """One control step's measurements: ``t`` (s), ``p`` (3,) knife edge (m, world),
    ``f_s`` (3,) measured force on the knife (N, world, tared), ``torque_ratio`` max
    ``|tau| / limit`` over the arm joints, ``done`` and ``outcome`` (None while running).

    The step computes ``p`` and ``f_s`` as plain floats: ``p_xyz`` and ``f_s_xyz`` are
    those (what the control loops read, no numpy), ``p`` and ``f_s`` the same as numpy
    arrays, made on first access."""

    __slots__ = ("t", "p_xyz", "f_s_xyz", "torque_ratio", "done", "outcome", "_p", "_f_s")

    def __init__(self, t: float, p: Sequence[float], f_s: Sequence[float], torque_ratio: float, done: bool,
                 outcome: Optional[str]) -> None:
        self.t, self.p_xyz, self.f_s_xyz = t, p, f_s
        self.torque_ratio, self.done, self.outcome = torque_ratio, done, outcome
        self._p: Optional[np.ndarray] = None
        self._f_s: Optional[np.ndarray] = None

    @property
    def p(self) -> np.ndarray:
        if self._p is None:
            self._p = np.asarray(self.p_xyz, dtype=float)
        return self._p

    @property
    def f_s(self) -> np.ndarray:
        if self._f_s is None:
            self._f_s = np.asarray(self.f_s_xyz, dtype=float)
        return self._f_s

    def __repr__(self) -> str:
        return (f"Observation(t={self.t!r}, p={self.p!r}, f_s={self.f_s!r}, torque_ratio={self.torque_ratio!r}, "
                f"done={self.done!r}, outcome={self.outcome!r})")


@dataclass
class SimState:
    """A restorable snapshot: pybullet's state id plus everything kept in Python."""

    bullet_id: int
    python: tuple


class CuttingEnv:
    """The simulated cutting scene (docs/architecture.md, Simulator)."""

    def __init__(self, sim: SimConfig, gui: bool = False) -> None:
        self.sim = sim
        self.gui = bool(gui or sim.gui)
        self.dt = 1.0 / float(sim.control_hz)
        self.substeps = int(sim.substeps)
        self._dt_phys = self.dt / self.substeps
        self.world: Optional[World] = None
        self.robot: Optional[Robot] = None
        self.object_body = -1
        self.law: Optional[ForceLaw] = None
        self.sensor = ForceSensor(sim.sensor_noise_n, 0)
        self.timeout_s = float(sim.collect_timeout_s)
        self.board_z = float(sim.board_thickness)
        self.object_top_z = self.board_z
        self.object_center_y = float(sim.knife_y)
        self.class_name = ""
        self._weight = -float(sim.knife_mass) * GRAVITY
        self._t = 0.0
        self._steps = 0
        self._torque_time = 0.0
        self._done = False
        self._outcome: Optional[str] = None
        self._q: list = []
        self._edge: tuple = ()
        # the velocity loop's lag: u_k = c u_(k-1) + (1 - c) u_cmd per control step (0: u = u_cmd)
        lag = float(sim.command_lag_s)
        self._lag_c = math.exp(-self.dt / lag) if lag > 0 else 0.0
        self._u = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ lifecycle
    def _ensure_world(self) -> None:
        if self.world is None:
            self.world = World.create(self.sim, gui=self.gui)
            self.robot = Robot(self.world.client, self.sim)
            self.board_z = self.world.board_z

    @property
    def client(self) -> int:
        self._ensure_world()
        return self.world.client  # type: ignore[union-attr]

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
        self.world = self.robot = None

    def __enter__(self) -> "CuttingEnv":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reset(self, class_name: str, cls: ClassConfig, size: Dict[str, float], seed: int,
              start_clearance: Optional[float] = None, timeout_s: Optional[float] = None) -> Observation:
        """Place a new object of ``cls`` with ``size`` (m: width, height, length, wall) under
        the knife, put the knife edge ``start_clearance`` (default ``sim.start_clearance``)
        above it at rest, tare the sensor and seed its noise with ``seed``.  ``timeout_s``
        (default ``sim.collect_timeout_s``) ends the trial with ``timeout``."""
        for key in ("width", "height", "length"):
            if key not in size or not float(size[key]) > 0:
                raise ValueError(f"size.{key}: missing or not > 0 in {size}")
        if float(size["width"]) >= float(self.sim.knife_length):
            raise ValueError(f"size.width: {size['width']} m is not shorter than the blade ({self.sim.knife_length} m)")
        section = CrossSection.build(cls.shape, size, cls.material.skin_thickness)
        self._ensure_world()
        c, robot = self.client, self.robot
        assert robot is not None
        sim = self.sim
        self.class_name = class_name
        self.object_center_y = float(sim.knife_y)
        self.object_top_z = self.board_z + section.height
        if self.object_body >= 0:
            pb.removeBody(self.object_body, physicsClientId=c)
        centre = (float(sim.knife_x), self.object_center_y, self.board_z + 0.5 * section.height)
        self.object_body = create_object_body(c, cls.shape, size, centre)
        self.law = ForceLaw(sim, cls.material, section, self.object_top_z, self.board_z,
                            wall=float(size.get("wall", 0.0)))
        clearance = float(sim.start_clearance if start_clearance is None else start_clearance)
        start = (float(sim.knife_x), self.object_center_y, self.object_top_z + clearance)
        robot.reset_to(start)
        self.timeout_s = float(sim.collect_timeout_s if timeout_s is None else timeout_s)
        # Tare: one physics step at rest with the knife's weight, the reading is the offset.
        self.sensor = ForceSensor(sim.sensor_noise_n, seed)
        pos, orn, _ = robot.edge_state()
        pb.applyExternalForce(robot.body, robot.knife_link, (0.0, 0.0, self._weight), pos, pb.WORLD_FRAME,
                              physicsClientId=c)
        pb.stepSimulation(physicsClientId=c)
        self._read_joints()
        self.sensor.set_tare(self._reaction, self._edge[1])
        self._t = 0.0
        self._steps = 0
        self._torque_time = 0.0
        self._done = False
        self._outcome = None
        self._u = (0.0, 0.0, 0.0)  # at rest
        return self._observe()

    # ------------------------------------------------------------------ stepping
    def _read_joints(self) -> None:
        """One ``getJointStates`` (7 arm joints + the sensed knife joint) and one
        ``getLinkState`` per control step (positional arguments: pybullet's keyword parsing
        costs as much as the call)."""
        robot = self.robot
        c = self.world.client
        states = pb.getJointStates(robot.body, robot.state_joints, c)
        self._q, _, _, self._torques = zip(*states[:7])
        self._reaction = states[7][2]
        self._edge = pb.getLinkState(robot.body, robot.knife_link, 1, 1, c)[4:7]  # = robot.edge_state()

    def step(self, u: np.ndarray) -> Observation:
        """One control period with the Cartesian velocity command ``u`` (3,) m/s, world frame."""
        if self._done:  # the trial has ended: nothing moves, the outcome stays
            return Observation(self._t, self._edge[0], self.sensor.read(self._reaction, self._edge[1]),
                               0.0, True, self._outcome)
        robot, law, c = self.robot, self.law, self.world.client
        ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
        if not (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)):
            return self._finish("non_finite")
        c_lag = self._lag_c
        if c_lag:
            ax, ay, az = self._u
            b = 1.0 - c_lag
            ux, uy, uz = self._u = (c_lag * ax + b * ux, c_lag * ay + b * uy, c_lag * az + b * uz)
        robot.command(robot.joint_velocities(self._q, (ux, uy, uz), self._edge[1]))
        (x, y, z), _, (vx, vy, vz) = self._edge
        body, link, weight, h = robot.body, robot.knife_link, self._weight, self._dt_phys
        apply_force, step_physics, frame = pb.applyExternalForce, pb.stepSimulation, pb.WORLD_FRAME
        for k in range(self.substeps):
            if k:
                # Within a control step the motors hold the joint velocities: the edge moves
                # on at the velocity read at the step's start (saves a query per sub-step).
                x, y, z = x + vx * h, y + vy * h, z + vz * h
            fy, fz = law(y, z, vy, vz)
            apply_force(body, link, (0.0, fy, fz + weight), (x, y, z), frame, c)
            step_physics(c)
        self._read_joints()
        self._t += self.dt
        self._steps += 1
        return self._observe()

    def _observe(self) -> Observation:
        p = self._edge[0]
        f = self.sensor.read(self._reaction, self._edge[1])
        ratio = 0.0
        if self._steps:
            # max |tau| / limit over the arm joints (abs(t * i) = t * i or -t * i exactly, i = 1 / limit > 0)
            ratio = max(0.0, *map(abs, map(mul, self._torques, self.robot.inv_limits)))
        if self._steps and not self._done:
            # One sum is non-finite iff a term is (inf - inf gives nan, still non-finite).
            if not math.isfinite(p[0] + p[1] + p[2] + f[0] + f[1] + f[2] + ratio):
                self._done, self._outcome = True, "non_finite"
            elif p[2] <= self.board_z + self.sim.success_margin:
                self._done, self._outcome = True, "success"
            else:
                if ratio >= self.sim.torque_limit_ratio:
                    self._torque_time += self.dt
                else:
                    self._torque_time = 0.0
                if self._torque_time > self.sim.torque_stop_s:
                    self._done, self._outcome = True, "torque_limit"
                elif self._t >= self.timeout_s - 1e-9:
                    self._done, self._outcome = True, "timeout"
        return Observation(self._t, p, f, ratio, self._done, self._outcome)

    def _finish(self, outcome: str) -> Observation:
        self._done, self._outcome = True, outcome
        p = np.array(self._edge[0]) if self._edge else np.full(3, np.nan)
        return Observation(self._t, p, np.full(3, np.nan), float("nan"), True, outcome)

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        return self._t

    @property
    def done(self) -> bool:
        return self._done

    def save_state(self) -> SimState:
        """Snapshot everything: pybullet's bodies plus the force law, sensor RNG, clocks."""
        bid = pb.saveState(physicsClientId=self.client)
        py = (self.law.get_state() if self.law else None, self.sensor.get_state(), self._t, self._steps,
              self._torque_time, self._done, self._outcome, list(self._q), list(self._torques),
              self._reaction, self._edge, self.robot.get_state(), self._u)
        return SimState(bid, py)

    def restore_state(self, token: SimState) -> None:
        """Return to a snapshot of :meth:`save_state` (same object: valid until the next reset)."""
        pb.restoreState(stateId=token.bullet_id, physicsClientId=self.client)
        (law, sensor, self._t, self._steps, self._torque_time, self._done, self._outcome, q, tq,
         self._reaction, self._edge, robot, self._u) = token.python
        self.robot.set_state(robot)
        self._q, self._torques = list(q), list(tq)
        if self.law is not None and law is not None:
            self.law.set_state(law)
        self.sensor.set_state(sensor)

    def discard_state(self, token: SimState) -> None:
        """Free a snapshot's pybullet memory."""
        pb.removeState(token.bullet_id, physicsClientId=self.client)
