"""The damping controller u = Ka (f_s - f_r), f_r = Ka^-1 (Kp e - dp_d), and the sawing trajectory."""

import numpy as np
import pytest

from pipeline.config import GainSet
from pipeline.control.damping import damping_command, reference_force
from pipeline.control.trajectory import SawingTrajectory


def test_damping_command_sign_convention():
    ka = np.array([0.005, 0.005, 0.005])
    # Free space: a positive f_r.z moves the knife down.
    u = damping_command(np.zeros(3), np.array([0.0, 0.0, 4.0]), ka)
    assert u[2] == pytest.approx(-0.02)
    # Contact force equal to the reference: the knife stops.
    np.testing.assert_allclose(damping_command([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], ka), 0.0)


def test_reference_force_tracks_in_free_space_and_broadcasts():
    rng = np.random.default_rng(0)
    p, p_d, dp_d = rng.normal(size=(3, 4, 5, 3))
    kp, ka = np.array([2.0, 3.0, 4.0]), np.array([0.002, 0.004, 0.008])
    f_r = reference_force(p, p_d, dp_d, kp, ka)
    assert f_r.shape == (4, 5, 3)
    # With f_s = 0 the command is the tracking law dp_d - Kp (p - p_d).
    np.testing.assert_allclose(damping_command(0.0, f_r, ka), dp_d - kp * (p - p_d), atol=1e-12)
    np.testing.assert_allclose(f_r[1, 2], (kp * (p[1, 2] - p_d[1, 2]) - dp_d[1, 2]) / ka)


def test_reference_force_rejects_non_positive_ka():
    with pytest.raises(ValueError, match="ka"):
        reference_force(np.zeros(3), np.zeros(3), np.zeros(3), [1, 1, 1], [0.0, 1.0, 1.0])


def test_sawing_trajectory_descends_and_saws_around_the_centre():
    g = GainSet(descent_rate=0.003, saw_amplitude=0.02, saw_frequency=0.5)
    traj = SawingTrajectory.from_gains(g, (0.4, 0.01, 0.1), center_y=0.01)
    t = np.linspace(0.0, 4.0, 801)
    p_d, dp_d = traj(t)
    assert p_d.shape == dp_d.shape == (801, 3)
    np.testing.assert_allclose(p_d[:, 2], 0.1 - 0.003 * t)
    np.testing.assert_allclose(p_d[:, 0], 0.4)
    assert p_d[:, 1].max() == pytest.approx(0.03, abs=1e-6) and p_d[:, 1].min() == pytest.approx(-0.01, abs=1e-6)
    # dp_d is the derivative of p_d.
    np.testing.assert_allclose(np.gradient(p_d[:, 1], t), dp_d[:, 1], atol=2e-4)
    # The scalar fast path agrees with the vectorized one.
    np.testing.assert_allclose(traj.at(1.3), np.concatenate(traj(1.3)), atol=1e-12)


def test_no_sawing_when_disabled_or_zero_frequency():
    g = GainSet(saw_amplitude=0.02, saw_frequency=0.0)
    for traj in (SawingTrajectory.from_gains(g, (0, 0, 0), 0.0),
                 SawingTrajectory.from_gains(GainSet(), (0, 0, 0), 0.0, saw=False)):
        p_d, dp_d = traj(np.linspace(0, 3, 50))
        np.testing.assert_allclose(p_d[:, 1], 0.0)
        np.testing.assert_allclose(dp_d[:, 1], 0.0)


def test_the_scalar_fast_paths_give_the_numpy_numbers_bit_for_bit():
    from pipeline.control.damping import damping_command_xyz, reference_force_xyz

    rng = np.random.default_rng(0)
    for _ in range(200):
        p, p_d, dp_d, f_s = (rng.normal(0, 1, 3) for _ in range(4))
        kp, ka = rng.uniform(0, 5, 3), rng.uniform(1e-4, 1e-2, 3)
        f_r = reference_force(p, p_d, dp_d, kp, ka)
        fast = reference_force_xyz(p.tolist(), p_d.tolist(), dp_d.tolist(), kp.tolist(), ka.tolist())
        np.testing.assert_array_equal(np.array(fast), f_r)
        np.testing.assert_array_equal(np.array(damping_command_xyz(f_s.tolist(), fast, ka.tolist())),
                                      damping_command(f_s, f_r, ka))
    with pytest.raises(ValueError, match="ka"):
        reference_force_xyz([0.0] * 3, [0.0] * 3, [0.0] * 3, [1.0] * 3, [0.0, 1.0, 1.0])
