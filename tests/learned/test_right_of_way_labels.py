"""The right-of-way label: hand-made crossings and a plain-Python reference on random scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learned.labels import LabelConfig, anchor_states_10hz, metric_labels
from learned.right_of_way_labels import right_of_way_labels
from learned.schema import NO_CONFLICT_ZONE

K, R, T = 3, 40, 30
GAP, RADIUS = 2.0, 2.5


def straight_anchor(speed: float) -> np.ndarray:
    """An anchor along +x at ``speed`` [m/s]."""
    a = np.zeros((6, 2))
    a[:, 0] = speed * 0.5 * np.arange(1, 7)
    return a


def scene(s: int = 1) -> dict[str, np.ndarray]:
    """A straight route along +x, a conflict zone from 10 to 20 m, no agents yet."""
    route = np.zeros((s, R, 2), np.float32)
    route[..., 0] = 3.0 * np.arange(R)
    return {
        "conflict_zone": np.tile(np.float32([10.0, 20.0]), (s, 1)),
        "label_route": route,
        "agent_future": np.zeros((s, K, T, 3), np.float32),
        "agent_valid": np.zeros((s, K, T), bool),
        "agent_priority": np.zeros((s, K), bool),
    }


def crossing(arr: dict, k: int, x: float, arrive_s: float, speed: float = 8.0) -> None:
    """Agent ``k`` crosses the route at ``x``, moving +y, at (x, 0) at ``arrive_s``."""
    t = 0.1 * np.arange(1, T + 1)
    arr["agent_future"][0, k, :, 0] = x
    arr["agent_future"][0, k, :, 1] = speed * (t - arrive_s)
    arr["agent_future"][0, k, :, 2] = math.pi / 2
    arr["agent_valid"][0, k] = True
    arr["agent_priority"][0, k] = True


def label(anchors: np.ndarray, arr: dict) -> np.ndarray:
    return right_of_way_labels(
        anchor_states_10hz(anchors)[0],
        arr["conflict_zone"],
        arr["label_route"],
        3.0,
        arr["agent_future"],
        arr["agent_valid"],
        arr["agent_priority"],
        GAP,
        RADIUS,
    )


GO, STOP = straight_anchor(10.0), straight_anchor(2.0)  # reach 15 m at 1.5 s / never the zone


def test_going_ahead_of_a_priority_car_fails_and_waiting_passes() -> None:
    arr = scene()
    crossing(arr, 0, x=15.0, arrive_s=2.5)  # arrives 1 s after the going ego
    got = label(np.stack([GO, STOP]), arr)
    assert got.tolist() == [[0.0, 1.0]]


def test_going_behind_a_priority_car_passes() -> None:
    arr = scene()
    crossing(arr, 0, x=15.0, arrive_s=0.5)  # gone 1 s before the ego gets there
    assert label(GO[None], arr).tolist() == [[1.0]]


def test_a_car_beyond_the_gap_or_without_priority_does_not_count() -> None:
    late = scene()
    crossing(late, 0, x=15.0, arrive_s=1.5 + GAP + 0.3)
    assert label(GO[None], late).tolist() == [[1.0]]
    plain = scene()
    crossing(plain, 0, x=15.0, arrive_s=2.5)
    plain["agent_priority"][:] = False
    assert label(GO[None], plain).tolist() == [[1.0]]


def test_no_zone_or_a_zone_behind_passes_and_a_zone_around_the_ego_counts_everywhere() -> None:
    arr = scene()
    crossing(arr, 0, x=5.0, arrive_s=1.5)  # crosses 5 m ahead, before the zone's start
    assert label(STOP[None], arr).tolist() == [[1.0]]  # STOP is at 5 m at about 2.5 s
    arr["conflict_zone"][0] = (-2.0, 8.0)  # the ego is inside the zone
    slow = straight_anchor(1.0)  # 1.5 m from the start when the car passes 5 m, then behind it
    assert label(slow[None], arr).tolist() == [[1.0]]
    early = straight_anchor(5.0)  # at x = 5 m at 1.0 s, the car arrives 0.5 s later
    assert label(early[None], arr).tolist() == [[0.0]]
    arr["conflict_zone"][0] = (NO_CONFLICT_ZONE, NO_CONFLICT_ZONE)
    assert label(early[None], arr).tolist() == [[1.0]]
    arr["conflict_zone"][0] = (-20.0, -5.0)
    assert label(early[None], arr).tolist() == [[1.0]]


def reference(anchors: np.ndarray, arr: dict, s: int) -> list[float]:
    """One anchor, point and agent time at a time; the zone line by its own geometry."""
    start, end = (float(z) for z in arr["conflict_zone"][s])
    route = arr["label_route"][s].astype(float)
    out = []
    for anchor in anchors:
        pts = anchor_states_10hz(anchor[None])[0][0]
        ok = True
        if start < NO_CONFLICT_ZONE and end > 0.0 and start < 3.0 * (R - 1):
            i = min(int(start // 3.0), R - 2)
            c = route[i] + (start / 3.0 - i) * (route[i + 1] - route[i])
            d = route[i + 1] - route[i]
            for j, p in enumerate(pts):
                inside = start <= 0.0 or (p - c) @ d >= 0.0
                for k in range(K):
                    for q in range(T):
                        if not (inside and arr["agent_priority"][s, k]):
                            continue
                        if not arr["agent_valid"][s, k, q]:
                            continue
                        lag = 0.1 * (q - j)
                        close = math.dist(p, arr["agent_future"][s, k, q, :2]) <= RADIUS
                        if close and -1e-6 <= lag <= GAP + 1e-6:
                            ok = False
        out.append(1.0 if ok else 0.0)
    return out


def test_matches_the_reference_on_random_scenes() -> None:
    rng = np.random.default_rng(3)
    s_count = 12
    arr = scene(s_count)
    heading = rng.uniform(-0.6, 0.6, size=s_count)
    ahead = 3.0 * np.arange(R)
    arr["label_route"] = np.stack(
        [np.stack([ahead * math.cos(h), ahead * math.sin(h)], axis=-1) for h in heading]
    ).astype(np.float32)
    arr["conflict_zone"][:, 0] = rng.uniform(-5.0, 25.0, size=s_count)
    arr["conflict_zone"][:, 1] = arr["conflict_zone"][:, 0] + 15.0
    t = 0.1 * np.arange(1, T + 1)
    for s in range(s_count):
        for k in range(K):
            x0, y0 = rng.uniform(0, 30), rng.uniform(-20, 20)
            vx, vy = rng.uniform(-8, 8, size=2)
            arr["agent_future"][s, k, :, 0] = x0 + vx * t
            arr["agent_future"][s, k, :, 1] = y0 + vy * t
            arr["agent_valid"][s, k] = rng.random(T) > 0.1
            arr["agent_priority"][s, k] = rng.random() > 0.3
    anchors = np.stack([straight_anchor(v) for v in (0.0, 3.0, 6.0, 9.0, 12.0)])
    anchors[:, :, 1] += rng.uniform(-3, 3, size=(5, 1)) * np.arange(1, 7) / 6
    got = label(anchors, arr)
    want = np.array([reference(anchors, arr, s) for s in range(s_count)])
    assert 0.0 < got.mean() < 1.0  # the scenes exercise both outcomes
    np.testing.assert_array_equal(got, want)


def test_metric_labels_reads_the_zone_and_the_priorities() -> None:
    arr = scene()
    crossing(arr, 0, x=15.0, arrive_s=2.5)
    ego = np.zeros((1, 10), np.float32)
    ego[:, 0] = 10.0
    traj = np.zeros((1, 6, 3), np.float32)
    traj[0, :, :2] = GO
    inputs = {
        "ego": ego,
        "traj": traj,
        "agents": np.zeros((1, K, 9), np.float32),
        "agent_mask": np.ones((1, K), bool),
        "agent_future": arr["agent_future"],
        "agent_future_mask": arr["agent_valid"],
        "label_lanes": np.zeros((1, 2, 4, 5), np.float32),
        "label_lane_mask": np.zeros((1, 2, 4), bool),
        "label_lane_width": np.zeros((1, 2, 4), np.float32),
        "label_route": arr["label_route"],
        "conflict_zone": arr["conflict_zone"],
        "agent_priority": arr["agent_priority"],
    }
    got = metric_labels(np.stack([GO, STOP]), inputs)["right_of_way"]
    assert got.tolist() == [[0.0, 1.0]]
    inputs["agent_mask"][:] = False  # an agent not in the observation is no one's priority
    assert metric_labels(np.stack([GO, STOP]), inputs)["right_of_way"].tolist() == [[1.0, 1.0]]
    with pytest.raises(ValueError, match="yield_gap"):
        LabelConfig(yield_gap=0.0)
