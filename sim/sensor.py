"""What a sensor on the ego can see: line of sight against the other road users' boxes.

The full sensor (the default) sees every agent within range. The occluding sensor sees an agent
only when enough of its outline is in line of sight from the ego: points spread along the
agent's box outline are tested against every other solid box (vehicles and solid objects;
markers such as landmarks do not block), and the agent is kept when at least
``min_visible`` of its points are unblocked. A car hidden behind the car ahead is then not
observed until it appears, as with a camera or a lidar.
"""

from __future__ import annotations

import numpy as np

SENSORS = ("full", "occluded")
"""The sensor models: every agent in range, or line of sight only."""


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Return the corners of oriented boxes, counter-clockwise.

    Parameters
    ----------
    boxes : ndarray, shape (n, 5)
        ``[x, y, yaw, length, width]`` per box (world frame).

    Returns
    -------
    ndarray, shape (n, 4, 2)
    """
    boxes = np.asarray(boxes, dtype=float)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    half_l, half_w = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
    signs = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    along = signs[None, :, 0] * half_l[:, None]
    across = signs[None, :, 1] * half_w[:, None]
    x = boxes[:, None, 0] + along * c[:, None] - across * s[:, None]
    y = boxes[:, None, 1] + along * s[:, None] + across * c[:, None]
    return np.stack([x, y], axis=-1)


def outline_points(boxes: np.ndarray, per_side: int = 3) -> np.ndarray:
    """Return ``4 * per_side`` points along each box's outline, shape ``(n, 4 * per_side, 2)``.

    Each side contributes points at fractions ``(k + 0.5) / per_side`` of its length, so that no
    point sits on a corner shared with a touching box.
    """
    corners = box_corners(boxes)
    nxt = np.roll(corners, -1, axis=1)
    t = (np.arange(per_side) + 0.5) / per_side
    pts = corners[:, :, None, :] + t[None, None, :, None] * (nxt - corners)[:, :, None, :]
    return pts.reshape(corners.shape[0], 4 * per_side, 2)


TOUCH = 1e-9
"""Signed areas [m^2] below this count as zero: a sight line ending on a box's edge only
touches that edge (rounding must not make it cross it)."""


def _segments_cross(p, q, a, b) -> np.ndarray:
    """Whether segments ``p-q`` and ``a-b`` properly cross (broadcast over leading axes)."""

    def orient(u, v, w):
        area = (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (
            w[..., 0] - u[..., 0]
        )
        return np.where(np.abs(area) < TOUCH, 0.0, area)

    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def visible_fraction(
    origin: np.ndarray, targets: np.ndarray, occluders: np.ndarray, per_side: int = 3
) -> np.ndarray:
    """Return the fraction of each target's outline in line of sight from ``origin``.

    Parameters
    ----------
    origin : array_like, shape (2,)
        The sensor position (world frame).
    targets : ndarray, shape (n, 5)
        ``[x, y, yaw, length, width]`` of the agents to see.
    occluders : ndarray of bool, shape (n,)
        Which targets block the view of the others (solid ones).
    per_side : int
        Outline points per box side.

    Returns
    -------
    ndarray, shape (n,)
        For each target, the fraction of its outline points whose sight line from ``origin``
        crosses no occluding box (its own included: the far side of a box is hidden by the
        box, so an unobstructed box shows about half its outline).
    """
    targets = np.asarray(targets, dtype=float).reshape(-1, 5)
    n = targets.shape[0]
    if n == 0:
        return np.zeros(0)
    origin = np.asarray(origin, dtype=float).reshape(2)
    points = outline_points(targets, per_side)  # (n, m, 2)
    corners = box_corners(targets)  # (n, 4, 2)
    edges_a, edges_b = corners, np.roll(corners, -1, axis=1)
    blockers = np.flatnonzero(np.asarray(occluders, dtype=bool))
    blocked = np.zeros(points.shape[:2], dtype=bool)
    if blockers.size:
        p = np.broadcast_to(origin, points.shape)[:, :, None, None, :]  # (n, m, 1, 1, 2)
        q = points[:, :, None, None, :]
        a = edges_a[blockers][None, None]  # (1, 1, k, 4, 2)
        b = edges_b[blockers][None, None]
        # a box hides its own far side too: a sight line to a point on the near side only
        # touches the box at that point (strict tests), one to the far side crosses it
        blocked = _segments_cross(p, q, a, b).any(axis=(2, 3))
    return 1.0 - blocked.mean(axis=1)


def visible_agents(
    origin: np.ndarray,
    targets: np.ndarray,
    occluders: np.ndarray,
    min_visible: float = 0.15,
    per_side: int = 3,
) -> np.ndarray:
    """Return which targets the occluding sensor sees (at least ``min_visible`` of the outline).

    Raises
    ------
    ValueError
        For ``min_visible`` outside (0, 1] or ``per_side`` below 1.
    """
    if not 0.0 < min_visible <= 1.0:
        raise ValueError(f"min_visible must lie in (0, 1], got {min_visible!r}")
    if isinstance(per_side, bool) or not isinstance(per_side, int) or per_side < 1:
        raise ValueError(f"per_side must be a positive integer, got {per_side!r}")
    return visible_fraction(origin, targets, occluders, per_side) >= min_visible - 1e-12
