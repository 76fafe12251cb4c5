"""The right-of-way label of the vocabulary scorer: does an anchor take a priority vehicle's way.

Definition (per sample, per anchor), from the logged futures like the collision label:

- the sample's ``conflict_zone`` gives the route arc lengths from the ego to the start and end
  of the stretch in which the ego is in the way of priority traffic; its start is a line across
  ``label_route`` (the point at that arc length, and the route's direction there);
- an anchor point (10 Hz, 0.1 .. 3.0 s) is *in the zone* when it lies on or past that line, or
  always once the ego has passed the start (a start at or behind the ego);
- the anchor fails when one of its points in the zone at time ``t`` is within ``radius`` of a
  priority agent's logged position (``agent_priority``, present then) at a time ``t'`` with
  ``0 <= t' - t <= gap``: the priority vehicle reaches where the ego is less than ``gap``
  after it, which is a post-encroachment time below ``gap``, the surrogate-safety measure of a
  taken right of way;
- every anchor passes in a sample without a zone (``conflict_zone`` is
  :data:`learned.schema.NO_CONFLICT_ZONE`), with the zone behind the ego, beyond
  ``label_route``, or without a priority agent.

The logged futures end at 3.0 s, so a priority vehicle that arrives later is not seen; the
radius is about the ego's width plus a margin, so traffic on a parallel lane (3.5-4 m away)
does not count.

The vocabulary's 10 Hz points are bucketed once in a grid of ``radius`` cells, so a sample
costs a lookup per priority-agent point rather than a distance per (anchor point, agent point)
pair: about 2 ms a junction sample at V = 1024 on one core.
"""

from __future__ import annotations

import numpy as np

from learned.schema import NO_CONFLICT_ZONE

_DT = 0.1  # the 10 Hz grid of anchors and logged futures [s]


def right_of_way_labels(
    positions: np.ndarray,
    conflict_zone: np.ndarray,
    label_route: np.ndarray,
    route_spacing: float,
    agent_future: np.ndarray,
    agent_valid: np.ndarray,
    agent_priority: np.ndarray,
    gap: float,
    radius: float,
) -> np.ndarray:
    """Label every anchor of every sample (see the module docstring).

    Parameters
    ----------
    positions : ndarray, shape (V, T, 2)
        The anchors on the 10 Hz grid ``0.1 .. 0.1 T`` s, ego frame.
    conflict_zone : ndarray, shape (S, 2)
        Route arc length from the ego to the zone's start and end [m].
    label_route : ndarray, shape (S, R, 2)
        The route from the ego, ``route_spacing`` apart.
    route_spacing : float
        Arc length between ``label_route`` points [m].
    agent_future : ndarray, shape (S, K, T, 3)
        Logged agent x, y, yaw on the same 10 Hz grid.
    agent_valid : ndarray of bool, shape (S, K, T)
        Agent present at that time.
    agent_priority : ndarray of bool, shape (S, K)
        Agent has right of way over the ego.
    gap : float
        Largest post-encroachment time that fails [s].
    radius : float
        Largest distance between the ego's point and the agent's centre that counts as the
        same place [m].

    Returns
    -------
    ndarray of float32, shape (S, V)
        1.0 where the anchor leaves every priority vehicle its way.
    """
    v, t_steps, _ = positions.shape
    s_total = conflict_zone.shape[0]
    out = np.ones((s_total, v), dtype=np.float32)
    route_len = route_spacing * (label_route.shape[1] - 1)
    start, end = conflict_zone[:, 0], conflict_zone[:, 1]
    has_priority = (agent_priority[:, :, None] & agent_valid).any(axis=(1, 2))
    todo = np.flatnonzero(
        (start < NO_CONFLICT_ZONE) & (end > 0.0) & (start < route_len) & has_priority
    )
    if todo.size == 0:
        return out
    grid = _PointGrid(positions.reshape(-1, 2), radius)
    pts = np.asarray(positions, dtype=np.float32)
    max_lag = int(np.floor(gap / _DT + 1e-6))  # agent time - ego time, in steps
    for s in todo:
        in_zone = _past_start(pts, float(start[s]), label_route[s], route_spacing)
        if not in_zone.any():
            continue
        keep = agent_priority[s][:, None] & agent_valid[s, :, :t_steps]  # (K, T)
        ks, qs = np.nonzero(keep)
        point, agent_point = grid.near(agent_future[s, ks, qs, :2].astype(np.float64))
        step = point % t_steps
        lag = qs[agent_point] - step
        hit = (lag >= 0) & (lag <= max_lag) & in_zone.reshape(-1)[point]
        out[s, np.unique(point[hit] // t_steps)] = 0.0
    return out


def _past_start(pts: np.ndarray, start: float, route: np.ndarray, spacing: float) -> np.ndarray:
    """Whether each anchor point lies on or past the zone's start line, shape (V, T)."""
    if start <= 0.0:
        return np.ones(pts.shape[:2], dtype=bool)
    i = min(int(start // spacing), route.shape[0] - 2)
    frac = start / spacing - i
    a, b = route[i].astype(np.float32), route[i + 1].astype(np.float32)
    centre = a + np.float32(frac) * (b - a)
    return ((pts - centre) @ (b - a)) >= 0.0


class _PointGrid:
    """The vocabulary's points bucketed in square cells of ``radius``, for radius queries."""

    _SPAN = 1 << 20  # cells per axis in the key; far beyond any anchor

    def __init__(self, points: np.ndarray, radius: float) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.radius = float(radius)
        keys = self._keys(np.floor(self.points / self.radius).astype(np.int64))
        self.order = np.argsort(keys, kind="stable")
        self.sorted_keys = keys[self.order]

    def _keys(self, cells: np.ndarray) -> np.ndarray:
        half = self._SPAN // 2
        return (cells[..., 0] + half) * self._SPAN + (cells[..., 1] + half)

    def near(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the (point index, query index) pairs closer than ``radius``, inclusive."""
        cells = np.floor(queries / self.radius).astype(np.int64)  # (Q, 2)
        shifts = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)
        keys = self._keys(cells[:, None, :] + shifts[None]).reshape(-1)  # (Q * 9,)
        lo = np.searchsorted(self.sorted_keys, keys, side="left")
        hi = np.searchsorted(self.sorted_keys, keys, side="right")
        counts = hi - lo
        total = int(counts.sum())
        if total == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        first = np.cumsum(counts) - counts
        position = np.repeat(lo - first, counts) + np.arange(total)
        point = self.order[position]
        query = np.repeat(np.arange(keys.size) // len(shifts), counts)
        d2 = ((self.points[point] - queries[query]) ** 2).sum(axis=-1)
        close = d2 <= self.radius * self.radius
        return point[close], query[close]


__all__ = ["right_of_way_labels"]
