"""Run closed-loop episodes: observe, ask the policy, actuate, step, score; one or a batch."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from dynamics import ActuationMap, Control, VehicleParams
from sim.faults import FaultConfig, FaultInjector
from sim.infractions import InfractionMonitor, traffic_speed
from sim.metrics import EpisodeMetrics, EpisodeTrace, Infraction, score_episode
from sim.observation import ObservationBuilder, ObservationConfig
from sim.policy import EpisodeContext, Policy, PolicyOutput
from sim.scenarios import make_env

POLICY_FREQUENCY = 10
DT = 1.0 / POLICY_FREQUENCY


EVENT_KEYS = ("fallback", "guard", "emergency")
"""Keys of a policy's step ``info`` recorded as events of the episode trace (see
:class:`sim.policy.PolicyOutput`)."""


@dataclass
class EpisodeResult:
    """A scored episode with its trace and optional video frames."""

    trace: EpisodeTrace
    metrics: EpisodeMetrics
    frames: list[np.ndarray] = field(default_factory=list)


class Episode:
    """One closed-loop episode stepped from outside: observe, let a policy decide, apply.

    :func:`run_episode` drives one with one policy; a batched runner drives several in
    lock-step and asks their policies together (:meth:`sim.policy.Policy.act_batch`). Both go
    through the same steps in the same order, so a policy sees the same episode either way.

    Parameters
    ----------
    policy : Policy
        The driver of this episode; it is reset here, with the episode's context.
    scenario_id, seed, simulation_frequency, render, actuation, faults, observation, env_config
        As for :func:`run_episode`.

    Attributes
    ----------
    context : EpisodeContext
        What the policy may know about the episode.
    done : bool
        Whether the episode has ended (:meth:`result` then scores it).
    """

    def __init__(
        self,
        policy: Policy,
        scenario_id: str,
        seed: int,
        *,
        simulation_frequency: int = 10,
        render: bool = False,
        actuation: ActuationMap | None = None,
        faults: FaultConfig | None = None,
        observation: ObservationConfig | None = None,
        env_config: dict | None = None,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if faults is not None and not isinstance(faults, FaultConfig):
            raise TypeError(f"faults must be a FaultConfig or None, got {faults!r}")
        if observation is not None and not isinstance(observation, ObservationConfig):
            raise TypeError(f"observation must be an ObservationConfig, got {observation!r}")
        self.policy, self.scenario_id, self.seed = policy, scenario_id, int(seed)
        self.render = render
        self.observation_config = observation
        overrides = dict(env_config or {})
        self.env = make_env(
            scenario_id,
            render_mode="rgb_array" if render else None,
            simulation_frequency=overrides.pop("simulation_frequency", simulation_frequency),
            **overrides,
        )
        self.amap = (
            actuation if actuation is not None else ActuationMap(VehicleParams.highway_env())
        )
        try:
            self._start(faults)
        except BaseException:
            self.env.close()
            raise

    def _start(self, faults: FaultConfig | None) -> None:
        env = self.env
        env.reset(seed=self.seed)
        self.core = core = env.unwrapped
        self.spec = core.scenario_spec
        self.route = route = core.route
        self.context = EpisodeContext(self.scenario_id, route, DT, self.seed, env=core)
        self.builder = ObservationBuilder(self.observation_config)
        self.monitor = InfractionMonitor(self.spec, DT)
        self.policy.reset(self.context)
        self.injector = (
            None if faults is None else FaultInjector(faults, self.seed, DT, self.amap.vehicle)
        )
        ego = core.ego
        self.s_now = float(route.project(ego.position)[0])
        self.states = [np.array([*ego.position, ego.heading, ego.speed], dtype=float)]
        self.route_s = [self.s_now]
        self.traffic = [traffic_speed(core.road, ego)]
        self.on_route = [True]
        self.env_return = 0.0
        self.controls: list[np.ndarray] = []
        self.planning_ms: list[float] = []
        self.events: list[dict] = []
        self.frames: list[np.ndarray] = []
        self.termination = "timeout"
        self.step = 0
        self.done = False

    def observe(self):
        """Return the observation the policy decides on now (through the faults, if any)."""
        core, step = self.core, self.step
        if self.injector is None:
            return self.builder.build(core.road, core.ego, self.route, time=step * DT, dt=DT)
        observation = self.injector.observe(
            self.builder, core.road, core.ego, self.route, step * DT, step
        )
        self.events.extend(self.injector.pop_events())
        return observation

    def apply(self, out: PolicyOutput, planning_ms: float) -> None:
        """Record the policy's decision, actuate it and step the simulator once.

        Parameters
        ----------
        out : PolicyOutput
            The decision for the observation of :meth:`observe`.
        planning_ms : float
            The wall time the decision took [ms].
        """
        step, core, amap = self.step, self.core, self.amap
        self.planning_ms.append(planning_ms)
        for key in EVENT_KEYS:
            if key in out.info:
                self.events.append({"step": step, key: out.info[key]})
        if self.injector is not None:
            out = self.injector.command(out, step)
            self.events.extend(self.injector.pop_events())
        ego = core.ego
        speed = float(ego.speed)
        if out.control is not None:
            control = out.control
            accel, wheel = amap.to_physical(control.as_array(), speed)
        else:
            accel, wheel = float(out.accel), float(out.wheel_angle)
            tup = amap.to_control_tuple(accel, wheel, speed)
            control = Control(int(tup[0]), float(tup[1]), float(tup[2]))
        self.controls.append(control.as_array())
        action = amap.to_env_action(accel, wheel)
        if self.injector is not None:
            self.injector.applied(*amap.from_env_action(action))
        _, reward, terminated, truncated, info = self.env.step(action)
        self.env_return += float(reward)
        self.step = step = step + 1
        ego = core.ego
        self.s_now = float(self.route.project(ego.position, s_hint=self.s_now)[0])
        self.states.append(np.array([*ego.position, ego.heading, ego.speed], dtype=float))
        self.route_s.append(self.s_now)
        self.traffic.append(traffic_speed(core.road, ego))
        self.monitor.update(core, self.s_now, step * DT)
        self.on_route.append(self.monitor.on_route)
        if self.render:
            self.frames.append(self.env.render())
        if terminated or truncated:
            self.termination = info.get("termination", "timeout" if truncated else "crashed")
            self.done = True
        elif self.monitor.offroute:  # a route deviation ends the episode (CARLA leaderboard)
            self.termination = "offroute"
            self.done = True

    def result(self) -> EpisodeResult:
        """Score the finished episode and close its environment."""
        try:
            if self.injector is not None:
                self.events.append({"step": self.step, "faults": self.injector.summary()})
            summary = getattr(self.policy, "summary", None)  # duck-typed drivers may lack it
            summary = summary() if callable(summary) else {}
            if summary:
                self.events.append({"step": self.step, **summary})
            infractions = list(self.monitor.infractions)
            if self.termination == "timeout":
                infractions.append(Infraction("timeout", self.step * DT, "time limit reached"))
            trace = EpisodeTrace(
                scenario_id=self.scenario_id,
                group=self.spec.group,
                policy=getattr(self.policy, "name", type(self.policy).__name__),
                seed=self.seed,
                dt=DT,
                states=np.array(self.states),
                controls=np.array(self.controls).reshape(-1, 3),
                route_s=np.array(self.route_s),
                goal_s=float(self.route.goal_s),
                traffic_speed=np.array(self.traffic),
                planning_ms=np.array(self.planning_ms),
                infractions=infractions,
                termination=self.termination,
                events=self.events,
                on_route=np.array(self.on_route, dtype=bool),
                env_return=self.env_return,
            )
            return EpisodeResult(trace, score_episode(trace), self.frames)
        finally:
            self.close()

    def close(self) -> None:
        """Close the environment (idempotent)."""
        self.env.close()


def run_episode(
    policy: Policy,
    scenario_id: str,
    seed: int,
    *,
    simulation_frequency: int = 10,
    render: bool = False,
    actuation: ActuationMap | None = None,
    faults: FaultConfig | None = None,
    observation: ObservationConfig | None = None,
    env_config: dict | None = None,
) -> EpisodeResult:
    """Drive one episode of ``scenario_id`` from ``seed`` with ``policy``.

    Parameters
    ----------
    policy : sim.policy.Policy
        The driver.
    scenario_id : str
        A registered scenario id.
    seed : int
        Reset seed.
    simulation_frequency : int
        highway-env's simulation frequency [Hz], a whole multiple of the 10 Hz policy.
    render : bool
        Keep an rgb frame per step.
    actuation : ActuationMap, optional
        The map from control tuples to physical inputs (the default one otherwise).
    faults : FaultConfig, optional
        Sensor noise, dropped observations, actuation delay and the EKF between the simulator
        and the policy (:mod:`sim.faults`); ``None`` runs without any. What was injected is
        recorded in the trace events.
    observation : ObservationConfig, optional
        What the policy observes (the default token sizes and the full sensor otherwise; the
        occluding sensor: ``ObservationConfig(sensor="occluded")``, :mod:`sim.sensor`).
    env_config : dict, optional
        Environment config keys (``lanes_count``, ``vehicles_density``, ...; see
        :func:`sim.scenarios.make_env`).

    Returns
    -------
    EpisodeResult
    """
    episode = Episode(
        policy,
        scenario_id,
        seed,
        simulation_frequency=simulation_frequency,
        render=render,
        actuation=actuation,
        faults=faults,
        observation=observation,
        env_config=env_config,
    )
    try:
        while not episode.done:
            observation = episode.observe()
            start = time.perf_counter()
            out = policy.act(observation, episode.context)
            episode.apply(out, 1e3 * (time.perf_counter() - start))
        return episode.result()
    finally:
        episode.close()


def run_batch(
    episodes: Sequence[tuple[str, int]],
    make_policy: Callable[[], Policy],
    batch: int,
    *,
    simulation_frequency: int = 10,
    actuation: ActuationMap | None = None,
    faults: FaultConfig | None = None,
    observation: ObservationConfig | None = None,
    env_config: dict | None = None,
) -> Iterator[tuple[int, EpisodeResult]]:
    """Drive ``episodes`` in lock-step, ``batch`` at a time, and yield each as it ends.

    Every step, each running episode is observed, their policies decide together
    (:meth:`Policy.act_batch`: one network pass for the batch where a policy supports it),
    and each episode is stepped. A finished episode leaves the batch and the next one joins,
    so the batch stays full while episodes remain. Each episode has its own policy instance,
    environment and seeds, and goes through :class:`Episode` as :func:`run_episode` does; its
    planning time per step is the batch call's wall time shared equally among the episodes.

    Parameters
    ----------
    episodes : sequence of (scenario_id, seed)
        What to drive, in order of joining the batch.
    make_policy : callable
        Returns a fresh policy instance for one episode.
    batch : int
        Episodes stepped together (at least 1; 1 is the single path).
    simulation_frequency, actuation, faults, observation, env_config
        As for :func:`run_episode`, for every episode.

    Yields
    ------
    (index, EpisodeResult)
        The index of the episode in ``episodes`` and its result, in order of finishing.
    """
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    pending = deque(enumerate(episodes))
    active: list[tuple[int, Episode]] = []
    try:
        while pending or active:
            while pending and len(active) < batch:
                index, (scenario_id, seed) = pending.popleft()
                episode = Episode(
                    make_policy(),
                    scenario_id,
                    seed,
                    simulation_frequency=simulation_frequency,
                    actuation=actuation,
                    faults=faults,
                    observation=observation,
                    env_config=env_config,
                )
                active.append((index, episode))
            observations = [episode.observe() for _, episode in active]
            outputs, planning_ms = _decide_together([e for _, e in active], observations)
            for (_, episode), out, ms in zip(active, outputs, planning_ms, strict=True):
                episode.apply(out, ms)
            finished = [(i, e) for i, e in active if e.done]
            active = [(i, e) for i, e in active if not e.done]
            for index, episode in finished:
                yield index, episode.result()
    finally:
        for _, episode in active:
            episode.close()


def _decide_together(episodes: list[Episode], observations: list) -> tuple[list, list[float]]:
    """Ask the episodes' policies together, one ``act_batch`` per policy class."""
    outputs: list[PolicyOutput | None] = [None] * len(episodes)
    planning_ms = [0.0] * len(episodes)
    by_class: dict[type, list[int]] = {}
    for k, episode in enumerate(episodes):
        by_class.setdefault(type(episode.policy), []).append(k)
    for cls, members in by_class.items():
        start = time.perf_counter()
        decided = cls.act_batch(
            [episodes[k].policy for k in members],
            [observations[k] for k in members],
            [episodes[k].context for k in members],
        )
        share = 1e3 * (time.perf_counter() - start) / len(members)
        for k, out in zip(members, decided, strict=True):
            outputs[k], planning_ms[k] = out, share
    return outputs, planning_ms
