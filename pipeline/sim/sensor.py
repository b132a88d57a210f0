"""The wrist force/torque sensor: the knife joint's reaction force, as the robot would read it.

pybullet reports a sensed fixed joint's reaction in the child (knife) link frame, as the
force the knife exerts on the hand; the force *on the knife* in the world frame is therefore
``-R r`` with ``R`` the knife link's orientation.  It contains everything the joint carries:
the force law's force, the knife's weight and its inertia.  The reading is tared at trial
start (the knife's weight at rest) and Gaussian noise of ``sim.sensor_noise_n`` is added.
"""

from __future__ import annotations

import random
from math import cos as _cos, log as _log, pi, sin as _sin, sqrt as _sqrt
from typing import Sequence, Tuple

_TWOPI = 2.0 * pi


def rotate(q: Sequence[float], v: Sequence[float]) -> Tuple[float, float, float]:
    """Rotate ``v`` by the unit quaternion ``q`` = (x, y, z, w) (plain floats)."""
    x, y, z, w = q
    vx, vy, vz = v
    # t = 2 q_vec x v ; v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def gauss3(rng: random.Random, sigma: float) -> Tuple[float, float, float]:
    """Three draws ``rng.gauss(0.0, sigma)`` in one call: CPython's ``Random.gauss``
    (Box-Muller pairs, the spare kept in ``rng.gauss_next``) inlined, so the numbers and the
    generator's state are the same bit for bit (``tests/test_sim_fast_path.py``).  Three
    draws use the spare and one new pair, or one new pair and half of the next (kept)."""
    rand = rng.random
    z = rng.gauss_next
    x2pi = rand() * _TWOPI
    g2rad = _sqrt(-2.0 * _log(1.0 - rand()))
    if z is None:  # new pair, its spare, a second new pair (its spare kept)
        first = 0.0 + _cos(x2pi) * g2rad * sigma
        second = 0.0 + (_sin(x2pi) * g2rad) * sigma
        x2pi = rand() * _TWOPI
        g2rad = _sqrt(-2.0 * _log(1.0 - rand()))
        rng.gauss_next = _sin(x2pi) * g2rad
        return first, second, 0.0 + _cos(x2pi) * g2rad * sigma
    rng.gauss_next = None  # the spare, then a new pair used whole
    return 0.0 + z * sigma, 0.0 + _cos(x2pi) * g2rad * sigma, 0.0 + (_sin(x2pi) * g2rad) * sigma


class ForceSensor:
    """Tared, noisy world-frame force from the knife joint's reaction."""

    def __init__(self, noise_std: float, seed: int) -> None:
        self.noise_std = float(noise_std)
        self.rng = random.Random(seed)
        self.tare = (0.0, 0.0, 0.0)

    @staticmethod
    def world_force(reaction: Sequence[float], orientation: Sequence[float]) -> Tuple[float, float, float]:
        """Force on the knife in the world frame from the joint reaction (link frame)."""
        fx, fy, fz = rotate(orientation, reaction[:3])
        return -fx, -fy, -fz

    def set_tare(self, reaction: Sequence[float], orientation: Sequence[float]) -> None:
        self.tare = self.world_force(reaction, orientation)

    def read(self, reaction: Sequence[float], orientation: Sequence[float]) -> Tuple[float, float, float]:
        rx, ry, rz = rotate(orientation, reaction[:3])  # -(rx, ry, rz) = world_force(reaction, orientation)
        t, s = self.tare, self.noise_std
        if s > 0.0:
            nx, ny, nz = gauss3(self.rng, s)
            return -rx - t[0] + nx, -ry - t[1] + ny, -rz - t[2] + nz
        return -rx - t[0], -ry - t[1], -rz - t[2]

    def get_state(self) -> tuple:
        return (self.rng.getstate(), self.tare)

    def set_state(self, token: tuple) -> None:
        self.rng.setstate(token[0])
        self.tare = token[1]
