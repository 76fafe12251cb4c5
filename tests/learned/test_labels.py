"""Vectorised metric labels against a direct per-sample, per-anchor reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learned.labels import (
    LABEL_INPUTS,
    PROGRESS_REFERENCES,
    TIE_TOLERANCE,
    LabelConfig,
    anchor_states_10hz,
    metric_labels,
)
from learned.schema import NO_CONFLICT_ZONE

K, M, P, R = 4, 5, 12, 40

# ------------------------------------------------------------------ reference implementation
# Plain Python, one sample, anchor, time and agent at a time: boxes by their corners, overlap by
# edge crossings and corner containment (not the separating axis theorem), distances by
# projecting onto each segment in turn.


def ref_states(anchor: np.ndarray) -> tuple[list[tuple[float, float]], list[float]]:
    knots = [(0.0, 0.0)] + [(float(x), float(y)) for x, y in anchor]
    pts, heads = [], []
    heading = 0.0
    for j in range(1, 31):
        t = 0.1 * j
        k = min(int(t / 0.5 - 1e-9), 5)  # segment index: knots k -> k + 1
        f = (t - 0.5 * k) / 0.5
        (x0, y0), (x1, y1) = knots[k], knots[k + 1]
        if math.hypot(x1 - x0, y1 - y0) >= 1e-3:
            heading = math.atan2(y1 - y0, x1 - x0)
        pts.append((x0 + f * (x1 - x0), y0 + f * (y1 - y0)))
        heads.append(heading)
    return pts, heads


def ref_corners(x: float, y: float, yaw: float, length: float, width: float) -> list:
    c, s = math.cos(yaw), math.sin(yaw)
    return [
        (
            x + a * 0.5 * length * c - b * 0.5 * width * s,
            y + a * 0.5 * length * s + b * 0.5 * width * c,
        )
        for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))
    ]


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _contains(poly, p) -> bool:
    signs = [_cross(poly[i], poly[(i + 1) % 4], p) for i in range(4)]
    return all(v > 0 for v in signs) or all(v < 0 for v in signs)


def ref_overlap(pa, pb) -> bool:
    if any(_contains(pb, p) for p in pa) or any(_contains(pa, p) for p in pb):
        return True
    for i in range(4):
        a1, a2 = pa[i], pa[(i + 1) % 4]
        for j in range(4):
            b1, b2 = pb[j], pb[(j + 1) % 4]
            if (
                _cross(b1, b2, a1) * _cross(b1, b2, a2) < 0
                and _cross(a1, a2, b1) * _cross(a1, a2, b2) < 0
            ):
                return True
    return False


def ref_point_segment(p, a, b) -> tuple[float, float]:
    ex, ey = b[0] - a[0], b[1] - a[1]
    den = ex * ex + ey * ey
    t = 0.0 if den == 0 else min(1.0, max(0.0, ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / den))
    return math.hypot(p[0] - a[0] - t * ex, p[1] - a[1] - t * ey), t


def ref_labels(anchors: np.ndarray, arr: dict, cfg: LabelConfig) -> dict[str, np.ndarray]:
    s_count, v_count = arr["agents"].shape[0], anchors.shape[0]
    out = {
        k: np.zeros((s_count, v_count), np.float32)
        for k in ("no_collision", "lane_keeping", "progress", "speed_limit")
    }
    states = [ref_states(a) for a in anchors]
    for s in range(s_count):
        out["speed_limit"][s] = ref_speed_labels(anchors, arr, s, cfg)
        segs = []
        lanes = arr["label_lanes"][s].astype(float)
        mask, width = arr["label_lane_mask"][s], arr["label_lane_width"][s].astype(float)
        for m in range(lanes.shape[0]):
            for q in range(lanes.shape[1] - 1):
                if mask[m, q] and mask[m, q + 1]:
                    a, b = tuple(lanes[m, q, :2]), tuple(lanes[m, q + 1, :2])
                    if math.hypot(b[0] - a[0], b[1] - a[1]) < 1e-6:
                        heading = math.atan2(lanes[m, q, 3], lanes[m, q, 2])
                    else:
                        heading = math.atan2(b[1] - a[1], b[0] - a[0])
                    segs.append((a, b, width[m, q], width[m, q + 1], heading))
        route = [tuple(p) for p in arr["label_route"][s].astype(float)]
        arc = [0.0]
        for i in range(len(route) - 1):
            arc.append(arc[-1] + math.dist(route[i], route[i + 1]))

        def project(p, route=route, arc=arc) -> float:
            best_d, best_s = math.inf, 0.0
            for i in range(len(route) - 1):
                d, t = ref_point_segment(p, route[i], route[i + 1])
                if d < best_d:
                    best_d, best_s = d, arc[i] + t * (arc[i + 1] - arc[i])
            return best_s

        origin = project((0.0, 0.0))
        progress = np.zeros(v_count)
        for v in range(v_count):
            pts, heads = states[v]
            hit = False
            for j in range(30):
                ego = ref_corners(
                    *pts[j],
                    heads[j],
                    cfg.ego_length + 2 * cfg.collision_margin,
                    cfg.ego_width + 2 * cfg.collision_margin,
                )
                for k in range(arr["agents"].shape[1]):
                    if arr["agent_mask"][s, k] and arr["agent_future_mask"][s, k, j]:
                        x, y, yaw = (float(c) for c in arr["agent_future"][s, k, j])
                        length, wid = (float(c) for c in arr["agents"][s, k, 6:8])
                        if ref_overlap(ego, ref_corners(x, y, yaw, length, wid)):
                            hit = True
                            break
                if hit:
                    break
            out["no_collision"][s, v] = 0.0 if hit else 1.0
            keep = True
            for w in range(6):
                p = (float(anchors[v, w, 0]), float(anchors[v, w, 1]))
                heading = heads[5 * w + 4]
                found = [(ref_point_segment(p, a, b), w0, w1, h) for a, b, w0, w1, h in segs]
                nearest = min((d for (d, _), *_ in found), default=math.inf)
                ok = False
                for (d, t), w0, w1, h in found:
                    if (
                        d <= nearest + TIE_TOLERANCE
                        and d <= 0.5 * (w0 + t * (w1 - w0)) + cfg.lane_margin
                    ):
                        err = abs((heading - h + math.pi) % (2 * math.pi) - math.pi)
                        ok = ok or err <= cfg.max_heading_error
                keep = keep and ok
            out["lane_keeping"][s, v] = 1.0 if keep else 0.0
            progress[v] = project((float(anchors[v, -1, 0]), float(anchors[v, -1, 1]))) - origin
        if cfg.progress_reference == "expert":
            end = arr["traj"][s, -1]
            reference = project((float(end[0]), float(end[1]))) - origin
        else:
            good = (out["no_collision"][s] > 0) & (out["lane_keeping"][s] > 0)
            reference = progress[good].max() if good.any() else progress.max()
        flags = (progress >= cfg.progress_ratio * reference) | (reference < cfg.min_progress)
        out["progress"][s] = flags.astype(np.float32)
    return out


def ref_speed_labels(anchors: np.ndarray, arr: dict, s: int, cfg: LabelConfig) -> np.ndarray:
    """Speed-limit labels of sample ``s`` by loops: nearest valid lane point per waypoint."""
    lanes, mask = arr["label_lanes"][s].astype(float), arr["label_lane_mask"][s]
    points = [(lanes[m, q, 0], lanes[m, q, 1], lanes[m, q, 4]) for m, q in np.argwhere(mask)]
    v0 = float(arr["ego"][s, 0])
    flags = np.ones(anchors.shape[0], np.float32)
    for v, anchor in enumerate(anchors.astype(float)):
        previous = (0.0, 0.0)
        for k, (x, y) in enumerate(anchor):
            speed = math.dist(previous, (x, y)) / 0.5
            previous = (x, y)
            if not points:
                continue
            limit = min(points, key=lambda p, x=x, y=y: (p[0] - x) ** 2 + (p[1] - y) ** 2)[2]
            if limit <= 0:
                continue
            slowing = v0 - cfg.speed_decel * (0.5 * k + 0.25)
            allowed = max(limit * (1 + cfg.speed_tolerance), slowing)
            if speed > allowed + 1e-4:
                flags[v] = 0.0
    return flags


# ------------------------------------------------------------------ data


def empty_arrays(s: int = 1) -> dict[str, np.ndarray]:
    """Samples with no agents, no lanes and a straight route along +x."""
    route = np.zeros((s, R, 2), np.float32)
    route[..., 0] = 3.0 * np.arange(R)
    ego = np.zeros((s, 10), np.float32)
    ego[:, 0] = 10.0  # speed [m/s]
    traj = np.zeros((s, 6, 3), np.float32)
    traj[..., 0] = 5.0 * np.arange(1, 7)  # the expert drives on along +x at 10 m/s
    return {
        "ego": ego,
        "traj": traj,
        "agents": np.zeros((s, K, 9), np.float32),
        "agent_mask": np.zeros((s, K), bool),
        "agent_future": np.zeros((s, K, 30, 3), np.float32),
        "agent_future_mask": np.zeros((s, K, 30), bool),
        "label_lanes": np.zeros((s, M, P, 5), np.float32),
        "label_lane_mask": np.zeros((s, M, P), bool),
        "label_lane_width": np.zeros((s, M, P), np.float32),
        "label_route": route,
        "conflict_zone": np.full((s, 2), NO_CONFLICT_ZONE, np.float32),
        "agent_priority": np.zeros((s, K), bool),
    }


def set_lane(arr: dict, s: int, m: int, points, width: float | np.ndarray = 4.0) -> None:
    """Put a polyline into lane slot ``m`` of sample ``s`` (headings from the geometry)."""
    pts = np.asarray(points, np.float32)
    n = len(pts)
    step = np.diff(pts, axis=0)
    yaw = np.arctan2(step[:, 1], step[:, 0])
    yaw = np.append(yaw, yaw[-1])
    arr["label_lanes"][s, m, :n, :2] = pts
    arr["label_lanes"][s, m, :n, 2] = np.cos(yaw)
    arr["label_lanes"][s, m, :n, 3] = np.sin(yaw)
    arr["label_lanes"][s, m, :n, 4] = 30.0
    arr["label_lane_mask"][s, m, :n] = True
    arr["label_lane_width"][s, m, :n] = width


def set_agent(arr: dict, s: int, k: int, x, y, yaw=0.0, length=5.0, width=2.0) -> None:
    """Agent ``k`` of sample ``s`` at poses x, y, yaw (scalars or 30 values)."""
    fut = arr["agent_future"][s, k]
    fut[:, 0], fut[:, 1], fut[:, 2] = x, y, yaw
    arr["agents"][s, k, :2] = fut[0, :2]
    arr["agents"][s, k, 6:8] = length, width
    arr["agent_mask"][s, k] = True
    arr["agent_future_mask"][s, k] = True


def straight_lane(y: float = 0.0, x0: float = -10.0, spacing: float = 10.0, reverse: bool = False):
    pts = [(x0 + spacing * i, y) for i in range(P)]
    return pts[::-1] if reverse else pts


def line_anchor(final_x: float, final_y: float = 0.0) -> np.ndarray:
    """Constant-velocity anchor from the origin to (final_x, final_y) at 3 s."""
    f = np.arange(1, 7)[:, None] / 6.0
    return (f * np.array([final_x, final_y])).astype(np.float32)


def random_anchors(rng: np.random.Generator, v: int) -> np.ndarray:
    t = 0.5 * np.arange(1, 7)
    speed = rng.uniform(0.0, 14.0, v)[:, None]
    lateral = rng.choice([-4.0, 0.0, 0.0, 4.0], v)[:, None] + rng.uniform(-1.5, 1.5, v)[:, None]
    lateral = lateral * np.clip(t / rng.uniform(1.5, 4.0, v)[:, None], 0, 1)
    curve = rng.normal(0.0, 0.01, v)[:, None]
    x = speed * t
    y = lateral + curve * x**2
    anchors = np.stack([x, y], -1)
    anchors[rng.random(v) < 0.1] *= -0.3  # a few reversing ones
    return anchors.astype(np.float32)


def random_arrays(rng: np.random.Generator, s: int) -> dict[str, np.ndarray]:
    arr = empty_arrays(s)
    t = 0.1 * np.arange(1, 31)
    for i in range(s):
        offsets = 4.0 * (np.arange(rng.integers(1, M)) - rng.integers(0, 2))
        curve = rng.normal(0.0, 0.005)
        for m, off in enumerate(offsets):
            xs = np.linspace(-15.0, 60.0, P) + rng.normal(0, 0.3, P)
            pts = np.stack([xs, off + curve * xs**2 + rng.normal(0, 0.1, P)], 1)
            if rng.random() < 0.2:
                pts = pts[::-1]  # a wrong-way lane
            width = rng.uniform(3.0, 4.5, P)
            set_lane(arr, i, m, pts, width)
            arr["label_lane_mask"][i, m] &= rng.random(P) > 0.05
            if rng.random() < 0.3:
                arr["label_lane_mask"][i, m, rng.integers(6, P) :] = False
        if rng.random() < 0.3:  # a crossing lane
            ang = rng.uniform(0, 2 * math.pi)
            c = rng.uniform([0, -10], [40, 10])
            d = np.linspace(-30, 30, P)[:, None] * np.array([math.cos(ang), math.sin(ang)])
            set_lane(arr, i, M - 1, c + d, 3.5)
        for k in range(K):
            x0, y0 = rng.uniform(-10, 45), rng.uniform(-8, 8)
            v, yaw = rng.uniform(-5, 12), rng.choice([0.0, rng.uniform(-math.pi, math.pi)])
            xs = x0 + v * math.cos(yaw) * t
            ys = y0 + v * math.sin(yaw) * t
            set_agent(arr, i, k, xs, ys, yaw, rng.uniform(3.0, 6.0), rng.uniform(1.5, 2.5))
            arr["agent_mask"][i, k] = rng.random() > 0.15
            arr["agent_future_mask"][i, k] = rng.random(30) > 0.2
        arr["label_route"][i, :, 1] = curve * arr["label_route"][i, :, 0] ** 2
        arr["label_route"][i] += rng.normal(0, 0.5, 2).astype(np.float32)
        end = rng.choice([0.3, rng.uniform(0.0, 45.0)])  # the expert waits or drives on
        arr["traj"][i, :, 0] = end * np.arange(1, 7) / 6
        arr["traj"][i, :, 1] = rng.normal(0, 1.0)
    return arr


def random_speeds(rng: np.random.Generator, arr: dict) -> dict[str, np.ndarray]:
    """Give every lane of ``arr`` a random limit (0: none) and the ego a random speed."""
    s, m = arr["label_lanes"].shape[:2]
    arr["label_lanes"][..., 4] = rng.choice([0.0, 6.0, 10.0, 30.0], (s, m))[..., None]
    arr["ego"][:, 0] = rng.uniform(0.0, 14.0, s)
    return arr


# ------------------------------------------------------------------ against the reference


@pytest.mark.parametrize("seed", [0, 1])
def test_random_cases_match_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    anchors = random_anchors(rng, 20)
    arr = random_speeds(np.random.default_rng(100 + seed), random_arrays(rng, 4))
    for reference in PROGRESS_REFERENCES:
        cfg = LabelConfig(collision_margin=0.1 * seed, progress_reference=reference)
        got = metric_labels(anchors, arr, cfg, chunk=3)
        want = ref_labels(anchors, arr, cfg)
        for key in want:
            assert got[key].dtype == np.float32 and got[key].shape == (4, 20)
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{key} ({reference})")
    # the cases are not degenerate
    for key in ("no_collision", "lane_keeping", "speed_limit"):
        assert 0.1 <= got[key].mean() <= 0.9, key


def test_dense_vocabulary_matches_the_reference_lane_keeping() -> None:
    rng = np.random.default_rng(7)
    anchors = random_anchors(rng, 120)
    arr = random_speeds(np.random.default_rng(107), random_arrays(rng, 2))
    arr["agent_mask"][:] = False
    got = metric_labels(anchors, arr)
    want = ref_labels(anchors, arr, LabelConfig())
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def test_chunk_size_does_not_change_results() -> None:
    rng = np.random.default_rng(3)
    anchors = random_anchors(rng, 30)
    arr = random_arrays(rng, 7)
    first = metric_labels(anchors, arr, chunk=1)
    for chunk in (2, 5, 64):
        other = metric_labels(anchors, arr, chunk=chunk)
        for key in first:
            np.testing.assert_array_equal(first[key], other[key], err_msg=f"{key} chunk={chunk}")


# ------------------------------------------------------------------ hand-made cases


def test_anchor_timing_and_heading() -> None:
    anchor = np.array([[2.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0], [1.0, 2.0], [0.0, 2.0]])
    pos, head = anchor_states_10hz(anchor[None])
    np.testing.assert_allclose(pos[0, 0], [0.4, 0.0], atol=1e-12)  # t = 0.1 s
    np.testing.assert_allclose(pos[0, 4], [2.0, 0.0], atol=1e-12)  # t = 0.5 s: waypoint 0
    np.testing.assert_allclose(pos[0, 12], [2.0, 0.6], atol=1e-12)  # t = 1.3 s
    assert head[0, 0] == 0.0 and head[0, 7] == 0.0  # standing still keeps the heading
    np.testing.assert_allclose(head[0, 12], math.pi / 2, atol=1e-6)  # moving to +y (right)
    np.testing.assert_allclose(head[0, 29], math.pi, atol=1e-6)


def test_head_on_agent_collides_and_parallel_neighbour_does_not() -> None:
    arr = empty_arrays(3)
    t = 0.1 * np.arange(1, 31)
    set_agent(arr, 0, 0, 40.0 - 10.0 * t, 0.0, math.pi)  # oncoming, meets the ego at t = 2 s
    set_agent(arr, 1, 0, 10.0 * t, 3.5)  # next lane, same speed
    set_agent(arr, 2, 0, 10.0 * t, 1.9)  # 0.1 m of overlap, also passing the standing ego
    anchors = np.stack([line_anchor(30.0), line_anchor(0.0)])
    got = metric_labels(anchors, arr)["no_collision"]
    np.testing.assert_array_equal(got, [[0, 1], [1, 1], [0, 0]])


def test_exact_box_test_not_circles() -> None:
    """Corners close but apart: the bounding circles overlap, the boxes do not."""
    arr = empty_arrays(4)
    set_agent(arr, 0, 0, 4.0, 2.05)  # side by side, 0.05 m apart
    set_agent(arr, 1, 0, 4.0, 1.95)  # 0.05 m of overlap
    c = math.cos(math.pi / 4)
    # a diamond beside the ego's front corner (2.5, 1): its lowest corner at y = 1.02
    set_agent(arr, 2, 0, 2.5, 1.02 + 2.0 * c, math.pi / 4, 2.0, 2.0)
    set_agent(arr, 3, 0, 2.5, 0.98 + 2.0 * c, math.pi / 4, 2.0, 2.0)
    got = metric_labels(line_anchor(0.0)[None], arr)["no_collision"][:, 0]
    np.testing.assert_array_equal(got, [1, 0, 1, 0])


def test_collision_margin_grows_the_ego() -> None:
    arr = empty_arrays(1)
    set_agent(arr, 0, 0, 0.0, 2.3)  # 0.3 m gap to the ego's side
    anchor = line_anchor(0.0)[None]
    for margin, expected in ((0.0, 1.0), (0.2, 1.0), (0.4, 0.0)):
        got = metric_labels(anchor, arr, LabelConfig(collision_margin=margin))["no_collision"]
        assert got[0, 0] == expected, margin


def test_masked_agents_and_times_are_ignored() -> None:
    arr = empty_arrays(4)
    for s in range(4):
        set_agent(arr, s, 1, 0.0, 0.0)  # on top of a stationary ego
    arr["agent_mask"][0, 1] = False
    arr["agent_future_mask"][1, 1] = False
    arr["agent_future_mask"][2, 1] = False
    arr["agent_future_mask"][2, 1, 17] = True  # present once
    arr["agent_future"][3, 1, :, 1] = 10.0  # away, except at masked times
    arr["agent_future"][3, 1, 5:9, 1] = 0.0
    arr["agent_future_mask"][3, 1, 5:9] = False
    got = metric_labels(line_anchor(0.0)[None], arr)["no_collision"][:, 0]
    np.testing.assert_array_equal(got, [1, 1, 0, 1])


@pytest.mark.parametrize(
    ("offset", "expected"), [(2.49, 1.0), (2.51, 0.0), (-2.49, 1.0), (-2.51, 0.0)]
)
def test_lane_half_width_plus_margin(offset: float, expected: float) -> None:
    arr = empty_arrays(1)
    set_lane(arr, 0, 0, straight_lane(0.0), 4.0)
    anchor = line_anchor(30.0)
    anchor[:, 1] = offset  # every waypoint at that offset; the first step heads 0.46 rad
    got = metric_labels(anchor[None], arr, LabelConfig(lane_margin=0.5))["lane_keeping"]
    assert got[0, 0] == expected


def test_wrong_way_lane_and_nearest_lane_decides() -> None:
    arr = empty_arrays(3)
    set_lane(arr, 0, 0, straight_lane(0.0))
    set_lane(arr, 1, 0, straight_lane(0.0, reverse=True))
    set_lane(arr, 2, 0, straight_lane(0.0))
    set_lane(arr, 2, 1, straight_lane(4.0, reverse=True))  # oncoming lane on the right
    anchors = np.stack([line_anchor(20.0), line_anchor(20.0, 4.0)])
    got = metric_labels(anchors, arr)["lane_keeping"]
    # the lane change ends in the oncoming lane; its first steps head 0.2 rad, allowed
    np.testing.assert_array_equal(got[0], [1, 0])
    np.testing.assert_array_equal(got[1], [0, 0])
    np.testing.assert_array_equal(got[2], [1, 0])


def test_heading_error_limit() -> None:
    arr = empty_arrays(1)
    set_lane(arr, 0, 0, straight_lane(0.0), 40.0)  # wide: only the heading matters
    anchors = np.stack([line_anchor(10.0, 10.0 * math.tan(a)) for a in (0.55, 0.65)])
    got = metric_labels(anchors, arr, LabelConfig(max_heading_error=0.6))["lane_keeping"]
    np.testing.assert_array_equal(got[0], [1, 0])


def test_no_lane_or_masked_gap_is_off_road() -> None:
    arr = empty_arrays(2)
    set_lane(arr, 1, 0, straight_lane(0.0, spacing=5.0))
    arr["label_lane_mask"][1, 0, 5:7] = False  # no segment from x = 10 to 25
    anchors = np.stack([line_anchor(6.0), line_anchor(30.0)])
    got = metric_labels(anchors, arr)["lane_keeping"]
    np.testing.assert_array_equal(got, [[0, 0], [1, 0]])


def test_tie_at_a_bend_vertex() -> None:
    """A point beyond a bend's vertex is nearest to both segments; either may pass it."""
    arr = empty_arrays(2)
    set_lane(arr, 0, 0, [(-10, 1), (13, 1), (13, 30)])  # turns to +y
    set_lane(arr, 1, 0, [(-10, 1), (13, 1), (13, -30)])  # turns to -y: nearer segment there
    got = metric_labels(line_anchor(14.0)[None], arr)
    want = ref_labels(line_anchor(14.0)[None], arr, LabelConfig())
    np.testing.assert_array_equal(got["lane_keeping"][:, 0], [1, 0])
    np.testing.assert_array_equal(got["lane_keeping"], want["lane_keeping"])


def test_progress_ratio_and_safe_best() -> None:
    arr = empty_arrays(3)
    for s in range(3):
        set_lane(arr, s, 0, straight_lane(0.0), 4.0)
    anchors = np.stack([line_anchor(x) for x in (30.0, 25.0, 21.0, 5.0)])
    set_agent(arr, 1, 0, 33.0, 0.0)  # blocks the 30 m anchor from 2.6 s on
    arr["agent_future_mask"][1, 0, :25] = False
    best = LabelConfig(progress_reference="best")
    got = metric_labels(anchors, arr, best)
    np.testing.assert_array_equal(got["no_collision"][1], [0, 1, 1, 1])
    np.testing.assert_array_equal(got["progress"][0], [1, 1, 0, 0])  # best 30: >= 24
    np.testing.assert_array_equal(got["progress"][1], [1, 1, 1, 0])  # best safe 25: >= 20 now
    strict = LabelConfig(progress_ratio=1.0, progress_reference="best")
    np.testing.assert_array_equal(metric_labels(anchors, arr, strict)["progress"][0], [1, 0, 0, 0])
    # nothing is safe: the best over all anchors counts
    arr["label_lane_mask"][2] = False
    np.testing.assert_array_equal(metric_labels(anchors, arr, best)["progress"][2], [1, 1, 0, 0])


def test_progress_against_the_expert() -> None:
    # the paper's reference: the expert's own progress, whatever the anchors can do
    arr = empty_arrays(3)
    arr["traj"][1, :, 0] = np.linspace(3.0, 20.0, 6)  # the expert covers 20 m
    arr["traj"][2, :, 0] = np.linspace(0.1, 0.5, 6)  # the expert waits (0.5 m)
    anchors = np.stack([line_anchor(x) for x in (30.0, 25.0, 16.0, 5.0)])
    expert = LabelConfig(progress_reference="expert")
    got = metric_labels(anchors, arr, expert)["progress"]
    np.testing.assert_array_equal(got[0], [1, 1, 0, 0])  # expert 30 m: >= 24
    np.testing.assert_array_equal(got[1], [1, 1, 1, 0])  # expert 20 m: >= 16
    np.testing.assert_array_equal(got[2], [1, 1, 1, 1])  # a waiting expert fails no anchor
    # a collision does not lower the reference (it does for "best")
    set_agent(arr, 0, 0, 33.0, 0.0)
    arr["label_lane_mask"][0] = False
    np.testing.assert_array_equal(metric_labels(anchors, arr, expert)["progress"][0], [1, 1, 0, 0])


def test_no_progress_possible_means_all_progress() -> None:
    arr = empty_arrays(1)
    anchors = np.stack([line_anchor(0.5), line_anchor(0.0), line_anchor(-2.0)])
    cfg = LabelConfig(min_progress=1.0, progress_reference="best")
    got = metric_labels(anchors, arr, cfg)["progress"]
    np.testing.assert_array_equal(got, [[1, 1, 1]])
    cfg = LabelConfig(min_progress=0.4, progress_reference="best")
    got = metric_labels(anchors, arr, cfg)["progress"]
    np.testing.assert_array_equal(got, [[1, 0, 0]])


def test_progress_measured_along_the_route_from_the_origin() -> None:
    arr = empty_arrays(1)
    arr["label_route"][0, :, 0] -= 6.0  # the route starts behind the ego
    anchors = np.stack([line_anchor(20.0, 3.0), line_anchor(16.0, -1.0), line_anchor(14.0)])
    cfg = LabelConfig(progress_ratio=0.85, progress_reference="best")
    got = metric_labels(anchors, arr, cfg)["progress"]
    np.testing.assert_array_equal(got, [[1, 0, 0]])  # 20 m best, 16 < 17
    arr["traj"][0, :, 0] = np.linspace(3.0, 18.0, 6)  # the expert's 18 m, from the origin
    cfg = LabelConfig(progress_ratio=0.85, progress_reference="expert")
    got = metric_labels(anchors, arr, cfg)["progress"]
    np.testing.assert_array_equal(got, [[1, 1, 0]])  # >= 15.3


# ------------------------------------------------------------------ speed limit


def _zone_arrays(v0: float) -> dict[str, np.ndarray]:
    """One lane along +x: 25 m/s up to x = 20 m, 15 m/s beyond (a zone ahead)."""
    arr = empty_arrays(1)
    set_lane(arr, 0, 0, straight_lane(spacing=5.0))
    xs = arr["label_lanes"][0, 0, :, 0]
    arr["label_lanes"][0, 0, :, 4] = np.where(xs < 20.0, 25.0, 15.0)
    arr["ego"][0, 0] = v0
    return arr


def _speed(anchors: np.ndarray, arr: dict, **cfg) -> np.ndarray:
    return metric_labels(anchors, arr, LabelConfig(**cfg))["speed_limit"][0]


def test_speed_limit_applies_where_a_segment_ends() -> None:
    arr = _zone_arrays(v0=14.0)
    # 14 m/s is legal everywhere, 20 m/s only before the zone: 20 m/s for 3 s ends at 60 m
    anchors = np.stack([line_anchor(3 * 14.0), line_anchor(3 * 20.0), line_anchor(3 * 15.7)])
    np.testing.assert_array_equal(_speed(anchors, arr), [1.0, 0.0, 1.0])  # 15.7 <= 15 * 1.05
    np.testing.assert_array_equal(_speed(anchors, arr, speed_tolerance=0.0), [1.0, 0.0, 0.0])
    # 20 m/s on a segment that ends before the zone (x = 10) passes, into it (x = 21) fails
    short = np.zeros((2, 6, 2), np.float32)
    short[0, :, 0] = 10.0
    short[1, :, 0] = [10.0, 21.0, 21.0, 21.0, 21.0, 21.0]
    np.testing.assert_array_equal(_speed(short, arr), [1.0, 0.0])


def test_an_anchor_slowing_hard_enough_from_above_the_limit_passes() -> None:
    t_end = 0.5 * np.arange(1, 7)

    def braking(v0: float, decel: float) -> np.ndarray:
        speed = np.maximum(v0 - decel * np.concatenate([[0.0], t_end]), 10.0)
        x = np.concatenate([[0.0], np.cumsum(0.5 * 0.5 * (speed[1:] + speed[:-1]))])
        return np.stack([x[1:], np.zeros(6)], -1).astype(np.float32)[None]

    arr = _zone_arrays(v0=24.0)
    assert _speed(braking(24.0, 4.0), arr)[0] == 1.0  # harder than speed_decel = 3
    assert _speed(braking(24.0, 1.0), arr)[0] == 0.0  # too gentle: still fast inside the zone
    assert _speed(braking(24.0, 1.0), arr, speed_decel=0.5)[0] == 1.0


def test_lanes_without_a_limit_and_samples_without_lanes_pass() -> None:
    arr = _zone_arrays(v0=30.0)
    arr["label_lanes"][0, 0, :, 4] = 0.0  # no posted limit
    fast = line_anchor(3 * 40.0)[None]
    assert _speed(fast, arr)[0] == 1.0
    assert _speed(fast, empty_arrays(1))[0] == 1.0
    arr = _zone_arrays(v0=30.0)
    assert _speed(fast, arr)[0] == 0.0


# ------------------------------------------------------------------ validation


def test_errors_name_the_field() -> None:
    arr = empty_arrays(2)
    anchors = line_anchor(5.0)[None]
    for name in LABEL_INPUTS:
        broken = {k: v for k, v in arr.items() if k != name}
        with pytest.raises(ValueError, match=name):
            metric_labels(anchors, broken)
    bad = dict(arr, agent_future=arr["agent_future"][:, :, :10])
    with pytest.raises(ValueError, match="agent_future"):
        metric_labels(anchors, bad)
    bad = dict(arr, label_route=arr["label_route"][:1])
    with pytest.raises(ValueError, match="label_route"):
        metric_labels(anchors, bad)
    lanes = arr["label_lanes"].copy()
    lanes[1, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="label_lanes.*NaN"):
        metric_labels(anchors, dict(arr, label_lanes=lanes))
    with pytest.raises(ValueError, match="anchors"):
        metric_labels(np.zeros((3, 5, 2)), arr)
    with pytest.raises(ValueError, match="chunk"):
        metric_labels(anchors, arr, chunk=0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("ego_length", 0.0),
        ("ego_width", -1.0),
        ("collision_margin", -0.1),
        ("lane_margin", math.nan),
        ("max_heading_error", 4.0),
        ("progress_ratio", 1.5),
        ("min_progress", -1.0),
        ("progress_reference", "nope"),
        ("speed_tolerance", -0.1),
        ("speed_decel", 0.0),
    ],
)
def test_config_is_validated(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        LabelConfig(**{field: value})
