r"""Kinematic bicycle at the centre of gravity, one set of equations for numpy, torch and CasADi.

State ``[x, y, yaw, v]``; physical input ``[acceleration, wheel_angle]``.

.. math::

    \\beta = \\arctan(l_r / L \\tan\\delta), \\quad
    \\dot x = v \\cos(\\psi + \\beta), \\quad \\dot y = v \\sin(\\psi + \\beta), \\quad
    \\dot\\psi = v \\sin\\beta / l_r, \\quad \\dot v = a

with the simulator's speed rule applied to ``a`` (see :class:`VehicleParams`). Explicit Euler on
this ODE is exactly highway-env's ``Vehicle.step``; RK4 is offered for accuracy at large steps.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import casadi as ca
import numpy as np

from dynamics.backend import CASADI, NUMPY, namespace_for
from dynamics.params import INPUT_DIM, STATE_DIM, VehicleParams

Integrator = Literal["euler", "rk4"]
_INTEGRATORS = ("euler", "rk4")


def _saturated_accel(ops, v, accel, params: VehicleParams):
    """Apply highway-env's speed rule: beyond a speed limit, push back towards it."""
    above = ops.minimum(accel, params.max_speed - v)
    below = ops.maximum(accel, params.min_speed - v)
    return ops.where(v > params.max_speed, above, ops.where(v < params.min_speed, below, accel))


def _derivative(ops, state, accel, wheel_angle, params: VehicleParams):
    yaw = ops.get(state, 2)
    v = ops.get(state, 3)
    beta = ops.atan(params.lr_ratio * ops.tan(wheel_angle))
    heading = yaw + beta
    return ops.stack_last(
        [
            v * ops.cos(heading),
            v * ops.sin(heading),
            v * ops.sin(beta) / params.rear_to_cg,
            _saturated_accel(ops, v, accel, params),
        ]
    )


def check_dt(dt: float) -> float:
    """Return ``dt`` as a float if it is a finite positive number, else raise naming it."""
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)):
        raise ValueError(f"dt must be a real number, got {dt!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and positive, got {dt!r}")
    return float(dt)


def _check_array(name: str, value: Any, last_dim: int | None = None) -> None:
    """Validate a numpy or torch array: finite, and with the expected last axis."""
    shape = tuple(value.shape)
    if last_dim is not None and (len(shape) == 0 or shape[-1] != last_dim):
        raise ValueError(f"{name} must have last axis of size {last_dim}, got shape {shape}")
    if isinstance(value, np.ndarray):
        finite = np.isfinite(value).all()
    else:
        finite = value.detach().isfinite().all()
    if not bool(finite):
        raise ValueError(f"{name} contains NaN or infinity")


def _check_wheel_angle(name: str, wheel_angle: Any) -> None:
    if not isinstance(wheel_angle, np.ndarray):
        wheel_angle = wheel_angle.detach()
    size = wheel_angle.size if isinstance(wheel_angle, np.ndarray) else wheel_angle.numel()
    largest = float(abs(wheel_angle).max()) if size else 0.0
    if largest >= math.pi / 2:
        raise ValueError(f"{name} must satisfy |wheel_angle| < pi/2, got max {largest}")


def _as_float_array(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}") from exc
    return arr


class KinematicBicycle:
    """Kinematic bicycle model with batched numpy/torch evaluation and CasADi expressions.

    Parameters
    ----------
    params : VehicleParams, optional
        Vehicle geometry and limits; highway-env's vehicle by default.
    integrator : {"euler", "rk4"}
        Discretisation used by :meth:`step`, :meth:`rollout` and :meth:`jacobians`. ``"euler"``
        is the simulator's own scheme.

    Notes
    -----
    numpy and torch inputs may carry any leading batch axes, e.g. ``(N, 4)`` states for N
    proposals. CasADi inputs are a 4x1 state and scalar inputs. Wheel angles must satisfy
    ``|delta| < pi/2``; they are not clipped to ``params.max_wheel_angle`` because the model is
    the physics, not the actuator.
    """

    def __init__(self, params: VehicleParams | None = None, integrator: Integrator = "euler"):
        if integrator not in _INTEGRATORS:
            raise ValueError(f"integrator must be one of {_INTEGRATORS}, got {integrator!r}")
        self.params = params if params is not None else VehicleParams.highway_env()
        self.integrator: Integrator = integrator

    def __repr__(self) -> str:
        return f"KinematicBicycle(params={self.params!r}, integrator={self.integrator!r})"

    # ------------------------------------------------------------------ validation
    def _prepare(self, state: Any, accel: Any, wheel_angle: Any):
        """Validate inputs and convert plain Python/numpy values to float arrays."""
        ops = namespace_for(state)
        if ops is CASADI:
            return ops, state, accel, wheel_angle
        if ops is NUMPY:
            state = _as_float_array("state", state)
            accel = _as_float_array("accel", accel)
            wheel_angle = _as_float_array("wheel_angle", wheel_angle)
        else:
            import torch

            accel = torch.as_tensor(accel, dtype=state.dtype, device=state.device)
            wheel_angle = torch.as_tensor(wheel_angle, dtype=state.dtype, device=state.device)
        _check_array("state", state, STATE_DIM)
        _check_array("accel", accel)
        _check_array("wheel_angle", wheel_angle)
        _check_wheel_angle("wheel_angle", wheel_angle)
        try:
            np.broadcast_shapes(
                tuple(state.shape[:-1]), tuple(accel.shape), tuple(wheel_angle.shape)
            )
        except ValueError as exc:
            raise ValueError(
                f"state batch shape {tuple(state.shape[:-1])}, accel shape {tuple(accel.shape)}, "
                f"wheel_angle shape {tuple(wheel_angle.shape)}: they do not broadcast"
            ) from exc
        return ops, state, accel, wheel_angle

    # ------------------------------------------------------------------ dynamics
    def derivative(self, state: Any, accel: Any, wheel_angle: Any) -> Any:
        """Return the continuous-time state derivative ``dx/dt``.

        Parameters
        ----------
        state : array_like, shape (..., 4), torch.Tensor or casadi 4x1
            State ``[x, y, yaw, v]``.
        accel, wheel_angle : array_like, broadcastable to ``state[..., 0]``
            Acceleration [m/s^2] and front wheel angle [rad].

        Returns
        -------
        Same type as ``state``, shape (..., 4).
        """
        ops, state, accel, wheel_angle = self._prepare(state, accel, wheel_angle)
        return _derivative(ops, state, accel, wheel_angle, self.params)

    def _step(self, ops, state, accel, wheel_angle, dt: float, integrator: str):
        f = lambda s: _derivative(ops, s, accel, wheel_angle, self.params)  # noqa: E731
        if integrator == "euler":
            return state + dt * f(state)
        k1 = f(state)
        k2 = f(state + 0.5 * dt * k1)
        k3 = f(state + 0.5 * dt * k2)
        k4 = f(state + dt * k3)
        return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(
        self, state: Any, accel: Any, wheel_angle: Any, dt: float, validate: bool = True
    ) -> Any:
        """Advance the state by one step of length ``dt`` with constant inputs.

        Parameters
        ----------
        state : array_like, shape (..., 4), torch.Tensor or casadi 4x1
            State ``[x, y, yaw, v]``.
        accel, wheel_angle : array_like, broadcastable to ``state[..., 0]``
            Acceleration [m/s^2] and front wheel angle [rad], held over the step.
        dt : float
            Step length [s].
        validate : bool
            Check the inputs (shapes, finiteness, wheel-angle range). Hot loops that built their
            inputs themselves may pass False.

        Returns
        -------
        Same type as ``state``: the next state, shape (..., 4).
        """
        if not validate:
            return self._step(namespace_for(state), state, accel, wheel_angle, dt, self.integrator)
        dt = check_dt(dt)
        ops, state, accel, wheel_angle = self._prepare(state, accel, wheel_angle)
        return self._step(ops, state, accel, wheel_angle, dt, self.integrator)

    def euler_step_planar(
        self,
        position: np.ndarray,
        yaw: np.ndarray,
        v: np.ndarray,
        accel: np.ndarray,
        wheel_angle: np.ndarray,
        dt: float,
        saturate: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One explicit-Euler step on a batch held as ``(x; y)``, ``yaw`` and ``v``, unchecked.

        The arithmetic of :meth:`step` with ``integrator="euler"``, element by element, for
        hot loops over small batches that validate their inputs themselves: no stacking of
        full states, no checks.

        Parameters
        ----------
        position : ndarray, shape (2, N)
            Rows ``x`` and ``y``.
        yaw, v, accel, wheel_angle : ndarray, shape (N,)
            The rest of the state, and the inputs.
        dt : float
            Step length [s].
        saturate : bool
            Apply the speed rule (:class:`VehicleParams`); pass False only for speeds known to
            lie within ``[min_speed, max_speed]``, where the rule changes nothing.

        Returns
        -------
        tuple of ndarray
            The next ``position``, ``yaw`` and ``v``.
        """
        p = self.params
        beta = np.arctan(p.lr_ratio * np.tan(wheel_angle))
        heading = yaw + beta
        direction = np.empty_like(position)
        np.cos(heading, out=direction[0])
        np.sin(heading, out=direction[1])
        v_dot = _saturated_accel(NUMPY, v, accel, p) if saturate else accel
        return (
            position + dt * (v * direction),
            yaw + dt * (v * np.sin(beta) / p.rear_to_cg),
            v + dt * v_dot,
        )

    def rollout(self, state0: Any, controls: Any, dt: float) -> Any:
        """Integrate a control sequence from an initial state.

        Parameters
        ----------
        state0 : array_like, shape (..., 4), or torch.Tensor
            Initial state(s).
        controls : array_like, shape (..., T, 2), or torch.Tensor
            Physical inputs ``(acceleration, wheel_angle)`` per step; leading axes broadcast
            against those of ``state0``. A CasADi ``T x 2`` matrix is accepted with a 4x1 state.
        dt : float
            Step length [s].

        Returns
        -------
        Same type as ``state0``, shape (..., T+1, 4): the initial state followed by the T
        integrated states.
        """
        dt = check_dt(dt)
        ops = namespace_for(state0)
        if ops is CASADI or isinstance(controls, (ca.SX, ca.MX, ca.DM)):
            return self._rollout_casadi(state0, controls, dt)
        if ops is NUMPY:
            state0 = _as_float_array("state0", state0)
            controls = _as_float_array("controls", controls)
        else:
            import torch

            controls = torch.as_tensor(controls, dtype=state0.dtype, device=state0.device)
        _check_array("state0", state0, STATE_DIM)
        _check_array("controls", controls, INPUT_DIM)
        if controls.ndim < 2:
            raise ValueError(f"controls must have shape (..., T, 2), got {tuple(controls.shape)}")
        accel = controls[..., 0]
        wheel = controls[..., 1]
        _check_wheel_angle("controls[..., 1] (wheel angle)", wheel)
        batch = np.broadcast_shapes(tuple(state0.shape[:-1]), tuple(controls.shape[:-2]))
        horizon = controls.shape[-2]
        if ops is NUMPY:
            state = np.broadcast_to(state0, batch + (STATE_DIM,)).copy()
            out = np.empty(batch + (horizon + 1, STATE_DIM))
            out[..., 0, :] = state
            for k in range(horizon):
                state = self._step(ops, state, accel[..., k], wheel[..., k], dt, self.integrator)
                out[..., k + 1, :] = state
            return out
        import torch

        state = state0.expand(batch + (STATE_DIM,))
        states = [state]
        for k in range(horizon):
            state = self._step(ops, state, accel[..., k], wheel[..., k], dt, self.integrator)
            states.append(state)
        return torch.stack(states, dim=-2)

    def _rollout_casadi(self, state0: Any, controls: Any, dt: float) -> Any:
        if controls.shape[1] != INPUT_DIM:
            raise ValueError(f"casadi controls must be T x 2, got {controls.shape}")
        state = state0
        rows = [state.T]
        for k in range(controls.shape[0]):
            state = self._step(CASADI, state, controls[k, 0], controls[k, 1], dt, self.integrator)
            rows.append(state.T)
        return ca.vertcat(*rows)

    def casadi_step_function(self, dt: float, name: str = "bicycle_step") -> ca.Function:
        """Return a CasADi ``Function(x[4], u[2]) -> x_next[4]`` of one discrete step."""
        dt = check_dt(dt)
        x = ca.SX.sym("x", STATE_DIM)
        u = ca.SX.sym("u", INPUT_DIM)
        x_next = self._step(CASADI, x, u[0], u[1], dt, self.integrator)
        return ca.Function(name, [x, u], [x_next], ["x", "u"], ["x_next"])

    # ------------------------------------------------------------------ Jacobians
    def continuous_jacobians(
        self, state: np.ndarray, accel: Any, wheel_angle: Any
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return analytic ``(df/dx, df/du)`` of the ODE, shapes (..., 4, 4) and (..., 4, 2).

        At a speed limit the derivative follows the active branch of the speed rule.
        """
        _, state, accel, wheel_angle = self._prepare(
            _as_float_array("state", state), accel, wheel_angle
        )
        return self._continuous_jacobians(state, accel, wheel_angle)

    def _continuous_jacobians(self, state, accel, wheel_angle):
        p = self.params
        batch = np.broadcast_shapes(state.shape[:-1], accel.shape, wheel_angle.shape)
        state = np.broadcast_to(state, batch + (STATE_DIM,))
        accel = np.broadcast_to(accel, batch)
        delta = np.broadcast_to(wheel_angle, batch)
        yaw, v = state[..., 2], state[..., 3]
        tan_d = np.tan(delta)
        beta = np.arctan(p.lr_ratio * tan_d)
        dbeta = p.lr_ratio / np.cos(delta) ** 2 / (1.0 + (p.lr_ratio * tan_d) ** 2)
        c, s = np.cos(yaw + beta), np.sin(yaw + beta)

        above = v > p.max_speed
        below = v < p.min_speed
        clip_hi = above & (accel > p.max_speed - v)
        clip_lo = below & (accel < p.min_speed - v)
        clipped = clip_hi | clip_lo

        fx = np.zeros(batch + (STATE_DIM, STATE_DIM))
        fx[..., 0, 2] = -v * s
        fx[..., 0, 3] = c
        fx[..., 1, 2] = v * c
        fx[..., 1, 3] = s
        fx[..., 2, 3] = np.sin(beta) / p.rear_to_cg
        fx[..., 3, 3] = np.where(clipped, -1.0, 0.0)
        fu = np.zeros(batch + (STATE_DIM, INPUT_DIM))
        fu[..., 0, 1] = -v * s * dbeta
        fu[..., 1, 1] = v * c * dbeta
        fu[..., 2, 1] = v * np.cos(beta) * dbeta / p.rear_to_cg
        fu[..., 3, 0] = np.where(clipped, 0.0, 1.0)
        return fx, fu

    def jacobians(
        self, state: np.ndarray, accel: Any, wheel_angle: Any, dt: float, validate: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return analytic Jacobians ``(A, B)`` of the discrete step ``x_next = F(x, u)``.

        Parameters
        ----------
        state : array_like, shape (..., 4)
            Linearisation state.
        accel, wheel_angle : array_like, broadcastable to ``state[..., 0]``
            Linearisation inputs.
        dt : float
            Step length [s].
        validate : bool
            Check the inputs; hot loops may pass False with numpy float arrays.

        Returns
        -------
        A : ndarray, shape (..., 4, 4)
            ``dF/dx``.
        B : ndarray, shape (..., 4, 2)
            ``dF/du`` with ``u = (acceleration, wheel_angle)``.
        """
        if validate:
            dt = check_dt(dt)
            _, state, accel, wheel_angle = self._prepare(
                _as_float_array("state", state), accel, wheel_angle
            )
        else:
            state, accel, wheel_angle = (
                np.asarray(a, dtype=float) for a in (state, accel, wheel_angle)
            )
        eye = np.eye(STATE_DIM)
        if self.integrator == "euler":
            fx, fu = self._continuous_jacobians(state, accel, wheel_angle)
            return eye + dt * fx, dt * fu
        # RK4: chain rule through the four stages, on the joint variable z = (x, u).
        batch = np.broadcast_shapes(state.shape[:-1], accel.shape, wheel_angle.shape)
        dz_x = np.zeros(batch + (STATE_DIM, STATE_DIM + INPUT_DIM))
        dz_x[..., :, :STATE_DIM] = eye
        dz_u = np.zeros(batch + (INPUT_DIM, STATE_DIM + INPUT_DIM))
        dz_u[..., :, STATE_DIM:] = np.eye(INPUT_DIM)

        def stage(x_stage, dx_stage):
            fx, fu = self._continuous_jacobians(x_stage, accel, wheel_angle)
            return fx @ dx_stage + fu @ dz_u

        f = lambda s: _derivative(NUMPY, s, accel, wheel_angle, self.params)  # noqa: E731
        x1 = np.broadcast_to(state, batch + (STATE_DIM,))
        k1 = f(x1)
        d1 = stage(x1, dz_x)
        x2 = x1 + 0.5 * dt * k1
        k2 = f(x2)
        d2 = stage(x2, dz_x + 0.5 * dt * d1)
        x3 = x1 + 0.5 * dt * k2
        k3 = f(x3)
        d3 = stage(x3, dz_x + 0.5 * dt * d2)
        x4 = x1 + dt * k3
        d4 = stage(x4, dz_x + dt * d3)
        total = dz_x + (dt / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        return total[..., :, :STATE_DIM], total[..., :, STATE_DIM:]
