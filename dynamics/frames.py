"""Conversions between the world frame and a vehicle's frame (a rotation, never a reflection)."""

from __future__ import annotations

import math

import numpy as np


def world_to_ego(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Express world points (..., 2) in the frame of ``pose = [x, y, yaw]``."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(points, dtype=float) - np.asarray(pose[:2], dtype=float)
    out = np.empty(d.shape)
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    return out


def ego_to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`world_to_ego`."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    p = np.asarray(points, dtype=float)
    out = np.empty(p.shape)
    out[..., 0] = pose[0] + c * p[..., 0] - s * p[..., 1]
    out[..., 1] = pose[1] + s * p[..., 0] + c * p[..., 1]
    return out
