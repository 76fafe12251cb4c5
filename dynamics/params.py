"""Vehicle parameters shared by every model, tracker and rollout."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum


class StateIndex(IntEnum):
    """Indices into a state vector ``[x, y, yaw, v]`` (centre of gravity, world or ego frame)."""

    X = 0
    Y = 1
    YAW = 2
    V = 3


class InputIndex(IntEnum):
    """Indices into a physical input vector ``[acceleration, wheel_angle]``."""

    ACCEL = 0
    WHEEL_ANGLE = 1


STATE_DIM = 4
INPUT_DIM = 2


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and limits of a kinematic bicycle.

    Parameters
    ----------
    wheelbase : float
        Distance between the axles ``L`` [m].
    rear_to_cg : float
        Distance from the rear axle to the centre of gravity ``l_r`` [m]; ``0 < l_r <= L``.
    length, width : float
        Footprint of the vehicle body [m], for collision checks.
    min_speed, max_speed : float
        Speed limits [m/s]. Outside them the simulator's rule applies: the acceleration is
        clipped to ``max_speed - v`` above the maximum and to ``min_speed - v`` below the minimum.
    max_accel : float
        Largest acceleration magnitude the simulator accepts [m/s^2] (its action range).
    max_wheel_angle : float
        Largest front wheel angle magnitude [rad] (its steering range).
    """

    wheelbase: float = 5.0
    rear_to_cg: float = 2.5
    length: float = 5.0
    width: float = 2.0
    min_speed: float = -40.0
    max_speed: float = 40.0
    max_accel: float = 5.0
    max_wheel_angle: float = math.pi / 4

    def __post_init__(self) -> None:
        for name in ("wheelbase", "rear_to_cg", "length", "width", "max_accel", "max_wheel_angle"):
            _check_positive(name, getattr(self, name))
        if self.rear_to_cg > self.wheelbase:
            raise ValueError(
                f"rear_to_cg ({self.rear_to_cg}) must not exceed wheelbase ({self.wheelbase})"
            )
        if not (math.isfinite(self.min_speed) and math.isfinite(self.max_speed)):
            raise ValueError(f"speed limits must be finite, got {self.min_speed}, {self.max_speed}")
        if self.min_speed >= self.max_speed:
            raise ValueError(
                f"min_speed ({self.min_speed}) must be below max_speed ({self.max_speed})"
            )
        if self.max_wheel_angle >= math.pi / 2:
            raise ValueError(f"max_wheel_angle must be below pi/2, got {self.max_wheel_angle}")

    @classmethod
    def highway_env(cls) -> VehicleParams:
        """Return the parameters of highway-env 1.12's ``Vehicle`` under ``ContinuousAction``.

        ``LENGTH = 5`` with the reference point at the middle (``l_r = L / 2``), ``WIDTH = 2``,
        speeds in ``[-40, 40]`` m/s, actions mapped to +-5 m/s^2 and +-pi/4 rad.
        """
        return cls()

    @property
    def lr_ratio(self) -> float:
        """Return ``l_r / L``, the factor in the slip angle ``beta = atan(l_r / L tan(delta))``."""
        return self.rear_to_cg / self.wheelbase
