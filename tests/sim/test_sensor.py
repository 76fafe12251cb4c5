"""The occluding sensor: line of sight against boxes, on a hand-made scene and random ones."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sim.observation import ObservationBuilder, ObservationConfig
from sim.sensor import box_corners, outline_points, visible_agents, visible_fraction

EGO = np.array([0.0, 0.0])


def _box(x, y, yaw=0.0, length=5.0, width=2.0):
    return [x, y, yaw, length, width]


def test_a_car_behind_the_car_ahead_is_hidden():
    boxes = np.array([_box(10, 0), _box(20, 0), _box(20, 4)])  # lead, behind it, next lane
    seen = visible_fraction(EGO, boxes, np.ones(3, dtype=bool))
    assert seen[1] == 0.0
    assert seen[0] == 0.25  # straight behind it, only its rear side (3 of 12 points) shows
    assert seen[2] > 0.15
    assert visible_agents(EGO, boxes, np.ones(3, dtype=bool)).tolist() == [True, False, True]
    # a marker that is not solid does not hide anything
    assert visible_agents(EGO, boxes, np.array([False, True, True])).tolist() == [True] * 3


def _inside(points, box):
    x, y, yaw, length, width = box
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = points[..., 0] - x, points[..., 1] - y
    along, across = c * dx + s * dy, -s * dx + c * dy
    return (np.abs(along) < 0.5 * length - 1e-6) & (np.abs(across) < 0.5 * width - 1e-6)


def _reference_fraction(origin, boxes, per_side=3, samples=2000):
    """Ray marching: a sight line is blocked if a sample strictly inside any box precedes it."""
    points = outline_points(boxes, per_side)
    t = np.linspace(0.0, 1.0, samples)[1:-1]
    out = []
    for i in range(boxes.shape[0]):
        free = 0
        for point in points[i]:
            line = origin + t[:, None] * (point - origin)
            if not any(_inside(line, box).any() for box in boxes):
                free += 1
        out.append(free / points.shape[1])
    return np.array(out)


def test_visibility_agrees_with_ray_marching_on_random_scenes():
    rng = np.random.default_rng(7)
    for _ in range(5):
        boxes = np.column_stack(
            [
                rng.uniform(5, 40, 8),
                rng.uniform(-12, 12, 8),
                rng.uniform(-np.pi, np.pi, 8),
                np.full(8, 5.0),
                np.full(8, 2.0),
            ]
        )
        fast = visible_fraction(EGO, boxes, np.ones(8, dtype=bool))
        slow = _reference_fraction(EGO, boxes)
        # a sight line grazing a corner may fall either side of the marching samples
        assert np.abs(fast - slow).max() <= 1.0 / 12 + 1e-9


def test_corners_are_counter_clockwise():
    corners = box_corners(np.array([_box(0, 0, 0.0, 4.0, 2.0)]))[0]
    np.testing.assert_allclose(corners, [[2, 1], [-2, 1], [-2, -1], [2, -1]])


def _vehicle(x, y, heading=0.0, speed=10.0):
    return SimpleNamespace(
        position=np.array([x, y]), heading=heading, speed=speed, LENGTH=5.0, WIDTH=2.0
    )


def test_the_observation_drops_hidden_agents_only_with_the_occluding_sensor():
    ego = _vehicle(0.0, 0.0)
    ego.lane, ego.action = None, {}
    road = SimpleNamespace(
        vehicles=[ego, _vehicle(10, 0), _vehicle(20, 0), _vehicle(20, 4)],
        objects=[],
        network=SimpleNamespace(graph={}),
    )
    builder = ObservationBuilder(ObservationConfig(sensor="occluded"))
    builder.lane_tokens = lambda network, pose: (
        np.zeros((10, 20, 5)),
        np.zeros((10, 20), dtype=bool),
        np.zeros((10, 20)),
    )
    seen = builder.build(road, ego)
    assert seen.agent_mask.sum() == 2
    assert sorted(seen.agents[seen.agent_mask, 0].round(1).tolist()) == [10.0, 20.0]
    assert seen.agents[seen.agent_mask][:, 1].round(1).tolist().count(4.0) == 1
    full = ObservationBuilder()
    full.lane_tokens = builder.lane_tokens
    assert full.build(road, ego).agent_mask.sum() == 3
    with pytest.raises(ValueError, match="sensor must be one of"):
        ObservationConfig(sensor="lidar")


def test_the_occluding_sensor_hides_the_stopped_car_of_brake_reveal_for_a_while():
    """In closed loop: the stopped car behind the lead is seen later than with the full sensor."""
    from planner.registry import make_policy
    from sim.runner import Episode

    episode = Episode(
        make_policy("idm"),
        "hydranext/brake-reveal-v0",
        100_000,
        observation=ObservationConfig(sensor="occluded"),
    )
    full = ObservationBuilder()
    hidden = 0
    try:
        while not episode.done:
            seen = episode.observe()
            everything = full.build(episode.core.road, episode.core.ego, episode.route)
            assert seen.agent_mask.sum() <= everything.agent_mask.sum()
            hidden += int(seen.agent_mask.sum() < everything.agent_mask.sum())
            episode.apply(episode.policy.act(seen, episode.context), 0.0)
    finally:
        episode.close()
    assert hidden >= 10
