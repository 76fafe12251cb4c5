"""Each infraction the runner records, provoked by a scripted ego; penalty and route completion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.metrics import PENALTIES
from sim.policy import Policy, PolicyOutput
from sim.runner import run_episode


class Scripted(Policy):
    """Applies ``command(step, observation) -> (accel, wheel_angle)`` as it is."""

    name = "scripted"

    def __init__(self, command) -> None:
        self.command = command
        self.step = 0

    def reset(self, context) -> None:
        self.step = 0

    def act(self, observation, context) -> PolicyOutput:
        accel, wheel = self.command(self.step, observation)
        self.step += 1
        return PolicyOutput(accel=float(accel), wheel_angle=float(wheel))


def _kinds(result) -> list[str]:
    return [i["kind"] for i in result.metrics.infractions]


def _check(result, kind: str) -> None:
    metrics = result.metrics
    assert kind in _kinds(result), _kinds(result)
    assert not metrics.success
    expected = math.prod(PENALTIES[k] for k in _kinds(result))
    assert metrics.penalty == pytest.approx(expected)
    assert metrics.driving_score == pytest.approx(metrics.route_completion * metrics.penalty)


def test_collision_with_a_vehicle():
    # full throttle into the braking lead
    result = run_episode(Scripted(lambda k, o: (5.0, 0.0)), "hydranext/brake-lead-v0", 100_000)
    _check(result, "collision_vehicle")
    assert result.metrics.termination == "crashed" and result.metrics.route_completion < 100


def test_collision_with_a_static_object_is_named_from_the_object():
    # straight into the roadworks' cones (solid highway-env obstacles)
    result = run_episode(
        Scripted(lambda k, o: (1.0, 0.0)), "hydranext/overtake-roadworks-v0", 100_000
    )
    _check(result, "collision_static")
    assert result.metrics.infractions[0]["detail"] == "Obstacle"
    assert result.metrics.penalty == PENALTIES["collision_static"]


def test_offroad():
    # steer right off the two-lane road
    result = run_episode(Scripted(lambda k, o: (0.0, 0.05)), "hydranext/overtake-slow-v0", 100_000)
    _check(result, "offroad")


def test_offroute_ends_the_episode_and_progress_off_the_route_does_not_count():
    # at the left turn, go straight on instead
    result = run_episode(
        Scripted(lambda k, o: (1.0, 0.0)), "hydranext/giveway-left-turn-v0", 100_000
    )
    assert result.metrics.termination in ("offroute", "crashed")
    if result.metrics.termination == "offroute":
        _check(result, "offroute")
        assert (~result.trace.on_route).any()
        assert result.metrics.route_completion < 100


def test_wrong_way_against_the_lane():
    """Turned round on a one-way road: more than 1 s against the lane is ``wrong_way``."""
    from sim.runner import Episode

    episode = Episode(Scripted(lambda k, o: (0.0, 0.0)), "hydranext/overtake-slow-v0", 100_000)
    episode.core.ego.heading += math.pi
    episode.core.ego.speed = 8.0
    while not episode.done:
        observation = episode.observe()
        episode.apply(episode.policy.act(observation, episode.context), 0.0)
    result = episode.result()
    assert "wrong_way" in _kinds(result)
    wrong = next(i for i in result.metrics.infractions if i["kind"] == "wrong_way")
    assert wrong["penalty"] == PENALTIES["wrong_way"] == 0.5 and wrong["time"] >= 1.0


def test_speeding_in_a_limit_zone():
    """20 m/s through the 15 m/s zone, on the road alone (the traffic is taken away)."""
    from sim.runner import Episode

    def hold(step, observation):
        return 2.0 * (20.0 - float(observation.ego_state[3])), 0.0

    episode = Episode(Scripted(hold), "hydranext/signs-speed-zone-v0", 100_000)
    episode.core.road.vehicles = [episode.core.ego]
    while not episode.done:
        observation = episode.observe()
        episode.apply(episode.policy.act(observation, episode.context), 0.0)
    result = episode.result()
    _check(result, "speeding")
    assert result.metrics.termination == "arrived" and result.metrics.route_completion == 100


@pytest.mark.parametrize("seed", range(100_000, 100_010))
def test_failure_to_yield_or_a_collision_at_the_yield_line(seed):
    # full speed across the priority road: either a priority car brakes hard, or a crash
    result = run_episode(Scripted(lambda k, o: (3.0, 0.0)), "hydranext/signs-yield-v0", seed)
    if "failure_to_yield" in _kinds(result):
        _check(result, "failure_to_yield")
        return
    pytest.skip(f"seed {seed}: no priority car braked for the ego ({_kinds(result)})")


def test_timeout():
    def stop(step, observation):
        return -min(5.0, float(observation.ego_state[3]) / 0.1), 0.0

    result = run_episode(Scripted(stop), "hydranext/brake-cut-in-v0", 100_000)
    _check(result, "timeout")
    assert result.metrics.termination == "timeout" and result.metrics.route_completion < 50
    assert np.isfinite(result.metrics.env_return)


def test_a_standing_ego_hit_from_behind_is_not_at_fault():
    """Parked in its lane, the ego is run into: the collision counts, but not as its fault."""
    from sim.runner import Episode

    episode = Episode(Scripted(lambda k, o: (0.0, 0.0)), "hydranext/signs-speed-zone-v0", 100_001)
    episode.core.ego.speed = 0.0
    while not episode.done:
        observation = episode.observe()
        episode.apply(episode.policy.act(observation, episode.context), 0.0)
    result = episode.result()
    crash = [i for i in result.metrics.infractions if i["kind"] == "collision_vehicle"]
    assert crash and crash[0]["at_fault"] is False
    assert result.metrics.penalty <= PENALTIES["collision_vehicle"]


def test_an_ego_inside_the_route_lane_is_on_the_route_whatever_lane_highway_env_names():
    """Past a fork highway-env's closest lane (it weighs the heading) may name the other branch
    for a slow ego on the route's lane; inside the route lane's width it is on the route."""
    from types import SimpleNamespace

    from sim.infractions import InfractionMonitor
    from sim.scenarios import make_env

    env = make_env("hydranext/giveway-left-turn-v0")
    env.reset(seed=0)
    base = env.unwrapped
    route = base.route
    roads = {tuple(index[:2]) for index in route.lane_indices}
    other = next(index for index in base.road.network.lanes_dict() if tuple(index[:2]) not in roads)
    s = 0.5 * route.length
    on_lane = SimpleNamespace(position=route.position_at(s), lane_index=other)
    monitor = InfractionMonitor(base.scenario_spec, 0.1)
    for k in range(20):  # 2 s on the route's centreline, named on another road
        monitor._check_route(base, on_lane, 0.1 * k)
    assert monitor.on_route and not monitor.offroute
    # 5 m to the side of the route, on another road: off the route, and a deviation after 1 s
    heading = float(route.heading_at(s))
    side = 5.0 * np.array([-math.sin(heading), math.cos(heading)])
    beside = SimpleNamespace(position=route.position_at(s) + side, lane_index=other)
    for k in range(11):
        monitor._check_route(base, beside, 0.1 * k)
    assert not monitor.on_route and monitor.offroute
    env.close()


def test_failure_to_yield_is_braking_for_the_ego_not_for_a_nearer_car():
    """A priority car that brakes hard with the ego 15 m ahead of it fails the ego to yield,
    unless another car sits between them in its way (it brakes for that one)."""
    from types import SimpleNamespace

    from sim.infractions import InfractionMonitor
    from sim.scenarios import SCENARIOS

    def car(x, speed):
        return SimpleNamespace(position=np.array([x, 0.0]), heading=0.0, speed=speed)

    def check(vehicles, priority):
        ego = vehicles[0]
        env = SimpleNamespace(
            conflict_zone_s=(0.0, 100.0), route=None, road=SimpleNamespace(vehicles=vehicles)
        )
        monitor = InfractionMonitor(SCENARIOS["hydranext/signs-yield-v0"], 0.1)
        monitor._prev_speeds = {id(v): v.speed for v in vehicles}
        priority.speed -= 0.5  # 5 m/s^2 over the step
        monitor._check_yield(env, ego, 50.0, 1.0)
        return [i.kind for i in monitor.infractions]

    priority = car(0.0, 10.0)
    assert check([car(15.0, 2.0), priority], priority) == ["failure_to_yield"]
    priority = car(0.0, 10.0)
    assert check([car(15.0, 2.0), priority, car(6.0, 3.0)], priority) == []


def test_a_driver_without_the_policy_base_runs_and_a_summary_is_recorded_last():
    """The runner needs only ``reset`` and ``act``; a ``summary`` becomes the last event."""

    class Bare:
        name = "bare"

        def reset(self, context) -> None:
            return None

        def act(self, observation, context) -> PolicyOutput:
            return PolicyOutput(accel=0.0, wheel_angle=0.0)

    plain = run_episode(Bare(), "hydranext/brake-lead-v0", 100_000)
    assert plain.trace.events == []

    class Summarising(Bare):
        def summary(self) -> dict:
            return {"note": {"steps": 3}}

    noted = run_episode(Summarising(), "hydranext/brake-lead-v0", 100_000)
    assert noted.trace.events == [{"step": noted.trace.controls.shape[0], "note": {"steps": 3}}]
