"""The trajectory vocabulary: k-means anchors over expert trajectories.

An anchor is a 3 s ego trajectory of :data:`learned.schema.TRAJ_STEPS` waypoints (x, y) at
0.5 .. 3.0 s, in the ego frame of its sample (x forward, y to the ego's right). The ego starts
at the origin with yaw 0 at t = 0, so an anchor's headings follow from finite differences that
start there (:func:`anchor_headings`).
"""

from __future__ import annotations

import math
from numbers import Integral

import numpy as np

from learned.schema import TRAJ_STEPS

HEADING_EPS = 1e-3
"""A step between consecutive waypoints shorter than this [m] keeps the previous heading."""

STOP_SPEEDS = (3.0, 5.0, 7.0, 9.0, 11.0, 13.0)
"""Initial speeds of the stop anchors [m/s]."""
STOP_DISTANCES = (2.0, 4.0, 6.0, 9.0, 12.0, 16.0, 20.0, 25.0, 30.0)
"""Distances the stop anchors stop at [m]."""
STOP_DECEL = (0.6, 4.0)
"""The constant decelerations a stop anchor may need [m/s^2]."""


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def stop_anchors() -> np.ndarray:
    """Return straight anchors that brake at a constant rate to a stop at a set distance.

    Expert data holds few stops, and k-means over it gives almost none that stop short of
    the horizon's end: the shipped 1024 anchors have 9 that end at rest, all within 5 m, so
    no anchor waits at a stop line 10-20 m ahead. These are one anchor per pair of
    :data:`STOP_SPEEDS` and :data:`STOP_DISTANCES` whose deceleration ``v^2 / (2 d)`` lies in
    :data:`STOP_DECEL` (26 anchors); a stop longer than the 3 s horizon is its first 3 s.

    Returns
    -------
    ndarray, shape (N, 6, 2), float32
        Ego-frame waypoints at 0.5 .. 3.0 s (y = 0).
    """
    t = 0.5 * np.arange(1, TRAJ_STEPS + 1)
    anchors = []
    for speed in STOP_SPEEDS:
        for distance in STOP_DISTANCES:
            decel = speed * speed / (2.0 * distance)
            if not STOP_DECEL[0] <= decel <= STOP_DECEL[1]:
                continue
            moving = np.minimum(t, speed / decel)
            x = speed * moving - 0.5 * decel * moving * moving
            anchors.append(np.stack([x, np.zeros_like(x)], axis=-1))
    return np.asarray(anchors, dtype=np.float32)


def build_vocabulary(
    trajectories: np.ndarray,
    size: int = 1024,
    seed: int = 0,
    max_iter: int = 100,
    extra: np.ndarray | None = None,
) -> np.ndarray:
    """Cluster expert trajectories into a vocabulary of anchors with k-means.

    Parameters
    ----------
    trajectories : ndarray, shape (S, 6, 2) or (S, 6, 3)
        Expert waypoints x, y (and yaw, ignored) at 0.5 .. 3.0 s in each sample's ego frame.
        Only x and y are clustered, as one 12-D vector per trajectory.
    size : int
        Number of anchors ``V`` (k-means clusters).
    seed : int
        Random state of the k-means++ initialisation.
    max_iter : int
        Most Lloyd iterations.
    extra : ndarray, shape (E, 6, 2), optional
        Anchors the vocabulary holds besides the clusters (:func:`stop_anchors`); k-means then
        fits ``size - E`` clusters.

    Returns
    -------
    ndarray, shape (size, 6, 2), float32
        The cluster centres (and ``extra``), sorted by final x, then final y, then the
        remaining coordinates, so that the same data and seed give the same array.

    Raises
    ------
    ValueError
        On a wrong shape, a NaN or infinity, a ``size`` below 1 or above the number of
        distinct trajectories, or a bad ``seed`` or ``max_iter``; the message names the value.
    """
    from sklearn.cluster import KMeans

    traj = np.asarray(trajectories)
    if traj.ndim != 3 or traj.shape[1] != TRAJ_STEPS or traj.shape[2] not in (2, 3):
        raise ValueError(
            f"trajectories must have shape (S, {TRAJ_STEPS}, 2) or (S, {TRAJ_STEPS}, 3), "
            f"got {traj.shape}"
        )
    if traj.dtype.kind not in "fiu":
        raise ValueError(f"trajectories must be numeric, got dtype {traj.dtype}")
    size = _check_int("size", size, 1)
    seed = _check_int("seed", seed, 0)
    added = np.zeros((0, TRAJ_STEPS * 2))
    if extra is not None:
        added = np.asarray(extra, dtype=np.float64).reshape(len(extra), -1)
        if added.shape[1] != TRAJ_STEPS * 2 or not np.isfinite(added).all():
            raise ValueError(f"extra anchors must be finite, shape (E, {TRAJ_STEPS}, 2)")
        if len(added) >= size:
            raise ValueError(f"{len(added)} extra anchors leave no cluster of size={size}")
    clusters = size - len(added)
    max_iter = _check_int("max_iter", max_iter, 1)
    points = traj[:, :, :2].reshape(traj.shape[0], -1).astype(np.float64)
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points)).any(axis=1).argmax())
        raise ValueError(f"trajectories have NaN or infinity (trajectory {bad})")
    distinct = int(np.unique(points, axis=0).shape[0]) if len(points) else 0
    if clusters > distinct:
        raise ValueError(
            f"size={size} exceeds the {distinct} distinct trajectories "
            f"({points.shape[0]} in all): collect more trajectories or ask for a smaller size"
        )
    km = KMeans(
        n_clusters=clusters, init="k-means++", n_init=1, max_iter=max_iter, random_state=seed
    )
    km.fit(points)
    centres = np.concatenate([km.cluster_centers_, added])
    # lexsort: the last key is the primary one -> final x, final y, then the others in order
    keys = [centres[:, i] for i in range(centres.shape[1] - 3, -1, -1)]
    keys += [centres[:, -1], centres[:, -2]]
    order = np.lexsort(keys)
    return centres[order].reshape(size, TRAJ_STEPS, 2).astype(np.float32)


def anchor_headings(anchors: np.ndarray) -> np.ndarray:
    """Heading of each anchor waypoint, the direction of motion arriving there.

    The heading of waypoint ``k`` is the direction of the step from waypoint ``k - 1`` to
    ``k``, where waypoint ``-1`` is the ego pose (origin, yaw 0). A step shorter than
    :data:`HEADING_EPS` keeps the previous heading (0 before the first real motion).

    Parameters
    ----------
    anchors : ndarray, shape (V, T, 2)
        Waypoints x, y in the ego frame.

    Returns
    -------
    ndarray, shape (V, T), float32
        Headings in radians in (-pi, pi], positive from +x towards +y.

    Raises
    ------
    ValueError
        On a wrong shape or a non-finite value.
    """
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 2 or a.shape[1] < 1:
        raise ValueError(f"anchors must have shape (V, T, 2), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("anchors have NaN or infinity")
    prev = np.concatenate([np.zeros_like(a[:, :1]), a[:, :-1]], axis=1)
    step = a - prev
    moving = np.hypot(step[..., 0], step[..., 1]) >= HEADING_EPS
    raw = np.arctan2(step[..., 1], step[..., 0])
    out = np.empty(a.shape[:2])
    current = np.zeros(a.shape[0])
    for k in range(a.shape[1]):
        current = np.where(moving[:, k], raw[:, k], current)
        out[:, k] = current
    # arctan2 already lies in [-pi, pi]; map -pi to pi for one convention
    out[out <= -math.pi] = math.pi
    return out.astype(np.float32)
