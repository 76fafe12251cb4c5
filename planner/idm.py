"""highway-env's own IDM/MOBIL driver on the ego (policy ``idm``), and a constant-speed follower.

:class:`IDMEgoPolicy` keeps a *shadow* ``IDMVehicle`` that is not on the road. Each call copies
the ego's pose and speed into it, swaps it into ``road.vehicles`` in place of the ego for the
duration of ``IDMVehicle.act`` (so that it does not see the ego as its own leader), and returns
the acceleration and steering it chose as a ``ContinuousAction`` array. Three additions make it
a driver that can finish a route, all documented on the class: MOBIL is biased towards the
route's lane on each road, lane-change decisions are timed by the policy period (the shadow
never steps), and at junctions it yields the way highway-env's ``RegulatedRoad`` makes its own
IDM traffic yield. :class:`IDMPolicy` is it behind the :class:`sim.policy.Policy` contract.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle

from dynamics.actuation import ActuationMap
from dynamics.params import VehicleParams
from sim.observation import Observation
from sim.policy import EpisodeContext, Policy, PolicyOutput
from sim.route import LaneIndex


def _actuation(env: gym.Env) -> ActuationMap:
    """Return the actuation map of an env's ``ContinuousAction`` ranges (symmetric only)."""
    action = env.unwrapped.config["action"]
    accel = action.get("acceleration_range", (-5.0, 5.0))
    steer = action.get("steering_range", (-np.pi / 4, np.pi / 4))
    if not (np.isclose(-accel[0], accel[1]) and np.isclose(-steer[0], steer[1])):
        raise ValueError(f"action ranges must be symmetric, got {accel} and {steer}")
    params = VehicleParams(max_accel=float(accel[1]), max_wheel_angle=float(steer[1]))
    return ActuationMap(params)


class _RouteIDMVehicle(IDMVehicle):
    """The shadow: IDM/MOBIL whose MOBIL prefers the route's lane on each road.

    Moving towards the route lane earns ``ROUTE_LANE_BIAS`` in MOBIL's incentive (moving away
    costs it); leaving a lane that ends before the route's next road (an acceleration lane)
    is mandatory and, as in highway-env's route branch of MOBIL, only has to be safe.
    """

    ROUTE_LANE_BIAS = 0.5
    """Acceleration gain [m/s^2] credited to moving towards the route lane (debited away)."""

    route_lanes: dict[tuple[str, str], int]

    MANDATORY_DISTANCE = 200.0
    """A lane that ends within this distance [m] must be left for the route's lane."""

    route_roads: list[tuple[str, str]]

    def _towards_route_lane(self, lane_index: LaneIndex) -> int:
        """+1 if ``lane_index`` is nearer the route lane than the current lane, -1 if farther."""
        wanted = self.route_lanes.get(tuple(lane_index[:2]))
        if wanted is None:
            return 0
        now, then = abs(self.lane_index[2] - wanted), abs(lane_index[2] - wanted)
        return int(np.sign(now - then))

    def _lane_ends_soon(self) -> bool:
        """Whether the current lane stops before the route's next road (an acceleration lane)."""
        road = tuple(self.lane_index[:2])
        if road not in self.route_roads:
            return False
        position = self.route_roads.index(road)
        if position + 1 >= len(self.route_roads):
            return False
        next_from, next_to = self.route_roads[position + 1]
        if self.lane_index[2] < len(self.road.network.graph[next_from][next_to]):
            return False
        longitudinal, _ = self.lane.local_coordinates(self.position)
        return self.lane.length - longitudinal <= self.MANDATORY_DISTANCE

    def predict_trajectory_constant_speed(
        self, times: np.ndarray
    ) -> tuple[tuple[np.ndarray, ...], tuple[float, ...]]:
        """Predict poses along the planned route at constant speed.

        As ``ControlledVehicle``'s, but with lane ids resolved per road (highway-env reuses
        the current id on every road, which fails where the next road has fewer lanes) and
        the distance measured from the route's first lane.
        """
        network = self.road.network
        lane_id = self.lane_index[2]
        route = [
            (a, b, min(lane_id, len(network.graph[a][b]) - 1) if i is None else i)
            for a, b, i in (self.route or [self.lane_index])
        ]
        start = network.get_lane(route[0]).local_coordinates(self.position)[0]
        poses = [
            network.position_heading_along_route(route, start + self.speed * t, 0, route[0])
            for t in times
        ]
        return tuple(zip(*poses, strict=True))

    CREEP_SPEED = 4.0
    """Speed cap [m/s] while pulling out of a lane blocked by a standing leader."""

    def change_lane_policy(self) -> None:
        """highway-env's lane-change policy, also at standstill (for pulling out)."""
        if self.lane_index != self.target_lane_index:
            super().change_lane_policy()
            return
        if not self.timer > self.LANE_CHANGE_DELAY:
            return
        self.timer = 0
        for lane_index in self.road.network.side_lanes(self.lane_index):
            if self.road.network.get_lane(lane_index).is_reachable_from(self.position):
                if self.mobil(lane_index):
                    self.target_lane_index = lane_index

    def act(self, action: dict | str | None = None) -> None:
        """IDM/MOBIL; pulling out from behind a standing leader, follow the target lane only."""
        super().act(action)
        if self.lane_index == self.target_lane_index:
            self._follow_merge_gap()
            return
        front, _ = self.road.neighbour_vehicles(self, self.lane_index)
        if front is None or abs(front.speed) > 1.0:
            return
        target_front, target_rear = self.road.neighbour_vehicles(self, self.target_lane_index)
        accel = self.acceleration(self, target_front, target_rear)
        creep = self.KP_A * (self.CREEP_SPEED - self.speed)
        self.action["acceleration"] = float(np.clip(min(accel, creep), -self.ACC_MAX, self.ACC_MAX))

    def _follow_merge_gap(self) -> None:
        """While a mandatory change waits, also follow the leader in the lane to merge into.

        Without it the IDM keeps pace beside a slower car and never finds a gap behind it. A
        leader less than a car length ahead (alongside) is ignored.
        """
        if not self._lane_ends_soon():
            return
        for lane_index in self.road.network.side_lanes(self.lane_index):
            if self._towards_route_lane(lane_index) > 0:
                front, _ = self.road.neighbour_vehicles(self, lane_index)
                if front is not None and self.lane_distance_to(front) > self.LENGTH:
                    accel = self.acceleration(ego_vehicle=self, front_vehicle=front)
                    self.action["acceleration"] = float(
                        np.clip(
                            min(self.action["acceleration"], accel), -self.ACC_MAX, self.ACC_MAX
                        )
                    )

    def mobil(self, lane_index: LaneIndex) -> bool:
        """MOBIL (highway-env's safety criteria and incentive) plus the route-lane bias."""
        new_preceding, new_following = self.road.neighbour_vehicles(self, lane_index)
        new_following_a = self.acceleration(ego_vehicle=new_following, front_vehicle=new_preceding)
        new_following_pred_a = self.acceleration(ego_vehicle=new_following, front_vehicle=self)
        if new_following_pred_a < -self.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            return False
        old_preceding, old_following = self.road.neighbour_vehicles(self)
        self_pred_a = self.acceleration(ego_vehicle=self, front_vehicle=new_preceding)
        if self_pred_a < -self.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            return False
        towards = self._towards_route_lane(lane_index)
        if towards > 0 and self._lane_ends_soon():
            return True  # a mandatory change: highway-env's route branch checks safety only
        self_a = self.acceleration(ego_vehicle=self, front_vehicle=old_preceding)
        old_following_a = self.acceleration(ego_vehicle=old_following, front_vehicle=self)
        old_following_pred_a = self.acceleration(
            ego_vehicle=old_following, front_vehicle=old_preceding
        )
        jerk = (
            self_pred_a
            - self_a
            + self.POLITENESS
            * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
        )
        return jerk + self.ROUTE_LANE_BIAS * towards >= self.LANE_CHANGE_MIN_ACC_GAIN


class IDMEgoPolicy:
    """highway-env's IDM/MOBIL model driving the ego along the scenario's route.

    Parameters
    ----------
    yield_at_junctions : bool
        Every ``1 / regulation_frequency`` seconds, check each vehicle within
        ``yield_radius`` that is on a road off the route with ``RegulatedRoad``'s conflict
        prediction (constant speed, 3 s) and priority rule; while the ego must yield it brakes
        to a stop (highway-env's traffic sets its target speed to 0 instead).
    route_lane_bias : float
        MOBIL gain [m/s^2] for moving towards the route's lane on the current road; it makes
        the ego merge off an acceleration lane and return to its lane after overtaking.
    regulation_frequency : float
        Rate of the yield decisions [Hz] (``RegulatedRoad`` uses 2).
    yield_radius : float
        Vehicles farther than this are not checked [m].

    Notes
    -----
    The shadow's target speed is the highest speed limit on the route; ``IDMVehicle`` clips it
    to the current lane's limit, so it obeys a speed-limit zone only once inside it.
    """

    def __init__(
        self,
        yield_at_junctions: bool = True,
        route_lane_bias: float = 0.5,
        regulation_frequency: float = 2.0,
        yield_radius: float = 60.0,
    ) -> None:
        self.yield_at_junctions = yield_at_junctions
        self.route_lane_bias = float(route_lane_bias)
        self.regulation_frequency = float(regulation_frequency)
        self.yield_radius = float(yield_radius)
        self._shadow: _RouteIDMVehicle | None = None
        self._env: gym.Env | None = None

    def reset(self, env: gym.Env) -> None:
        """Build the shadow IDM vehicle from the env's ego and route (call after env.reset)."""
        unwrapped = env.unwrapped
        ego, route = unwrapped.ego, unwrapped.route
        graph = unwrapped.road.network.graph
        roads: list[tuple[str, str]] = []
        for lane_index in route.lane_indices:
            if not roads or roads[-1] != lane_index[:2]:
                roads.append(tuple(lane_index[:2]))
        current = tuple(ego.lane_index[:2])
        ahead = roads[roads.index(current) + 1 :] if current in roads else roads
        shadow = _RouteIDMVehicle(
            unwrapped.road,
            ego.position.copy(),
            heading=ego.heading,
            speed=ego.speed,
            target_speed=float(np.max(route.speed_limit[np.isfinite(route.speed_limit)])),
        )
        shadow.route_lanes = {tuple(index[:2]): int(index[2]) for index in route.lane_indices}
        shadow.route_roads = roads
        shadow.ROUTE_LANE_BIAS = self.route_lane_bias
        shadow.route = [ego.lane_index] + [
            (a, b, 0 if len(graph[a][b]) == 1 else None) for a, b in ahead
        ]
        shadow.target_lane_index = ego.lane_index
        self._shadow = shadow
        self._env = unwrapped
        self._actuation = _actuation(env)
        self._dt = 1.0 / unwrapped.config["policy_frequency"]
        self._route_roads = set(roads)
        self._since_regulation = np.inf
        self._yielding = False

    def _sync(self) -> None:
        ego, shadow = self._env.ego, self._shadow
        shadow.position = ego.position.copy()
        shadow.heading = float(ego.heading)
        shadow.speed = float(ego.speed)
        shadow.lane_index = ego.lane_index
        shadow.lane = ego.lane
        shadow.crashed = ego.crashed
        shadow.timer += self._dt

    def _must_yield(self) -> bool:
        road, ego, shadow = self._env.road, self._env.ego, self._shadow
        for other in road.vehicles:
            if other is ego or tuple(other.lane_index[:2]) in self._route_roads:
                continue
            if np.linalg.norm(other.position - ego.position) > self.yield_radius:
                continue
            try:
                conflict = RegulatedRoad.is_conflict_possible(shadow, other)
            except IndexError:
                # highway-env predicts a route lane with no id on the road's lane of the
                # vehicle's *current* id, which a one-lane exit does not have (stock
                # roundabout traffic on the outer ring): that vehicle cannot be predicted
                conflict = False
            if conflict and RegulatedRoad.respect_priorities(shadow, other) is shadow:
                return True
        return False

    def act(self, env: gym.Env) -> np.ndarray:
        """Return the ``ContinuousAction`` array ``[acceleration, steering]`` in [-1, 1]."""
        if self._shadow is None or env.unwrapped is not self._env:
            raise RuntimeError("call reset(env) after env.reset() before act(env)")
        road, ego, shadow = self._env.road, self._env.ego, self._shadow
        if ego.crashed:
            return np.zeros(2)
        self._sync()
        if self.yield_at_junctions:
            self._since_regulation += self._dt
            if self._since_regulation >= 1.0 / self.regulation_frequency - 1e-9:
                self._since_regulation = 0.0
                self._yielding = self._must_yield()
        index = road.vehicles.index(ego)
        road.vehicles[index] = shadow
        try:
            shadow.act()
        finally:
            road.vehicles[index] = ego
        accel = float(shadow.action["acceleration"])
        steering = float(shadow.action["steering"])
        if self._yielding:
            accel = min(accel, -2.0 * ego.speed)
        accel = max(accel, -max(ego.speed, 0.0) / self._dt)  # brake to a stop, never reverse
        return self._actuation.to_env_action(accel, steering)


class ConstantSpeedPolicy:
    """Follow the route's centreline at the initial speed, blind to all traffic.

    Pure pursuit on the route polyline (look-ahead ``max(min_lookahead, lookahead_time * v)``),
    zero acceleration. It fails wherever anything must be reacted to, which is what the
    scenarios are for.

    Parameters
    ----------
    lookahead_time : float
        Look-ahead distance per unit speed [s].
    min_lookahead : float
        Smallest look-ahead distance [m].
    """

    def __init__(self, lookahead_time: float = 0.8, min_lookahead: float = 6.0) -> None:
        self.lookahead_time = float(lookahead_time)
        self.min_lookahead = float(min_lookahead)
        self._env = None

    def reset(self, env: gym.Env) -> None:
        """Remember the env (call after env.reset)."""
        self._env = env.unwrapped
        self._actuation = _actuation(env)

    def act(self, env: gym.Env) -> np.ndarray:
        """Return the ``ContinuousAction`` array: zero acceleration, pure-pursuit steering."""
        if env.unwrapped is not self._env:
            raise RuntimeError("call reset(env) after env.reset() before act(env)")
        unwrapped = self._env
        ego, route = unwrapped.ego, unwrapped.route
        lookahead = max(self.min_lookahead, self.lookahead_time * abs(ego.speed))
        target = route.position_at(unwrapped.route_s + lookahead)
        delta = target - ego.position
        alpha = np.arctan2(delta[1], delta[0]) - ego.heading
        wheelbase = ego.LENGTH
        steering = np.arctan2(2.0 * wheelbase * np.sin(alpha), np.linalg.norm(delta))
        return self._actuation.to_env_action(0.0, steering)


class IDMPolicy(Policy):
    """highway-env's IDM/MOBIL on the ego, wrapping :class:`IDMEgoPolicy`.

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
