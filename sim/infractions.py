"""Detect infractions while an episode runs, from the privileged road state."""

from __future__ import annotations

import math

import numpy as np

from dynamics.frames import world_to_ego
from sim.metrics import Infraction


def priority_vehicles(road, ego, route, zone: tuple[float, float]) -> list:
    """Vehicles whose lane outranks the lowest-priority lane of the route in ``zone``.

    A vehicle on one of the route's own lanes is going the ego's way (a follower on the
    ego's approach, which outranks the turn the ego is about to take, brakes because the ego
    waits, not because the ego took its right of way), so it is never a priority vehicle.

    Parameters
    ----------
    road : highway_env.road.road.Road
        The road with its vehicles.
    ego : highway_env.vehicle.kinematics.Vehicle
        The ego vehicle (never a priority vehicle).
    route : sim.route.Route
        The ego's route.
    zone : (float, float)
        Route arc lengths of the conflict zone [m].

    Returns
    -------
    list
        The vehicles the ego must give way to, in ``road.vehicles`` order.
    """
    network = road.network
    lowest = math.inf
    own_lanes = set(route.lane_indices)
    for index in route.lane_indices:
        lane = network.get_lane(index)
        start = route.s_of_lane(index, 0.0)
        if start <= zone[1] and start + lane.length >= zone[0]:
            lowest = min(lowest, getattr(lane, "priority", 0))
    return [
        v
        for v in road.vehicles
        if v is not ego
        and v.lane is not None
        and v.lane_index not in own_lanes
        and getattr(v.lane, "priority", 0) > lowest
    ]


class InfractionMonitor:
    """Watch one episode and record each infraction once.

    Parameters
    ----------
    spec : sim.scenarios.ScenarioSpec
        Supplies the speed-limit zones and whether the route crosses priority traffic.
    dt : float
        Policy period [s].
    offroad_time_s : float
        Time off the drivable area before it counts [s].
    speeding_tolerance : float
        Speeds up to ``limit * (1 + tolerance)`` are not speeding.
    speeding_time_s : float
        Time above the tolerance inside one zone before it counts [s].
    yield_decel : float
        A priority vehicle braking harder than this [m/s^2] with the ego ahead of it in the
        conflict zone means the ego failed to give way.
    yield_min_speed : float
        Only a vehicle that was moving at least this fast [m/s] can brake for the ego.
    route_deviation_m : float
        Farther than this from the route's centreline [m] is a route deviation (CARLA
        leaderboard 2.0: 30 m), which ends the episode (``offroute``).
    off_route_time_s : float
        Time off every lane of the route's roads [s] that is a route deviation too.
    wrong_way_time_s : float
        Time driving against the direction of the lane the ego is on [s] (heading more than
        90 degrees from it, moving) before it counts as ``wrong_way`` (the penalty: nuPlan's
        driving-direction compliance, 0.5).

    Attributes
    ----------
    on_route : bool
        Whether the ego is on a lane of the route's roads after the last update (progress
        made off them does not count, :func:`sim.metrics.credited_progress`).
    offroute : bool
        Whether the ego has deviated from the route (the runner then ends the episode).

    Notes
    -----
    A priority vehicle is one on a lane that outranks the route's lanes in the conflict zone
    (:func:`priority_vehicles`), and stays one for the episode once seen there (a car that has
    crossed into the junction's lower-priority lanes still had the right of way). The ego's own
    followers, which brake because the ego waits for a gap, are not priority vehicles.
    """

    def __init__(
        self,
        spec,
        dt: float,
        offroad_time_s: float = 0.5,
        speeding_tolerance: float = 0.1,
        speeding_time_s: float = 1.0,
        yield_decel: float = 3.0,
        yield_min_speed: float = 0.5,
        route_deviation_m: float = 30.0,
        off_route_time_s: float = 1.0,
        wrong_way_time_s: float = 1.0,
    ) -> None:
        self.spec = spec
        self.dt = dt
        self.offroad_time_s = offroad_time_s
        self.speeding_tolerance = speeding_tolerance
        self.speeding_time_s = speeding_time_s
        self.yield_decel = yield_decel
        self.yield_min_speed = yield_min_speed
        self._priority_ids: set[int] = set()
        self.infractions: list[Infraction] = []
        self._offroad_time = 0.0
        self._offroad_recorded = False
        self._crash_recorded = False
        self._zone_time = [0.0] * len(spec.speed_limit_zones)
        self._zone_recorded = [False] * len(spec.speed_limit_zones)
        self._yield_recorded = False
        self._prev_speeds: dict[int, float] = {}
        self.route_deviation_m = float(route_deviation_m)
        self.off_route_time_s = float(off_route_time_s)
        self.wrong_way_time_s = float(wrong_way_time_s)
        self.on_route = True
        self.offroute = False
        self._off_route_time = 0.0
        self._wrong_way_time = 0.0
        self._wrong_way_recorded = False
        self._prev_ego_speed = math.inf

    def _add(self, kind: str, time: float, detail: str, at_fault: bool = True) -> None:
        self.infractions.append(Infraction(kind, round(time, 3), detail, at_fault))

    def update(self, env, route_s: float, time: float) -> None:
        """Check the state after a policy step."""
        road = env.road
        ego = env.ego
        if ego.crashed and not self._crash_recorded:
            self._crash_recorded = True
            kind, what, at_fault = _collided_with(road, ego, self._prev_ego_speed)
            self._add(kind, time, what, at_fault)
        self._check_route(env, ego, time)
        self._check_direction(ego, time)
        if not ego.on_road:
            self._offroad_time += self.dt
            if self._offroad_time >= self.offroad_time_s - 1e-9 and not self._offroad_recorded:
                self._offroad_recorded = True
                self._add("offroad", time, f"off the drivable area at s = {route_s:.1f} m")
        else:
            self._offroad_time = 0.0
        for k, zone in enumerate(self.spec.speed_limit_zones):
            if zone.s_start <= route_s <= zone.s_end:
                if ego.speed > zone.speed_limit * (1.0 + self.speeding_tolerance):
                    self._zone_time[k] += self.dt
                if self._zone_time[k] >= self.speeding_time_s - 1e-9 and not self._zone_recorded[k]:
                    self._zone_recorded[k] = True
                    self._add(
                        "speeding",
                        time,
                        f"{ego.speed:.1f} m/s in a {zone.speed_limit:.1f} m/s zone",
                    )
        if self.spec.priority_traffic and not self._yield_recorded:
            self._check_yield(env, ego, route_s, time)
        self._prev_speeds = {id(v): float(v.speed) for v in road.vehicles}
        self._prev_ego_speed = float(ego.speed)

    def _check_route(self, env, ego, time: float) -> None:
        """Track whether the ego is on the route's roads, and record a route deviation."""
        route = getattr(env, "route", None)
        if route is None or self.offroute:
            return
        roads = {tuple(index[:2]) for index in route.lane_indices}
        s, lateral = route.project(ego.position)
        # highway-env's closest lane weighs the heading: just past a fork a slow ego whose
        # heading lags sits on the route's lane and is still given the other branch. Inside
        # the route lane's own width it is on the route whatever lane highway-env names.
        inside = abs(float(lateral)) <= 0.5 * float(route.width_at(s))
        on_road = ego.lane_index is not None and tuple(ego.lane_index[:2]) in roads
        self.on_route = inside or on_road
        self._off_route_time = 0.0 if self.on_route else self._off_route_time + self.dt
        far = abs(float(lateral)) > self.route_deviation_m
        if far or self._off_route_time >= self.off_route_time_s - 1e-9:
            self.offroute = True
            where = f"{abs(float(lateral)):.1f} m from the route" if far else "off its roads"
            self._add("offroute", time, f"route deviation: {where}")

    def _check_direction(self, ego, time: float) -> None:
        """Record driving against the direction of the ego's lane for ``wrong_way_time_s``."""
        lane = ego.lane
        if lane is None or self._wrong_way_recorded:
            return
        longitudinal = float(lane.local_coordinates(ego.position)[0])
        delta = (float(ego.heading) - float(lane.heading_at(longitudinal)) + math.pi) % (
            2.0 * math.pi
        ) - math.pi
        against = abs(delta) > 0.5 * math.pi and float(ego.speed) > 0.5
        self._wrong_way_time = self._wrong_way_time + self.dt if against else 0.0
        if self._wrong_way_time >= self.wrong_way_time_s - 1e-9:
            self._wrong_way_recorded = True
            self._add("wrong_way", time, f"against the lane {ego.lane_index} for 1 s")

    def _check_yield(self, env, ego, route_s: float, time: float) -> None:
        zone = getattr(env, "conflict_zone_s", None)
        if zone is None:
            return
        route = getattr(env, "route", None)
        if route is not None:
            self._priority_ids.update(id(v) for v in priority_vehicles(env.road, ego, route, zone))
        if not zone[0] <= route_s <= zone[1]:
            return
        for v in env.road.vehicles:
            if v is ego or id(v) not in self._prev_speeds:
                continue
            if route is not None and id(v) not in self._priority_ids:
                continue
            if self._prev_speeds[id(v)] < self.yield_min_speed:
                continue
            decel = (self._prev_speeds[id(v)] - float(v.speed)) / self.dt
            if decel <= self.yield_decel:
                continue
            others = [o.position for o in env.road.vehicles if o is not v and o is not ego]
            local = world_to_ego(np.array([ego.position, *others]), (*v.position, v.heading))
            ahead, side = local[0]
            if not (0.0 < ahead < 25.0 and abs(side) < 3.5):
                continue
            # braking for a nearer car in its way is not braking for the ego
            between = (local[1:, 0] > 0.0) & (local[1:, 0] < ahead) & (np.abs(local[1:, 1]) < 3.5)
            if between.any():
                continue
            self._yield_recorded = True
            self._add("failure_to_yield", time, f"priority vehicle braked {decel:.1f} m/s^2")
            return


def _collided_with(road, ego, ego_speed: float) -> tuple[str, str, bool]:
    """Return the infraction kind, what the crashed ego hit, and whether the ego was at fault.

    highway-env marks both parties of a collision ``crashed`` (solid objects included; a
    non-solid marker is only ``hit`` and stops nothing), so the nearest crashed vehicle or
    object to the ego is what it hit: an object is a static collision, a vehicle a vehicle one.
    The ego is not at fault when it was standing (``ego_speed`` before the step below 0.5
    m/s) or was hit from behind by a faster vehicle.
    """
    crashed = [(o, True) for o in road.objects if getattr(o, "crashed", False)]
    crashed += [(v, False) for v in road.vehicles if v is not ego and v.crashed]
    if not crashed:
        return "collision_vehicle", "", ego_speed >= 0.5

    def distance(item) -> float:
        return float(np.hypot(*(item[0].position - ego.position)))

    other, static = min(crashed, key=distance)
    behind = world_to_ego(other.position, (*ego.position, ego.heading))[0] < 0.0
    closing = float(other.speed) * math.cos(other.heading - ego.heading) > float(ego.speed)
    at_fault = ego_speed >= 0.5 and not (not static and behind and closing)
    kind = "collision_static" if static else "collision_vehicle"
    return kind, type(other).__name__, at_fault


def traffic_speed(road, ego, radius: float = 50.0) -> float:
    """Return the mean speed of the vehicles within ``radius`` of the ego (NaN if none)."""
    speeds = [
        v.speed
        for v in road.vehicles
        if v is not ego and np.hypot(*(v.position - ego.position)) <= radius
    ]
    return float(np.mean(speeds)) if speeds else math.nan
