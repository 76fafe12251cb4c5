"""highway-env's own IDM/MOBIL driver on the ego (``idm``): an outside reference."""

from __future__ import annotations

from dynamics import ActuationMap, VehicleParams
from planner.policy import EpisodeContext, Policy, PolicyOutput
from sim.idm_policy import IDMEgoPolicy
from sim.observation import Observation


class IDMPolicy(Policy):
    """highway-env's IDM/MOBIL on the ego, wrapping :class:`sim.idm_policy.IDMEgoPolicy`.

    Its (acceleration, steering) go straight to the simulator, not through the control tuple,
    so it is not handicapped by the binary brake.
    """

    name = "idm"

    def __init__(self) -> None:
        self.inner = IDMEgoPolicy()
        self.actuation = ActuationMap(VehicleParams.highway_env())

    def reset(self, context: EpisodeContext) -> None:
        """Build the shadow IDM vehicle for this episode."""
        self.inner.reset(context.env)

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Return the IDM/MOBIL command."""
        accel, wheel = self.actuation.from_env_action(self.inner.act(context.env))
        return PolicyOutput(accel=float(accel), wheel_angle=float(wheel))
