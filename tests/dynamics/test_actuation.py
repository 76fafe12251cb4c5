"""The control-tuple actuation map and its inverse."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams

AMAP = ActuationMap(VehicleParams.highway_env())


@settings(max_examples=200, deadline=None)
@given(
    throttle=st.floats(0.0, 1.0),
    steer=st.floats(-1.0, 1.0),
    speed=st.floats(0.0, 40.0),
)
def test_inverse_recovers_throttle_and_steer(throttle, steer, speed):
    physical = AMAP.to_physical([0.0, throttle, steer], speed)
    back = AMAP.to_control_tuple(physical[0], physical[1], speed)
    assert back[0] == 0.0
    # throttle is recoverable wherever the forward map did not saturate the accel range
    if abs(physical[0]) < AMAP.vehicle.max_accel - 1e-9:
        assert back[1] == pytest.approx(throttle, abs=1e-9)
    assert back[2] == pytest.approx(steer, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(speed=st.floats(1.0, 40.0), steer=st.floats(-1.0, 1.0))
def test_brake_is_labelled_as_brake(speed, steer):
    physical = AMAP.to_physical([1.0, 0.0, steer], speed)
    assert physical[0] == pytest.approx(-AMAP.brake_decel)
    back = AMAP.to_control_tuple(physical[0], physical[1], speed)
    assert back[0] == 1.0 and back[1] == 0.0


def test_braking_stops_without_reversing():
    model = KinematicBicycle()
    controls = np.tile([1.0, 0.0, 0.0], (100, 1))
    traj = AMAP.rollout(model, [0, 0, 0, 20.0], controls, 0.1)
    assert traj[:, 3].min() >= -1e-12
    assert traj[-1, 3] == pytest.approx(0.0, abs=1e-9)
    # coasting also fades out instead of reversing
    traj = AMAP.rollout(model, [0, 0, 0, 3.0], np.zeros((300, 3)), 0.1)
    assert traj[:, 3].min() >= -1e-12


def test_steer_budget_gives_speed_independent_lateral_acceleration():
    speeds = np.array([10.0, 20.0, 30.0])
    wheel = AMAP.wheel_angle_budget(speeds)
    params = AMAP.vehicle
    beta = np.arctan(params.lr_ratio * np.tan(wheel))
    lateral = speeds**2 * np.sin(beta) / params.rear_to_cg
    # at speed, full steer asks for about lateral_accel_ref
    np.testing.assert_allclose(lateral, AMAP.lateral_accel_ref, rtol=0.02)
    assert AMAP.wheel_angle_budget(0.0) == pytest.approx(params.max_wheel_angle)


def test_holding_speed_needs_partial_throttle():
    for speed in (5.0, 15.0, 30.0):
        tup = AMAP.to_control_tuple(0.0, 0.0, speed)
        assert 0.0 < tup[1] < 1.0 and tup[0] == 0.0
        accel = AMAP.to_physical(tup, speed)[0]
        assert accel == pytest.approx(0.0, abs=1e-12)


def test_batched_rollout_equals_single_rollouts():
    rng = np.random.default_rng(0)
    controls = np.stack(
        [
            rng.integers(0, 2, (4, 10)).astype(float),
            rng.uniform(0, 1, (4, 10)),
            rng.uniform(-1, 1, (4, 10)),
        ],
        axis=-1,
    )
    model = KinematicBicycle()
    batch = AMAP.rollout(model, [0, 0, 0, 15.0], controls, 0.1)
    for i in range(4):
        np.testing.assert_allclose(batch[i], AMAP.rollout(model, [0, 0, 0, 15.0], controls[i], 0.1))


@pytest.mark.parametrize(
    ("controls", "match"),
    [
        ([0.5, 0.2, 0.0], "brake"),
        ([0.0, 1.5, 0.0], "throttle"),
        ([0.0, 0.2, -1.2], "steer"),
        ([0.0, np.nan, 0.0], "NaN"),
        ([0.0, 0.2], "shape"),
    ],
)
def test_invalid_controls_raise(controls, match):
    with pytest.raises(ValueError, match=match):
        AMAP.to_physical(controls, 10.0)


def test_control_tuple_validation():
    assert Control(1, 0.0, 0.5).as_array().tolist() == [1.0, 0.0, 0.5]
    assert Control.from_array([0.0, 0.3, -0.2]) == Control(0, 0.3, -0.2)
    for kwargs, name in (
        ({"brake": 2}, "brake"),
        ({"throttle": -0.1}, "throttle"),
        ({"steer": float("inf")}, "steer"),
    ):
        with pytest.raises(ValueError, match=name):
            Control(**kwargs)


@pytest.mark.parametrize(("field", "value"), [("brake_decel", 0.0), ("drag_coeff", -1.0)])
def test_invalid_map_parameters(field, value):
    with pytest.raises(ValueError, match=field):
        ActuationMap(**{field: value})


def test_control_takes_numpy_scalars():
    control = Control(0, np.float32(0.25), np.float64(-0.5))
    assert control.throttle == 0.25 and isinstance(control.throttle, float)
    assert control.steer == -0.5
