"""Trackers that turn a reference trajectory into (acceleration, wheel angle)."""

from controllers.base import (
    ReferenceTrajectory,
    Tracker,
    TrackerOutput,
    TrackerStatus,
    check_state,
    wrap_angle,
)

__all__ = [
    "ReferenceTrajectory",
    "Tracker",
    "TrackerOutput",
    "TrackerStatus",
    "check_state",
    "wrap_angle",
]
