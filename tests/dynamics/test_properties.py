"""Property tests of the bicycle: geometry, robustness and input validation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynamics import KinematicBicycle, VehicleParams

PARAMS = VehicleParams.highway_env()
finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-1e3, 1e3),
    y=st.floats(-1e3, 1e3),
    yaw=st.floats(-math.pi, math.pi),
    speed=st.floats(0.0, 40.0),
    accel=st.floats(-5.0, 5.0),
)
def test_zero_wheel_angle_drives_a_straight_line(x, y, yaw, speed, accel):
    model = KinematicBicycle(PARAMS)
    controls = np.column_stack([np.full(30, accel), np.zeros(30)])
    traj = model.rollout([x, y, yaw, speed], controls, 0.1)
    np.testing.assert_allclose(traj[:, 2], yaw, atol=1e-12)
    offset = traj[:, :2] - np.array([x, y])
    cross = np.cos(yaw) * offset[:, 1] - np.sin(yaw) * offset[:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-9 * (1 + np.abs(offset).max()))


@settings(max_examples=60, deadline=None)
@given(
    speed=st.floats(0.5, 40.0),
    wheel=st.floats(0.02, 1.2) | st.floats(-1.2, -0.02),
    yaw=st.floats(-math.pi, math.pi),
)
def test_constant_wheel_angle_and_speed_drives_a_circle(speed, wheel, yaw):
    beta = math.atan(PARAMS.lr_ratio * math.tan(wheel))
    radius = PARAMS.rear_to_cg / abs(math.sin(beta))
    turn = math.copysign(1.0, wheel)
    start = np.array([0.0, 0.0, yaw, speed])
    centre = radius * turn * np.array([-math.sin(yaw + beta), math.cos(yaw + beta)])
    controls = np.column_stack([np.zeros(200), np.full(200, wheel)])

    # RK4 at a fine step follows the circle of radius l_r / sin(beta)
    rk4 = KinematicBicycle(PARAMS, integrator="rk4").rollout(start, controls, 0.005)
    dist = np.linalg.norm(rk4[:, :2] - centre, axis=1)
    np.testing.assert_allclose(dist, radius, rtol=1e-6)

    # Euler's points are the vertices of a regular polygon inscribed in a nearby circle
    dt = 0.05
    euler = KinematicBicycle(PARAMS).rollout(start, controls, dt)
    omega = speed * math.sin(beta) / PARAMS.rear_to_cg
    chord_radius = speed * dt / (2 * abs(math.sin(omega * dt / 2)))
    assert chord_radius == pytest.approx(radius, rel=0.01 + (omega * dt) ** 2)
    heading0 = yaw + beta - omega * dt / 2
    centre_e = chord_radius * turn * np.array([-math.sin(heading0), math.cos(heading0)])
    dist_e = np.linalg.norm(euler[:, :2] - centre_e, axis=1)
    np.testing.assert_allclose(dist_e, chord_radius, rtol=1e-8)


@settings(max_examples=100, deadline=None)
@given(
    xy=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
    yaw=st.floats(-1e4, 1e4),
    speed=st.floats(-1e3, 1e3),
    accel=st.floats(-1e3, 1e3),
    wheel=st.floats(-math.pi / 2 + 1e-6, math.pi / 2 - 1e-6),
    integrator=st.sampled_from(["euler", "rk4"]),
)
def test_no_nan_for_extreme_valid_inputs(xy, yaw, speed, accel, wheel, integrator):
    model = KinematicBicycle(PARAMS, integrator=integrator)
    state = np.array([*xy, yaw, speed])
    out = model.rollout(state, np.tile([accel, wheel], (5, 1)), 0.1)
    assert np.isfinite(out).all()
    A, B = model.jacobians(state, accel, wheel, 0.1)
    assert np.isfinite(A).all() and np.isfinite(B).all()


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda m: m.step([0, 0, np.nan, 1.0], 0.0, 0.0, 0.1), "state"),
        (lambda m: m.step([0, 0, 0], 0.0, 0.0, 0.1), "state"),
        (lambda m: m.step([0, 0, 0, 1.0], np.inf, 0.0, 0.1), "accel"),
        (lambda m: m.step([0, 0, 0, 1.0], 0.0, np.nan, 0.1), "wheel_angle"),
        (lambda m: m.step([0, 0, 0, 1.0], 0.0, 1.6, 0.1), "wheel_angle"),
        (lambda m: m.step([0, 0, 0, 1.0], 0.0, 0.0, -0.1), "dt"),
        (lambda m: m.step([0, 0, 0, 1.0], 0.0, 0.0, float("nan")), "dt"),
        (lambda m: m.step(np.zeros((3, 4)), np.zeros(2), 0.0, 0.1), "broadcast"),
        (lambda m: m.rollout([0, 0, 0, 1.0], np.zeros((5, 3)), 0.1), "controls"),
        (lambda m: m.rollout([0, 0, 0, 1.0], np.full((5, 2), np.nan), 0.1), "controls"),
        (lambda m: m.rollout([0, 0, 0, np.nan], np.zeros((5, 2)), 0.1), "state0"),
        (lambda m: m.rollout([0, 0, 0, 1.0], [[0.0, 2.0]], 0.1), "wheel angle"),
    ],
)
def test_invalid_inputs_raise_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call(KinematicBicycle(PARAMS))


@pytest.mark.parametrize(
    ("field", "value"),
    [("wheelbase", -1.0), ("rear_to_cg", 6.0), ("max_speed", -50.0), ("width", float("nan"))],
)
def test_invalid_params_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})


def test_unknown_integrator_is_rejected():
    with pytest.raises(ValueError, match="integrator"):
        KinematicBicycle(PARAMS, integrator="midpoint")
