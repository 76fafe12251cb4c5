"""The expert when nothing in its lane is safe: an evasive lane change, then the hard brake."""

from dataclasses import replace

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from dynamics import ActuationMap, VehicleParams
from planner.expert import ExpertConfig, ExpertPolicy
from sim.observation import ObservationBuilder
from sim.policy import EpisodeContext
from sim.scenarios import make_env


class _HardBraker(Vehicle):
    """A lead that brakes at 6 m/s^2, harder than the ego can (5 m/s^2), down to a stop."""

    def act(self, action=None) -> None:
        self.action = {"steering": 0.0, "acceleration": -6.0 if self.speed > 0.0 else 0.0}


def _scene(lanes: int):
    """The ego at 25 m/s on the rightmost lane, a hard braker 10 m ahead at 21 m/s."""
    env = make_env("highway-v0", lanes_count=lanes, vehicles_count=0)
    env.reset(seed=0)
    core = env.unwrapped
    ego = core.ego
    lane_index = ("0", "1", lanes - 1)
    lane = core.road.network.get_lane(lane_index)
    ego.lane_index, ego.lane = lane_index, lane
    ego.position = lane.position(100.0, 0.0)
    ego.heading, ego.speed = lane.heading_at(100.0), 25.0
    lead = _HardBraker(core.road, lane.position(110.0, 0.0), lane.heading_at(110.0), 21.0)
    lead.act()
    core.road.vehicles = [ego, lead]
    return env, core


def _drive(config: ExpertConfig, lanes: int, steps: int = 40):
    env, core = _scene(lanes)
    expert = ExpertPolicy(config)
    context = EpisodeContext("test", core.route, 0.1, 0, env=core)
    expert.reset(context)
    builder = ObservationBuilder()
    amap = ActuationMap(VehicleParams.highway_env())
    accels, emergency, ys = [], [], []
    for k in range(steps):
        out = expert.act(builder.build(core.road, core.ego, core.route, time=0.1 * k), context)
        if out.control is not None:
            accel, wheel = amap.to_physical(out.control.as_array(), float(core.ego.speed))
        else:
            accel, wheel = out.accel, out.wheel_angle
        accels.append(float(accel))
        emergency.append("emergency" in out.info)
        env.step(amap.to_env_action(accel, wheel))
        ys.append(float(core.ego.position[1]))
        if core.ego.crashed:
            break
    passed = bool(core.ego.position[0] > core.road.vehicles[1].position[0] + 5.0)
    env.close()
    return core.ego.crashed, np.array(ys), passed, np.array(accels), np.array(emergency)


def test_the_expert_passes_a_lead_that_brakes_harder_than_it_can():
    crashed, ys, passed, _, _ = _drive(ExpertConfig(), lanes=3)
    assert not crashed and passed
    # it moved out of the rightmost lane (y = 8) towards the one on its left (y = 4)
    assert ys.min() < 8.0 - 2.5


def test_without_the_evasive_moves_it_brakes_in_its_lane_and_hits_it():
    crashed, ys, _, _, _ = _drive(replace(ExpertConfig(), evasive_times=()), lanes=3)
    assert crashed
    assert np.abs(ys - 8.0).max() < 1.0


def test_with_no_lane_to_move_to_it_brakes_at_the_emergency_deceleration():
    crashed, _, _, accels, emergency = _drive(ExpertConfig(), lanes=1, steps=8)
    assert emergency.any()
    # the emergency steps brake at 5 m/s^2, beyond the actuation map's 4 m/s^2
    np.testing.assert_allclose(accels[emergency], -5.0, atol=1e-9)
    assert (accels[~emergency] >= -4.0 - 1e-9).all()
    _, _, _, accels_off, emergency_off = _drive(
        replace(ExpertConfig(), emergency_decel=None), lanes=1, steps=8
    )
    assert not emergency_off.any()
    assert accels_off.min() >= -4.0 - 1e-9


@pytest.mark.parametrize(
    "kwargs, named",
    [
        ({"evasive_times": (1.0, -1.0)}, "evasive_times"),
        ({"evasive_times": [1.0]}, "evasive_times"),
        ({"evasive_min_length": 0.0}, "evasive_min_length"),
        ({"emergency_decel": 0.0}, "emergency_decel"),
        ({"emergency_decel": float("nan")}, "emergency_decel"),
    ],
)
def test_bad_evasive_settings_are_named(kwargs, named):
    with pytest.raises(ValueError, match=named):
        ExpertConfig(**kwargs)
