"""Vehicle models: the kinematic bicycle, its Jacobians, and the actuation map."""

from dynamics.actuation import ActuationMap, Control, validate_controls
from dynamics.bicycle import KinematicBicycle
from dynamics.params import INPUT_DIM, STATE_DIM, InputIndex, StateIndex, VehicleParams

__all__ = [
    "ActuationMap",
    "Control",
    "INPUT_DIM",
    "InputIndex",
    "KinematicBicycle",
    "STATE_DIM",
    "StateIndex",
    "VehicleParams",
    "validate_controls",
]
