"""Sawing metrics on hand-made trajectories: a sweep, strokes, dither under the hysteresis."""

import numpy as np
import pytest

from pipeline.evaluation.sawing import count_reversals, lateral_travel_per_mm, saw_reversals

H = 0.003  # 3 mm hysteresis
TOP = 0.05  # object top (m)


def _descent(n):
    return np.linspace(0.049, 0.0, n)  # always in contact, 49 mm cut


def test_a_single_sweep_has_no_reversal():
    n = 400
    y = np.linspace(0.0, 0.015, n)
    assert saw_reversals(y, _descent(n), TOP, H) == 0
    assert lateral_travel_per_mm(y, _descent(n), TOP) == pytest.approx(15.0 / 49.0)


@pytest.mark.parametrize("strokes", [1, 2, 5, 8])
def test_strokes_count_one_reversal_each(strokes):
    n = 2000
    phase = np.linspace(0.0, np.pi * (strokes + 1), n)  # strokes+1 half-periods: strokes turns
    y = 0.012 * np.sin(phase - np.pi / 2)  # start at one end
    z = _descent(n)
    assert saw_reversals(y, z, TOP, H) == strokes
    travel = np.abs(np.diff(y)).sum() * 1000.0
    assert lateral_travel_per_mm(y, z, TOP) == pytest.approx(travel / 49.0)
    assert lateral_travel_per_mm(y, z, TOP) == pytest.approx(24.0 * (strokes + 1) / 49.0, rel=1e-3)


def test_dither_under_the_hysteresis_counts_nothing():
    n = 1000
    rng = np.random.default_rng(0)
    y = 0.004 + 0.0012 * np.sin(np.linspace(0, 60 * np.pi, n)) + rng.uniform(-2e-4, 2e-4, n)  # < 3 mm p-p
    assert np.ptp(y) < H
    assert saw_reversals(y, _descent(n), TOP, H) == 0
    # the same dither with a larger amplitude than the hysteresis counts every turn
    big = 0.004 + 0.004 * np.sin(np.linspace(0, 6 * np.pi, n))
    assert saw_reversals(big, _descent(n), TOP, H) == 6  # 3 maxima, 3 minima


def test_only_the_steps_in_contact_count():
    n = 600
    y = np.concatenate([0.012 * np.sin(np.linspace(0, 6 * np.pi, n)), np.full(n, 0.0)])
    z = np.concatenate([np.full(n, TOP + 0.01), np.linspace(0.04, 0.0, n)])  # strokes in free space only
    assert saw_reversals(y, z, TOP, H) == 0
    assert lateral_travel_per_mm(y, z, TOP) == 0.0
    assert lateral_travel_per_mm(y, np.full(2 * n, TOP + 0.01), TOP) is None  # never in contact
    assert lateral_travel_per_mm(y, np.full(2 * n, 0.04), TOP) is None  # in contact, no descent


def test_bad_hysteresis_is_refused():
    with pytest.raises(ValueError, match="hysteresis"):
        count_reversals(np.zeros(3), 0.0)
