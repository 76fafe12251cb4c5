"""The expert with static obstacles (cones) and at a yield line, in small scripted cases."""

import numpy as np
import pytest
from highway_env.vehicle.objects import Obstacle

from dynamics import ActuationMap, VehicleParams
from planner.expert import ExpertPolicy
from planner.local_path import RouteTables, curve_speed_limit
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.scenarios import make_env
from sim.scenarios.junction import Arrival

ROADWORKS = "hydranext/overtake-roadworks-v0"
YIELD = "hydranext/signs-yield-v0"


def _drive(env, steps, until=None):
    """Drive the expert for up to ``steps`` steps; return per-step (state, junction state)."""
    core = env.unwrapped
    expert = ExpertPolicy()
    context = EpisodeContext("test", core.route, 0.1, 0, env=core)
    expert.reset(context)
    builder = ObservationBuilder()
    amap = ActuationMap(VehicleParams.highway_env())
    log = []
    for k in range(steps):
        out = expert.act(builder.build(core.road, core.ego, core.route, time=0.1 * k), context)
        accel, wheel = amap.to_physical(out.control.as_array(), float(core.ego.speed))
        env.step(amap.to_env_action(accel, wheel))
        log.append((core.ego.position.copy(), float(core.ego.speed), expert.junction.state))
        if core.ego.crashed or (until is not None and until(core)):
            break
    return log


def _roadworks_alone():
    env = make_env(ROADWORKS)
    env.reset(seed=0)
    core = env.unwrapped
    core.road.vehicles = [core.ego]  # no traffic: only the cones
    return env, core


def test_expert_passes_the_cones_in_the_free_lane():
    env, core = _roadworks_alone()
    last_cone = max(o.position[0] for o in core.road.objects)
    log = _drive(env, 200, until=lambda c: c.ego.position[0] > last_cone + 8.0)
    assert not core.ego.crashed
    assert core.ego.position[0] > last_cone + 8.0
    # it moved over to the left lane (y = 0) to pass, from the closed right one (y = 4)
    ys = np.array([p[1] for p, _, _ in log])
    assert ys.min() < 1.0
    env.close()


def test_expert_stops_before_cones_that_close_the_road():
    env, core = _roadworks_alone()
    # close the left lane as well, level with the taper
    first = min(o.position[0] for o in core.road.objects)
    for y in (-1.5, -0.5, 0.5, 1.5):
        cone = Obstacle(core.road, np.array([first + 15.0, y]), 0.0)
        cone.LENGTH = cone.WIDTH = 0.6
        core.road.objects.append(cone)
    log = _drive(env, 160)
    assert not core.ego.crashed
    assert log[-1][1] < 0.2  # standing
    # its front short of the row of cones across the left lane
    assert log[-1][0][0] + 2.5 < first + 15.0 - 0.3
    env.close()


def test_expert_waits_at_the_yield_line_for_a_priority_vehicle_then_goes():
    env = make_env(YIELD)
    env.reset(seed=100000)
    core = env.unwrapped
    core.road.vehicles = [core.ego]
    core.arrivals, core._next_arrival = [], 0
    # two cars from the west, straight on, 2 s apart, the first one reaching the crossing a
    # little before the ego: no gap between them
    first = core.spawn(Arrival(0.0, 1, 3, 70.0, 8.0))
    other = core.spawn(Arrival(0.0, 1, 3, 54.0, 8.0))
    assert first is not None and other is not None
    zone = core.conflict_zone_s
    route = core.route

    def s_of(c):
        return float(route.project(c.ego.position)[0])

    braked = []
    gaps = []
    prev = float(other.speed)

    def watch(c):
        nonlocal prev
        if other in c.road.vehicles and zone[0] <= s_of(c) <= zone[1]:
            braked.append((prev - float(other.speed)) / 0.1)
        prev = float(other.speed)
        gaps.append(float(np.hypot(*(other.position - c.ego.position))))
        return s_of(c) > zone[1] + 2.0

    log = _drive(env, 200, until=watch)
    assert not core.ego.crashed
    assert s_of(core) > zone[1]  # it went through in the end
    assert "stop" in [state for _, _, state in log]
    # it stood before the zone, and let the second car pass well clear in front of it
    s_log = np.array([float(route.project(p)[0]) for p, _, _ in log])
    v_log = np.array([v for _, v, _ in log])
    assert v_log[s_log < zone[0]].min() < 0.5
    assert min(gaps) > 5.0
    # the priority car never had to brake hard while it was in the junction
    assert max(braked, default=0.0) < 3.0
    env.close()


def test_curve_speed_limit_slows_for_the_left_turn_only():
    env = make_env("hydranext/giveway-left-turn-v0")
    env.reset(seed=0)
    tables = RouteTables(env.unwrapped.route)
    limit = curve_speed_limit(tables, 4.0, 1.5)
    zone = env.unwrapped.conflict_zone_s
    inside = (tables.s > zone[0] + 2.0) & (tables.s < zone[1] - 2.0)
    # the 13 m radius turn at 4 m/s^2: about 7.2 m/s, below the 10 m/s limit
    assert limit[inside].min() == pytest.approx(np.sqrt(4.0 * 13.0), abs=0.4)
    assert (limit <= tables.speed_limit).all()
    # on the straight approach, far from the turn, the lane's own limit
    far = tables.s < zone[0] - 30.0
    np.testing.assert_array_equal(limit[far], tables.speed_limit[far])
    with pytest.raises(ValueError, match="positive"):
        curve_speed_limit(tables, 0.0, 1.5)
    env.close()
