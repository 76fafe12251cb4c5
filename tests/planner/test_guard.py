"""The collision guard (planner/guard.py, collision_check.py): overlap, first hit, braking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynamics import Control
from dynamics.geometry import boxes_overlap
from planner.collision_check import (
    along_route,
    first_collision,
    hold_rollout,
    lane_change_steer,
    neighbour_lanes,
    on_lanes,
)
from planner.guard import (
    ESCAPE_STEERS,
    GuardConfig,
    crossers,
    crossing_braked,
    emergency_accel,
    emergency_brake,
    guard_control,
    leaders,
)
from planner.refinement import default_models
from sim.observation import AGENT_FEATURES, LANE_FEATURES

ACTUATION, BICYCLE = default_models()


def overlap(center_a, yaw_a, half_a, center_b, yaw_b, half_b, xp=np):
    """boxes_overlap from centres, headings and half extents (broadcasting)."""
    d = center_b - center_a
    return boxes_overlap(
        d[..., 0],
        d[..., 1],
        xp.cos(yaw_a),
        xp.sin(yaw_a),
        half_a[..., 0],
        half_a[..., 1],
        xp.cos(yaw_b),
        xp.sin(yaw_b),
        half_b[..., 0],
        half_b[..., 1],
    )


def corners(center, yaw, half):
    c, s = math.cos(yaw), math.sin(yaw)
    along, across = np.array([c, s]) * half[0], np.array([-s, c]) * half[1]
    return [center + a * along + b * across for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))]


def segments_cross(p1, p2, q1, q2):
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    return orient(p1, p2, q1) != orient(p1, p2, q2) and orient(q1, q2, p1) != orient(q1, q2, p2)


def inside(point, poly):
    signs = [
        np.sign((b[0] - a[0]) * (point[1] - a[1]) - (b[1] - a[1]) * (point[0] - a[0]))
        for a, b in zip(poly, poly[1:] + poly[:1], strict=True)
    ]
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


def polygons_overlap(a, b):
    """Independent reference: edges cross, or one polygon holds a vertex of the other."""
    for p1, p2 in zip(a, a[1:] + a[:1], strict=True):
        for q1, q2 in zip(b, b[1:] + b[:1], strict=True):
            if segments_cross(p1, p2, q1, q2):
                return True
    return inside(a[0], b) or inside(b[0], a)


def test_box_overlap_matches_a_polygon_reference():
    rng = np.random.default_rng(0)
    n = 400
    ca, cb = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    ya, yb = rng.uniform(-math.pi, math.pi, n), rng.uniform(-math.pi, math.pi, n)
    ha, hb = rng.uniform(0.3, 3, (n, 2)), rng.uniform(0.3, 3, (n, 2))
    got = overlap(ca, ya, ha, cb, yb, hb)
    want = [
        polygons_overlap(corners(ca[i], ya[i], ha[i]), corners(cb[i], yb[i], hb[i]))
        for i in range(n)
    ]
    assert got.tolist() == want
    assert 0.2 < np.mean(want) < 0.8  # both outcomes are exercised
    # the same function on torch tensors (the collision labels call it so)
    import torch

    as_t = [torch.as_tensor(a) for a in (ca, ya, ha, cb, yb, hb)]
    assert overlap(*as_t, xp=torch).tolist() == want


def agent_row(x, y, vx=0.0, vy=0.0, yaw=0.0, length=5.0, width=2.0):
    row = np.zeros(len(AGENT_FEATURES))
    values = {"x": x, "y": y, "cos_yaw": math.cos(yaw), "sin_yaw": math.sin(yaw), "vx": vx}
    values.update({"vy": vy, "length": length, "width": width})
    for name, value in values.items():
        row[AGENT_FEATURES.index(name)] = value
    return row


def straight_states(speed, steps=10, dt=0.1):
    t = dt * np.arange(steps + 1)
    return np.column_stack([speed * t, 0 * t, 0 * t, speed + 0 * t])


def test_first_collision_with_a_stopped_car_ahead():
    cfg = GuardConfig()
    ego = straight_states(10.0)
    # bumpers meet when the gap of 10 - 5 - 2 * 0.2 = 4.6 m is closed: after 0.46 s, step 5
    step, agent = first_collision(
        ego, agent_row(10.0, 0.0)[None], np.array([True]), BICYCLE.params, cfg
    )
    assert (step, agent) == (5, 0)
    far = first_collision(ego, agent_row(30.0, 0.0)[None], np.array([True]), BICYCLE.params, cfg)
    assert far == (None, None)
    masked = first_collision(
        ego, agent_row(10.0, 0.0)[None], np.array([False]), BICYCLE.params, cfg
    )
    assert masked == (None, None)
    # a neighbour in the next lane (3.5 m over) is never hit
    beside = first_collision(
        ego, agent_row(5.0, 3.5, vx=8.0)[None], np.array([True]), BICYCLE.params, cfg
    )
    assert beside == (None, None)


def test_guard_brakes_for_a_stopped_car_and_not_for_one_from_behind():
    cfg = GuardConfig()
    cruise = Control(0, 0.5, 0.0)
    ahead = agent_row(9.0, 0.0)[None]
    control, reason = guard_control(cruise, ahead, np.array([True]), 10.0, cfg, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "agent 0" in reason
    # a fast car closing from behind hits as soon or sooner when the ego brakes: no brake
    behind = agent_row(-7.0, 0.0, vx=25.0)[None]
    control, reason = guard_control(cruise, behind, np.array([True]), 10.0, cfg, ACTUATION, BICYCLE)
    assert control == cruise and reason is None
    # nothing near: the control passes unchanged; a braking control is never touched
    empty = np.zeros((1, len(AGENT_FEATURES)))
    assert guard_control(cruise, empty, np.array([False]), 10.0, cfg, ACTUATION, BICYCLE) == (
        cruise,
        None,
    )
    braking = Control(1, 0.0, 0.1)
    assert guard_control(braking, ahead, np.array([True]), 10.0, cfg, ACTUATION, BICYCLE) == (
        braking,
        None,
    )


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"horizon_s": 0.0}, "horizon_s"),
        ({"dt": -0.1}, "dt"),
        ({"margin_m": float("nan")}, "margin_m"),
        ({"horizon_s": 0.05}, "dt"),
        ({"horizon_s": "1"}, "horizon_s"),
        ({"emergency_decel": 0.0}, "emergency_decel"),
        ({"emergency_decel": "5"}, "emergency_decel"),
        ({"emergency_horizon_s": 0.05}, "emergency_horizon_s"),
    ],
)
def test_bad_guard_config_names_the_value(kwargs, named):
    with pytest.raises(ValueError, match=named):
        GuardConfig(**kwargs)


def test_reachable_drops_only_agents_out_of_reach():
    from planner.collision_check import reachable

    cfg = GuardConfig()
    rows = np.stack(
        [
            agent_row(40.0, 0.0),  # 10 m/s + 5 m/s^2 for 1 s covers 15 m: out of reach
            agent_row(18.0, 0.0),  # within 15 m + both half diagonals
            agent_row(60.0, 0.0, vx=-40.0),  # oncoming at 40 m/s: in reach
            agent_row(5.0, 0.0),  # near, but masked
        ]
    )
    mask = reachable(rows, np.array([True, True, True, False]), 10.0, BICYCLE.params, cfg)
    assert mask.tolist() == [False, True, True, False]
    # the bound never drops an agent the full check hits: random scenes, 10 m/s, 1 s
    rng = np.random.default_rng(3)
    ego = straight_states(10.0)
    hits = 0
    for _ in range(300):
        row = agent_row(*rng.uniform(-30, 30, 2), *rng.uniform(-15, 15, 2), rng.uniform(-3, 3))
        hit, _ = first_collision(ego, row[None], np.array([True]), BICYCLE.params, cfg)
        if hit is not None:
            hits += 1
            assert reachable(row[None], np.array([True]), 10.0, BICYCLE.params, cfg)[0]
    assert hits >= 10


def test_first_collision_equals_the_check_of_every_pair():
    """The circle pre-filter changes nothing: same step and agent as SAT on all pairs."""
    cfg = GuardConfig()
    rng = np.random.default_rng(5)
    half_ego = np.array([0.5 * BICYCLE.params.length, 0.5 * BICYCLE.params.width]) + cfg.margin_m
    seen = 0
    for _ in range(200):
        k = 6
        rows = np.stack(
            [
                agent_row(*rng.uniform(-25, 25, 2), *rng.uniform(-12, 12, 2), rng.uniform(-3, 3))
                for _ in range(k)
            ]
        )
        mask = rng.random(k) < 0.8
        yaw_rate = rng.uniform(-0.3, 0.3)
        t = 0.1 * np.arange(11)
        ego = np.column_stack([10 * t, 0.5 * yaw_rate * 10 * t**2, yaw_rate * t, 10 + 0 * t])
        got = first_collision(ego, rows, mask, BICYCLE.params, cfg)
        tok = rows[mask]
        centers = tok[None, :, :2] + t[1:, None, None] * tok[None, :, 4:6]
        hit = overlap(
            ego[1:, None, :2],
            ego[1:, None, 2],
            half_ego,
            centers,
            np.arctan2(tok[:, 3], tok[:, 2])[None],
            0.5 * tok[None, :, 6:8],
        )
        if hit.any():
            step, agent = np.argwhere(hit)[0]
            want = (int(step) + 1, int(np.flatnonzero(mask)[agent]))
            seen += 1
        else:
            want = (None, None)
        assert got == want
    assert seen >= 20


@pytest.mark.parametrize("speed", [0.0, 0.3, 4.0, 12.0, 31.0])
def test_hold_rollout_equals_the_refinement_rollout(speed):
    from planner.refinement import rollout_batch

    rng = np.random.default_rng(int(speed * 10))
    for _ in range(20):
        control = Control(
            int(rng.random() < 0.3), float(rng.uniform(0, 1)), float(rng.uniform(-1, 1))
        )
        if control.brake:
            control = Control(1, 0.0, control.steer)
        seq = np.tile(np.array(control.as_array()), (1, 10, 1))
        (want,) = rollout_batch([seq], speed, ACTUATION, BICYCLE)
        got = hold_rollout(control, speed, 10, ACTUATION, BICYCLE)
        np.testing.assert_allclose(got, want[0], rtol=0, atol=1e-12)


def braked_distance(speed: float, decel: float, steps: int = 30, dt: float = 0.1) -> float:
    """Distance of an Euler rollout braking at ``decel`` from ``speed`` (no fade above 0.5 m/s)."""
    return sum(dt * max(speed - decel * k * dt, 0.0) for k in range(steps))


def test_emergency_brake_only_when_the_ordinary_brake_hits_and_the_hard_one_does_not():
    cfg = GuardConfig()
    brake = Control(1, 0.0, 0.0)
    soft, hard = braked_distance(25.0, 4.0), braked_distance(25.0, 5.0)  # 57.6 m, 53.25 m
    assert soft == pytest.approx(57.6) and hard == pytest.approx(53.25)
    contact = BICYCLE.params.length / 2 + cfg.margin_m + 2.5  # centre distance at contact
    between = agent_row(contact + 0.5 * (soft + hard), 0.0)[None]
    reason = emergency_brake(brake, between, np.array([True]), 25.0, cfg, ACTUATION, BICYCLE)
    assert reason is not None and "5 m/s^2" in reason
    # far enough for 4 m/s^2 within the horizon: no emergency
    far = agent_row(contact + soft + 1.0, 0.0)[None]
    assert emergency_brake(brake, far, np.array([True]), 25.0, cfg, ACTUATION, BICYCLE) is None
    # so close that even 5 m/s^2 hits as soon: the ordinary brake stays, unless the emergency
    # brake is to slow an unavoidable impact ahead (and never one from behind)
    near = agent_row(contact + 1.0, 0.0)[None]
    plain = GuardConfig(emergency_unavoidable=False)
    assert emergency_brake(brake, near, np.array([True]), 25.0, plain, ACTUATION, BICYCLE) is None
    slower = GuardConfig()  # emergency_unavoidable, the default
    reason = emergency_brake(brake, near, np.array([True]), 25.0, slower, ACTUATION, BICYCLE)
    assert reason is not None and "unavoidable" in reason
    behind = agent_row(-(contact + 1.0), 0.0, vx=35.0)[None]
    mask = np.array([True])
    assert emergency_brake(brake, behind, mask, 25.0, slower, ACTUATION, BICYCLE) is None
    # nor one that crosses the ego's way ahead (the harder brake meets it no slower)
    crossing = agent_row(contact + 1.0, 0.0, yaw=math.pi / 2)[None]
    assert emergency_brake(brake, crossing, mask, 25.0, plain, ACTUATION, BICYCLE) is None
    assert emergency_brake(brake, crossing, mask, 25.0, slower, ACTUATION, BICYCLE) is None
    # a control that does not brake, or the emergency brake off: never
    cruise = Control(0, 0.3, 0.0)
    assert emergency_brake(cruise, between, np.array([True]), 25.0, cfg, ACTUATION, BICYCLE) is None
    off = GuardConfig(emergency_decel=None)
    assert emergency_brake(brake, between, np.array([True]), 25.0, off, ACTUATION, BICYCLE) is None


def test_emergency_accel_is_the_limit_and_fades_at_standstill():
    cfg = GuardConfig()
    assert emergency_accel(20.0, cfg, ACTUATION) == -5.0
    assert emergency_accel(0.25, cfg, ACTUATION) == pytest.approx(-2.5)
    assert emergency_accel(0.0, cfg, ACTUATION) == 0.0
    with pytest.raises(ValueError, match="off"):
        emergency_accel(10.0, GuardConfig(emergency_decel=None), ACTUATION)


def lane_tokens(*ys: float, points: int = 20, spacing: float = 5.0):
    """Straight lanes along x at the given lateral offsets, from 20 m behind the ego."""
    lanes = np.zeros((len(ys), points, len(LANE_FEATURES)))
    for m, y in enumerate(ys):
        lanes[m, :, LANE_FEATURES.index("x")] = -20.0 + spacing * np.arange(points)
        lanes[m, :, LANE_FEATURES.index("y")] = y
        lanes[m, :, LANE_FEATURES.index("cos_yaw")] = 1.0
    return lanes, np.ones((len(ys), points), dtype=bool)


def test_on_lanes_measures_the_distance_to_the_centrelines():
    lanes, mask = lane_tokens(0.0, -4.0)
    on = np.array([[0.0, 0.0], [10.0, -2.4], [30.0, -4.0]])
    assert on_lanes(on, lanes, mask, 2.5)
    assert not on_lanes(np.array([[0.0, 0.0], [10.0, 2.6]]), lanes, mask, 2.5)
    # between two points of a lane counts (the segment, not only its points)
    assert on_lanes(np.array([[2.5, 2.4]]), lanes, mask, 2.5)
    assert not on_lanes(on, lanes, np.zeros_like(mask), 2.5)


ALONGSIDE = agent_row(0.0, -2.6, vx=20.0)[None]
"""A car in the lane to the ego's left, level with it and as fast (20 m/s)."""


def hits(control: Control, agents: np.ndarray, speed: float, cfg: GuardConfig) -> bool:
    states = hold_rollout(control, speed, cfg.steps, ACTUATION, BICYCLE, cfg.dt)
    return (
        first_collision(states, agents, np.ones(len(agents), bool), BICYCLE.params, cfg)[0]
        is not None
    )


def test_the_escape_steer_is_the_smallest_change_that_misses_a_car_alongside():
    drift = Control(0, 0.3, -0.3)  # steering into the car alongside
    plain = GuardConfig(escape_steers=())
    assert hits(drift, ALONGSIDE, 20.0, plain)
    assert hits(Control(1, 0.0, -0.3), ALONGSIDE, 20.0, plain)  # braking does not escape
    lanes = lane_tokens(0.0, -4.0)
    # without escape steers the guard cannot avoid it: whatever it returns still hits
    control, _ = guard_control(
        drift, ALONGSIDE, np.array([True]), 20.0, plain, ACTUATION, BICYCLE, lanes
    )
    assert hits(control, ALONGSIDE, 20.0, plain)
    cfg = GuardConfig()
    assert cfg.escape_steers == ESCAPE_STEERS  # the default
    control, reason = guard_control(
        drift, ALONGSIDE, np.array([True]), 20.0, cfg, ACTUATION, BICYCLE, lanes
    )
    assert "steering" in reason and control.steer in ESCAPE_STEERS
    assert control.brake == 0 and control.throttle == drift.throttle  # holding, not braking
    assert not hits(control, ALONGSIDE, 20.0, cfg)
    closer = [s for s in ESCAPE_STEERS if abs(s - drift.steer) < abs(control.steer - drift.steer)]
    assert closer and all(hits(Control(0, 0.3, s), ALONGSIDE, 20.0, cfg) for s in closer)
    assert all(hits(Control(1, 0.0, s), ALONGSIDE, 20.0, cfg) for s in closer)


def test_the_guard_does_not_steer_off_the_observed_lanes_or_without_them():
    drift = Control(0, 0.3, -0.3)
    cfg = GuardConfig(escape_steers=ESCAPE_STEERS)
    plain = guard_control(
        drift, ALONGSIDE, np.array([True]), 20.0, GuardConfig(escape_steers=()), ACTUATION, BICYCLE
    )
    # the only lanes are 4 m and 8 m to the left: no escape keeps the ego on them
    far = lane_tokens(-4.0, -8.0)
    assert (
        guard_control(drift, ALONGSIDE, np.array([True]), 20.0, cfg, ACTUATION, BICYCLE, far)
        == plain
    )
    assert guard_control(drift, ALONGSIDE, np.array([True]), 20.0, cfg, ACTUATION, BICYCLE) == plain
    # a stopped car ahead is still met by the brake, as without escape steers
    ahead = agent_row(9.0, 0.0)[None]
    cruise = Control(0, 0.5, 0.0)
    got = guard_control(
        cruise, ahead, np.array([True]), 10.0, cfg, ACTUATION, BICYCLE, lane_tokens(0.0)
    )
    assert got[0] == Control(1, 0.0, 0.0) and got[1].endswith("braking")


@pytest.mark.parametrize("bad", [(1.5,), (float("nan"),), ("0.1",), (True,)])
def test_bad_escape_steers_are_named(bad):
    with pytest.raises(ValueError, match="escape_steers"):
        GuardConfig(escape_steers=bad)


def first_hit_step(control: Control, agents: np.ndarray, speed: float, cfg: GuardConfig):
    states = hold_rollout(control, speed, cfg.steps, ACTUATION, BICYCLE, cfg.dt)
    return first_collision(states, agents, np.ones(len(agents), bool), BICYCLE.params, cfg)[0]


def test_the_guard_brakes_into_an_unavoidable_hit_ahead_and_not_behind():
    cruise = Control(0, 0.3, 0.0)
    cfg = GuardConfig()
    # a stopped car 0.6 m beyond the bumpers and margins at 20 m/s: holding and braking both
    # overlap it at the first step (Euler: the position moves before the brake acts)
    ahead = agent_row(6.0, 0.0)[None]
    assert first_hit_step(cruise, ahead, 20.0, cfg) == 1
    assert first_hit_step(Control(1, 0.0, 0.0), ahead, 20.0, cfg) == 1
    for lanes in (None, lane_tokens(0.0, -4.0)):
        control, reason = guard_control(
            cruise, ahead, np.array([True]), 20.0, cfg, ACTUATION, BICYCLE, lanes
        )
        assert control == Control(1, 0.0, 0.0) and "unavoidable" in reason
        # the ablation keeps the held control, as before
        off = dataclasses.replace(cfg, brake_unavoidable=False)
        assert guard_control(
            cruise, ahead, np.array([True]), 20.0, off, ACTUATION, BICYCLE, lanes
        ) == (cruise, None)
    # the same overlap from behind (a car 6 m back closing at 40 m/s): braking would only
    # make the rear impact harder, so the held control stays
    behind = agent_row(-6.0, 0.0, vx=40.0)[None]
    assert first_hit_step(cruise, behind, 20.0, cfg) == first_hit_step(
        Control(1, 0.0, 0.0), behind, 20.0, cfg
    )
    assert guard_control(cruise, behind, np.array([True]), 20.0, cfg, ACTUATION, BICYCLE) == (
        cruise,
        None,
    )


def test_brake_unavoidable_must_be_a_bool():
    with pytest.raises(ValueError, match="brake_unavoidable.*'yes'"):
        GuardConfig(brake_unavoidable="yes")


def test_leaders_are_ahead_in_the_egos_way_and_driving_its_way():
    rows = np.stack(
        [
            agent_row(15.0, 0.5),  # ahead in the lane
            agent_row(-15.0, 0.0),  # behind
            agent_row(15.0, 3.5),  # the next lane
            agent_row(15.0, 0.0, yaw=math.pi),  # oncoming
            agent_row(15.0, -1.9, yaw=0.5),  # ahead, turning slightly
        ]
    )
    got = leaders(rows, np.ones(5, bool), 2.0)
    assert got.tolist() == [True, False, False, False, True]
    assert not leaders(rows, np.zeros(5, bool), 2.0).any()


def test_the_leaders_check_brakes_earlier_for_a_slower_car_ahead_only():
    cruise = Control(0, 0.3, 0.0)
    near = GuardConfig(follow_horizon_s=None)
    follow = dataclasses.replace(near, follow_horizon_s=2.0)
    # 25 m/s, 14 m behind a car at 20 m/s: the bumpers (8.6 m apart with the margins) meet
    # after about 1.9 s of holding; a brake from now never meets it
    ahead = agent_row(14.0, 0.0, vx=20.0)[None]
    steps = follow.follow_horizon_s / follow.dt
    long = dataclasses.replace(near, horizon_s=2.0)
    assert 1.0 / near.dt < first_hit_step(cruise, ahead, 25.0, long) <= steps
    assert first_hit_step(Control(1, 0.0, 0.0), ahead, 25.0, long) is None
    assert guard_control(cruise, ahead, np.array([True]), 25.0, near, ACTUATION, BICYCLE) == (
        cruise,
        None,
    )
    control, reason = guard_control(
        cruise, ahead, np.array([True]), 25.0, follow, ACTUATION, BICYCLE
    )
    assert control == Control(1, 0.0, 0.0) and "leader 0" in reason
    # the same car in the next lane, reached only by holding a lane-change steer for 2 s, is
    # not a leader: the held steer is no forecast of a lane change that long
    change = Control(0, 0.3, 0.1)
    beside = agent_row(14.0, 3.5, vx=20.0)[None]
    assert first_hit_step(change, beside, 25.0, long) is not None
    assert guard_control(change, beside, np.array([True]), 25.0, follow, ACTUATION, BICYCLE) == (
        change,
        None,
    )


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), "2", True, 0.05])
def test_bad_follow_horizon_is_named(bad):
    with pytest.raises(ValueError, match="follow_horizon_s"):
        GuardConfig(follow_horizon_s=bad)


def test_crossers_move_across_or_against_the_egos_heading():
    rows = np.stack(
        [
            agent_row(20.0, 15.0, vx=0.0, vy=-7.0, yaw=-math.pi / 2),  # crossing from the right
            agent_row(30.0, -3.5, vx=-10.0, yaw=math.pi),  # oncoming
            agent_row(15.0, 0.0, vx=10.0),  # ahead, the ego's way
            agent_row(20.0, 15.0, yaw=-math.pi / 2),  # waiting at its line
            agent_row(20.0, -15.0, vx=4.0, vy=4.0, yaw=math.pi / 4 + 0.05),  # just past 45 deg
        ]
    )
    assert crossers(rows, np.ones(5, bool)).tolist() == [True, True, False, False, True]
    assert not crossers(rows, np.zeros(5, bool)).any()


def crossing_lane(x: float, points: int = 20, spacing: float = 5.0):
    """One lane token polyline across the ego's way at ``x``, driven towards -y."""
    lane = np.zeros((1, points, len(LANE_FEATURES)))
    lane[0, :, LANE_FEATURES.index("x")] = x
    lane[0, :, LANE_FEATURES.index("y")] = 40.0 - spacing * np.arange(points)
    lane[0, :, LANE_FEATURES.index("sin_yaw")] = -1.0
    return lane, np.ones((1, points), bool)


@pytest.mark.parametrize("with_lanes", [False, True])
def test_the_crossing_check_stops_short_of_a_crossing_cars_way_but_never_in_it(with_lanes):
    cruise = Control(0, 0.3, 0.0)
    lanes = crossing_lane(20.0) if with_lanes else None
    base = GuardConfig()
    crossing = dataclasses.replace(base, crossing_horizon_s=3.0, crossing_brake_delay_s=0.0)
    mask = np.array([True])
    # the ego at 8 m/s reaches x = 20 in about 2.5 s, the car from the right at 7 m/s the
    # ego's line (y = 0) in about 2.1 s: the 1 s and the leaders' checks see nothing
    car = agent_row(20.0, 15.0, vy=-7.0, yaw=-math.pi / 2)[None]
    assert guard_control(cruise, car, mask, 8.0, base, ACTUATION, BICYCLE, lanes) == (cruise, None)
    control, reason = guard_control(cruise, car, mask, 8.0, crossing, ACTUATION, BICYCLE, lanes)
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason
    # in its way already (the car's lane 8 m ahead, within the stop): going on takes the car's
    # time gap, but braking would stop the ego in its path when it arrives
    inside = agent_row(8.0, 17.7, vy=-7.0, yaw=-math.pi / 2)[None]
    lanes = crossing_lane(8.0) if with_lanes else None
    no_gap = dataclasses.replace(crossing, crossing_gap_s=0.0)
    assert guard_control(cruise, inside, mask, 8.0, no_gap, ACTUATION, BICYCLE, lanes)[1] is None
    assert guard_control(cruise, inside, mask, 8.0, crossing, ACTUATION, BICYCLE, lanes) == (
        cruise,
        None,
    )
    # a car that has crossed already and drives away is no reason to wait
    gone = agent_row(20.0, -6.0, vy=-7.0, yaw=-math.pi / 2)[None]
    assert guard_control(cruise, gone, mask, 8.0, crossing, ACTUATION, BICYCLE) == (cruise, None)
    # a braking ego is left alone
    brake = Control(1, 0.0, 0.0)
    assert guard_control(brake, car, mask, 8.0, crossing, ACTUATION, BICYCLE) == (brake, None)


def test_the_crossing_gap_keeps_the_ego_out_of_the_way_just_ahead_of_a_car():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    # the ego (at 10 m/s) is past the car's line (x = 25) a few tenths of a second before the
    # car gets there, and can stop short of it
    car = agent_row(25.0, 24.0, vy=-7.0, yaw=-math.pi / 2)[None]
    no_gap = GuardConfig(crossing_horizon_s=3.0, crossing_gap_s=0.0, crossing_brake_delay_s=0.0)
    assert guard_control(cruise, car, mask, 10.0, no_gap, ACTUATION, BICYCLE) == (cruise, None)
    gap = dataclasses.replace(no_gap, crossing_gap_s=1.5)
    control, reason = guard_control(cruise, car, mask, 10.0, gap, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"crossing_horizon_s": 0.0}, "crossing_horizon_s"),
        ({"crossing_horizon_s": "3"}, "crossing_horizon_s"),
        ({"crossing_horizon_s": 0.05}, "crossing_horizon_s"),
        ({"crossing_gap_s": -0.5}, "crossing_gap_s"),
        ({"crossing_gap_s": float("nan")}, "crossing_gap_s"),
        ({"crossing_gap_s": True}, "crossing_gap_s"),
        ({"crossing_forecast": "straight"}, "crossing_forecast"),
        ({"crossing_margin_m": -0.1}, "crossing_margin_m"),
        ({"crossing_margin_m": "1"}, "crossing_margin_m"),
    ],
)
def test_bad_crossing_settings_are_named(kwargs, named):
    with pytest.raises(ValueError, match=named):
        GuardConfig(**kwargs)


def test_the_leaders_headway_brakes_behind_a_leader_that_is_too_close():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    plain = GuardConfig()
    headway = dataclasses.replace(plain, follow_headway_s=0.5)
    # both at 25 m/s, 14 m between the centres: 8.6 m between the bumpers (with the margins),
    # a headway of 0.34 s; holding the throttle never reaches the car itself
    close = agent_row(14.0, 0.0, vx=25.0)[None]
    assert guard_control(cruise, close, mask, 25.0, plain, ACTUATION, BICYCLE) == (cruise, None)
    control, reason = guard_control(cruise, close, mask, 25.0, headway, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "leader 0" in reason
    # 1 s of headway (30 m between the centres) is more than the 0.5 s it keeps
    far = agent_row(30.0, 0.0, vx=25.0)[None]
    assert guard_control(cruise, far, mask, 25.0, headway, ACTUATION, BICYCLE) == (cruise, None)
    with pytest.raises(ValueError, match="follow_headway_s"):
        GuardConfig(follow_headway_s=-0.1)


def test_along_route_keeps_the_distances_and_follows_the_route():
    states = hold_rollout(Control(0, 0.3, 0.0), 8.0, 30, ACTUATION, BICYCLE)
    # a left turn: 10 m straight on, then a quarter circle of radius 10 m (y to the right,
    # so a left turn goes to negative y)
    angle = np.linspace(0.0, math.pi / 2, 16)
    turn = np.column_stack([10.0 + 10.0 * np.sin(angle), -10.0 * (1.0 - np.cos(angle))])
    route = np.vstack([np.column_stack([np.arange(1.0, 10.0), np.zeros(9)]), turn])
    moved = along_route(states, route)
    driven = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(states[:, :2], axis=0).T))])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(moved[:, :2], axis=0).T))])
    # the same distance along a chord of the polyline: equal to 1e-9 on straight pieces,
    # shorter by at most the chord error of a 6-degree step on the arc
    assert np.all(arc <= driven + 1e-9) and np.all(driven - arc <= 0.01 * driven + 1e-9)
    assert np.allclose(moved[:, 3], states[:, 3])
    assert moved[-1, 1] < -5.0 and moved[-1, 2] < -1.0  # turned left with the route
    # past the route's end it goes on straight
    far = along_route(states, np.array([[2.0, 0.0], [4.0, 0.0]]))
    assert np.allclose(far[:, 1], 0.0) and np.isclose(far[-1, 0], driven[-1])
    with pytest.raises(ValueError, match="route"):
        along_route(states, np.zeros((3, 3)))


def test_the_crossing_check_drives_the_route_through_a_left_turn():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    crossing = GuardConfig(crossing_horizon_s=3.0, crossing_brake_delay_s=0.0)
    angle = np.linspace(0.0, math.pi / 2, 16)
    turn = np.column_stack([10.0 + 10.0 * np.sin(angle), -10.0 * (1.0 - np.cos(angle))])
    route = np.vstack([np.column_stack([np.arange(5.0, 10.0), np.zeros(5)]), turn])
    # an oncoming car in the lane to the left reaches the turn's crossing (x = 17.6) in
    # about 2.2 s, as the ego does; holding the straight steer never meets it
    oncoming = agent_row(40.0, -3.5, vx=-10.0, yaw=math.pi)[None]
    assert guard_control(cruise, oncoming, mask, 8.0, crossing, ACTUATION, BICYCLE) == (
        cruise,
        None,
    )
    control, reason = guard_control(
        cruise, oncoming, mask, 8.0, crossing, ACTUATION, BICYCLE, route=route
    )
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason
    # driving straight on (the route straight ahead) it is no reason to wait
    straight = np.column_stack([np.arange(5.0, 55.0, 5.0), np.zeros(10)])
    assert guard_control(
        cruise, oncoming, mask, 8.0, crossing, ACTUATION, BICYCLE, route=straight
    ) == (cruise, None)


def test_road_keeping_takes_the_smallest_steer_change_that_stays_on_the_lanes():
    lanes = lane_tokens(0.0)
    mask = np.zeros(1, bool)
    nobody = agent_row(50.0, 0.0)[None]
    drift = Control(0, 0.3, 0.6)
    keep = GuardConfig(road_half_width_m=1.0)
    held = hold_rollout(drift, 10.0, keep.steps, ACTUATION, BICYCLE)
    assert not on_lanes(held, *lanes, 1.0)
    control, reason = guard_control(drift, nobody, mask, 10.0, keep, ACTUATION, BICYCLE, lanes)
    assert "leaves the road" in reason and control.throttle == drift.throttle
    kept = hold_rollout(control, 10.0, keep.steps, ACTUATION, BICYCLE)
    assert on_lanes(kept, *lanes, 1.0)
    # the smallest change: 0.05 less would still leave the lane
    less = Control(0, 0.3, round(control.steer + 0.05, 2))
    assert not on_lanes(hold_rollout(less, 10.0, keep.steps, ACTUATION, BICYCLE), *lanes, 1.0)
    # off (None), without lanes, and for an ego that is off the lanes already
    no_road = GuardConfig(road_half_width_m=None)
    assert guard_control(drift, nobody, mask, 10.0, no_road, ACTUATION, BICYCLE, lanes)[1] is None
    assert GuardConfig().road_half_width_m == 2.0 and GuardConfig().crossing_horizon_s == 3.0
    assert guard_control(drift, nobody, mask, 10.0, keep, ACTUATION, BICYCLE)[1] is None
    off = lane_tokens(3.0)
    assert guard_control(drift, nobody, mask, 10.0, keep, ACTUATION, BICYCLE, off)[1] is None
    with pytest.raises(ValueError, match="road_half_width_m"):
        GuardConfig(road_half_width_m=0.0)


def test_the_crossing_check_brakes_only_when_braking_later_would_not_stop_short():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    now = GuardConfig(crossing_horizon_s=3.0, crossing_brake_delay_s=0.0)
    later = dataclasses.replace(now, crossing_brake_delay_s=0.5)
    # the car from the right of the first test: at 8 m/s and 20 m from its lane the ego can
    # hold the throttle 0.5 s more and still stop short
    car = agent_row(20.0, 15.0, vy=-7.0, yaw=-math.pi / 2)[None]
    assert guard_control(cruise, car, mask, 8.0, now, ACTUATION, BICYCLE)[0].brake
    assert guard_control(cruise, car, mask, 8.0, later, ACTUATION, BICYCLE) == (cruise, None)
    # 4 m nearer, half a second later it could not: it brakes now
    near = agent_row(16.0, 15.0, vy=-7.0, yaw=-math.pi / 2)[None]
    control, reason = guard_control(cruise, near, mask, 8.0, later, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason
    with pytest.raises(ValueError, match="crossing_brake_delay_s"):
        GuardConfig(crossing_brake_delay_s=-1.0)


def test_hold_rollout_brakes_from_brake_after_on():
    cruise = Control(0, 0.3, 0.1)
    states = hold_rollout(cruise, 8.0, 20, ACTUATION, BICYCLE, brake_after=5)
    held = hold_rollout(cruise, 8.0, 5, ACTUATION, BICYCLE)
    assert np.array_equal(states[:6], held)
    assert np.all(np.diff(states[5:, 3]) < 0)
    braked = hold_rollout(Control(1, 0.0, 0.1), 8.0, 20, ACTUATION, BICYCLE, brake_after=0)
    assert np.array_equal(braked, hold_rollout(Control(1, 0.0, 0.1), 8.0, 20, ACTUATION, BICYCLE))


def test_the_crossing_margin_widens_the_clearance_to_a_crossing_car():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    base = GuardConfig(
        crossing_horizon_s=3.0,
        crossing_gap_s=0.0,
        crossing_rear_gap_s=0.0,
        crossing_brake_delay_s=0.0,
    )
    # a car crossing from the right just ahead of where the held ego gets to: clear with the
    # 0.2 m margin, not with 1.5 m
    car = agent_row(24.5, 12.0, vy=-7.0, yaw=-math.pi / 2)[None]
    wide = dataclasses.replace(base, crossing_margin_m=1.5)
    assert guard_control(cruise, car, mask, 8.0, base, ACTUATION, BICYCLE) == (cruise, None)
    control, reason = guard_control(cruise, car, mask, 8.0, wide, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason


def test_the_crossing_check_can_judge_the_stop_with_the_emergency_brake():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    base = GuardConfig(crossing_horizon_s=3.0, crossing_brake_delay_s=0.0)
    hard = dataclasses.replace(base, crossing_hard_stop=True)
    # at 10 m/s, a crossing car's lane 15 m ahead: 4 m/s^2 stops in it, 5 m/s^2 short of it
    car = agent_row(15.0, 14.0, vy=-7.0, yaw=-math.pi / 2)[None]
    assert guard_control(cruise, car, mask, 10.0, base, ACTUATION, BICYCLE) == (cruise, None)
    control, reason = guard_control(cruise, car, mask, 10.0, hard, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason
    # and the emergency brake then takes the step to 5 m/s^2
    assert emergency_brake(control, car, mask, 10.0, hard, ACTUATION, BICYCLE) is not None
    with pytest.raises(ValueError, match="crossing_hard_stop"):
        GuardConfig(crossing_hard_stop=1)


def test_the_crossing_check_sees_a_car_pulling_away_from_its_stop():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    lanes, lane_mask = crossing_lane(20.0)
    lanes[..., LANE_FEATURES.index("speed_limit")] = 10.0
    speed_up = GuardConfig(crossing_brake_delay_s=0.0)
    steady = dataclasses.replace(speed_up, crossing_speed_up=False)
    # a car from the right standing 15 m from the ego's line (a priority car that waited for
    # other traffic), seen pulling away at 5 m/s^2: to its lane's 10 m/s limit it is at the
    # ego's line in about 2.4 s, when the ego at 8 m/s gets to x = 20; at its own speed, never
    for speed in (0.0, 0.3):
        car = agent_row(20.0, 15.0, vy=-speed, yaw=-math.pi / 2)[None]
        scene = (car, mask, 8.0)
        pulling = np.array([5.0])
        control, reason = guard_control(
            cruise, *scene, speed_up, ACTUATION, BICYCLE, (lanes, lane_mask), pulling
        )
        assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason
        assert guard_control(
            cruise, *scene, steady, ACTUATION, BICYCLE, (lanes, lane_mask), pulling
        ) == (cruise, None)
        # standing still, or on a lane with no speed limit to speed up to: no reason to brake
        assert guard_control(
            cruise, *scene, speed_up, ACTUATION, BICYCLE, (lanes, lane_mask), np.zeros(1)
        ) == (cruise, None)
        no_limit = crossing_lane(20.0)
        assert guard_control(cruise, *scene, speed_up, ACTUATION, BICYCLE, no_limit, pulling) == (
            cruise,
            None,
        )
    assert crossers(car, mask, accelerations=np.array([5.0])).tolist() == [True]
    assert crossers(car, mask, accelerations=np.zeros(1)).tolist() == [False]
    with pytest.raises(ValueError, match="crossing_speed_up"):
        GuardConfig(crossing_speed_up="on")


def test_the_crossing_rear_gap_keeps_the_ego_off_a_crossing_cars_tail():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    tail = GuardConfig(crossing_brake_delay_s=0.0, crossing_rear_gap_s=0.0, crossing_margin_m=0.2)
    rear = dataclasses.replace(tail, crossing_rear_gap_s=0.5)
    # a car crossing at 7 m/s 12 m ahead: the ego at 6 m/s gets to its way in 1.4 s, when the
    # car's tail is 0.1 m past the ego's box (with the 0.2 m margin): clear without a rear
    # gap; half a second of the car's travel behind it (3.5 m) makes the check brake
    car = agent_row(12.0, -6.0, vy=7.0, yaw=math.pi / 2)[None]
    assert guard_control(cruise, car, mask, 6.0, tail, ACTUATION, BICYCLE) == (cruise, None)
    control, reason = guard_control(cruise, car, mask, 6.0, rear, ACTUATION, BICYCLE)
    assert control == Control(1, 0.0, 0.0) and "crossing agent 0" in reason
    # 4 m farther on, its tail is past by more than that gap: no reason to wait
    past = agent_row(12.0, -2.0, vy=7.0, yaw=math.pi / 2)[None]
    assert guard_control(cruise, past, mask, 6.0, rear, ACTUATION, BICYCLE) == (cruise, None)
    with pytest.raises(ValueError, match="crossing_rear_gap_s"):
        GuardConfig(crossing_rear_gap_s=-0.5)


def test_a_held_crossing_brake_does_not_wait_for_the_last_moment_again():
    cruise = Control(0, 0.3, 0.0)
    mask = np.array([True])
    delay = GuardConfig(crossing_brake_delay_s=0.5)
    hold = dataclasses.replace(delay, crossing_hold_speed=2.0)
    # 20 m from the crossing car's lane at 8 m/s the delay lets the ego go on ...
    car = agent_row(20.0, 15.0, vy=-7.0, yaw=-math.pi / 2)[None]
    assert guard_control(cruise, car, mask, 8.0, hold, ACTUATION, BICYCLE) == (cruise, None)
    # ... but not once the check is braking for it: the brake is held
    control, reason = guard_control(
        cruise, car, mask, 8.0, hold, ACTUATION, BICYCLE, crossing_braking=True
    )
    assert control == Control(1, 0.0, 0.0) and crossing_braked(reason)
    assert guard_control(
        cruise, car, mask, 8.0, delay, ACTUATION, BICYCLE, crossing_braking=True
    ) == (cruise, None)
    # a car that has crossed is no reason to hold it
    gone = agent_row(20.0, -8.0, vy=-7.0, yaw=-math.pi / 2)[None]
    assert guard_control(
        cruise, gone, mask, 8.0, hold, ACTUATION, BICYCLE, crossing_braking=True
    ) == (cruise, None)
    assert not crossing_braked(None) and not crossing_braked("guard: holding the control hits")
    # slower than the hold speed, the delay applies again: the ego may inch forward
    slow = dataclasses.replace(hold, crossing_hold_speed=9.0)
    assert guard_control(
        cruise, car, mask, 8.0, slow, ACTUATION, BICYCLE, crossing_braking=True
    ) == (cruise, None)
    with pytest.raises(ValueError, match="crossing_hold_speed"):
        GuardConfig(crossing_hold_speed=-1.0)


def test_neighbour_lanes_are_the_lanes_beside_the_ego_running_its_way():
    lanes, mask = lane_tokens(0.0, -4.0, 4.0, -8.0, 12.0)
    oncoming, oncoming_mask = lane_tokens(-7.5)
    oncoming[..., LANE_FEATURES.index("cos_yaw")] = -1.0
    tokens = np.concatenate([lanes, oncoming])
    valid = np.concatenate([mask, oncoming_mask])
    # not its own lane, not the oncoming one (nor the -8 lane hidden by it: counted once),
    # not one 12 m away; the nearest first
    assert neighbour_lanes(tokens, valid) == [-4.0, 4.0]
    # a lane that ends behind the ego does not count
    valid[1, :] = False
    valid[1, :3] = True  # x = -20 .. -10
    assert neighbour_lanes(tokens, valid) == [4.0]


def test_the_lane_change_rollout_settles_on_the_target_lane_within_the_steer_limit():
    speed = 25.0
    states = hold_rollout(Control(0, 0.3, 0.0), speed, 50, ACTUATION, BICYCLE, lateral_target=-4.0)
    assert abs(states[-1, 1] + 4.0) < 0.2 and abs(states[-1, 2]) < 0.02
    assert states[:, 1].min() > -4.0 - 0.3  # no more than a small overshoot
    # the steer law asks for the full steer at first, towards the target, and then less
    assert lane_change_steer(-4.0, 0.0, speed, ACTUATION.lateral_accel_ref) == -1.0
    assert lane_change_steer(4.0, 0.0, speed, ACTUATION.lateral_accel_ref) == 1.0
    assert abs(lane_change_steer(0.0, -0.05, speed, ACTUATION.lateral_accel_ref)) < 1.0
    # lateral acceleration from the rollout (finite differences of the heading) within the
    # actuation map's full-steer reference, 6 m/s^2 (plus the Euler step's rounding)
    yaw_rate = np.diff(states[:, 2]) / 0.1
    assert np.abs(states[1:, 3] * yaw_rate).max() <= ACTUATION.lateral_accel_ref * 1.05


# the ego at 25 m/s, a lead 16 m ahead at 21 m/s braking at 6 m/s^2 to a stop, harder than the
# ego can (it is hit within 3 s however the ego brakes); the lane on the left is free
HARD_BRAKER = agent_row(16.0, 0.0, vx=21.0)[None]
HARD_BRAKE = np.array([-6.0])


def test_the_guard_changes_lanes_when_braking_does_not_stop_short_of_the_leader():
    cruise = Control(0, 0.3, 0.0)
    lanes = lane_tokens(0.0, -4.0)
    args = (HARD_BRAKER, np.array([True]), 25.0)
    braking = GuardConfig()  # the default: off
    control, reason = guard_control(cruise, *args, braking, ACTUATION, BICYCLE, lanes, HARD_BRAKE)
    assert control.brake and control.steer == 0.0
    for when in ("after", "first"):
        config = GuardConfig(lane_change_escape=when)
        control, reason = guard_control(
            cruise, *args, config, ACTUATION, BICYCLE, lanes, HARD_BRAKE
        )
        assert control.steer < -0.5 and "changing to the lane at y = -4.0 m" in reason
    # a car level with the ego in that lane: no lane change, the brake
    beside = np.concatenate([HARD_BRAKER, agent_row(0.0, -4.0, vx=25.0)[None]])
    config = GuardConfig(lane_change_escape="after")
    control, reason = guard_control(
        cruise,
        beside,
        np.array([True, True]),
        25.0,
        config,
        ACTUATION,
        BICYCLE,
        lanes,
        np.array([-6.0, 0.0]),
    )
    assert control.brake and "changing" not in reason
    # a lead that braking does stop short of (it brakes at 2 m/s^2): the brake, no lane change
    control, reason = guard_control(
        cruise, *args, config, ACTUATION, BICYCLE, lanes, np.array([-2.0])
    )
    assert reason is None or "changing" not in reason


def test_bad_lane_change_escape_is_named():
    with pytest.raises(ValueError, match="lane_change_escape.*'sometimes'"):
        GuardConfig(lane_change_escape="sometimes")
