"""Bad input at the vehicle model and the actuation map: each call must raise a ValueError or
TypeError that names the offending argument (hypothesis generates the bad values)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams

SETTINGS = settings(max_examples=40, deadline=None)
MODEL = KinematicBicycle()
AMAP = ActuationMap(VehicleParams.highway_env())

non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
finite = st.floats(-50.0, 50.0)
states = st.lists(finite, min_size=4, max_size=4).map(np.array)
bad_shapes = st.lists(st.integers(1, 5), min_size=1, max_size=3)


def with_bad_entry(draw_values, index, bad):
    values = np.array(draw_values, dtype=float)
    values.flat[index % values.size] = bad
    return values


@SETTINGS
@given(states, st.integers(0, 3), non_finite)
def test_step_rejects_non_finite_state(state, index, bad):
    with pytest.raises(ValueError, match="state"):
        MODEL.step(with_bad_entry(state, index, bad), 0.0, 0.0, 0.1)


@SETTINGS
@given(states, non_finite, st.booleans())
def test_step_rejects_non_finite_inputs(state, bad, on_accel):
    accel, wheel = (bad, 0.0) if on_accel else (0.0, bad)
    with pytest.raises(ValueError, match="accel" if on_accel else "wheel_angle"):
        MODEL.step(state, accel, wheel, 0.1)


@SETTINGS
@given(states, st.floats(math.pi / 2, 100.0), st.sampled_from([-1.0, 1.0]))
def test_step_rejects_wheel_angles_beyond_a_right_angle(state, wheel, sign):
    with pytest.raises(ValueError, match="wheel_angle"):
        MODEL.step(state, 0.0, sign * wheel, 0.1)


@SETTINGS
@given(states, st.one_of(non_finite, st.floats(-10.0, 0.0)))
def test_step_and_rollout_reject_bad_dt(state, dt):
    with pytest.raises(ValueError, match="dt"):
        MODEL.step(state, 0.0, 0.0, dt)
    with pytest.raises(ValueError, match="dt"):
        MODEL.rollout(state, np.zeros((3, 2)), dt)


@SETTINGS
@given(bad_shapes.filter(lambda s: s[-1] != 4))
def test_step_rejects_wrong_state_shape(shape):
    with pytest.raises(ValueError, match="state"):
        MODEL.step(np.zeros(shape), 0.0, 0.0, 0.1)


@SETTINGS
@given(bad_shapes.filter(lambda s: s[-1] != 2 and len(s) >= 2), states)
def test_rollout_rejects_wrong_control_shape(shape, state):
    with pytest.raises(ValueError, match="controls"):
        MODEL.rollout(state, np.zeros(shape), 0.1)


@SETTINGS
@given(st.integers(1, 6), st.integers(0, 11), non_finite, states)
def test_rollout_rejects_non_finite_controls(steps, index, bad, state):
    controls = with_bad_entry(np.zeros((steps, 2)), index, bad)
    with pytest.raises(ValueError, match="controls"):
        MODEL.rollout(state, controls, 0.1)


@SETTINGS
@given(
    st.sampled_from(["wheelbase", "length", "width", "max_accel", "max_wheel_angle"]),
    st.one_of(non_finite, st.floats(-10.0, 0.0)),
)
def test_vehicle_params_reject_non_positive(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})


# ----------------------------------------------------------------------------- actuation
@SETTINGS
@given(
    st.sampled_from(["brake", "throttle", "steer"]),
    st.one_of(non_finite, st.floats(1.001, 1e6), st.floats(-1e6, -1.001), st.just(0.5)),
)
def test_control_tuple_out_of_range(field, value):
    if field != "brake" and value == 0.5:
        value = 2.0  # 0.5 is only out of range for the brake
    values = {"brake": 0, "throttle": 0.2, "steer": 0.0, field: value}
    with pytest.raises(ValueError, match=field):
        Control(**values)
    # the array form names the component, or the argument for NaN / infinity
    with pytest.raises(ValueError, match=f"{field}|controls contains NaN"):
        AMAP.to_physical(np.array([values["brake"], values["throttle"], values["steer"]]), 10.0)


@SETTINGS
@given(non_finite, st.sampled_from(["accel", "wheel_angle", "speed"]))
def test_inverse_map_rejects_non_finite(bad, name):
    args = {"accel": 1.0, "wheel_angle": 0.0, "speed": 10.0, name: bad}
    with pytest.raises(ValueError, match=name):
        AMAP.to_control_tuple(args["accel"], args["wheel_angle"], args["speed"])


@SETTINGS
@given(non_finite)
def test_forward_map_rejects_non_finite_speed(bad):
    with pytest.raises(ValueError, match="speed"):
        AMAP.to_physical(np.array([0.0, 0.5, 0.0]), bad)


@SETTINGS
@given(non_finite, st.booleans())
def test_env_action_maps_reject_non_finite(bad, first):
    accel, wheel = (bad, 0.0) if first else (0.0, bad)
    with pytest.raises(ValueError, match="accel" if first else "wheel_angle"):
        AMAP.to_env_action(accel, wheel)
    with pytest.raises(ValueError, match="action"):
        AMAP.from_env_action(np.array([accel, wheel]))


@SETTINGS
@given(bad_shapes.filter(lambda s: s[-1] != 2))
def test_from_env_action_rejects_wrong_shape(shape):
    with pytest.raises(ValueError, match="action"):
        AMAP.from_env_action(np.zeros(shape))


@SETTINGS
@given(
    st.sampled_from(["max_throttle_accel", "brake_decel", "stop_speed", "lateral_accel_ref"]),
    st.one_of(non_finite, st.floats(-10.0, 0.0)),
)
def test_actuation_map_rejects_bad_constants(field, value):
    with pytest.raises(ValueError, match=field):
        ActuationMap(**{field: value})
