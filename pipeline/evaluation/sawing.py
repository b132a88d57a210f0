"""Sawing metrics of a closed-loop trajectory: strokes, not a single sweep.

Both metrics look only at the steps *in contact*, with the knife edge below the object's
top (``p_z < object_top_z``); the steps out of contact are dropped and the rest joined.

- ``saw_reversals``: the number of direction reversals of ``p_y`` with a hysteresis
  ``h`` (m): a reversal is counted when ``p_y`` has moved ``h`` back from the extreme
  reached since the last turn *after* a direction was established.  A single sweep to
  one side has 0 reversals; ``n`` back-and-forth strokes of amplitude ``> h`` have ``n``
  (a sweep +, back -, again + = 2); dither whose peak-to-peak stays under ``h`` has 0.
- ``lateral_travel_per_mm``: the ``p_y`` path length in contact divided by the descent
  in contact (the first in-contact height minus the lowest), both in mm, so it is
  dimensionless (mm of lateral travel per mm cut).  ``None`` when the knife descended
  less than ``min_descent`` in contact (the ratio would be meaningless).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

MIN_DESCENT = 1e-4  # m: below this descent in contact the travel ratio is undefined


def in_contact(p_z: np.ndarray, object_top_z: float) -> np.ndarray:
    """``N`` bool: the steps with the knife edge below the object's top."""
    return np.asarray(p_z, dtype=float) < float(object_top_z)


def count_reversals(y: np.ndarray, hysteresis: float) -> int:
    """Direction reversals of the sequence ``y`` (``N``, m) with hysteresis ``hysteresis`` (m).

    The direction is undecided until ``y`` has moved ``hysteresis`` away from its lowest
    or highest value so far; from then on a move of ``hysteresis`` back from the running
    extreme is one reversal.
    """
    if hysteresis <= 0:
        raise ValueError(f"saw hysteresis: must be > 0, got {hysteresis}")
    y = np.asarray(y, dtype=float)
    if y.size < 2:
        return 0
    direction = 0  # +1 rising, -1 falling, 0 undecided
    hi = lo = float(y[0])  # running extremes since the last turn (or the start)
    reversals = 0
    for v in y[1:].tolist():
        if direction == 0:
            hi, lo = max(hi, v), min(lo, v)
            if v - lo >= hysteresis:
                direction, hi = 1, v
            elif hi - v >= hysteresis:
                direction, lo = -1, v
        elif direction == 1:
            hi = max(hi, v)
            if hi - v >= hysteresis:
                reversals, direction, lo = reversals + 1, -1, v
        else:
            lo = min(lo, v)
            if v - lo >= hysteresis:
                reversals, direction, hi = reversals + 1, 1, v
    return reversals


def saw_reversals(p_y: np.ndarray, p_z: np.ndarray, object_top_z: float, hysteresis: float) -> int:
    """Y reversals while in contact (``p_y``, ``p_z``: ``N``, m; see the module docstring)."""
    mask = in_contact(p_z, object_top_z)
    return count_reversals(np.asarray(p_y, dtype=float)[mask], hysteresis)


def lateral_travel_per_mm(p_y: np.ndarray, p_z: np.ndarray, object_top_z: float,
                          min_descent: float = MIN_DESCENT) -> Optional[float]:
    """Y path length in contact / Z descent in contact (``N`` arrays, m), or ``None``."""
    mask = in_contact(p_z, object_top_z)
    if mask.sum() < 2:
        return None
    y = np.asarray(p_y, dtype=float)[mask]
    z = np.asarray(p_z, dtype=float)[mask]
    descent = float(z[0] - z.min())
    if descent < min_descent:
        return None
    return float(np.abs(np.diff(y)).sum() / descent)
