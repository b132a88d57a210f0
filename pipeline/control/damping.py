"""Velocity-resolved (inverse) damping control, the paper's Eq. (1)-(2).

The controller commands a Cartesian velocity ``u = Ka (f_s - f_r)``; for a desired
trajectory ``(p_d, dp_d)`` the reference force is ``f_r = Ka^-1 (Kp e - dp_d)`` with
``e = p - p_d``, so that in free space (``f_s = 0``) ``u = dp_d - Kp e`` tracks it, and in
contact the knife yields to the measured force.  Sign convention (docs/architecture.md):
``f_s`` is the force on the knife, +Z while pressing down into the object, so a positive
``f_r.z`` moves the knife down in free space.

All functions are numpy and broadcast over leading axes (``... x 3``); the diagonal gains
``kp``/``ka`` are ``(3,)`` arrays (or scalars).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np
from numpy.typing import ArrayLike

Vec3 = Tuple[float, float, float]


def damping_command(f_s: ArrayLike, f_r: ArrayLike, ka: ArrayLike) -> np.ndarray:
    """Cartesian velocity command ``u = Ka (f_s - f_r)``.

    f_s, f_r: ``... x 3`` measured / reference force (N); ka: ``(3,)`` diagonal of Ka
    (m/(N s)).  Returns ``... x 3`` velocities (m/s).
    """
    return np.asarray(ka, dtype=float) * (np.asarray(f_s, dtype=float) - np.asarray(f_r, dtype=float))


def reference_force(p: ArrayLike, p_d: ArrayLike, dp_d: ArrayLike, kp: ArrayLike, ka: ArrayLike) -> np.ndarray:
    """Reference force ``f_r = Ka^-1 (Kp e - dp_d)`` with ``e = p - p_d``.

    p, p_d: ``... x 3`` positions (m); dp_d: ``... x 3`` desired velocity (m/s);
    kp: ``(3,)`` diagonal of Kp (1/s); ka: ``(3,)`` diagonal of Ka, all > 0.
    Returns ``... x 3`` forces (N).
    """
    ka = np.asarray(ka, dtype=float)
    if (ka <= 0).any():  # the method: np.any's dispatch costs more than this whole function
        raise ValueError(f"ka: the admittance gains must be > 0, got {ka}")
    e = np.asarray(p, dtype=float) - np.asarray(p_d, dtype=float)
    return (np.asarray(kp, dtype=float) * e - np.asarray(dp_d, dtype=float)) / ka


def damping_command_xyz(f_s: Sequence[float], f_r: Sequence[float], ka: Sequence[float]) -> Vec3:
    """:func:`damping_command` for one step on plain floats (``3`` each), the control loops'
    fast path: the same operations in the same order, so the same numbers bit for bit."""
    return ka[0] * (f_s[0] - f_r[0]), ka[1] * (f_s[1] - f_r[1]), ka[2] * (f_s[2] - f_r[2])


def reference_force_xyz(p: Sequence[float], p_d: Sequence[float], dp_d: Sequence[float],
                        kp: Sequence[float], ka: Sequence[float]) -> Vec3:
    """:func:`reference_force` for one step on plain floats (``3`` each), bit-identical to it."""
    if not (ka[0] > 0 and ka[1] > 0 and ka[2] > 0):
        raise ValueError(f"ka: the admittance gains must be > 0, got {list(ka)}")
    return ((kp[0] * (p[0] - p_d[0]) - dp_d[0]) / ka[0], (kp[1] * (p[1] - p_d[1]) - dp_d[1]) / ka[1],
            (kp[2] * (p[2] - p_d[2]) - dp_d[2]) / ka[2])
