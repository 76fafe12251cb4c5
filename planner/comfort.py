"""A comfort stage on the planner's final control: jerk-limited acceleration, rate-limited steer.

The ensemble's control tuple changes abruptly from step to step (a brake vote flips the
acceleration from +1 to -4 m/s^2; the mean steer jumps when a proposal changes). The comfort
stage maps the tuple to (acceleration, wheel angle) through the actuation map, passes the
acceleration through ruckig (:class:`controllers.profiles.JerkLimitedFilter`: nuPlan's
longitudinal bounds, -4.05..2.40 m/s^2 and 4.13 m/s^3) and limits the wheel-angle rate so that
the yaw acceleration stays within nuPlan's 1.93 rad/s^2 (on highway-env's bicycle the yaw
acceleration is about ``v / L`` times the wheel-angle rate). An emergency brake of the
collision guard passes unfiltered, and the filter restarts from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controllers.profiles import (
    COMFORT_MAX_ACCEL,
    COMFORT_MAX_JERK,
    COMFORT_MIN_ACCEL,
    JerkLimitedFilter,
)


@dataclass(frozen=True)
class ComfortConfig:
    """Bounds of the comfort stage.

    Parameters
    ----------
    min_accel, max_accel : float
        Acceleration bounds [m/s^2] (nuPlan: -4.05, 2.40).
    max_jerk : float
        Longitudinal jerk bound [m/s^3] (nuPlan: 4.13).
    max_snap : float
        Rate of change of the jerk [m/s^4] (the filter's; the jerk swings over its range in
        about a step).
    max_yaw_accel : float
        Yaw acceleration bound [rad/s^2] (nuPlan: 1.93) that sets the wheel-angle rate limit.
    min_speed : float
        Speed [m/s] below which the wheel-angle rate limit no longer grows.
    wheelbase : float
        ``L`` of the bicycle [m] (highway-env: 5).
    dt : float
        Policy period [s].

    Raises
    ------
    ValueError
        For a bound of the wrong sign or a non-positive rate, speed, wheelbase or period.
    """

    min_accel: float = COMFORT_MIN_ACCEL
    max_accel: float = COMFORT_MAX_ACCEL
    max_jerk: float = COMFORT_MAX_JERK
    max_snap: float = 40.0
    max_yaw_accel: float = 1.93
    min_speed: float = 2.0
    wheelbase: float = 5.0
    dt: float = 0.1

    def __post_init__(self) -> None:
        for name in ("max_snap", "max_yaw_accel", "min_speed", "wheelbase", "dt"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        JerkLimitedFilter(self.dt, self.min_accel, self.max_accel, self.max_jerk, self.max_snap)

    def max_wheel_rate(self, speed: float) -> float:
        """Return the wheel-angle rate [rad/s] that keeps the yaw acceleration in bounds."""
        return self.max_yaw_accel * self.wheelbase / max(abs(float(speed)), self.min_speed)


class ComfortStage:
    """The comfort stage of one episode (stateful: the held acceleration and wheel angle).

    Parameters
    ----------
    config : ComfortConfig
    """

    def __init__(self, config: ComfortConfig) -> None:
        if not isinstance(config, ComfortConfig):
            raise ValueError(f"config must be a ComfortConfig, got {config!r}")
        self.config = config
        self.filter = JerkLimitedFilter(
            config.dt, config.min_accel, config.max_accel, config.max_jerk, config.max_snap
        )
        self.wheel: float | None = None

    def reset(self) -> None:
        """Start a new episode from rest: no acceleration, no steering history."""
        self.filter.reset()
        self.wheel = None

    def apply(
        self, accel: float, wheel: float, speed: float, emergency: bool = False
    ) -> tuple[float, float]:
        """Return the comfortable (acceleration, wheel angle) for a requested input.

        Parameters
        ----------
        accel, wheel : float
            The requested input [m/s^2], [rad].
        speed : float
            The ego's speed [m/s] (for the wheel-angle rate limit).
        emergency : bool
            A guard's brake: applied as it is, and the filter restarts from it.
        """
        cfg = self.config
        if emergency:
            held = min(max(float(accel), cfg.min_accel), cfg.max_accel)
            self.filter.reset(held)
            self.wheel = float(wheel)
            return float(accel), float(wheel)
        out_accel = self.filter.step(float(accel))
        if self.wheel is None:
            out_wheel = float(wheel)
        else:
            step = cfg.max_wheel_rate(speed) * cfg.dt
            out_wheel = self.wheel + min(max(float(wheel) - self.wheel, -step), step)
        self.wheel = out_wheel
        return out_accel, out_wheel
