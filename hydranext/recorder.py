"""Record the expert in closed loop, with perturbations, and cut the log into samples.

The expert drives; :class:`RecordingPolicy` wraps it, logs what the learned models will see
(the observation tokens) and what they must learn (the expert's clean control), and, in short
random bursts, applies a perturbed control instead (a steer and throttle offset) so that the
data holds off-nominal states and the recoveries from them. Labels are the expert's realised
future, so a sample is kept only where its whole label window (3 s) is free of perturbation:
the states it starts from may be off-nominal, what it teaches is clean expert driving.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dynamics import ActuationMap, Control
from dynamics.frames import world_to_ego
from learned.schema import (
    CTRL_DT,
    CTRL_STEPS,
    DP_STEPS,
    FUTURE_STEPS,
    LABEL_LANES,
    LABEL_ROUTE_POINTS,
    LABEL_ROUTE_SPACING,
    NO_CONFLICT_ZONE,
    POLICY_DT,
    TRAJ_DT,
    TRAJ_STEPS,
    sample_fields,
)
from sim.infractions import priority_vehicles
from sim.observation import Observation, ObservationBuilder
from sim.policy import EpisodeContext, Policy, PolicyOutput
from sim.situations import situation


@dataclass(frozen=True)
class PerturbationConfig:
    """Random control perturbations applied while recording.

    Parameters
    ----------
    burst_rate : float
        Expected bursts per second of driving (a Bernoulli trial per step).
    start_probability : float
        Probability that an episode starts with a burst (a noisy start).
    duration : tuple of float
        Range of a burst's duration [s].
    steer : float
        Largest steer offset (tuple units, a fraction of the wheel-angle budget).
    throttle : float
        Largest throttle offset.
    """

    burst_rate: float = 0.08
    start_probability: float = 0.5
    duration: tuple[float, float] = (0.5, 1.5)
    steer: float = 0.3
    throttle: float = 0.3

    def __post_init__(self) -> None:
        for name in ("burst_rate", "steer", "throttle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
        if not 0.0 <= self.start_probability <= 1.0:
            raise ValueError(f"start_probability must lie in [0, 1], got {self.start_probability}")
        lo, hi = self.duration
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise ValueError(f"duration must be (lo, hi) with 0 < lo <= hi, got {self.duration}")

    @classmethod
    def none(cls) -> PerturbationConfig:
        """No perturbation at all."""
        return cls(burst_rate=0.0, start_probability=0.0)


@dataclass
class _Step:
    observation: Observation
    clean: np.ndarray
    perturbed: bool
    agent_keys: list[int]
    world: dict[int, tuple[float, float, float]]
    label_lanes: tuple[np.ndarray, np.ndarray, np.ndarray]
    label_route: np.ndarray
    situation: int = 0
    conflict_zone: tuple[float, float] = (NO_CONFLICT_ZONE, NO_CONFLICT_ZONE)
    agent_priority: np.ndarray | None = None


@dataclass
class EpisodeLog:
    """Everything recorded in one episode."""

    steps: list[_Step] = field(default_factory=list)
    keepalive: dict[int, object] = field(default_factory=dict)


class RecordingPolicy(Policy):
    """Drive with ``policy``, record each step and perturb the applied control in bursts.

    Parameters
    ----------
    policy : Policy
        The (privileged) driver whose clean controls are the labels; a physical command (the
        expert's emergency brake) is applied as it is and labelled by the actuation map's
        inverse (``to_control_tuple``: a full brake with the same steer).
    perturbation : PerturbationConfig
        Burst statistics.
    seed : int
        Seed of the perturbation generator (combined with the episode seed at reset).
    """

    name = "recorder"

    def __init__(self, policy: Policy, perturbation: PerturbationConfig, seed: int = 0) -> None:
        self.policy = policy
        self.perturbation = perturbation
        self.seed = int(seed)
        self.label_builder = ObservationBuilder(LABEL_LANES)
        self.actuation = ActuationMap()
        self.log = EpisodeLog()

    def reset(self, context: EpisodeContext) -> None:
        """Reset the driver, the log and the perturbation generator."""
        self.policy.reset(context)
        self.log = EpisodeLog()
        self.label_builder.reset()
        self.rng = np.random.default_rng([self.seed, context.seed, 7919])
        self._burst_left = 0
        self._offset = np.zeros(2)
        if self.rng.random() < self.perturbation.start_probability:
            self._start_burst(context.dt)

    def _start_burst(self, dt: float) -> None:
        p = self.perturbation
        self._burst_left = max(1, int(round(self.rng.uniform(*p.duration) / dt)))
        self._offset = self.rng.uniform(-1.0, 1.0, size=2) * np.array([p.throttle, p.steer])

    def summary(self) -> dict:
        """Return the driver's end-of-episode summary."""
        return self.policy.summary()

    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Ask the driver, record, and return the (possibly perturbed) control."""
        out = self.policy.act(observation, context)
        if out.control is None:
            # a physical command (the expert's emergency brake): labelled as the tuple it maps to
            speed = float(observation.ego_state[3])
            clean = self.actuation.to_control_tuple(out.accel, out.wheel_angle, speed)
        else:
            clean = out.control.as_array()
        if self._burst_left == 0 and self.rng.random() < self.perturbation.burst_rate * context.dt:
            self._start_burst(context.dt)
        perturbed = self._burst_left > 0
        applied = out.control
        if perturbed:
            self._burst_left -= 1
            throttle = float(np.clip(clean[1] + self._offset[0], 0.0, 1.0))
            steer = float(np.clip(clean[2] + self._offset[1], -1.0, 1.0))
            applied = Control(0 if throttle > 0 else int(clean[0]), throttle, steer)
        self._record(observation, context, clean, perturbed)
        if applied is None:
            return PolicyOutput(accel=out.accel, wheel_angle=out.wheel_angle, info=out.info)
        return PolicyOutput(applied, info=out.info)

    def _record(self, observation, context, clean, perturbed) -> None:
        core = context.env
        road, ego = core.road, core.ego
        others = [v for v in road.vehicles if v is not ego] + list(road.objects)
        world = {}
        for v in others:
            world[id(v)] = (float(v.position[0]), float(v.position[1]), float(v.heading))
            self.log.keepalive[id(v)] = v  # a live reference keeps ids unique for the episode
        keys = [id(others[i]) if i >= 0 else -1 for i in observation.agent_ids]
        pose = observation.ego_state[:3]
        lanes = self.label_builder.lane_tokens(road.network, pose)
        route = context.route
        s0 = float(route.project(pose[:2], s_hint=getattr(self, "_route_s", None))[0])
        self._route_s = s0
        ahead = s0 + LABEL_ROUTE_SPACING * np.arange(LABEL_ROUTE_POINTS)
        label_route = world_to_ego(route.position_at(ahead), pose)
        where = situation(core, s0, float(ego.speed))
        zone, priority = _right_of_way(core, route, s0, keys)
        self.log.steps.append(
            _Step(
                observation,
                clean,
                perturbed,
                keys,
                world,
                lanes,
                label_route,
                where,
                zone,
                priority,
            )
        )


def _right_of_way(env, route, s0: float, keys: list[int]) -> tuple[tuple[float, float], np.ndarray]:
    """Return the conflict zone from the ego (route arc lengths) and the agent slots with priority.

    Without a conflict zone the zone is ``NO_CONFLICT_ZONE`` twice and no agent has priority.
    """
    priority = np.zeros(len(keys), dtype=bool)
    zone = getattr(env, "conflict_zone_s", None)
    if zone is None:
        return (NO_CONFLICT_ZONE, NO_CONFLICT_ZONE), priority
    ids = {id(v) for v in priority_vehicles(env.road, env.ego, route, zone)}
    priority[:] = [key in ids for key in keys]
    return (float(zone[0]) - s0, float(zone[1]) - s0), priority


def episode_samples(
    log: EpisodeLog, scenario_index: int, seed: int, sample_every: int = 2
) -> dict[str, np.ndarray] | None:
    """Cut an episode log into samples (schema :func:`~learned.schema.sample_fields`).

    A step ``t`` becomes a sample when ``t % sample_every == 0``, the log extends
    :data:`~learned.schema.FUTURE_STEPS` steps beyond it, and no step in ``[t, t + 30]`` was
    perturbed.

    Parameters
    ----------
    log : EpisodeLog
        The recording.
    scenario_index : int
        Index of the scenario in :data:`sim.scenarios.DATA_IDS`.
    seed : int
        The episode's reset seed.
    sample_every : int
        Keep every n-th step (neighbouring steps are nearly identical).

    Returns
    -------
    dict of str to ndarray or None
        Stacked fields, or ``None`` when the episode yields no sample.
    """
    if sample_every < 1:
        raise ValueError(f"sample_every must be at least 1, got {sample_every}")
    steps = log.steps
    n = len(steps)
    perturbed = np.array([s.perturbed for s in steps], dtype=bool)
    ratio_traj = round(TRAJ_DT / POLICY_DT)
    ratio_ctrl = round(CTRL_DT / POLICY_DT)
    fields = sample_fields()
    rows: dict[str, list] = {name: [] for name in fields}
    for t in range(0, n - FUTURE_STEPS, sample_every):
        if perturbed[t : t + FUTURE_STEPS + 1].any():
            continue
        step = steps[t]
        obs = step.observation
        pose = obs.ego_state[:3]
        future = np.array([steps[t + j].observation.ego_state for j in range(1, FUTURE_STEPS + 1)])
        ego_future = np.empty((FUTURE_STEPS, 4))
        ego_future[:, :2] = world_to_ego(future[:, :2], pose)
        ego_future[:, 2] = np.unwrap(future[:, 2] - pose[2])
        ego_future[:, 2] = (ego_future[:, 2] + np.pi) % (2 * np.pi) - np.pi
        ego_future[:, 3] = future[:, 3]
        agent_future = np.zeros((len(step.agent_keys), FUTURE_STEPS, 3))
        agent_mask = np.zeros((len(step.agent_keys), FUTURE_STEPS), dtype=bool)
        for k, key in enumerate(step.agent_keys):
            if key == -1:
                continue
            for j in range(1, FUTURE_STEPS + 1):
                pose_j = steps[t + j].world.get(key)
                if pose_j is not None:
                    agent_future[k, j - 1] = pose_j
                    agent_mask[k, j - 1] = True
        if agent_mask.any():
            xy = agent_future[agent_mask][:, :2]
            agent_future[agent_mask, :2] = world_to_ego(xy, pose)
            yaw = agent_future[agent_mask, 2] - pose[2]
            agent_future[agent_mask, 2] = (yaw + np.pi) % (2 * np.pi) - np.pi
        clean = np.array([s.clean for s in steps[t : t + max(DP_STEPS, CTRL_STEPS * ratio_ctrl)]])
        lanes, lane_mask, lane_width = step.label_lanes
        values = {
            "ego": obs.ego,
            "agents": obs.agents,
            "agent_mask": obs.agent_mask,
            "lanes": obs.lanes,
            "lane_mask": obs.lane_mask,
            "route": obs.route,
            "traj": ego_future[ratio_traj - 1 :: ratio_traj, :3][:TRAJ_STEPS],
            "ego_future": ego_future,
            "ctrl": clean[::ratio_ctrl][:CTRL_STEPS],
            "ctrl_seq": clean[:DP_STEPS],
            "label_lanes": lanes,
            "label_lane_mask": lane_mask,
            "label_lane_width": lane_width,
            "label_route": step.label_route,
            "agent_future": agent_future,
            "agent_future_mask": agent_mask,
            "ego_state_world": obs.ego_state,
            "scenario": scenario_index,
            "situation": step.situation,
            "conflict_zone": step.conflict_zone,
            "agent_priority": (
                step.agent_priority
                if step.agent_priority is not None
                else np.zeros(len(step.agent_keys), dtype=bool)
            ),
            "seed": seed,
            "step": t,
        }
        for name, value in values.items():
            rows[name].append(value)
    if not rows["step"]:
        return None
    return {
        name: np.asarray(rows[name]).astype(spec.dtype, copy=False) for name, spec in fields.items()
    }
