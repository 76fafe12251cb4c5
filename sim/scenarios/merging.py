"""Merging: enter the main road from an on-ramp, and let ramp traffic merge in front.

The road is ``MergeGenericEnv``'s: a two-lane main road (lanes 0 and 1, y = 0 and 4), an
on-ramp (``j -> k`` straight, ``k -> b`` converging) that becomes an acceleration lane
(``b -> c`` lane 2, x in [230, 430]) ending at an obstacle. Every lane is limited to 25 m/s.
"""

from __future__ import annotations

from highway_env.envs.merge_env import MergeGenericEnv

from sim.route import LaneIndex, Route
from sim.scenarios.base import ScenarioEnv
from sim.scenarios.vehicles import ScriptedVehicle, TrafficVehicle

SPEED_LIMIT = 25.0
"""Speed limit of every lane [m/s]."""


class _MergeScenario(ScenarioEnv, MergeGenericEnv):
    """Shared road, configuration and traffic helpers of the merge scenarios."""

    @classmethod
    def default_config(cls) -> dict:
        """Return the base defaults with the merge road's geometry and a wide screen."""
        config = super().default_config()
        config.update(
            {
                "lanes_count": 2,
                "before_merge_length": 150,
                "converge_merge_length": 80,
                "parallel_merge_length": 200,
                "after_merge_length": 150,
                "screen_width": 900,
                "screen_height": 300,
                "centering_position": [0.4, 0.5],
                "scaling": 5.0,
            }
        )
        return config

    def _configure_road(self) -> None:
        for lane in self.road.network.lanes_list():
            lane.speed_limit = SPEED_LIMIT

    def _place(
        self,
        lane_index: LaneIndex,
        x: float,
        speed: float,
        vehicle_class: type = TrafficVehicle,
        **kw,
    ) -> TrafficVehicle:
        lane = self.road.network.get_lane(lane_index)
        longitudinal, _ = lane.local_coordinates((x, lane.position(0.0, 0.0)[1]))
        vehicle = vehicle_class(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed, **kw
        )
        self.road.vehicles.append(vehicle)
        return vehicle

    def _main_stream(
        self,
        lane_id: int,
        x_start: float,
        x_end: float,
        gap: tuple[float, float],
        speed: tuple[float, float],
    ) -> None:
        x = x_start
        while x <= x_end:
            v = float(self.np_random.uniform(*speed))
            vehicle = self._place(("a", "b", lane_id), x, v, target_speed=v)
            vehicle.randomize_behavior()
            x += float(self.np_random.uniform(*gap))


class MergeOnrampEnv(_MergeScenario):
    """The ego comes down the on-ramp and must find a gap in dense right-lane traffic."""

    SCENARIO_ID = "hydranext/merge-onramp-v0"

    def _make_route(self) -> Route:
        lanes = [("j", "k", 0), ("k", "b", 0), ("b", "c", 2), ("b", "c", 1), ("c", "d", 1)]
        return Route(self.road.network, lanes, goal_lane=(("c", "d", 1), 20.0))

    def _make_vehicles(self) -> None:
        ego_x = float(self.np_random.uniform(60.0, 75.0))
        self._add_ego(("j", "k", 0), ego_x, float(self.np_random.uniform(21.0, 24.0)))
        self._main_stream(
            1, float(self.np_random.uniform(0.0, 15.0)), 170.0, (45.0, 110.0), (21.0, 24.0)
        )
        self._main_stream(
            0, float(self.np_random.uniform(0.0, 30.0)), 220.0, (30.0, 50.0), (23.0, 25.0)
        )


class MergeRampCutInEnv(_MergeScenario):
    """The ego drives in the right lane; a ramp vehicle merges a few metres in front of it."""

    SCENARIO_ID = "hydranext/merge-ramp-cut-in-v0"

    def _make_route(self) -> Route:
        lanes = [("a", "b", 1), ("b", "c", 1), ("c", "d", 1)]
        return Route(self.road.network, lanes, goal_lane=(("c", "d", 1), 20.0))

    def _make_vehicles(self) -> None:
        rng = self.np_random
        ego_x, ego_speed = float(rng.uniform(20.0, 30.0)), 24.0
        self._add_ego(("a", "b", 1), ego_x, ego_speed)
        merge_x = float(rng.uniform(245.0, 265.0))
        gap = float(rng.uniform(6.0, 22.0))  # merger's centre ahead of the ego's at merge_x [m]
        ramp_speed = float(rng.uniform(21.0, 23.0))
        meet_time = (merge_x - gap - ego_x) / ego_speed
        merger_x = merge_x - ramp_speed * meet_time
        self._place(
            ("j", "k", 0),
            merger_x,
            ramp_speed,
            ScriptedVehicle,
            target_speed=ramp_speed,
            lane_change_x=merge_x,
            lane_change_to=1,
        )
        follower_x = merger_x - float(rng.uniform(30.0, 45.0))
        if follower_x >= 0.0:
            follower = self._place(("j", "k", 0), follower_x, ramp_speed, target_speed=ramp_speed)
            follower.randomize_behavior()
        ahead_speed = float(rng.uniform(23.0, 25.0))
        self._place(
            ("a", "b", 1),
            ego_x + float(rng.uniform(70.0, 90.0)),
            ahead_speed,
            target_speed=ahead_speed,
        )
        self._main_stream(0, float(rng.uniform(0.0, 30.0)), 220.0, (30.0, 50.0), (23.0, 25.0))
