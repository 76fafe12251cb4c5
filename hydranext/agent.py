"""A drop-in agent for your own highway-env loop: any named policy behind ``act(env)``.

.. code-block:: python

    import gymnasium as gym
    from hydranext import Agent

    env = gym.make("highway-v0", config=Agent.env_config())    # ContinuousAction at 10 Hz
    agent = Agent.load("hydranext")                             # any named policy; checkpoint=...
    obs, info = env.reset(seed=0)
    agent.reset(env)
    while True:
        obs, reward, terminated, truncated, info = env.step(agent.act(env))
        if terminated or truncated:
            break

:meth:`Agent.reset` checks that the environment can be driven (a continuous action of the
project's ranges, a simulation frequency that is a whole multiple of 10 Hz, at 10 Hz) and
raises a ``ValueError`` naming the config key and the value to set otherwise; it changes
nothing in the environment's behaviour. It builds the ego's route as the harness does
(:func:`sim.scenarios.stock.route_for`: the destination highway-env plans, the exit, or the
road ahead) and attaches what the privileged policies read (``route``, ``ego``,
``conflict_zone_s``: an intersection's box, :func:`sim.scenarios.stock.junction_zone`) to
the unwrapped environment. Each :meth:`Agent.act` observes the road
with the project's observation builder, asks the policy and returns the action array.

highway-env's traffic reads ``target_speed`` of the ego when it judges a lane change next to
it; a plain ``Vehicle`` ego has none, so no car merges in front of it. The harness's own
stock environments (``sim.scenarios.make_env("highway-v0")``, ``hydranext eval --scenarios
highway-v0``) use the project's ego, which has one.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dynamics import ActuationMap, VehicleParams
from planner.registry import make_policy
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext, Policy, PolicyOutput
from sim.scenarios.base import validate_frequencies
from sim.scenarios.stock import ACTION_CONFIG, POLICY_FREQUENCY, junction_zone, route_for
from sim.scenarios.stock_ids import DEFAULT_TIME_LIMIT_S


class Agent:
    """A named policy of the project driving a highway-env environment.

    Parameters
    ----------
    policy : Policy
        The policy (see :meth:`load`).

    Attributes
    ----------
    last_step : object or None
        What the last :meth:`act` planned: the learned policies' step record (the refinement's
        matching and ensemble, which :func:`sim.visual.draw_refinement` draws), else the
        policy's output.
    """

    def __init__(self, policy: Policy) -> None:
        if not isinstance(policy, Policy):
            raise ValueError(f"policy must be a sim.policy.Policy, got {policy!r}")
        self.policy = policy
        self.last_step: Any = None
        self._env = None
        self._builder: ObservationBuilder | None = None
        self._context: EpisodeContext | None = None
        self._actuation = ActuationMap(VehicleParams.highway_env())
        self._step = 0

    @staticmethod
    def env_config() -> dict:
        """Return the environment config keys the agent needs (merge them into yours)."""
        return {
            "action": dict(ACTION_CONFIG),
            "policy_frequency": POLICY_FREQUENCY,
            "simulation_frequency": POLICY_FREQUENCY,
        }

    @classmethod
    def load(cls, name: str = "hydranext", checkpoint: str | None = None) -> Agent:
        """Build the agent of a named policy (``planner.registry``; variants included).

        Parameters
        ----------
        name : str
            ``"hydranext"``, ``"expert"``, ``"idm"``, ``"traj+pid"``, ``"hydranext@tau=3"``, ...
        checkpoint : path, optional
            The learned policies' checkpoint (the shipped one by default).
        """
        return cls(make_policy(name, checkpoint))

    def reset(self, env, seed: int = 0) -> None:
        """Start an episode on ``env`` (wrapped or not), just after ``env.reset``.

        Parameters
        ----------
        env : gymnasium.Env
            A highway-env environment configured with :meth:`env_config`.
        seed : int
            Seeds the policy's own sampling (the diffusion proposals).

        Raises
        ------
        ValueError
            Naming the config key and the value to set, when the environment's action or
            frequencies are not the ones the agent drives with; or when it is not a
            highway-env environment that has been reset.
        """
        core = env.unwrapped
        config = getattr(core, "config", None)
        if config is None or getattr(core, "road", None) is None:
            raise ValueError("agent.reset(env) needs a highway-env environment after env.reset()")
        check_env_config(config)
        env_id = getattr(getattr(core, "spec", None), "id", None) or type(core).__name__
        limit = float(config.get("duration") or DEFAULT_TIME_LIMIT_S)
        route = getattr(core, "route", None)
        if route is None or not hasattr(route, "project"):
            route = route_for(core, env_id, limit)
            core.route = route
        if not hasattr(core, "ego"):
            core.ego = core.vehicle  # the privileged policies read env.ego
        if not hasattr(core, "conflict_zone_s"):
            core.conflict_zone_s = junction_zone(env_id, route)
        self._env = core
        self._builder = ObservationBuilder()
        self._context = EpisodeContext(env_id, route, 1.0 / POLICY_FREQUENCY, int(seed), env=core)
        self.policy.reset(self._context)
        self.last_step = None
        self._step = 0

    def act(self, env) -> np.ndarray:
        """Return the action for the current step, in ``env.action_space``.

        Raises
        ------
        RuntimeError
            If :meth:`reset` was not called on this environment.
        """
        core = env.unwrapped
        if self._env is None or core is not self._env:
            raise RuntimeError("call agent.reset(env) after env.reset() before agent.act(env)")
        ego = core.vehicle
        observation = self._builder.build(
            core.road, ego, self._context.route, time=self._step / POLICY_FREQUENCY
        )
        out: PolicyOutput = self.policy.act(observation, self._context)
        self.last_step = getattr(self.policy, "last", None) or out
        speed = float(ego.speed)
        if out.control is not None:
            accel, wheel = self._actuation.to_physical(out.control.as_array(), speed)
        else:
            accel, wheel = float(out.accel), float(out.wheel_angle)
        self._step += 1
        return np.asarray(self._actuation.to_env_action(accel, wheel), dtype=np.float32)


def check_env_config(config: dict) -> None:
    """Raise a ``ValueError`` naming the key and value to set unless the agent can drive it."""
    action = config.get("action", {})
    if action.get("type") != "ContinuousAction":
        raise ValueError(
            f"config['action']['type'] is {action.get('type')!r}; set it to 'ContinuousAction' "
            "(Agent.env_config() has every key)"
        )
    for key in ("longitudinal", "lateral"):
        if not action.get(key, True):
            raise ValueError(f"config['action']['{key}'] is False; set it to True")
    if action.get("dynamical", False):
        raise ValueError("config['action']['dynamical'] is True; set it to False")
    for key, wanted in (
        ("acceleration_range", ACTION_CONFIG["acceleration_range"]),
        ("steering_range", ACTION_CONFIG["steering_range"]),
    ):
        found = action.get(key)
        if found is None or not np.allclose(found, wanted):
            raise ValueError(
                f"config['action']['{key}'] is {found!r}; set it to "
                f"[{wanted[0]:.6g}, {wanted[1]:.6g}] (the actuation map's range)"
            )
    if config.get("policy_frequency") != POLICY_FREQUENCY:
        raise ValueError(
            f"config['policy_frequency'] is {config.get('policy_frequency')!r}; set it to "
            f"{POLICY_FREQUENCY}"
        )
    try:
        validate_frequencies(config.get("simulation_frequency"), config.get("policy_frequency"))
    except ValueError as exc:
        raise ValueError(
            f"config['simulation_frequency'] is {config.get('simulation_frequency')!r}: {exc}; "
            f"set it to {POLICY_FREQUENCY} (or a multiple)"
        ) from exc
    if not math.isfinite(float(config.get("duration") or DEFAULT_TIME_LIMIT_S)):
        raise ValueError(f"config['duration'] is {config.get('duration')!r}; set a number")
