"""Overtaking: pass a stalled vehicle, a slow vehicle or roadworks and return to the route lane.

All run on a straight two-lane road; the ego drives in the right lane (lane 1), which is
also the route lane, and the goal lies in that lane well past the obstacle, so the ego has to
change to the left lane, pass, and change back. The roadworks are highway-env ``Obstacle``
objects (solid): hitting one is a collision with a static object.
"""

from __future__ import annotations

from highway_env.vehicle.objects import Obstacle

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


class OvertakeRoadworksEnv(StraightRoadScenario):
    """Cones close the ego lane over 30 m (roadworks); traffic flows in the left lane."""

    SCENARIO_ID = "hydranext/overtake-roadworks-v0"
    SEGMENTS = ((600.0, 25.0),)
    GOAL_X = 330.0
    CONE_SPACING = 5.0
    CONE_SIZE = 0.6
    NEIGHBOUR_MARGIN = 1.0

    def _make_vehicles(self) -> None:
        self.add_ego_at(40.0, uniform(self, 19.0, 22.0))
        start = uniform(self, 170.0, 210.0)
        lane_index, longitudinal = self.lane_at(self.ROUTE_LANE, start)
        lane = self.road.network.get_lane(lane_index)
        # a taper from the lane's right edge towards its left one, then a closed stretch. No
        # cone centre comes within NEIGHBOUR_MARGIN of the next lane: highway-env's
        # Road.neighbour_vehicles counts an object up to 1 m beyond a lane's edge as on that
        # lane, and the next lane's traffic would stop behind the cone for good.
        half = 0.5 * float(lane.width_at(longitudinal))
        right = half - 0.5 * self.CONE_SIZE
        left = -(half - self.NEIGHBOUR_MARGIN - 0.1)
        for k in range(7):
            offset = right + (left - right) * min(k, 3) / 3.0
            self._cone(lane, longitudinal + k * self.CONE_SPACING, offset)
        self.add_stream(0, uniform(self, -100.0, -40.0), 330.0, (40.0, 90.0), (20.0, 24.0))

    def _cone(self, lane, longitudinal: float, lateral: float) -> None:
        cone = Obstacle(
            self.road, lane.position(longitudinal, lateral), lane.heading_at(longitudinal)
        )
        cone.LENGTH = cone.WIDTH = self.CONE_SIZE
        self.road.objects.append(cone)
