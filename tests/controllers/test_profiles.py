"""Ruckig speed profiles and the jerk-limited comfort filter, checked against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controllers.base import ReferenceTrajectory, Tracker, TrackerOutput
from controllers.lqr import LQRTracker
from controllers.profiles import (
    COMFORT_MAX_ACCEL,
    COMFORT_MAX_JERK,
    COMFORT_MIN_ACCEL,
    FilteredTracker,
    JerkLimitedFilter,
    plan_speed_profile,
)
from dynamics import KinematicBicycle

J = COMFORT_MAX_JERK
CASES = [(20.0, 0.0, 0.0), (10.0, 1.0, 25.0), (5.0, -2.0, 5.0), (0.0, 0.0, 30.0), (20.0, 0.0, 19.0)]


def _trapezoid(y, x):
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


# ---------------------------------------------------------------------------- plans
@pytest.mark.parametrize(("v0", "a0", "v_target"), CASES)
def test_profile_respects_limits_and_reaches_target(v0, a0, v_target):
    dt = 0.1
    p = plan_speed_profile(v0, a0, v_target, dt=dt)
    assert p.t[0] == 0.0 and p.t[-1] >= p.duration
    assert_allclose(np.diff(p.t), dt, atol=1e-12)
    assert (p.v[0], p.a[0], p.s[0]) == pytest.approx((v0, a0, 0.0), abs=1e-12)
    assert p.v[-1] == pytest.approx(v_target, abs=1e-9)
    assert p.a[-1] == pytest.approx(0.0, abs=1e-9)
    assert p.a.min() >= COMFORT_MIN_ACCEL - 1e-9
    assert p.a.max() <= COMFORT_MAX_ACCEL + 1e-9
    # The acceleration is piecewise linear with slope <= max_jerk, so sampled differences are too.
    assert np.abs(np.diff(p.a)).max() <= J * dt + 1e-9


@pytest.mark.parametrize(("v0", "a0", "v_target"), CASES)
@pytest.mark.parametrize(("dt", "tol"), [(0.1, 2e-2), (0.01, 2e-4)])
def test_integrated_acceleration_equals_speed_change(v0, a0, v_target, dt, tol):
    p = plan_speed_profile(v0, a0, v_target, dt=dt)
    # Trapezoid error comes from the jerk kinks between samples: O(max_jerk dt^2) per kink.
    assert _trapezoid(p.a, p.t) == pytest.approx(p.v[-1] - v0, abs=tol)
    travelled = np.concatenate([[0.0], np.cumsum(0.5 * (p.v[1:] + p.v[:-1]) * dt)])
    assert_allclose(travelled, p.s, atol=tol * max(1.0, p.duration))


def test_duration_matches_closed_form():
    # 20 -> 0: jerk to -4.05, hold, jerk back to 0 (trapezoidal acceleration).
    a = -COMFORT_MIN_ACCEL
    ramp = a / J
    hold = (20.0 - a * ramp) / a
    assert plan_speed_profile(20.0, 0.0, 0.0).duration == pytest.approx(2 * ramp + hold, rel=1e-9)
    # 20 -> 19: the bound is not reached; triangular acceleration with peak sqrt(J dv).
    peak = math.sqrt(J * 1.0)
    assert plan_speed_profile(20.0, 0.0, 19.0).duration == pytest.approx(2 * peak / J, rel=1e-9)


def test_profile_holds_target_until_horizon():
    p = plan_speed_profile(10.0, 0.0, 15.0, dt=0.1, horizon=8.0)
    assert p.t[-1] == pytest.approx(8.0)
    after = p.t > p.duration
    assert after.sum() > 10
    assert_allclose(p.v[after], 15.0, atol=1e-12)
    assert_allclose(p.a[after], 0.0, atol=1e-12)
    assert_allclose(np.diff(p.s[after]), 1.5, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"v0": float("nan")}, "v0"),
        ({"a0": "fast"}, "a0"),
        ({"v_target": float("inf")}, "v_target"),
        ({"dt": 0.0}, "dt"),
        ({"horizon": -1.0}, "horizon"),
        ({"min_accel": 1.0}, "min_accel"),
        ({"max_accel": -1.0}, "max_accel"),
        ({"max_jerk": 0.0}, "max_jerk"),
        ({"a0": 3.0}, "a0"),
    ],
)
def test_plan_rejects_bad_inputs(kwargs, name):
    args = {"v0": 10.0, "a0": 0.0, "v_target": 0.0} | kwargs
    with pytest.raises(ValueError, match=name):
        plan_speed_profile(**args)


# ---------------------------------------------------------------------------- filter
def _rate_limiter(requests, dt, lo, hi, jerk):
    """Independent reference: project each request on the jerk and acceleration box."""
    out, a = [], 0.0
    for r in requests:
        target = min(max(r, lo), hi)
        a = min(max(a + min(max(target - a, -jerk * dt), jerk * dt), lo), hi)
        out.append(a)
    return np.array(out)


def _requests(seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([np.zeros(5), np.full(20, -8.0), np.full(20, 3.0), rng.normal(0, 3, 60)])


def test_filter_keeps_bounds_and_jerk_limit():
    f = JerkLimitedFilter()
    out = np.array([f.step(r) for r in _requests()])
    assert out.min() >= COMFORT_MIN_ACCEL - 1e-12
    assert out.max() <= COMFORT_MAX_ACCEL + 1e-12
    assert np.abs(np.diff(np.concatenate([[0.0], out]))).max() <= J * 0.1 + 1e-9
    # The saturated requests are reached, not exceeded.
    assert out[24] == pytest.approx(COMFORT_MIN_ACCEL, abs=1e-9)
    assert out[44] == pytest.approx(COMFORT_MAX_ACCEL, abs=1e-9)


def test_filter_with_fast_snap_is_the_rate_limiter():
    requests = _requests(1)
    f = JerkLimitedFilter(max_snap=1e6)
    out = np.array([f.step(r) for r in requests])
    expected = _rate_limiter(requests, 0.1, COMFORT_MIN_ACCEL, COMFORT_MAX_ACCEL, J)
    # The finite snap costs J^2 / (2 snap) = 8.5e-6 m/s^2 of acceleration per change of sign.
    assert_allclose(out, expected, atol=1e-4)


def test_filter_default_snap_is_smoother_but_converges():
    f = JerkLimitedFilter()
    out = np.array([f.step(-2.0) for _ in range(20)])
    assert 0.0 > out[0] > -J * 0.1  # a snap-limited start
    assert out[-1] == pytest.approx(-2.0, abs=1e-9)
    assert np.all(np.diff(out) <= 1e-12)  # monotone approach, no overshoot
    assert f.accel == out[-1] and f.jerk == pytest.approx(0.0, abs=1e-9)


def test_filter_reset_and_validation():
    f = JerkLimitedFilter()
    f.step(-4.0)
    f.reset()
    assert f.accel == 0.0 and f.jerk == 0.0
    f.reset(accel=-1.0)
    assert f.step(-1.0) == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="accel"):
        f.reset(accel=-5.0)
    with pytest.raises(ValueError, match="jerk"):
        f.reset(jerk=10.0)
    with pytest.raises(ValueError, match="requested_accel"):
        f.step(float("nan"))
    for kwargs, name in [
        ({"dt": -0.1}, "dt"),
        ({"max_snap": 0.0}, "max_snap"),
        ({"max_jerk": float("nan")}, "max_jerk"),
        ({"min_accel": 0.5}, "min_accel"),
        ({"max_accel": 0.0}, "max_accel"),
    ]:
        with pytest.raises(ValueError, match=name):
            JerkLimitedFilter(**kwargs)


# ---------------------------------------------------------------------------- wrapper
class _Harsh(Tracker):
    """Asks for a hard brake: -8 m/s^2, wheels straight."""

    name = "harsh"

    def _track(self, state, reference):
        return TrackerOutput(-8.0, 0.0)


def _stop_reference():
    times = np.arange(0.0, 20.0, 0.1)
    v = np.clip(20.0 - 3.0 * np.clip(times - 1.0, 0.0, None), 0.0, None)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.1)])
    zeros = np.zeros_like(times)
    return times, np.column_stack([x, zeros, zeros, v])


def test_filtered_tracker_limits_a_harsh_tracker():
    tracker = FilteredTracker(_Harsh())
    assert tracker.name == "harsh+ruckig"
    times, states = _stop_reference()
    ref = ReferenceTrajectory.from_states(times[:31], states[:31])
    accels = [tracker.track(states[0], ref).accel for _ in range(15)]
    assert_allclose(accels, _rate_limiter([-8.0] * 15, 0.1, -4.05, 2.4, J), atol=0.25)
    assert min(accels) == pytest.approx(COMFORT_MIN_ACCEL)
    tracker.reset()
    assert tracker.comfort_filter.accel == 0.0


def test_filtered_lqr_closed_loop_stop_is_comfortable():
    times, states = _stop_reference()
    tracker = FilteredTracker(LQRTracker())
    assert tracker.name == "lqr+ruckig"
    model = KinematicBicycle()
    state = states[0].copy()
    tracker.reset()
    accels = []
    for i in range(140):
        ref = ReferenceTrajectory.from_states(times[i : i + 31] - times[i], states[i : i + 31])
        out = tracker.track(state, ref)
        accels.append(out.accel)
        state = model.step(state, out.accel, out.wheel_angle, 0.1)
    accels = np.array(accels)
    assert np.abs(np.diff(np.concatenate([[0.0], accels]))).max() <= J * 0.1 + 1e-9
    assert accels.min() >= COMFORT_MIN_ACCEL
    assert 0.0 <= state[3] < 0.05
    assert abs(state[0] - states[-1, 0]) < 3.6  # the unfiltered LQR overshoots by 3.1 m


def test_filtered_tracker_validation():
    with pytest.raises(ValueError, match="inner"):
        FilteredTracker("lqr")
    with pytest.raises(ValueError, match="comfort_filter"):
        FilteredTracker(LQRTracker(), comfort_filter=object())
    with pytest.raises(ValueError, match="dt"):
        FilteredTracker(LQRTracker(dt=0.1), JerkLimitedFilter(dt=0.05))
