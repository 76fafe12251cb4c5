"""The paper's control tuple and its map to physical inputs and to highway-env actions.

A :class:`Control` is ``(brake, throttle, steer)`` with ``brake`` in {0, 1}, ``throttle`` in
[0, 1] and ``steer`` in [-1, 1], as in CARLA and the paper. :class:`ActuationMap` turns it into
``(acceleration, wheel_angle)`` for the bicycle and the simulator, and back for labelling expert
data. Every learned control and every refinement rollout passes through the same map.

The longitudinal model is a simple powertrain: throttle ``t`` gives ``t * max_throttle_accel``
minus a speed-dependent resistance (rolling plus aerodynamic drag, which makes ``t = 0`` coast
down like a car with engine braking); ``brake = 1`` gives a fixed deceleration that fades out
below ``stop_speed`` so that braking stops the car instead of reversing it (highway-env would
otherwise drive backwards). Steering is scaled by a speed-dependent wheel-angle budget
``min(max_wheel_angle, atan(lateral_accel_ref * L / v^2))``: ``steer = 1`` asks for about
``lateral_accel_ref`` of lateral acceleration at speed, so that one steer value means a similar
manoeuvre at 8 m/s and at 30 m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real

import numpy as np

from dynamics.bicycle import KinematicBicycle
from dynamics.params import VehicleParams


@dataclass(frozen=True)
class Control:
    """One control tuple ``(brake, throttle, steer)``.

    Parameters
    ----------
    brake : int
        1 to brake, 0 otherwise.
    throttle : float
        In [0, 1].
    steer : float
        In [-1, 1]; positive turns towards +y (the right-hand lanes).
    """

    brake: int = 0
    throttle: float = 0.0
    steer: float = 0.0

    def __post_init__(self) -> None:
        if self.brake not in (0, 1):
            raise ValueError(f"brake must be 0 or 1, got {self.brake!r}")
        for name, low in (("throttle", 0.0), ("steer", -1.0)):
            value = getattr(self, name)
            if not (isinstance(value, Real) and math.isfinite(value)):  # numpy scalars too
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if not low <= value <= 1.0:
                raise ValueError(f"{name} must lie in [{low}, 1], got {value!r}")
        object.__setattr__(self, "brake", int(self.brake))
        object.__setattr__(self, "throttle", float(self.throttle))
        object.__setattr__(self, "steer", float(self.steer))

    def as_array(self) -> np.ndarray:
        """Return ``[brake, throttle, steer]`` as a float array."""
        return np.array([self.brake, self.throttle, self.steer], dtype=float)

    @classmethod
    def from_array(cls, values: np.ndarray) -> Control:
        """Build a control from ``[brake, throttle, steer]``; brake must be 0 or 1."""
        values = np.asarray(values, dtype=float)
        if values.shape != (3,):
            raise ValueError(f"control array must have shape (3,), got {values.shape}")
        if values[0] not in (0.0, 1.0):
            raise ValueError(f"brake must be 0 or 1, got {values[0]!r}")
        return cls(int(values[0]), float(values[1]), float(values[2]))


def validate_controls(name: str, controls: np.ndarray) -> np.ndarray:
    """Check an array of control tuples, shape (..., 3), and return it as floats."""
    controls = np.asarray(controls, dtype=float)
    if controls.ndim == 0 or controls.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got {controls.shape}")
    if not np.isfinite(controls).all():
        raise ValueError(f"{name} contains NaN or infinity")
    brake, throttle, steer = controls[..., 0], controls[..., 1], controls[..., 2]
    if not np.isin(brake, (0.0, 1.0)).all():
        raise ValueError(f"{name}: brake must be 0 or 1, got values {np.unique(brake)[:5]}")
    if (throttle < 0).any() or (throttle > 1).any():
        raise ValueError(
            f"{name}: throttle must lie in [0, 1], got range [{throttle.min()}, {throttle.max()}]"
        )
    if (steer < -1).any() or (steer > 1).any():
        raise ValueError(
            f"{name}: steer must lie in [-1, 1], got range [{steer.min()}, {steer.max()}]"
        )
    return controls


@dataclass(frozen=True)
class ActuationMap:
    """Map between control tuples and ``(acceleration, wheel_angle)``.

    Parameters
    ----------
    vehicle : VehicleParams
        Supplies the wheelbase, the simulator's acceleration range and the wheel-angle limit.
    max_throttle_accel : float
        Acceleration at full throttle before resistance [m/s^2].
    brake_decel : float
        Deceleration of ``brake = 1`` [m/s^2]; 4.0 sits inside nuPlan's comfort bound (-4.05).
    rolling_decel : float
        Speed-independent resistance when moving [m/s^2].
    drag_coeff : float
        Aerodynamic resistance ``drag_coeff * v * |v|`` [1/m].
    stop_speed : float
        Below this speed brake and rolling resistance fade linearly to zero [m/s].
    lateral_accel_ref : float
        Lateral acceleration that ``steer = 1`` asks for at speed [m/s^2].
    brake_label_fraction : float
        Inverse map only: a requested acceleration below
        ``coast + brake_label_fraction * (full_brake - coast)`` is labelled ``brake = 1``.
    """

    vehicle: VehicleParams = VehicleParams()
    max_throttle_accel: float = 4.0
    brake_decel: float = 4.0
    rolling_decel: float = 0.8
    drag_coeff: float = 0.0012
    stop_speed: float = 0.5
    lateral_accel_ref: float = 6.0
    brake_label_fraction: float = 0.5

    def __post_init__(self) -> None:
        for name in ("max_throttle_accel", "brake_decel", "stop_speed", "lateral_accel_ref"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and positive, got {value!r}")
        for name in ("rolling_decel", "drag_coeff"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
        if not 0.0 < self.brake_label_fraction < 1.0:
            raise ValueError(
                f"brake_label_fraction must lie in (0, 1), got {self.brake_label_fraction!r}"
            )

    # ------------------------------------------------------------------ components
    def _fade(self, speed: np.ndarray) -> np.ndarray:
        return np.clip(speed / self.stop_speed, -1.0, 1.0)

    def resistance(self, speed: np.ndarray) -> np.ndarray:
        """Return the coasting deceleration magnitude at ``speed`` (signed against motion)."""
        speed = np.asarray(speed, dtype=float)
        return self.rolling_decel * self._fade(speed) + self.drag_coeff * speed * np.abs(speed)

    def wheel_angle_budget(self, speed: np.ndarray) -> np.ndarray:
        """Return the wheel angle of ``steer = 1`` at ``speed`` [rad]."""
        speed = np.asarray(speed, dtype=float)
        lateral = np.arctan2(self.lateral_accel_ref * self.vehicle.wheelbase, speed * speed)
        return np.minimum(self.vehicle.max_wheel_angle, lateral)

    # ------------------------------------------------------------------ maps
    def to_physical(self, controls: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Map control tuples to ``(acceleration, wheel_angle)``.

        Parameters
        ----------
        controls : array_like, shape (..., 3)
            ``[brake, throttle, steer]`` per row.
        speed : array_like, broadcastable to ``controls[..., 0]``
            Current speed [m/s].

        Returns
        -------
        ndarray, shape (..., 2)
            Acceleration (clipped to the simulator's range) and wheel angle.
        """
        controls = validate_controls("controls", controls)
        speed = np.asarray(speed, dtype=float)
        if not np.isfinite(speed).all():
            raise ValueError("speed contains NaN or infinity")
        brake, throttle, steer = controls[..., 0], controls[..., 1], controls[..., 2]
        drive = throttle * self.max_throttle_accel - self.resistance(speed)
        braking = -self.brake_decel * self._fade(speed)
        accel = np.where(brake > 0.5, braking, drive)
        limit = self.vehicle.max_accel
        accel = np.clip(accel, -limit, limit)
        wheel = steer * self.wheel_angle_budget(speed)
        return np.stack(np.broadcast_arrays(accel, wheel), axis=-1)

    def to_control_tuple(
        self, accel: np.ndarray, wheel_angle: np.ndarray, speed: np.ndarray
    ) -> np.ndarray:
        """Inverse map: label ``(acceleration, wheel_angle)`` at ``speed`` as control tuples.

        Throttle and steer are exact inverses inside their ranges (clipped outside); the binary
        brake is set where the request is nearer full braking than coasting (see
        ``brake_label_fraction``).

        Returns
        -------
        ndarray, shape (..., 3)
            ``[brake, throttle, steer]``.
        """
        accel, wheel_angle, speed = np.broadcast_arrays(
            np.asarray(accel, dtype=float),
            np.asarray(wheel_angle, dtype=float),
            np.asarray(speed, dtype=float),
        )
        for name, value in (("accel", accel), ("wheel_angle", wheel_angle), ("speed", speed)):
            if not np.isfinite(value).all():
                raise ValueError(f"{name} contains NaN or infinity")
        resist = self.resistance(speed)
        coast = -resist
        full_brake = -self.brake_decel * self._fade(speed)
        threshold = coast + self.brake_label_fraction * (full_brake - coast)
        brake = (accel < threshold) & (full_brake < coast)
        throttle = np.clip((accel + resist) / self.max_throttle_accel, 0.0, 1.0)
        throttle = np.where(brake, 0.0, throttle)
        steer = np.clip(wheel_angle / self.wheel_angle_budget(speed), -1.0, 1.0)
        return np.stack([brake.astype(float), throttle, steer], axis=-1)

    def to_env_action(self, accel: np.ndarray, wheel_angle: np.ndarray) -> np.ndarray:
        """Normalise physical inputs to highway-env's ``ContinuousAction`` box [-1, 1]^2."""
        for name, value in (("accel", accel), ("wheel_angle", wheel_angle)):
            if not np.isfinite(np.asarray(value, dtype=float)).all():
                raise ValueError(f"{name} contains NaN or infinity: {value!r}")
        accel = np.asarray(accel, dtype=float) / self.vehicle.max_accel
        wheel = np.asarray(wheel_angle, dtype=float) / self.vehicle.max_wheel_angle
        return np.clip(np.stack(np.broadcast_arrays(accel, wheel), axis=-1), -1.0, 1.0)

    def from_env_action(self, action: np.ndarray) -> np.ndarray:
        """Return the ``(acceleration, wheel_angle)`` that highway-env applies for ``action``."""
        action = np.asarray(action, dtype=float)
        if action.shape[-1:] != (2,):
            raise ValueError(f"action must have shape (..., 2), got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action contains NaN or infinity: {action}")
        action = np.clip(action, -1.0, 1.0)
        scale = np.array([self.vehicle.max_accel, self.vehicle.max_wheel_angle])
        return action * scale

    def rollout(
        self, model: KinematicBicycle, state0: np.ndarray, controls: np.ndarray, dt: float
    ) -> np.ndarray:
        """Roll control tuples through the bicycle, mapping each at the current speed.

        Parameters
        ----------
        model : KinematicBicycle
            The vehicle model.
        state0 : array_like, shape (..., 4)
            Initial state(s).
        controls : array_like, shape (..., T, 3)
            Control tuples per step; leading axes broadcast against ``state0``.
        dt : float
            Step length [s].

        Returns
        -------
        ndarray, shape (..., T+1, 4)
        """
        controls = validate_controls("controls", controls)
        state0 = np.asarray(state0, dtype=float)
        if controls.ndim < 2:
            raise ValueError(f"controls must have shape (..., T, 3), got {controls.shape}")
        batch = np.broadcast_shapes(state0.shape[:-1], controls.shape[:-2])
        state = np.broadcast_to(state0, batch + state0.shape[-1:]).copy()
        horizon = controls.shape[-2]
        out = np.empty(batch + (horizon + 1, state.shape[-1]))
        out[..., 0, :] = state
        for k in range(horizon):
            physical = self.to_physical(controls[..., k, :], state[..., 3])
            state = model.step(state, physical[..., 0], physical[..., 1], dt)
            out[..., k + 1, :] = state
        return out
