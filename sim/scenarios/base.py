"""The common base of every scenario: ego, route, termination, time limit, rendering.

``ScenarioEnv`` is mixed in front of a highway-env environment class (or used alone) and
replaces its reward, termination, truncation, info and stepping, which also removes the
defects of the stock environments listed in DESIGN section 3:

- rewards never inspect the action, so ``ContinuousAction`` works for merge and roundabout
  (their stock rewards evaluate ``action in [0, 2]``, which raises for an array);
- every scenario has its own time limit, counted in simulated time from the step counter;
- arrival is judged against the scenario's route and goal, not against "any exit";
- frames render under ``SDL_VIDEODRIVER=dummy`` (highway-env's viewer draws nothing there);
- per-simulation-step hooks (``_on_simulation_step``) carry spawning and scripted events, so
  they do not depend on the policy frequency.

Termination: ``"crashed"`` (the ego collided), ``"arrived"`` (route arc length >= goal and the
ego within the goal's lateral tolerance), ``"offroad"`` (the ego was off its closest lane for
``offroad_duration_s`` in a row; ``None`` disables it). Truncation: ``"timeout"`` when the
simulated time reaches ``time_limit_s``. The reason is in ``info["termination"]`` (``None``
while the episode runs).

``arrival_runout_s`` (0 by default) keeps an arrived episode running that long past the goal
before it ends as ``"arrived"`` (a crash or leaving the road in the run-out still ends it, the
time limit no longer does). Data collection uses it: a sample needs 3 s of logged future, so
without a run-out the last 3 s before every goal (the roundabout's exit turn) never become
training samples.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType, observation_factory
from highway_env.vehicle.kinematics import Vehicle

from sim.route import LaneIndex, Route
from sim.scenarios.registry import SCENARIOS
from sim.scenarios.roads import with_connected_lanes
from sim.scenarios.spec import ScenarioSpec
from sim.scenarios.vehicles import EgoVehicle

TERMINAL_REASONS: tuple[str, ...] = ("crashed", "arrived", "offroad")
"""Values of ``info["termination"]`` that end an episode with ``terminated=True``."""

TRUNCATION_REASON = "timeout"
"""Value of ``info["termination"]`` when the time limit truncates an episode."""


def validate_frequencies(simulation_frequency: object, policy_frequency: object) -> None:
    """Check that the simulation frequency is a whole multiple of the policy frequency.

    Raises
    ------
    ValueError
        Naming both values, when either is not a positive integer or the ratio is not whole.
    """
    values = {"simulation_frequency": simulation_frequency, "policy_frequency": policy_frequency}
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise ValueError(
                f"{name} must be a positive integer, got simulation_frequency="
                f"{simulation_frequency!r}, policy_frequency={policy_frequency!r}"
            )
    if simulation_frequency % policy_frequency != 0:
        raise ValueError(
            f"simulation_frequency ({simulation_frequency} Hz) must be a whole multiple of "
            f"policy_frequency ({policy_frequency} Hz)"
        )


def check_config_number(env_id: str, name: str, value: object, *, allow_zero: bool) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is a finite number above 0.

    ``allow_zero`` admits 0 as well; a bool is not a number here.
    """
    ok = (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and (value >= 0 if allow_zero else value > 0)
    )
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound} for {env_id}, got {value!r}")


def reject_unknown_keys(env_id: str, config: dict, known) -> None:
    """Raise ``ValueError`` naming the keys of ``config`` not in ``known`` (and the valid ones)."""
    unknown = sorted(set(config) - set(known))
    if unknown:
        raise ValueError(f"unknown config keys {unknown} for {env_id}; valid keys: {sorted(known)}")


def validate_harness_config(env_id: str, config: dict) -> None:
    """Check the frequencies (:func:`validate_frequencies`) and the continuous action.

    Raises
    ------
    ValueError
        Naming the offending values.
    """
    validate_frequencies(config["simulation_frequency"], config["policy_frequency"])
    if config["action"].get("type") != "ContinuousAction":
        raise ValueError(
            f"the harness drives a continuous ego; action type must be 'ContinuousAction' for "
            f"{env_id}, got {config['action'].get('type')!r}"
        )


class EgoRouteObservation(ObservationType):
    """A cheap observation: ``[x, y, heading, speed, route_s, route_lateral]`` of the ego.

    World frame, float32. Planners build their own scene tokens from the road state; this keeps
    the env's own observation from costing as much as the simulation (highway-env's Kinematics
    observation is pandas-based, 3.5-9 ms a call). Any highway-env observation can be chosen
    instead through the ``observation`` config key.
    """

    def __init__(self, env: ScenarioEnv, **kwargs: object) -> None:
        super().__init__(env)

    def space(self) -> spaces.Box:
        """Return the unbounded float32 box of shape (6,)."""
        return spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        """Return the ego's pose, speed and route coordinates."""
        env = self.env
        ego = env.vehicle
        return np.array(
            [*ego.position, ego.heading, ego.speed, env.route_s, env.route_lateral],
            dtype=np.float32,
        )


class ScenarioEnv(AbstractEnv):
    """Base of the scenario environments; put it first among the bases.

    Subclasses set ``SCENARIO_ID`` and implement ``_make_road`` (or inherit it from a
    highway-env environment), ``_make_route`` and ``_make_vehicles`` (which calls
    :meth:`_add_ego`). Optional hooks: ``_configure_road`` (after the road is built) and
    ``_on_simulation_step`` (after every simulation step).

    Attributes
    ----------
    scenario_spec : ScenarioSpec
        The registered description of the scenario.
    route : Route
        The ego's route, rebuilt at every reset.
    ego : Vehicle
        The controlled vehicle.
    route_s, route_lateral : float
        The ego's projection on the route after the last reset or step.
    termination : str or None
        Why the episode ended, see the module docstring.
    conflict_zone_s : (float, float) or None
        Stretch of route arc length where the ego crosses priority traffic.
    """

    SCENARIO_ID: ClassVar[str] = ""

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        if self.SCENARIO_ID not in SCENARIOS:
            raise TypeError(f"{type(self).__name__} has no registered SCENARIO_ID")
        self.scenario_spec: ScenarioSpec = SCENARIOS[self.SCENARIO_ID]
        self.route: Route | None = None
        self.route_s = 0.0
        self.route_lateral = 0.0
        self.termination: str | None = None
        self.conflict_zone_s: tuple[float, float] | None = None
        self._arrived_at: float | None = None
        self._previous_route_s = 0.0
        self.start_route_s = 0.0
        self._offroad_time = 0.0
        super().__init__(config=config, render_mode=render_mode)

    # ------------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict:
        """Return the defaults: continuous ego, 10 Hz policy and simulation, the time limit."""
        config = super().default_config()
        spec = SCENARIOS.get(cls.SCENARIO_ID)
        config.update(
            {
                "observation": {"type": "EgoRoute"},
                "action": {
                    "type": "ContinuousAction",
                    "acceleration_range": [-5.0, 5.0],
                    "steering_range": [-math.pi / 4, math.pi / 4],
                    "longitudinal": True,
                    "lateral": True,
                    "dynamical": False,
                    "clip": True,
                },
                "simulation_frequency": 10,
                "policy_frequency": 10,
                "neighbour_vehicles_connected_lanes": True,
                "time_limit_s": spec.time_limit_s if spec else 20.0,
                "offroad_duration_s": 1.0,
                "arrival_runout_s": 0.0,
                "collision_reward": -1.0,
                "real_time_rendering": False,
            }
        )
        return config

    def configure(self, config: dict | None) -> None:
        """Update the configuration, rejecting unknown keys and invalid frequencies."""
        if config:
            reject_unknown_keys(self.SCENARIO_ID, config, self.config)
        super().configure(config)
        validate_harness_config(self.SCENARIO_ID, self.config)
        limit = self.config["time_limit_s"]
        if not (isinstance(limit, (int, float)) and math.isfinite(limit) and limit > 0):
            raise ValueError(f"time_limit_s must be a positive number, got {limit!r}")
        check_config_number(
            self.SCENARIO_ID, "arrival_runout_s", self.config["arrival_runout_s"], allow_zero=True
        )

    def define_spaces(self) -> None:
        """Create the observation and action types from the config."""
        observation = self.config["observation"]
        if observation.get("type") == "EgoRoute":
            self.observation_type = EgoRouteObservation(self, **observation)
        else:
            self.observation_type = observation_factory(self, observation)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # ------------------------------------------------------------------ scene
    @property
    def ego(self) -> Vehicle:
        """The controlled vehicle."""
        return self.vehicle

    @property
    def sim_time(self) -> float:
        """Simulated time since the reset [s], exact from the simulation step counter."""
        return self.steps / self.config["simulation_frequency"]

    def _reset(self) -> None:
        self._arrived_at = None
        self._make_road()
        self._configure_road()
        self.road = with_connected_lanes(
            self.road, self.config["neighbour_vehicles_connected_lanes"]
        )
        self.route = self._make_route()
        self.controlled_vehicles = []
        self._make_vehicles()
        if not self.controlled_vehicles:
            raise RuntimeError(f"{type(self).__name__}._make_vehicles did not add the ego")
        self.termination = None
        self._offroad_time = 0.0
        self._update_route_state()
        self._previous_route_s = self.route_s
        self.start_route_s = self.route_s
        if self.route.goal_s <= self.start_route_s:
            raise RuntimeError(
                f"{type(self).__name__}: the ego starts at s = {self.start_route_s:.1f} m, at or "
                f"past the goal (goal_s = {self.route.goal_s:.1f} m)"
            )

    def _configure_road(self) -> None:
        """Adjust the road after it is built (speed limits, priorities); nothing by default."""

    def _make_route(self) -> Route:
        raise NotImplementedError

    def _make_vehicles(self) -> None:
        raise NotImplementedError

    def _add_ego(self, lane_index: LaneIndex, longitudinal: float, speed: float) -> EgoVehicle:
        """Place the ego on a lane, at its centre and heading, and register it as controlled."""
        lane = self.road.network.get_lane(lane_index)
        ego = EgoVehicle(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed
        )
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        return ego

    def _on_simulation_step(self, dt: float) -> None:
        """Run after every simulation step (spawning, scripted events); nothing by default."""

    # ------------------------------------------------------------------ stepping
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply the action for one policy period and return the gymnasium 5-tuple."""
        if self.road is None or self.vehicle is None:
            raise RuntimeError("call reset() before step()")
        self._simulate(action)
        self.time = self.sim_time
        self._previous_route_s = self.route_s
        self._update_route_state()
        obs = self.observation_type.observe()
        reward = self._reward(action)
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        info = self._info(obs, action)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def _simulate(self, action: np.ndarray | None = None) -> None:
        frames = self.config["simulation_frequency"] // self.config["policy_frequency"]
        dt = 1.0 / self.config["simulation_frequency"]
        for frame in range(frames):
            if action is not None and not self.config["manual_control"] and frame == 0:
                self.action_type.act(action)
            self.road.act()
            self.road.step(dt)
            self.steps += 1
            self._on_simulation_step(dt)
            if frame < frames - 1:
                self._automatic_rendering()
        self.enable_auto_render = False

    def _update_route_state(self) -> None:
        ego = self.vehicle
        s, lateral = self.route.project(ego.position)
        self.route_s, self.route_lateral = float(s), float(lateral)
        if ego.on_road:
            self._offroad_time = 0.0
        else:
            self._offroad_time += 1.0 / self.config["policy_frequency"]
        limit_offroad = self.config["offroad_duration_s"]
        if self._arrived_at is None and self._goal_reached(self.route_s, self.route_lateral):
            self._arrived_at = self.sim_time
        if ego.crashed:
            self.termination = "crashed"
        elif self._arrived_at is not None and (
            self.sim_time >= self._arrived_at + self.config["arrival_runout_s"] - 1e-9
        ):
            self.termination = "arrived"
        elif limit_offroad is not None and self._offroad_time >= limit_offroad - 1e-9:
            self.termination = "offroad"
        elif self._arrived_at is None and self.sim_time >= self.config["time_limit_s"] - 1e-9:
            self.termination = TRUNCATION_REASON
        else:
            self.termination = None

    def has_arrived(
        self, vehicle: Vehicle | None = None, exit_distance: float | None = None
    ) -> bool:
        """Whether a vehicle has reached the route's goal.

        Parameters
        ----------
        vehicle : Vehicle, optional
            Defaults to the ego.
        exit_distance : float, optional
            Ignored; accepted for compatibility with ``IntersectionEnv.has_arrived``.

        Returns
        -------
        bool
            ``s >= goal_s`` and ``|lateral| <= goal_lateral_tolerance`` on the route.
        """
        vehicle = vehicle or self.vehicle
        s, lateral = self.route.project(vehicle.position)
        return self._goal_reached(float(s), float(lateral))

    def _goal_reached(self, s: float, lateral: float) -> bool:
        return s >= self.route.goal_s and abs(lateral) <= self.route.goal_lateral_tolerance

    # ------------------------------------------------------------------ reward, info
    def _rewards(self, action: np.ndarray | None) -> dict[str, float]:
        return {
            "progress": (self.route_s - self._previous_route_s) / self._route_span,
            "collision": float(self.vehicle.crashed),
            "arrived": float(self.termination == "arrived"),
        }

    @property
    def _route_span(self) -> float:
        """Route length from the ego's start to the goal [m]."""
        return self.route.goal_s - self.start_route_s

    def _reward(self, action: np.ndarray | None) -> float:
        """Route progress as a fraction of the goal distance, plus the collision penalty."""
        rewards = self._rewards(action)
        return float(rewards["progress"] + self.config["collision_reward"] * rewards["collision"])

    def _is_terminated(self) -> bool:
        return self.termination in TERMINAL_REASONS

    def _is_truncated(self) -> bool:
        return self.termination == TRUNCATION_REASON

    def _info(self, obs: np.ndarray, action: np.ndarray | None = None) -> dict:
        return {
            "scenario": self.SCENARIO_ID,
            "time": self.sim_time,
            "speed": float(self.vehicle.speed),
            "crashed": bool(self.vehicle.crashed),
            "action": action,
            "rewards": self._rewards(action),
            "termination": self.termination,
            "route_s": self.route_s,
            "route_lateral": self.route_lateral,
            "route_completion": float(
                np.clip((self.route_s - self.start_route_s) / self._route_span, 0.0, 1.0)
            ),
        }

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray | None:
        """Render a frame; ``rgb_array`` frames are drawn even under ``SDL_VIDEODRIVER=dummy``."""
        if self.render_mode is not None and self.viewer is None:
            self.viewer = EnvViewer(self)
            # highway-env disables all drawing when SDL_VIDEODRIVER is "dummy", which gives
            # black frames; surfaces draw fine with that driver, so drawing is re-enabled.
            self.viewer.enabled = True
        return super().render()
