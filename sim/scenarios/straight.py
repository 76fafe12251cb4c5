"""Scenarios on a straight multi-lane road made of consecutive segments.

The road runs along +x from x = 0; segment ``k`` joins nodes ``"s{k}"`` and ``"s{k+1}"`` and has
its own speed limit, so a segment can be a speed-limit zone. Lane 0 is the leftmost lane (lowest
y); the route follows one lane over every segment, so its arc length equals world x.
"""

from __future__ import annotations

from typing import ClassVar

from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from sim.route import LaneIndex, Route
from sim.scenarios.base import ScenarioEnv
from sim.scenarios.vehicles import TrafficVehicle


class StraightRoadScenario(ScenarioEnv):
    """Base of the straight-road scenarios.

    Class attributes
    ----------------
    LANES : int
        Number of lanes.
    SEGMENTS : tuple of (length [m], speed limit [m/s])
        The road's segments, in driving order.
    ROUTE_LANE : int
        The lane the route follows.
    GOAL_X : float
        World x (= route arc length) of the goal [m].
    GOAL_ANY_LANE : bool
        If true, the goal counts in any lane of the road, not only ``ROUTE_LANE``.
    """

    LANES: ClassVar[int] = 2
    SEGMENTS: ClassVar[tuple[tuple[float, float], ...]] = ((600.0, 25.0),)
    ROUTE_LANE: ClassVar[int] = 1
    GOAL_X: ClassVar[float] = 400.0
    GOAL_ANY_LANE: ClassVar[bool] = False

    @classmethod
    def default_config(cls) -> dict:
        """Return the base defaults with a wide, low screen centred ahead of the ego."""
        config = super().default_config()
        config.update(
            {
                "screen_width": 900,
                "screen_height": 220,
                "centering_position": [0.3, 0.5],
                "scaling": 5.0,
            }
        )
        return config

    def _make_road(self) -> None:
        network = RoadNetwork()
        start = 0.0
        for k, (length, limit) in enumerate(self.SEGMENTS):
            RoadNetwork.straight_road_network(
                self.LANES,
                start=start,
                length=length,
                speed_limit=limit,
                nodes_str=(f"s{k}", f"s{k + 1}"),
                net=network,
            )
            start += length
        self.road = Road(
            network=network,
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
        )

    def _make_route(self) -> Route:
        lanes = [(f"s{k}", f"s{k + 1}", self.ROUTE_LANE) for k in range(len(self.SEGMENTS))]
        tolerance = None
        if self.GOAL_ANY_LANE:
            width = self.road.network.get_lane(lanes[0]).width
            farthest = max(self.ROUTE_LANE, self.LANES - 1 - self.ROUTE_LANE)
            tolerance = (farthest + 0.5) * width
        return Route(self.road.network, lanes, goal_s=self.GOAL_X, goal_lateral_tolerance=tolerance)

    # ------------------------------------------------------------------ placement
    def lane_at(self, lane_id: int, x: float) -> tuple[LaneIndex, float]:
        """Return the lane index of lane ``lane_id`` at world ``x`` and the longitudinal there."""
        start = 0.0
        for k, (length, _) in enumerate(self.SEGMENTS):
            if x < start + length or k == len(self.SEGMENTS) - 1:
                return (f"s{k}", f"s{k + 1}", int(lane_id)), float(x - start)
            start += length
        raise AssertionError("unreachable")

    def place(self, vehicle_class: type[Vehicle], lane_id: int, x: float, speed: float, **kwargs):
        """Create a vehicle on lane ``lane_id`` at world ``x``, add it to the road, return it."""
        lane_index, longitudinal = self.lane_at(lane_id, x)
        lane = self.road.network.get_lane(lane_index)
        vehicle = vehicle_class(
            self.road,
            lane.position(longitudinal, 0.0),
            lane.heading_at(longitudinal),
            speed,
            **kwargs,
        )
        self.road.vehicles.append(vehicle)
        return vehicle

    def add_ego_at(self, x: float, speed: float, lane_id: int | None = None) -> Vehicle:
        """Place the ego at world ``x`` on ``lane_id`` (the route lane by default)."""
        lane_index, longitudinal = self.lane_at(self.ROUTE_LANE if lane_id is None else lane_id, x)
        return self._add_ego(lane_index, longitudinal, speed)

    def add_stream(
        self,
        lane_id: int,
        x_start: float,
        x_end: float,
        gap: tuple[float, float],
        speed: tuple[float, float],
        keep_clear: tuple[tuple[float, float], ...] = (),
        lane_change: bool = False,
    ) -> list[TrafficVehicle]:
        """Fill a lane with IDM traffic from ``x_start`` to ``x_end``.

        Parameters
        ----------
        lane_id : int
            The lane.
        x_start, x_end : float
            World x range of the vehicle centres [m].
        gap : (float, float)
            Range of the centre-to-centre spacing, drawn uniformly [m].
        speed : (float, float)
            Range of the initial (and target) speeds, drawn uniformly [m/s].
        keep_clear : tuple of (float, float)
            World x intervals where no vehicle is placed.
        lane_change : bool
            Whether the vehicles may change lane (MOBIL).

        Returns
        -------
        list of TrafficVehicle
        """
        vehicles = []
        x = x_start + self.np_random.uniform(0.0, gap[0])
        while x <= x_end:
            v = float(self.np_random.uniform(*speed))
            if not any(low <= x <= high for low, high in keep_clear):
                vehicle = self.place(TrafficVehicle, lane_id, x, v, target_speed=v)
                vehicle.enable_lane_change = lane_change
                vehicle.randomize_behavior()
                vehicles.append(vehicle)
            x += float(self.np_random.uniform(*gap))
        return vehicles


def uniform(env: ScenarioEnv, low: float, high: float) -> float:
    """Draw one float from the env's random generator."""
    return float(env.np_random.uniform(low, high))
