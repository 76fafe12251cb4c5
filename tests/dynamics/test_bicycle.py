"""The bicycle against an ODE integrator, across backends, and its Jacobians."""

import casadi as ca
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from dynamics import KinematicBicycle, VehicleParams

PARAMS = VehicleParams.highway_env()
HOLD = 0.4  # [s] each control is held this long, so every dt below divides it
CONTROLS = np.array([[0.8, 0.12], [-0.5, -0.2], [1.2, 0.05], [-1.0, 0.3], [0.0, -0.1]])
STATE0 = np.array([1.0, -2.0, 0.3, 12.0])


def _reference_solution() -> np.ndarray:
    model = KinematicBicycle(PARAMS)
    state = STATE0.copy()
    for accel, wheel in CONTROLS:
        sol = solve_ivp(
            lambda _t, s, a=accel, d=wheel: model.derivative(s, a, d),
            (0.0, HOLD),
            state,
            method="DOP853",
            rtol=1e-13,
            atol=1e-13,
        )
        state = sol.y[:, -1]
    return state


@pytest.mark.parametrize(("integrator", "order"), [("euler", 1), ("rk4", 4)])
def test_convergence_order_against_solve_ivp(integrator, order):
    exact = _reference_solution()
    model = KinematicBicycle(PARAMS, integrator=integrator)
    steps = np.array([0.1, 0.05, 0.025, 0.0125])
    errors = []
    for dt in steps:
        per_hold = round(HOLD / dt)
        controls = np.repeat(CONTROLS, per_hold, axis=0)
        final = model.rollout(STATE0, controls, dt)[-1]
        errors.append(np.linalg.norm(final - exact))
    slope = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert slope == pytest.approx(order, abs=0.15)


def _random_batch(rng, shape):
    state = np.stack(
        [
            rng.uniform(-50, 50, shape),
            rng.uniform(-10, 10, shape),
            rng.uniform(-np.pi, np.pi, shape),
            rng.uniform(0, 35, shape),
        ],
        axis=-1,
    )
    controls = np.stack(
        [rng.uniform(-5, 5, shape + (8,)), rng.uniform(-0.7, 0.7, shape + (8,))], axis=-1
    )
    return state, controls


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_torch_equals_numpy_and_batches(integrator):
    rng = np.random.default_rng(0)
    state, controls = _random_batch(rng, (3, 5))
    model = KinematicBicycle(PARAMS, integrator=integrator)
    ref = model.rollout(state, controls, 0.1)
    out = model.rollout(torch.from_numpy(state), torch.from_numpy(controls), 0.1)
    assert out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=1e-10)
    # batching is the same as one call per proposal
    single = model.rollout(state[1, 2], controls[1, 2], 0.1)
    np.testing.assert_allclose(ref[1, 2], single, rtol=0, atol=1e-12)
    # float32 runs and stays close
    out32 = model.rollout(torch.from_numpy(state).float(), torch.from_numpy(controls).float(), 0.1)
    assert out32.dtype == torch.float32
    np.testing.assert_allclose(out32.numpy(), ref, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_casadi_equals_numpy(integrator):
    rng = np.random.default_rng(1)
    state, controls = _random_batch(rng, (4,))
    model = KinematicBicycle(PARAMS, integrator=integrator)
    step = model.casadi_step_function(0.1)
    for s, c in zip(state, controls, strict=True):
        expected = model.step(s, c[0, 0], c[0, 1], 0.1)
        got = np.array(step(s, c[0])).ravel()
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10)
        rolled = np.array(model.rollout(ca.DM(s), ca.DM(c), 0.1))
        np.testing.assert_allclose(rolled, model.rollout(s, c, 0.1), rtol=0, atol=1e-10)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_torch_gradients_match_finite_differences(integrator):
    model = KinematicBicycle(PARAMS, integrator=integrator)
    rng = np.random.default_rng(2)
    state, controls = _random_batch(rng, (2,))
    state_t = torch.from_numpy(state).requires_grad_(True)
    controls_t = torch.from_numpy(controls[:, :4]).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda s, c: model.rollout(s, c, 0.1), (state_t, controls_t), eps=1e-6, atol=1e-6
    )


def _finite_difference_jacobians(model, state, accel, wheel, dt, eps=1e-6):
    def f(z):
        return model.step(z[:4], z[4], z[5], dt)

    z0 = np.concatenate([state, [accel, wheel]])
    jac = np.empty((4, 6))
    for i in range(6):
        dz = np.zeros(6)
        dz[i] = eps
        jac[:, i] = (f(z0 + dz) - f(z0 - dz)) / (2 * eps)
    return jac[:, :4], jac[:, 4:]


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_jacobians_match_finite_differences_and_casadi(integrator):
    model = KinematicBicycle(PARAMS, integrator=integrator)
    rng = np.random.default_rng(3)
    states, controls = _random_batch(rng, (6,))
    accel, wheel = controls[:, 0, 0], controls[:, 0, 1]
    dt = 0.1
    A, B = model.jacobians(states, accel, wheel, dt)
    assert A.shape == (6, 4, 4) and B.shape == (6, 4, 2)

    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    nxt = model.step(x, u[0], u[1], dt)
    jac_fn = ca.Function("step_jacobians", [x, u], [ca.jacobian(nxt, x), ca.jacobian(nxt, u)])
    for k in range(6):
        fd_a, fd_b = _finite_difference_jacobians(model, states[k], accel[k], wheel[k], dt)
        np.testing.assert_allclose(A[k], fd_a, rtol=0, atol=1e-7)
        np.testing.assert_allclose(B[k], fd_b, rtol=0, atol=1e-7)
        ca_a, ca_b = jac_fn(states[k], controls[k, 0])
        np.testing.assert_allclose(A[k], np.array(ca_a), rtol=0, atol=1e-7)
        np.testing.assert_allclose(B[k], np.array(ca_b), rtol=0, atol=1e-7)


def test_jacobians_at_speed_limit_follow_active_branch():
    model = KinematicBicycle(PARAMS)
    state = np.array([0.0, 0.0, 0.0, PARAMS.max_speed + 1.0])
    A, B = model.jacobians(state, 2.0, 0.0, 0.1)
    fd_a, fd_b = _finite_difference_jacobians(model, state, 2.0, 0.0, 0.1)
    np.testing.assert_allclose(A, fd_a, atol=1e-7)
    np.testing.assert_allclose(B, fd_b, atol=1e-7)


def test_speed_rule_matches_simulator():
    model = KinematicBicycle(PARAMS)
    # above the maximum the acceleration is clipped to (max - v); highway-env does the same
    out = model.step([0, 0, 0, 41.0], 3.0, 0.0, 0.1)
    assert out[3] == pytest.approx(41.0 + 0.1 * (40.0 - 41.0))
    out = model.step([0, 0, 0, -41.0], -3.0, 0.0, 0.1)
    assert out[3] == pytest.approx(-41.0 + 0.1 * 1.0)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_unvalidated_fast_path_gives_the_same_numbers(integrator):
    model = KinematicBicycle(PARAMS, integrator=integrator)
    rng = np.random.default_rng(4)
    states, controls = _random_batch(rng, (5,))
    accel, wheel = controls[:, 0, 0], controls[:, 0, 1]
    np.testing.assert_array_equal(
        model.step(states, accel, wheel, 0.1, validate=False), model.step(states, accel, wheel, 0.1)
    )
    fast = model.jacobians(states, accel, wheel, 0.1, validate=False)
    slow = model.jacobians(states, accel, wheel, 0.1)
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a, b)
