"""The comfort stage: jerk-limited acceleration, rate-limited wheel angle, emergencies exempt."""

from __future__ import annotations

import numpy as np
import pytest

from planner.comfort import ComfortConfig, ComfortStage


def test_the_stage_keeps_the_jerk_and_wheel_rate_bounds():
    cfg = ComfortConfig()
    stage = ComfortStage(cfg)
    stage.reset()
    rng = np.random.default_rng(0)
    accel, wheel, speed = [], [], 12.0
    for _ in range(200):
        a, w = stage.apply(rng.choice([-4.0, 0.0, 1.0, 2.0]), rng.uniform(-0.3, 0.3), speed)
        accel.append(a)
        wheel.append(w)
    accel, wheel = np.array(accel), np.array(wheel)
    assert (accel >= cfg.min_accel - 1e-9).all() and (accel <= cfg.max_accel + 1e-9).all()
    assert np.abs(np.diff(accel)).max() <= cfg.max_jerk * cfg.dt + 1e-9
    step = cfg.max_wheel_rate(speed) * cfg.dt
    assert np.abs(np.diff(wheel)).max() <= step + 1e-12
    assert cfg.max_wheel_rate(speed) == pytest.approx(1.93 * 5.0 / 12.0)


def test_an_emergency_brake_passes_and_the_filter_restarts_from_it():
    stage = ComfortStage(ComfortConfig())
    stage.reset()
    for _ in range(20):
        stage.apply(2.0, 0.0, 10.0)
    assert stage.apply(-4.0, 0.1, 10.0, emergency=True) == (-4.0, 0.1)
    assert stage.filter.accel == -4.0
    after, _ = stage.apply(-4.0, 0.1, 10.0)
    assert after == pytest.approx(-4.0)


def test_bad_bounds_are_named():
    with pytest.raises(ValueError, match="max_yaw_accel"):
        ComfortConfig(max_yaw_accel=0.0)
    with pytest.raises(ValueError, match="min_accel"):
        ComfortConfig(min_accel=1.0)
