"""Overtaking: pass a stalled or a slow vehicle and return to the route lane.

Both run on a straight two-lane road; the ego drives in the right lane (lane 1), which is
also the route lane, and the goal lies in that lane well past the obstacle, so the ego has to
change to the left lane, pass, and change back.
"""

from __future__ import annotations

from sim.scenarios.straight import StraightRoadScenario, uniform
from sim.scenarios.vehicles import HAZARD_COLOR, StoppedVehicle, TrafficVehicle


class OvertakeStalledEnv(StraightRoadScenario):
    """A broken-down vehicle stands in the ego lane; traffic flows in the left lane."""

    SCENARIO_ID = "hydranext/overtake-stalled-v0"
    SEGMENTS = ((600.0, 25.0),)
    GOAL_X = 330.0

    def _make_vehicles(self) -> None:
        self.add_ego_at(40.0, uniform(self, 19.0, 22.0))
        self.place(StoppedVehicle, 1, uniform(self, 170.0, 210.0), 0.0)
        self.add_stream(0, uniform(self, -100.0, -40.0), 330.0, (40.0, 90.0), (20.0, 24.0))


class OvertakeSlowEnv(StraightRoadScenario):
    """A slow vehicle drives ahead in the ego lane; following it misses the time limit."""

    SCENARIO_ID = "hydranext/overtake-slow-v0"
    SEGMENTS = ((700.0, 25.0),)
    GOAL_X = 440.0

    def _make_vehicles(self) -> None:
        ego_x = 40.0
        self.add_ego_at(ego_x, uniform(self, 20.0, 23.0))
        slow_speed = uniform(self, 9.0, 12.0)
        slow = self.place(
            TrafficVehicle,
            1,
            ego_x + uniform(self, 45.0, 70.0),
            slow_speed,
            target_speed=slow_speed,
        )
        slow.enable_lane_change = False
        slow.color = HAZARD_COLOR
        self.add_stream(0, uniform(self, -80.0, -20.0), 300.0, (60.0, 120.0), (22.0, 25.0))
