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

import numpy as np
from numpy.typing import ArrayLike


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
