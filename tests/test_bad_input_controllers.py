"""Bad input at the trackers (PID, LQR, MPC) and their reference: each call must raise a
ValueError or TypeError naming the offending argument (hypothesis generates the bad values)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.base import ReferenceTrajectory
from controllers.mpc_common import MPCConfig
from controllers.pid import PIDConfig, PIDTracker
from controllers.registry import make_tracker

SETTINGS = settings(max_examples=30, deadline=None)
TRACKER_NAMES = ("pid", "lqr", "lqr-dlqr", "mpc-osqp", "mpc-casadi")

non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
finite = st.floats(-50.0, 50.0)
states = st.lists(finite, min_size=4, max_size=4).map(np.array)
tracker_names = st.sampled_from(TRACKER_NAMES)


@pytest.fixture(scope="module")
def trackers():
    return {name: make_tracker(name) for name in TRACKER_NAMES}


def straight_reference() -> ReferenceTrajectory:
    times = 0.5 * np.arange(1, 7)
    xy = np.column_stack([10.0 * times, np.zeros_like(times)])
    return ReferenceTrajectory.from_waypoints(times, xy, start=np.array([0.0, 0.0, 0.0, 10.0]))


REFERENCE = straight_reference()


@SETTINGS
@given(tracker_names, states, st.integers(0, 3), non_finite)
def test_track_rejects_non_finite_state(trackers, name, state, index, bad):
    state = state.copy()
    state[index] = bad
    with pytest.raises(ValueError, match="state"):
        trackers[name].track(state, REFERENCE)


@SETTINGS
@given(tracker_names, st.integers(0, 8).filter(lambda n: n != 4))
def test_track_rejects_wrong_state_shape(trackers, name, size):
    with pytest.raises(ValueError, match="state"):
        trackers[name].track(np.zeros(size), REFERENCE)


@SETTINGS
@given(tracker_names, st.sampled_from([None, 3.0, "straight", np.zeros((6, 4))]))
def test_track_rejects_a_reference_of_another_type(trackers, name, reference):
    with pytest.raises(ValueError, match="reference"):
        trackers[name].track(np.zeros(4), reference)


@SETTINGS
@given(tracker_names, st.one_of(non_finite, st.floats(-1.0, 0.0)))
def test_trackers_reject_bad_dt(name, dt):
    with pytest.raises(ValueError, match="dt"):
        make_tracker(name, dt=dt)


@SETTINGS
@given(st.text(min_size=1, max_size=12).filter(lambda s: s not in TRACKER_NAMES))
def test_unknown_tracker_name(name):
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker(name)


# ----------------------------------------------------------------------------- reference
@SETTINGS
@given(
    st.sampled_from(["times", "poses", "speeds"]), st.integers(0, 11), non_finite, st.integers(2, 6)
)
def test_reference_rejects_non_finite(field, index, bad, n):
    values = {
        "times": 0.1 * np.arange(1, n + 1),
        "poses": np.zeros((n, 3)),
        "speeds": np.ones(n),
    }
    values[field].flat[index % values[field].size] = bad
    with pytest.raises(ValueError, match=field):
        ReferenceTrajectory(values["times"], values["poses"], values["speeds"])


@SETTINGS
@given(st.lists(st.floats(0.0, 5.0), min_size=2, max_size=8))
def test_reference_rejects_times_that_do_not_increase(times):
    times = np.array(times)
    if np.all(np.diff(times) > 0):
        times = times[::-1].copy()
        if np.all(np.diff(times) > 0):  # pragma: no cover - a two-element descending list
            times[-1] = times[0]
    with pytest.raises(ValueError, match="times"):
        ReferenceTrajectory(times, np.zeros((times.size, 3)), np.ones(times.size))


@SETTINGS
@given(st.integers(2, 6), st.sampled_from([(1,), (2, 3), (3, 1)]))
def test_waypoints_of_the_wrong_shape(n, shape):
    with pytest.raises(ValueError, match="xy"):
        ReferenceTrajectory.from_waypoints(0.5 * np.arange(1, n + 1), np.zeros((n, *shape[1:])))


# ----------------------------------------------------------------------------- PID
@SETTINGS
@given(st.one_of(non_finite, st.just("fast"), st.just(None)))
def test_pid_rejects_bad_speed(speed):
    waypoints = np.column_stack([5.0 * np.arange(1, 7), np.zeros(6)])
    with pytest.raises(ValueError, match="speed"):
        PIDTracker().control_from_waypoints(waypoints, speed)


@SETTINGS
@given(st.integers(0, 11), non_finite)
def test_pid_rejects_non_finite_waypoints(index, bad):
    waypoints = np.column_stack([5.0 * np.arange(1, 7), np.zeros(6)])
    waypoints.flat[index] = bad
    with pytest.raises(ValueError, match="waypoints"):
        PIDTracker().control_from_waypoints(waypoints, 10.0)


@SETTINGS
@given(st.sampled_from([(1, 2), (6,), (6, 3), (2, 6, 2)]))
def test_pid_rejects_wrong_waypoint_shape(shape):
    with pytest.raises(ValueError, match="waypoints"):
        PIDTracker().control_from_waypoints(np.zeros(shape), 10.0)


@SETTINGS
@given(
    st.sampled_from(
        [
            ("turn_kp", st.floats(-10.0, -1e-6)),
            ("speed_ki", st.floats(-10.0, -1e-6)),
            ("turn_window", st.integers(-5, 1)),
            ("speed_window", st.floats(2.5, 50.0)),
            ("num_waypoints", st.integers(-3, 1)),
            ("aim_distance", st.floats(-5.0, 0.0)),
            ("max_throttle", non_finite),
            ("brake_ratio", st.just("high")),
        ]
    ).flatmap(lambda pair: st.tuples(st.just(pair[0]), pair[1]))
)
def test_pid_config_rejects_out_of_range(field_value):
    field, value = field_value
    with pytest.raises(ValueError, match=field):
        PIDConfig(**{field: value})


# ----------------------------------------------------------------------------- MPC
@SETTINGS
@given(st.one_of(st.integers(-5, 1), st.integers(501, 10_000), st.floats(2.5, 40.0), non_finite))
def test_mpc_config_rejects_bad_horizon(horizon):
    with pytest.raises(ValueError, match="horizon"):
        MPCConfig(horizon=horizon)


@SETTINGS
@given(
    st.sampled_from(["w_lateral", "w_heading", "w_speed", "w_accel", "w_jerk"]),
    st.one_of(non_finite, st.floats(-10.0, -1e-6)),
)
def test_mpc_config_rejects_bad_weights(field, value):
    with pytest.raises(ValueError, match=field):
        MPCConfig(**{field: value})


@SETTINGS
@given(st.sampled_from(["mpc-osqp", "mpc-casadi"]), st.sampled_from([{}, 3, "N=20"]))
def test_mpc_rejects_a_config_of_another_type(name, config):
    with pytest.raises(ValueError, match="config"):
        make_tracker(name, config=config)
