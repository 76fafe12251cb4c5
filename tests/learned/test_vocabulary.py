"""The k-means trajectory vocabulary and anchor headings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from learned.vocabulary import STOP_DECEL, anchor_headings, build_vocabulary, stop_anchors


def expert_like(rng: np.random.Generator, n: int) -> np.ndarray:
    """Smooth (S, 6, 3) trajectories: speeds, accelerations, lane changes, yaw."""
    t = 0.5 * np.arange(1, 7)
    v0 = rng.uniform(0.0, 30.0, n)[:, None]
    acc = rng.uniform(-3.0, 2.0, n)[:, None]
    x = np.maximum.accumulate(np.maximum(v0 * t + 0.5 * acc * t**2, 0.0), axis=1)
    y = rng.uniform(-4.0, 4.0, n)[:, None] * np.clip(t / 3.0, 0, 1) ** 2
    yaw = np.arctan2(np.gradient(y, axis=1), np.gradient(x, axis=1) + 1e-3)
    return np.stack([x, y, yaw], -1)


def test_same_seed_same_anchors_and_sorted() -> None:
    traj = expert_like(np.random.default_rng(0), 800)
    a = build_vocabulary(traj, size=32, seed=3)
    b = build_vocabulary(traj.copy(), size=32, seed=3)
    assert a.shape == (32, 6, 2) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    keys = list(zip(a[:, -1, 0], a[:, -1, 1], strict=True))
    assert keys == sorted(keys)
    # yaw is ignored: x, y alone give the same anchors
    np.testing.assert_array_equal(a, build_vocabulary(traj[..., :2], size=32, seed=3))


def test_recovers_well_separated_modes() -> None:
    rng = np.random.default_rng(1)
    t = 0.5 * np.arange(1, 7)[:, None]
    modes = np.stack(
        [
            np.hstack([v * t, lat * (t / 3.0) ** 2])
            for v, lat in ((5, 0), (15, 0), (15, 4), (25, -4))
        ]
    )
    labels = rng.integers(0, len(modes), 400)
    traj = modes[labels] + rng.normal(0.0, 0.05, (400, 6, 2))
    anchors = build_vocabulary(traj, size=4, seed=0)
    for mode in modes:
        err = np.abs(anchors - mode).max(axis=(1, 2)).min()
        assert err < 0.05, err


def test_large_vocabulary_works() -> None:
    traj = expert_like(np.random.default_rng(2), 6000)
    anchors = build_vocabulary(traj, size=4096, max_iter=2)
    assert anchors.shape == (4096, 6, 2)
    assert np.isfinite(anchors).all()
    assert len(np.unique(anchors.reshape(4096, -1), axis=0)) == 4096


def test_errors_name_the_bad_value() -> None:
    traj = expert_like(np.random.default_rng(3), 50)
    with pytest.raises(ValueError, match=r"\(50, 6, 4\)"):
        build_vocabulary(np.zeros((50, 6, 4)))
    with pytest.raises(ValueError, match=r"\(50, 5, 2\)"):
        build_vocabulary(traj[:, :5, :2])
    bad = traj.copy()
    bad[7, 2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN.*trajectory 7"):
        build_vocabulary(bad, size=4)
    with pytest.raises(ValueError, match="size must be >= 1, got 0"):
        build_vocabulary(traj, size=0)
    with pytest.raises(ValueError, match="size must be an integer"):
        build_vocabulary(traj, size=2.5)
    with pytest.raises(ValueError, match="max_iter"):
        build_vocabulary(traj, size=4, max_iter=0)
    repeated = np.repeat(traj[:3], 10, axis=0)  # 30 trajectories, 3 distinct
    with pytest.raises(ValueError, match="size=4 exceeds the 3 distinct.*smaller size"):
        build_vocabulary(repeated, size=4)
    assert build_vocabulary(repeated, size=3).shape == (3, 6, 2)


def test_anchor_headings_start_from_the_ego_pose() -> None:
    anchors = np.array(
        [
            [[1, 0], [2, 0], [3, 0], [4, 0], [5, 0], [6, 0]],  # straight ahead
            [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]],  # standing still: yaw 0
            [[0, 1], [0, 2], [0, 2], [-1, 2], [-1, 2], [-1, 1]],  # right, stop, back, left
        ],
        dtype=np.float32,
    )
    head = anchor_headings(anchors)
    assert head.shape == (3, 6) and head.dtype == np.float32
    np.testing.assert_allclose(head[0], 0.0)
    np.testing.assert_allclose(head[1], 0.0)
    half = math.pi / 2
    np.testing.assert_allclose(head[2], [half, half, half, math.pi, math.pi, -half], atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        anchor_headings(np.zeros((3, 6)))


def test_stop_anchors_brake_evenly_to_their_distance_and_join_the_vocabulary() -> None:
    stops = stop_anchors()
    assert stops.shape == (26, 6, 2) and np.all(stops[..., 1] == 0.0)
    for anchor in stops:
        x = anchor[:, 0].astype(float)
        assert np.all(np.diff(x) >= -1e-6)  # never backwards
        # constant deceleration: second differences of the moving part are equal
        moving = np.flatnonzero(np.diff(x) > 1e-4)
        if moving.size >= 3:
            second = np.diff(np.concatenate([[0.0], x]))[: moving[-1]]
            decel = -np.diff(second) / 0.25
            assert np.ptp(decel) < 1e-3 and STOP_DECEL[0] - 1e-6 <= decel[0] <= STOP_DECEL[1]
    # anchors that are at rest 9, 12 and 16 m ahead by the horizon's end (a line at 20 m is
    # beyond a comfortable stop within 3 s: they slow towards it)
    ends = {round(float(a[-1, 0]), 3) for a in stops}
    assert {9.0, 12.0, 16.0} <= ends, ends
    traj = expert_like(np.random.default_rng(4), 800)
    vocabulary = build_vocabulary(traj, size=64, seed=1, extra=stops)
    assert vocabulary.shape == (64, 6, 2)
    for anchor in stops:
        assert np.abs(vocabulary - anchor).max(axis=(1, 2)).min() < 1e-6
    with pytest.raises(ValueError, match="leave no cluster"):
        build_vocabulary(traj, size=26, extra=stops)
