"""Comfort signals against analytic derivatives, and the windowed score."""

import numpy as np
import pytest

from sim.comfort import ComfortBounds, comfort_signals, comfort_violations, windowed_comfort

DT = 0.1


def test_signals_match_analytic_derivatives_of_smooth_motion():
    t = np.arange(0, 10, DT)
    speed = 10 + 0.5 * t**2 / 10  # accel t/10, jerk 0.1
    yaw = 0.2 * np.sin(0.5 * t)  # yaw rate 0.1 cos(0.5 t)
    states = np.column_stack([np.zeros_like(t), np.zeros_like(t), yaw, speed])
    sig = comfort_signals(states, DT)
    inner = slice(5, -5)
    np.testing.assert_allclose(sig["lon_accel"][inner], t[inner] / 10, atol=1e-9)
    np.testing.assert_allclose(sig["lon_jerk"][inner], 0.1, atol=1e-9)
    np.testing.assert_allclose(sig["yaw_rate"][inner], 0.1 * np.cos(0.5 * t[inner]), atol=2e-4)
    np.testing.assert_allclose(sig["yaw_accel"][inner], -0.05 * np.sin(0.5 * t[inner]), atol=2e-3)
    np.testing.assert_allclose(sig["lat_accel"], speed * sig["yaw_rate"])


def test_hard_braking_breaks_the_bound_and_windows_count():
    t = np.arange(0, 6, DT)
    speed = np.maximum(20 - 6 * np.clip(t - 2, 0, None), 0)  # -6 m/s^2 from t = 2 s
    states = np.column_stack([np.zeros_like(t), np.zeros_like(t), np.zeros_like(t), speed])
    viol = comfort_violations(comfort_signals(states, DT), ComfortBounds())
    assert viol[:15].sum() == 0 and viol[25:45].all()
    assert windowed_comfort(np.zeros(50, bool)) == 1.0
    flags = np.zeros(50, bool)
    flags[25] = True
    # windows of 20 frames over 50 samples: 31 windows, 20 of them contain sample 25
    assert windowed_comfort(flags) == pytest.approx(11 / 31)


def test_bad_states_are_rejected():
    with pytest.raises(ValueError, match="states"):
        comfort_signals(np.zeros((10, 3)), DT)
    with pytest.raises(ValueError, match="window"):
        comfort_signals(np.zeros((10, 4)), DT, window=4)
