"""Give way: an unprotected left turn against oncoming traffic, and a roundabout entry."""

from __future__ import annotations

from highway_env.envs.roundabout_env import RoundaboutEnv

from sim.route import Route, lanes_along_path
from sim.scenarios.base import ScenarioEnv
from sim.scenarios.junction import Arrival, IntersectionScenario
from sim.scenarios.vehicles import plan_route
from sim.scenarios.yielding import LanePath, RingVehicle, setup

RING_NODES = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")
"""The roundabout's ring nodes, in driving order."""

RING_SPEED_LIMIT = 10.0
"""Speed limit on the ring [m/s]; highway-env's 20 m/s would mean 16 m/s^2 on its 24 m radius."""

ACCESS_SPEED_LIMIT = 12.0
"""Speed limit on entries and exits [m/s]."""


class LeftTurnEnv(IntersectionScenario):
    """The ego turns left from the priority road across oncoming priority traffic.

    The oncoming stream leaves one gap (:meth:`IntersectionScenario.gap_window`).
    """

    SCENARIO_ID = "hydranext/giveway-left-turn-v0"
    EGO_APPROACH = 3
    EGO_DESTINATION = 0

    def _traffic(self) -> list[Arrival]:
        until = self.config["time_limit_s"]
        gap = self.gap_window()
        oncoming = self.stream(1, (3, 0), (0.75, 0.25), (40.0, 70.0), (2.0, 5.0), until, gap)
        minor = [Arrival(0.0, 2, 0, float(self.np_random.uniform(20.0, 60.0)), 8.0)]
        return [*oncoming, *minor]


class RoundaboutEntryEnv(ScenarioEnv, RoundaboutEnv):
    """The ego enters the roundabout from the south; traffic on the ring has priority.

    Ring lanes get priority 1 and the accesses 0, so that a policy can tell who has the right
    of way. Ring traffic is :class:`~sim.scenarios.yielding.RingVehicle`: it keeps its
    lane (no lane changes), brakes for whatever is on its path (also a car between a ring lane
    and an exit), does not give way to the entering ego, and a car leaving from the inner lane
    gives way to the outer lane's traffic before it crosses it.
    """

    SCENARIO_ID = "hydranext/giveway-roundabout-v0"

    @classmethod
    def default_config(cls) -> dict:
        """Return the base defaults with the roundabout's square screen."""
        config = super().default_config()
        config.update({"screen_width": 600, "screen_height": 600, "centering_position": [0.5, 0.6]})
        return config

    def _configure_road(self) -> None:
        network = self.road.network
        for (_from, _to, _), lane in network.lanes_dict().items():
            on_ring = _from in RING_NODES and _to in RING_NODES
            lane.speed_limit = RING_SPEED_LIMIT if on_ring else ACCESS_SPEED_LIMIT
            lane.priority = 1 if on_ring else 0  # read by policies' yield rules

    def _make_route(self) -> Route:
        network = self.road.network
        outer = {(a, b): 1 for a, b in zip(RING_NODES[:-1], RING_NODES[1:], strict=True)}
        lanes = lanes_along_path(network, "ser", "nxr", outer)
        route = Route(network, lanes, goal_lane=(("nxs", "nxr", 0), 10.0))
        self.conflict_zone_s = (
            route.s_of_lane(("ses", "se", 0), 10.0),
            route.s_of_lane(("se", "ex", 1), 10.0),
        )
        return route

    def _ring_position(self, upstream: float) -> tuple[tuple[str, str, int], float]:
        """Outer ring lane and longitudinal at arc distance ``upstream`` before node "se"."""
        ring = list(zip(RING_NODES, RING_NODES[1:] + RING_NODES[:1], strict=True))
        for from_node, to_node in reversed(ring):
            lane = self.road.network.get_lane((from_node, to_node, 1))
            if upstream <= lane.length:
                return (from_node, to_node, 1), lane.length - upstream
            upstream -= lane.length
        raise ValueError("upstream distance exceeds the ring")

    def _make_vehicles(self) -> None:
        ego = self._add_ego(("ser", "ses", 0), float(self.np_random.uniform(97.0, 105.0)), 8.0)
        ego.path = LanePath(self.road.network, self.route.lane_indices)
        exits = ("exr", "nxr", "wxr", "sxr")
        upstream = float(self.np_random.uniform(10.0, 30.0))
        while upstream < 145.0:
            lane_index, longitudinal = self._ring_position(upstream)
            if self.np_random.uniform() < 0.15:
                lane_index = (lane_index[0], lane_index[1], 0)
            speed = float(self.np_random.uniform(8.0, 10.0))
            vehicle = RingVehicle.make_on_lane(self.road, lane_index, longitudinal, speed)
            vehicle.target_speed = RING_SPEED_LIMIT
            plan_route(vehicle, exits[int(self.np_random.integers(len(exits)))])
            vehicle.randomize_behavior()
            setup(vehicle)
            self.road.vehicles.append(vehicle)
            upstream += float(self.np_random.uniform(15.0, 32.0))

    def _on_simulation_step(self, dt: float) -> None:
        def leaving(vehicle: RingVehicle) -> bool:
            _from, _to, _ = vehicle.lane_index
            if not _to.endswith("r") or _from.endswith("r"):
                return False
            longitudinal, _ = vehicle.lane.local_coordinates(vehicle.position)
            return longitudinal >= vehicle.lane.length - 20.0

        self.road.vehicles = [v for v in self.road.vehicles if v is self.vehicle or not leaving(v)]
