"""The data-collection desired trajectory: descent along Z plus sawing along Y.

From a :class:`~pipeline.config.GainSet`: starting at ``p0`` at ``t = 0`` the set-point
descends along -Z at ``descent_rate`` and saws along Y around the object's centre
``center_y`` as ``y_d = center_y + saw_amplitude sin(2 pi saw_frequency t)``
(``saw_frequency = 0`` or ``saw_amplitude = 0``: no sawing); X is held at ``p0.x``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

import numpy as np
from numpy.typing import ArrayLike

from pipeline.config import GainSet


@dataclass(frozen=True)
class SawingTrajectory:
    """Descent + sawing set-point; ``p0`` is the start position (m, world frame)."""

    p0: Tuple[float, float, float]
    center_y: float
    descent_rate: float
    saw_amplitude: float
    saw_frequency: float

    @classmethod
    def from_gains(cls, gains: GainSet, p0: ArrayLike, center_y: float, saw: bool = True) -> "SawingTrajectory":
        """The trajectory of ``gains`` starting at ``p0``; ``saw=False`` drops the sawing."""
        x, y, z = (float(v) for v in np.asarray(p0, dtype=float).reshape(3))
        amp = float(gains.saw_amplitude) if saw else 0.0
        freq = float(gains.saw_frequency) if saw else 0.0
        return cls((x, y, z), float(center_y), float(gains.descent_rate), amp, freq)

    @property
    def saws(self) -> bool:
        return self.saw_amplitude > 0 and self.saw_frequency > 0

    def __call__(self, t: ArrayLike) -> Tuple[np.ndarray, np.ndarray]:
        """Desired position and velocity at times ``t`` (shape ``T`` or scalar).

        Returns ``p_d``, ``dp_d`` of shape ``T x 3`` (``3`` for a scalar ``t``).
        """
        t = np.asarray(t, dtype=float)
        w = 2.0 * np.pi * self.saw_frequency
        amp = self.saw_amplitude if self.saws else 0.0
        p_d = np.empty(t.shape + (3,))
        dp_d = np.empty(t.shape + (3,))
        p_d[..., 0] = self.p0[0]
        # Sawing starts at the object's centre; the start position's y is the centre too.
        p_d[..., 1] = self.center_y + amp * np.sin(w * t)
        p_d[..., 2] = self.p0[2] - self.descent_rate * t
        dp_d[..., 0] = 0.0
        dp_d[..., 1] = amp * w * np.cos(w * t)
        dp_d[..., 2] = -self.descent_rate
        return p_d, dp_d

    def at(self, t: float) -> Tuple[float, float, float, float, float, float]:
        """Scalar fast path for the control loop: ``(x_d, y_d, z_d, dx_d, dy_d, dz_d)``."""
        if self.saws:
            w = 2.0 * math.pi * self.saw_frequency
            y = self.center_y + self.saw_amplitude * math.sin(w * t)
            dy = self.saw_amplitude * w * math.cos(w * t)
        else:
            y, dy = self.center_y, 0.0
        return self.p0[0], y, self.p0[2] - self.descent_rate * t, 0.0, float(dy), -self.descent_rate
