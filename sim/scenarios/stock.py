"""highway-env's own environments in the harness: stock traffic, the project's ego, a route.

``make_stock_env("highway-v0")`` builds highway-env's environment class with a thin adapter in
front of it (:class:`StockAdapter`) that gives the runner, the infraction monitor and the
privileged policies what the project's scenarios give them, and changes as little as it can:

- the ego is the project's :class:`~sim.scenarios.vehicles.EgoVehicle` (the continuous action's
  vehicle class is replaced): it has a ``target_speed``, which highway-env's MOBIL reads when
  it judges a lane change around the ego; a plain ``Vehicle`` ego has none, so no IDM car
  would ever merge in front of it;
- ``route``: where the environment plans a destination for its ego (roundabout, intersection,
  u-turn; the ego's ``plan_route_to`` call is recorded), the lanes to it; on the exit road, the
  exit; otherwise the road ahead from the ego's lane as a corridor, in which a policy may change
  lanes (the route does not leave its lane; lane changes are not infractions);
- termination reasons in ``info["termination"]``: ``"crashed"``; ``"arrived"`` when the ego
  reaches a destination route's goal, or when a corridor episode reaches the environment's own
  time limit without a crash; ``"timeout"`` when a destination is not reached in time;
  ``"ended"`` when the environment ends the episode for a reason of its own (an intersection's
  "any exit" arrival at another exit); on the merge, the environment's end of the episode
  (the ego has passed the ramp) is arrival;
- two stock defects are fixed: a reward that tests ``action in [0, 2]`` (merge, roundabout)
  receives no action, since that test raises for a continuous action; and no vehicle drives
  backwards (highway-env's speed floor is -40 m/s; IDM traffic stopped behind a car can roll
  back) - traffic speeds are clipped at zero after every step; two-way's lane reward, which
  divides by zero on a one-lane road, counts 0 there. Everything else (road, traffic,
  rewards, time limits) is the environment's own; ``info["env_reward"]`` is its reward;
- highway-env's intersection sets its traffic's IDM parameters on the traffic *class*
  (``DISTANCE_WANTED = 7``, ``COMFORT_ACC_MAX = 6``, ``COMFORT_ACC_MIN = -3`` on
  ``IDMVehicle``), which changed every later episode in the same process, stock or not (the
  expert crashed at merge-v0 after an intersection episode and arrived without one); there
  the traffic is a private subclass of the configured class (:func:`private_traffic_class`,
  the same name and behaviour), so the parameters stay the intersection's;
- highway-env's intersection tries to spawn a car after every ``step``, with probability
  ``spawn_probability``, i.e. once per policy period: its traffic flow scales with the policy
  frequency. It was designed at highway-env's default of 1 Hz; at the project's 10 Hz it tried
  ten times a second, and every entry filled up with cars 15 m apart (the spawn's minimum
  spacing). Here the attempt runs once per ``spawn_period_s`` of simulated time (1 s, the
  stock policy period, by default; 0.1 gives the old per-step rate at 10 Hz);
- highway-env's intersection traffic gives way by ``RegulatedRoad``'s rule (a vehicle whose
  constant-speed prediction overlaps a higher-priority one's gets ``target_speed = 0`` for half
  a second), which reacts late and releases early: with the ego parked at its start, its
  traffic collided on its own in 75 of 200 seeds (25 s each; 149 when spawning ten times a
  second; ``hydranext survey traffic``). With ``yielding_traffic`` (on by default; none of
  the 200 collided) the traffic is the project's
  junction traffic instead (:class:`~sim.scenarios.yielding.IntersectionJunctionVehicle`, the
  same intersection IDM parameters, with the path-aware give-way of the project's junctions;
  the road rule is off), and the ego carries its route as ``path`` so that the traffic sees
  where it goes. The spawns, their routes and speeds are the environment's own;
  ``yielding_traffic=false`` restores highway-env's traffic (and ``other_vehicles_type``);
- the intersection's route crosses the box on lanes of the lowest priority: the route's lane
  from an ``ir*`` to an ``il*`` node is its conflict zone (``conflict_zone_s``, as on the
  project's junctions), where failures to yield are checked and the expert's gap acceptance
  decides.

Environments that cannot be driven this way raise a ``ValueError`` that says why
(:data:`UNSUPPORTED`).

``arrival_runout_s`` [s] (0 by default), as on the project's scenarios, keeps an arrived
episode running that long (the environment's own end and time limit are held off; a crash still
ends it): data collection needs the steps before arrival to have their logged future.

One key is added where the road allows it: ``speed_limit`` [m/s] on the highway family
(:data:`SPEED_LIMIT_FAMILIES`), whose road highway-env builds with a fixed 30 m/s. It sets every
lane's limit before the traffic is placed, so the traffic's speeds (highway-env draws them at 0.7
to 0.8 times the lane's limit) follow it; ``None`` (the default) keeps highway-env's road.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np
from highway_env import utils
from highway_env.envs.common.action import ContinuousAction
from highway_env.vehicle.controller import MDPVehicle

from sim.route import LaneIndex, Route
from sim.scenarios.base import (
    check_config_number,
    reject_unknown_keys,
    validate_harness_config,
)
from sim.scenarios.roads import with_connected_lanes
from sim.scenarios.spec import ScenarioSpec
from sim.scenarios.stock_ids import DEFAULT_TIME_LIMIT_S, check_supported, family, stock_group
from sim.scenarios.vehicles import EgoVehicle
from sim.scenarios.yielding import lane_path

SPEED_LIMIT_FAMILIES = ("highway",)
"""Stock families whose road takes the ``speed_limit`` key (one limit on every lane)."""

JUNCTION_FAMILIES = ("intersection",)
"""Stock families whose route crosses an intersection's box (:func:`junction_zone`)."""

SPAWNING_FAMILIES = ("intersection",)
"""Stock families that spawn traffic in ``step`` (they take ``spawn_period_s``)."""

YIELDING_FAMILIES = ("intersection",)
"""Stock families whose traffic can be the project's junction traffic (``yielding_traffic``)."""

JUNCTION_TRAFFIC = "sim.scenarios.yielding.IntersectionJunctionVehicle"
"""The traffic class of ``yielding_traffic``."""

STOCK_SPAWN_PERIOD_S = 1.0
"""highway-env's default policy period [s], at which the spawning families try to spawn."""

ACTION_TESTING_REWARDS = ("merge", "roundabout")
"""Families whose reward tests ``action in [0, 2]`` (a lane-change penalty for discrete
actions): they get no action, so the lane-change term is 0."""

POLICY_FREQUENCY = 10
"""The project's policy frequency [Hz]."""

ACTION_CONFIG = {
    "type": "ContinuousAction",
    "acceleration_range": [-5.0, 5.0],
    "steering_range": [-math.pi / 4, math.pi / 4],
    "longitudinal": True,
    "lateral": True,
    "dynamical": False,
    "clip": True,
}
"""The project's continuous action (the actuation map's ranges)."""


def stock_spec(
    env_id: str,
    time_limit_s: float,
    priority_traffic: bool = False,
    yielding_traffic: bool = False,
) -> ScenarioSpec:
    """Return the :class:`ScenarioSpec` the harness scores a stock environment with.

    ``priority_traffic``: the route crosses a junction where the ego gives way
    (:func:`junction_zone`), so failures to yield are checked. ``yielding_traffic``: the
    traffic is the project's junction traffic (said in the description).
    """
    entry = gym.registry[env_id].entry_point
    traffic = "the project's give-way traffic" if yielding_traffic else "stock traffic"
    return ScenarioSpec(
        id=env_id,
        group=stock_group(env_id),
        description=f"highway-env's own {env_id}, {traffic}",
        time_limit_s=float(time_limit_s),
        entry_point=str(entry),
        priority_traffic=priority_traffic,
    )


def junction_zone(env_id: str, route: Route) -> tuple[float, float] | None:
    """Return the route's stretch across an intersection's box, or None.

    highway-env's intersections name the box's inner nodes ``ir<k>`` (entries) and ``il<k>``
    (exits), as the project's junctions do: the conflict zone is the route's lane from an
    entry to an exit, where it crosses or joins the other approaches' lanes. Other families
    have no zone (their priority rules are not lane priorities across a box).
    """
    if family(env_id) not in JUNCTION_FAMILIES:
        return None
    lanes = route.lane_indices
    for k, index in enumerate(lanes):
        if index[0].startswith("ir") and index[1].startswith("il"):
            end = route.s_of_lane(lanes[k + 1], 0.0) if k + 1 < len(lanes) else route.length
            return float(route.s_of_lane(index, 0.0)), float(end)
    return None


class StockEgo(EgoVehicle):
    """The project's ego, recording the destination an environment plans for it.

    Two stock rewards (two-way, u-turn) read the discrete speed index and the target lane of
    highway-env's ``MDPVehicle``; they are given here as the index of the nearest of its
    default target speeds and the current lane, which is what an ``MDPVehicle`` driving this
    way would report.
    """

    planned_destination: str | None = None
    route: list | None = None
    target_speeds = MDPVehicle.DEFAULT_TARGET_SPEEDS
    index_to_speed = MDPVehicle.index_to_speed
    speed_to_index = MDPVehicle.speed_to_index

    def plan_route_to(self, destination: str) -> StockEgo:
        """Record ``destination``, and plan highway-env's lane route to it as its own ego does.

        The harness's route is built by the adapter (:func:`route_for`); ``route`` is the one
        highway-env's observations and regulation read for a controlled vehicle.
        """
        self.planned_destination = destination
        path = self.road.network.shortest_path(self.lane_index[1], destination)
        ahead = [(a, b, None) for a, b in zip(path[:-1], path[1:], strict=True)]
        self.route = [self.lane_index, *ahead]
        return self

    @property
    def target_lane_index(self):
        """Return the lane the ego is on (a stock reward reads an MDP ego's target lane)."""
        return self.lane_index

    @property
    def speed_index(self) -> int:
        """Return the index of the default target speed nearest to the speed."""
        return int(self.speed_to_index(self.speed))


class StockContinuousAction(ContinuousAction):
    """highway-env's continuous action, creating the project's ego (:class:`StockEgo`)."""

    @property
    def vehicle_class(self):
        """Return the ego class the environment instantiates."""
        return StockEgo


class StockAdapter:
    """Mixed in front of a highway-env environment class by :func:`stock_class`."""

    STOCK_ID: ClassVar[str] = ""

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self.route: Route | None = None
        self.termination: str | None = None
        self.conflict_zone_s: tuple[float, float] | None = None
        self.scenario_spec: ScenarioSpec | None = None
        self.env_return = 0.0
        self._stepping = False  # inside ``step`` (the spawn clock runs only there)
        super().__init__(config=config, render_mode=render_mode)

    # ------------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict:
        """Return the environment's defaults, plus the adapter's keys.

        ``arrival_runout_s`` is 0 on every stock environment; ``speed_limit`` (None) only
        where the road takes one (:data:`SPEED_LIMIT_FAMILIES`); ``spawn_period_s`` (1 s) only
        where the environment spawns traffic as it steps (:data:`SPAWNING_FAMILIES`);
        ``yielding_traffic`` (True) where the project's junction traffic can replace
        highway-env's (:data:`YIELDING_FAMILIES`).
        """
        config = super().default_config()
        if cls.STOCK_ID:
            config["arrival_runout_s"] = 0.0
        if cls.STOCK_ID and family(cls.STOCK_ID) in SPEED_LIMIT_FAMILIES:
            config["speed_limit"] = None
        if cls.STOCK_ID and family(cls.STOCK_ID) in SPAWNING_FAMILIES:
            config["spawn_period_s"] = STOCK_SPAWN_PERIOD_S
        if cls.STOCK_ID and family(cls.STOCK_ID) in YIELDING_FAMILIES:
            config["yielding_traffic"] = True
        return config

    def configure(self, config: dict | None) -> None:
        """Update the configuration, rejecting unknown keys and invalid frequencies."""
        if config:
            reject_unknown_keys(self.STOCK_ID, config, {*self.config, "time_limit_s"})
        super().configure(config)
        validate_harness_config(self.STOCK_ID, self.config)
        check_config_number(
            self.STOCK_ID,
            "arrival_runout_s",
            self.config.get("arrival_runout_s", 0.0),
            allow_zero=True,
        )
        if self.config.get("speed_limit") is not None:
            check_config_number(
                self.STOCK_ID, "speed_limit", self.config["speed_limit"], allow_zero=False
            )
        if not isinstance(self.config.get("yielding_traffic", False), bool):
            raise ValueError(
                f"yielding_traffic must be true or false for {self.STOCK_ID}, "
                f"got {self.config['yielding_traffic']!r}"
            )
        if "spawn_period_s" in self.config:
            check_config_number(
                self.STOCK_ID, "spawn_period_s", self.config["spawn_period_s"], allow_zero=False
            )

    def define_spaces(self) -> None:
        """Create the spaces; the continuous action creates the project's ego."""
        super().define_spaces()
        action = {k: v for k, v in self.config["action"].items() if k != "type"}
        self.action_type = StockContinuousAction(self, **action)
        self.action_space = self.action_type.space()

    @property
    def ego(self):
        """Return the controlled vehicle."""
        return self.vehicle

    @property
    def time_limit_s(self) -> float:
        """Return the episode's time limit [s]: the environment's ``duration`` (or 40 s)."""
        limit = self.config.get("time_limit_s") or self.config.get("duration")
        return float(limit) if limit else DEFAULT_TIME_LIMIT_S

    # ------------------------------------------------------------------ reset and step
    def _create_road(self) -> None:
        super()._create_road()
        limit = self.config.get("speed_limit")
        if limit is not None:
            for ends in self.road.network.graph.values():
                for lanes in ends.values():
                    for lane in lanes:
                        lane.speed_limit = float(limit)

    def _make_road(self) -> None:
        super()._make_road()
        if self.config.get("yielding_traffic"):
            # the junction traffic gives way on its own: highway-env's road rule is off
            self.road = with_connected_lanes(
                self.road, connected=bool(self.road.neighbour_vehicles_connected_lanes)
            )
            self.road.regulated = False

    def _reset(self) -> None:
        if family(self.STOCK_ID) in CLASS_MUTATING_FAMILIES:
            if not hasattr(self, "_stock_traffic"):  # the configured class, before any reset
                self._stock_traffic = self.config["other_vehicles_type"]
            yielding = self.config.get("yielding_traffic")
            traffic = JUNCTION_TRAFFIC if yielding else self._stock_traffic
            self.config["other_vehicles_type"] = private_traffic_class(traffic)
        super()._reset()
        self.route = route_for(self, self.STOCK_ID, self.time_limit_s)
        if self.config.get("yielding_traffic"):
            self.vehicle.path = lane_path(self.road.network, self.route.lane_indices)
        self.conflict_zone_s = junction_zone(self.STOCK_ID, self.route)
        self.scenario_spec = stock_spec(
            self.STOCK_ID,
            self.time_limit_s,
            priority_traffic=self.conflict_zone_s is not None,
            yielding_traffic=bool(self.config.get("yielding_traffic")),
        )
        self.termination = None
        self.env_return = 0.0
        self._arrived_at: float | None = None
        self._next_spawn_s = float(self.config.get("spawn_period_s") or 0.0)

    def _spawn_vehicle(self, *args, **kwargs):
        # inside ``step``, the environment's spawn attempt runs once per ``spawn_period_s``
        # (its set-up's spawns, outside ``step``, are its own)
        if self._stepping:
            if self.time < self._next_spawn_s - 1e-9:
                return None
            self._next_spawn_s += float(self.config["spawn_period_s"])
        return super()._spawn_vehicle(*args, **kwargs)

    def _rewards(self, action):
        if family(self.STOCK_ID) in ACTION_TESTING_REWARDS and isinstance(action, np.ndarray):
            action = None  # their ``action in [0, 2]`` raises for a continuous action
        return super()._rewards(action)

    def _reward(self, action) -> float:
        try:
            return super()._reward(action)
        except ZeroDivisionError:
            # two-way's lane reward divides by the side lanes minus one: 0 on a one-lane road
            return 0.0

    def _is_truncated(self) -> bool:
        return bool(super()._is_truncated()) or self.time >= self.time_limit_s - 1e-9

    def step(self, action):
        """Step the environment, clip traffic speeds at zero, and say why an episode ends."""
        self._stepping = True
        try:
            obs, reward, terminated, truncated, info = super().step(action)
        finally:
            self._stepping = False
        for vehicle in self.road.vehicles:
            if vehicle is not self.vehicle and vehicle.speed < 0.0:
                vehicle.speed = 0.0
        self.env_return += float(reward)
        self.termination = self._termination(bool(terminated), bool(truncated))
        if self.termination == "arrived" and self._in_runout():
            self.termination, terminated, truncated = None, False, False
        if self.termination in ("arrived", "crashed"):
            terminated = True
        info = dict(info)
        info.update(
            termination=self.termination,
            env_reward=float(reward),
            env_return=self.env_return,
            route_s=float(self.route.project(self.vehicle.position)[0]),
        )
        return obs, reward, terminated, truncated, info

    def _in_runout(self) -> bool:
        """Record the first arrival; whether the episode is still inside its run-out."""
        if self._arrived_at is None:
            self._arrived_at = float(self.time)
        runout = float(self.config.get("arrival_runout_s") or 0.0)
        return self.time < self._arrived_at + runout - 1e-9

    def _termination(self, terminated: bool, truncated: bool) -> str | None:
        ego = self.vehicle
        if self._arrived_at is not None:
            return "crashed" if ego.crashed else "arrived"
        if ego.crashed:
            return "crashed"
        corridor = getattr(self.route, "corridor", False)
        if not corridor:
            s, lateral = self.route.project(ego.position)
            if s >= self.route.goal_s and abs(lateral) <= self.route.goal_lateral_tolerance:
                return "arrived"
        if truncated:
            return "arrived" if corridor else "timeout"
        if terminated:
            return "arrived" if getattr(self.route, "arrive_when_ended", False) else "ended"
        return None


CLASS_MUTATING_FAMILIES = frozenset({"intersection"})
"""Stock families whose vehicle set-up assigns the traffic class's attributes."""


def private_traffic_class(path: str) -> str:
    """Return the path of a private subclass of the vehicle class at ``path`` (made once).

    It has the same ``__name__`` (infractions name the class) and adds nothing; an
    environment that assigns attributes on its traffic class then changes this subclass, not
    the class that every other environment's traffic uses. A path already private is returned
    as it is.
    """
    module_name, _, class_name = path.rpartition(".")
    if module_name == __name__ and class_name.startswith("_Private_"):
        return path
    private = "_Private_" + path.replace(".", "_")
    if private not in globals():
        base = utils.class_from_path(path)
        cls = type(base.__name__, (base,), {"__module__": __name__, "__qualname__": private})
        globals()[private] = cls
    return f"{__name__}.{private}"


def stock_class(env_id: str) -> type:
    """Return the adapted environment class of ``env_id`` (built once per id)."""
    check_supported(env_id)
    if env_id not in _CLASSES:
        entry = gym.registry[env_id].entry_point
        module_name, class_name = str(entry).split(":")
        module = __import__(module_name, fromlist=[class_name])
        base = getattr(module, class_name)
        _CLASSES[env_id] = type(f"Stock{base.__name__}", (StockAdapter, base), {"STOCK_ID": env_id})
    return _CLASSES[env_id]


_CLASSES: dict[str, type] = {}


def config_keys(env_id: str) -> set[str]:
    """Return the config keys of ``env_id`` (its defaults, and ``time_limit_s``)."""
    return set(stock_class(env_id).default_config()) | {"time_limit_s"}


def config_for(env_id: str, config: dict) -> dict:
    """Return the keys of ``config`` that ``env_id`` has (the run's keys, applied where known)."""
    known = config_keys(env_id)
    return {key: value for key, value in config.items() if key in known}


def check_config_keys(env_ids: list[str], config: dict) -> None:
    """Raise a ``ValueError`` naming a key of ``config`` that none of ``env_ids`` has.

    A key is applied to every stock environment of a run that has it, so it must exist in
    at least one of them.
    """
    known: set[str] = set()
    for env_id in env_ids:
        known |= config_keys(env_id)
    unknown = sorted(set(config) - known)
    if unknown:
        names = ", ".join(env_ids)
        raise ValueError(
            f"no stock environment of the run ({names}) has config key {unknown[0]!r}; "
            f"their keys: {', '.join(sorted(known))}"
        )


def make_stock_env(
    env_id: str,
    render_mode: str | None = None,
    simulation_frequency: int = 10,
    **config_overrides: object,
):
    """Build highway-env's ``env_id`` for the harness (:class:`StockAdapter`).

    Parameters
    ----------
    env_id : str
        A registered highway-env id (``"highway-v0"``, ``"roundabout-v0"``, ...).
    render_mode : {None, "rgb_array", "human"}
    simulation_frequency : int
        Simulation steps per second, a whole multiple of the 10 Hz policy.
    **config_overrides
        Environment config keys (``lanes_count``, ``vehicles_density``, ``duration``, ...);
        ``time_limit_s`` overrides the time limit. Unknown keys raise ``ValueError``.

    Returns
    -------
    gymnasium.Env
        The environment, time-limit wrapped as gymnasium does; ``env.unwrapped`` has
        ``route``, ``scenario_spec``, ``ego`` and ``conflict_zone_s`` (None).

    Raises
    ------
    ValueError
        For an unsupported environment (naming it and why), unknown config keys, an action
        type other than continuous, or frequencies whose ratio is not whole.
    """
    cls = stock_class(env_id)
    config = {
        "action": dict(ACTION_CONFIG),
        "policy_frequency": POLICY_FREQUENCY,
        "simulation_frequency": simulation_frequency,
        **config_overrides,
    }
    env = cls(config=config, render_mode=render_mode)
    return gym.wrappers.OrderEnforcing(env)


# ---------------------------------------------------------------------- routes
def _connected_lane(network, road: tuple[str, str], previous_end: np.ndarray | None) -> int:
    """Return the lane of ``road`` starting nearest to ``previous_end`` (0 without one)."""
    lanes = network.graph[road[0]][road[1]]
    if previous_end is None or len(lanes) == 1:
        return 0
    starts = [np.linalg.norm(lane.position(0.0, 0.0) - previous_end) for lane in lanes]
    return int(np.argmin(starts))


def _path_lanes(network, first: LaneIndex, nodes: list[str]) -> list[LaneIndex]:
    lanes = [first]
    end = network.get_lane(first).position(network.get_lane(first).length, 0.0)
    for a, b in zip(nodes[:-1], nodes[1:], strict=True):
        index = (a, b, _connected_lane(network, (a, b), end))
        lanes.append(index)
        lane = network.get_lane(index)
        end = lane.position(lane.length, 0.0)
    return lanes


def corridor_route(env, length: float) -> Route:
    """Return the road ahead of the ego along its lane (``next_lane``) for ``length`` metres.

    The route is marked ``corridor``: reaching the time limit without a crash is arrival.
    """
    network = env.road.network
    index = tuple(env.vehicle.lane_index)
    lanes = [index]
    lane = network.get_lane(index)
    start = float(lane.local_coordinates(env.vehicle.position)[0])
    total = lane.length - start
    while total < length and len(lanes) < 200:
        nxt = network.next_lane(lanes[-1], position=lane.position(lane.length, 0.0))
        if nxt is None or tuple(nxt) == tuple(lanes[-1]):
            break
        lanes.append(tuple(nxt))
        lane = network.get_lane(nxt)
        total += lane.length
    route = Route(network, lanes)
    route.corridor = True
    return route


def route_for(env, env_id: str, time_limit_s: float) -> Route:
    """Return the ego's route in a highway-env environment (see the module docstring).

    Parameters
    ----------
    env : highway_env.envs.common.abstract.AbstractEnv
        The unwrapped environment, after its reset.
    env_id : str
        Its registered id (which family of road it is).
    time_limit_s : float
        The episode's time limit [s] (a corridor covers the road the ego can drive in it).
    """
    network = env.road.network
    ego = env.vehicle
    first = tuple(ego.lane_index)
    destination = getattr(ego, "planned_destination", None)
    name = family(env_id)
    if name == "exit":
        count = env.config["lanes_count"]
        lanes = [first, ("0", "1", count - 1), ("1", "2", count), ("2", "exit", 0)]
        lanes = [lane for k, lane in enumerate(lanes) if k == 0 or lane != lanes[k - 1]]
        return Route(network, lanes)
    if destination is not None and destination != first[1]:
        nodes = network.shortest_path(first[1], destination)
        if len(nodes) >= 2:
            lanes = _path_lanes(network, first, nodes)
            route = Route(network, lanes)
            last = network.get_lane(lanes[-1])
            goal = route.s_of_lane(lanes[-1], min(25.0, last.length))
            return Route(network, lanes, goal_s=min(goal, route.length))
    if name == "merge":
        # the environment ends the episode once the ego has passed the ramp: that is arrival
        route = corridor_route(env, 600.0)
        route.corridor = False
        route.arrive_when_ended = True
        return route
    speed = max(float(ego.speed), float(getattr(ego.lane, "speed_limit", 0.0) or 0.0), 10.0)
    driven_s = time_limit_s + float(env.config.get("arrival_runout_s") or 0.0)
    return corridor_route(env, 1.2 * speed * driven_s + 50.0)
