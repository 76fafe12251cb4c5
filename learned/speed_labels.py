"""The speed-limit label of the vocabulary scorer: whether an anchor keeps to the posted limit.

Definition (per sample, per anchor):

- segment ``k`` (k = 0 .. 5) runs from waypoint ``k - 1`` (the origin for ``k = 0``) to
  waypoint ``k``; its mean speed is its length over 0.5 s;
- the limit of segment ``k`` is the ``speed_limit`` of the valid label-lane point nearest to
  waypoint ``k`` (a lane without a limit, stored as 0, has none), so a segment that ends inside
  a zone is held to the zone's limit;
- the anchor passes when every segment's speed is at most
  ``max(limit * (1 + tolerance), v0 - decel * t_k)``, where ``v0`` is the ego's speed now and
  ``t_k = 0.5 k + 0.25`` s the segment's middle: an anchor already above the limit passes while
  it slows at ``decel`` or harder, since no anchor could do better.

Most samples see one limit only (every valid lane point the same); those are decided against
that one value. The rest take the nearest lane point of every waypoint, one sample at a time.
"""

from __future__ import annotations

import numpy as np
import torch

from learned.schema import TRAJ_DT, TRAJ_STEPS
from sim.observation import EGO_FEATURES, LANE_FEATURES

_LIMIT = LANE_FEATURES.index("speed_limit")
_SPEED = EGO_FEATURES.index("speed")


def anchor_segment_speeds(anchors: np.ndarray) -> np.ndarray:
    """Mean speed of each anchor segment [m/s], shape (V, 6).

    Parameters
    ----------
    anchors : ndarray, shape (V, 6, 2)
        Waypoints at 0.5 .. 3.0 s, the ego at the origin at t = 0.
    """
    knots = np.concatenate([np.zeros_like(anchors[:, :1]), anchors], axis=1)
    return np.linalg.norm(np.diff(knots, axis=1), axis=-1) / TRAJ_DT


def speed_limit_labels(
    anchors: np.ndarray,
    ego: np.ndarray,
    label_lanes: np.ndarray,
    label_lane_mask: np.ndarray,
    tolerance: float,
    decel: float,
) -> np.ndarray:
    """Label every anchor of every sample against the speed limit (module docstring).

    Parameters
    ----------
    anchors : ndarray, shape (V, 6, 2)
    ego : ndarray, shape (S, len(EGO_FEATURES))
        Ego features; reads the speed [m/s].
    label_lanes : ndarray, shape (S, M, P, len(LANE_FEATURES))
        Label lanes in the ego frame; reads x, y and the speed limit [m/s].
    label_lane_mask : ndarray of bool, shape (S, M, P)
    tolerance : float
        Relative margin above the limit that still passes.
    decel : float
        Deceleration [m/s^2] that excuses a segment above the limit.

    Returns
    -------
    ndarray of bool, shape (S, V)
        True where the anchor keeps to the limit.
    """
    speeds = torch.as_tensor(anchor_segment_speeds(anchors), dtype=torch.float32)  # (V, 6)
    waypoints = torch.as_tensor(anchors.reshape(-1, 2), dtype=torch.float32)  # (6 V, 2)
    t_mid = TRAJ_DT * torch.arange(TRAJ_STEPS, dtype=torch.float32) + 0.5 * TRAJ_DT
    n, v = ego.shape[0], anchors.shape[0]
    out = np.ones((n, v), dtype=bool)
    for s in range(n):
        valid = label_lane_mask[s]
        limits = label_lanes[s][..., _LIMIT][valid]
        limits = np.where(limits > 0, limits, np.inf)
        if limits.size == 0 or not np.isfinite(limits).any():
            continue
        if np.all(limits == limits[0]):
            limit = torch.full((v, TRAJ_STEPS), float(limits[0]))
        else:
            points = torch.as_tensor(label_lanes[s][..., :2][valid], dtype=torch.float32)
            nearest = torch.cdist(waypoints, points).argmin(dim=1)
            limit = torch.as_tensor(limits, dtype=torch.float32)[nearest].reshape(v, TRAJ_STEPS)
        slowing = float(ego[s, _SPEED]) - decel * t_mid  # (6,)
        allowed = torch.maximum(limit * (1.0 + tolerance), slowing[None])
        out[s] = (speeds <= allowed + 1e-6).all(dim=1).numpy()
    return out


__all__ = ["anchor_segment_speeds", "speed_limit_labels"]
