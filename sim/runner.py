"""Run one closed-loop episode: observe, ask the policy, actuate, step, score."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dynamics import ActuationMap, Control, VehicleParams
from sim.faults import FaultConfig, FaultInjector
from sim.infractions import InfractionMonitor, traffic_speed
from sim.metrics import EpisodeMetrics, EpisodeTrace, Infraction, score_episode
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext, Policy
from sim.scenarios import make_env

POLICY_FREQUENCY = 10
DT = 1.0 / POLICY_FREQUENCY


@dataclass
class EpisodeResult:
    """A scored episode with its trace and optional video frames."""

    trace: EpisodeTrace
    metrics: EpisodeMetrics
    frames: list[np.ndarray] = field(default_factory=list)


def run_episode(
    policy: Policy,
    scenario_id: str,
    seed: int,
    *,
    simulation_frequency: int = 10,
    render: bool = False,
    actuation: ActuationMap | None = None,
    faults: FaultConfig | None = None,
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

    Returns
    -------
    EpisodeResult
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if faults is not None and not isinstance(faults, FaultConfig):
        raise TypeError(f"faults must be a FaultConfig or None, got {faults!r}")
    env = make_env(
        scenario_id,
        render_mode="rgb_array" if render else None,
        simulation_frequency=simulation_frequency,
    )
    amap = actuation if actuation is not None else ActuationMap(VehicleParams.highway_env())
    try:
        env.reset(seed=int(seed))
        core = env.unwrapped
        spec = core.scenario_spec
        route = core.route
        context = EpisodeContext(scenario_id, route, DT, int(seed), env=core)
        builder = ObservationBuilder()
        monitor = InfractionMonitor(spec, DT)
        policy.reset(context)
        injector = None if faults is None else FaultInjector(faults, int(seed), DT, amap.vehicle)

        ego = core.ego
        s_now = float(route.project(ego.position)[0])
        states = [np.array([*ego.position, ego.heading, ego.speed], dtype=float)]
        route_s = [s_now]
        traffic = [traffic_speed(core.road, ego)]
        controls, planning_ms, events, frames = [], [], [], []
        termination = "timeout"
        step = 0
        while True:
            if injector is None:
                observation = builder.build(core.road, ego, route, time=step * DT, dt=DT)
            else:
                observation = injector.observe(builder, core.road, ego, route, step * DT, step)
                events.extend(injector.pop_events())
            start = time.perf_counter()
            out = policy.act(observation, context)
            planning_ms.append(1e3 * (time.perf_counter() - start))
            if "fallback" in out.info:
                events.append({"step": step, "fallback": out.info["fallback"]})
            if "guard" in out.info:
                events.append({"step": step, "guard": out.info["guard"]})
            if injector is not None:
                out = injector.command(out, step)
                events.extend(injector.pop_events())
            speed = float(ego.speed)
            if out.control is not None:
                control = out.control
                accel, wheel = amap.to_physical(control.as_array(), speed)
            else:
                accel, wheel = float(out.accel), float(out.wheel_angle)
                tup = amap.to_control_tuple(accel, wheel, speed)
                control = Control(int(tup[0]), float(tup[1]), float(tup[2]))
            controls.append(control.as_array())
            action = amap.to_env_action(accel, wheel)
            if injector is not None:
                injector.applied(*amap.from_env_action(action))
            _, _, terminated, truncated, info = env.step(action)
            step += 1
            ego = core.ego
            s_now = float(route.project(ego.position, s_hint=s_now)[0])
            states.append(np.array([*ego.position, ego.heading, ego.speed], dtype=float))
            route_s.append(s_now)
            traffic.append(traffic_speed(core.road, ego))
            monitor.update(core, s_now, step * DT)
            if render:
                frames.append(env.render())
            if terminated or truncated:
                termination = info.get("termination", "timeout" if truncated else "crashed")
                break
        if injector is not None:
            events.append({"step": step, "faults": injector.summary()})
        infractions = list(monitor.infractions)
        if termination == "timeout":
            infractions.append(Infraction("timeout", step * DT, "time limit reached"))
        trace = EpisodeTrace(
            scenario_id=scenario_id,
            group=spec.group,
            policy=getattr(policy, "name", type(policy).__name__),
            seed=int(seed),
            dt=DT,
            states=np.array(states),
            controls=np.array(controls).reshape(-1, 3),
            route_s=np.array(route_s),
            goal_s=float(route.goal_s),
            traffic_speed=np.array(traffic),
            planning_ms=np.array(planning_ms),
            infractions=infractions,
            termination=termination,
            events=events,
        )
        return EpisodeResult(trace, score_episode(trace), frames)
    finally:
        env.close()
