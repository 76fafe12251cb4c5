"""A short stretch of the route as a dense polyline, with fast vectorised projection.

The expert projects hundreds of forecast points per step; projecting them against a window of
a few hundred metres of the route, instead of the whole route, keeps that cheap.

Each point goes to the segment nearest to it (the first one of equally near ones). Instead of
measuring every point against every segment, the segments are grouped into short blocks with a
bounding circle each: a block whose circle lies farther from the point than some vertex of the
polyline cannot hold the nearest segment, and only the remaining blocks' segments are measured,
with the same arithmetic, so the result is the one the exhaustive search gives, bit for bit.
"""

from __future__ import annotations

import numpy as np

_BLOCK = 8
"""Segments per block of the pruned search."""

_MARGIN = 1e-3
"""Slack of the block pruning [m]; far above the rounding error of the distances."""


class LocalPath:
    """The route between ``s_from`` and ``s_to`` sampled every ``spacing`` metres.

    Parameters
    ----------
    route : sim.route.Route
        The route (``position_at``, ``heading_at``).
    s_from, s_to : float
        Window in route arc length [m].
    spacing : float
        Sample spacing [m].
    """

    def __init__(self, route, s_from: float, s_to: float, spacing: float = 1.0) -> None:
        if not s_to > s_from:
            raise ValueError(f"need s_to > s_from, got {s_from}, {s_to}")
        self.s = np.arange(s_from, s_to + 1e-9, spacing)
        self.xy = route.position_at(self.s)
        seg = np.diff(self.xy, axis=0)
        self._length = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)
        self._dir = seg / self._length[:, None]
        self._start = self.xy[:-1]
        # route arc length at the start of each segment (the window samples are route-s exact)
        self._s0 = self.s[:-1]
        self._ds = np.diff(self.s)
        self._blocks = self._make_blocks() if self._length.size >= 4 * _BLOCK else None

    def _make_blocks(self) -> dict[str, np.ndarray]:
        """Blocks of consecutive segments: the two end segments alone, the others by ``_BLOCK``.

        The end segments extend beyond the window, so no circle bounds them: they are always
        searched.
        """
        m = self._length.size
        first = np.concatenate([[0], np.arange(1, m - 1, _BLOCK), [m - 1]])
        end = np.concatenate([first[1:], [m]])  # one past each block's last segment
        segments = first[:, None] + np.arange(_BLOCK)[None, :]
        valid = segments < end[:, None]
        segments = np.where(valid, segments, 0)
        vertices = np.minimum(first[:, None] + np.arange(_BLOCK + 1)[None, :], end[:, None])
        vx, vy = self.xy[vertices, 0], self.xy[vertices, 1]
        cx = 0.5 * (vx.min(axis=1) + vx.max(axis=1))
        cy = 0.5 * (vy.min(axis=1) + vy.max(axis=1))
        radius = np.sqrt(((vx - cx[:, None]) ** 2 + (vy - cy[:, None]) ** 2).max(axis=1))
        return {
            "segments": segments,
            "valid": valid,
            "vx": vx,
            "vy": vy,
            "cx": cx,
            "cy": cy,
            "radius": radius,
            "start_x": self._start[:, 0].copy(),
            "start_y": self._start[:, 1].copy(),
            "dir_x": self._dir[:, 0].copy(),
            "dir_y": self._dir[:, 1].copy(),
        }

    def _nearest_dense(self, flat: np.ndarray):
        """Nearest segment of every point, measuring all segments."""
        rel = flat[:, None, :] - self._start[None, :, :]
        t = np.einsum("nmk,mk->nm", rel, self._dir) / self._length[None, :]
        tc = np.clip(t, 0.0, 1.0)
        tc[:, 0] = np.minimum(t[:, 0], 1.0)
        tc[:, -1] = np.maximum(tc[:, -1], t[:, -1])
        foot = self._start[None] + (tc * self._length[None, :])[..., None] * self._dir[None]
        off = flat[:, None, :] - foot
        d2 = np.einsum("nmk,nmk->nm", off, off)
        best = d2.argmin(axis=1)
        rows = np.arange(flat.shape[0])
        return best, tc[rows, best], off[rows, best], d2[rows, best]

    def _nearest_pruned(self, flat: np.ndarray):
        """Nearest segment of every point, measuring only the blocks that may hold it."""
        b = self._blocks
        m = self._length.size
        px, py = flat[:, 0], flat[:, 1]
        ex = px[:, None] - b["cx"][None, :]
        ey = py[:, None] - b["cy"][None, :]
        centre = np.sqrt(ex * ex + ey * ey)  # (N, K)
        # an upper bound on the distance to the polyline: the nearest vertex of the block
        # whose centre is nearest
        home = centre.argmin(axis=1)
        wx = px[:, None] - b["vx"][home]
        wy = py[:, None] - b["vy"][home]
        bound = np.sqrt((wx * wx + wy * wy).min(axis=1))
        keep = centre - b["radius"][None, :] <= (bound + _MARGIN)[:, None]
        keep[:, 0] = True
        keep[:, -1] = True
        point, block = np.nonzero(keep)  # sorted by point, then block (= segment order)
        mask = b["valid"][block]
        seg = b["segments"][block][mask]
        point = np.broadcast_to(point[:, None], mask.shape)[mask]
        # the arithmetic of the exhaustive search, on the (point, segment) pairs
        qx, qy = px[point], py[point]
        sx, sy = b["start_x"][seg], b["start_y"][seg]
        dx, dy = b["dir_x"][seg], b["dir_y"][seg]
        length = self._length[seg]
        rx, ry = qx - sx, qy - sy
        t = (rx * dx + ry * dy) / length
        tc = np.clip(t, 0.0, 1.0)
        head = seg == 0
        tc[head] = np.minimum(t[head], 1.0)
        tail = seg == m - 1
        tc[tail] = np.maximum(tc[tail], t[tail])
        along = tc * length
        ox = qx - (sx + along * dx)
        oy = qy - (sy + along * dy)
        d2 = ox * ox + oy * oy
        starts = np.flatnonzero(np.concatenate([[True], point[1:] != point[:-1]]))
        lowest = np.minimum.reduceat(d2, starts)
        hits = np.flatnonzero(d2 == lowest[point])
        first = hits[np.concatenate([[True], point[hits[1:]] != point[hits[:-1]]])]
        return seg[first], tc[first], np.column_stack([ox[first], oy[first]]), d2[first]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return route arc length and signed lateral offset (positive right) of ``points``.

        Points beyond the window ends are projected on the extended end segments.
        """
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 2)
        if self._blocks is not None and flat.shape[0] and np.isfinite(flat).all():
            best, tc, o, d2 = self._nearest_pruned(flat)
        else:
            best, tc, o, d2 = self._nearest_dense(flat)
        s = self._s0[best] + tc * self._ds[best]
        d = self._dir[best]
        cross = d[:, 0] * o[:, 1] - d[:, 1] * o[:, 0]
        lateral = np.sign(cross + 1e-300) * np.sqrt(d2)
        return s.reshape(points.shape[:-1]), lateral.reshape(points.shape[:-1])


class RouteTables:
    """A route's samples as contiguous arrays, for many interpolations per planning step.

    ``position_at``, ``heading_at``, ``width_at`` and ``speed_limit_at`` are those of
    :class:`sim.route.Route`, number for number (the same interpolation of the same samples),
    without converting the sample columns and unwrapping the headings at every call.

    Parameters
    ----------
    route : sim.route.Route
        The route; its samples are read-only.
    """

    def __init__(self, route) -> None:
        self.route = route
        self.s = np.ascontiguousarray(route.s)
        self.x = np.ascontiguousarray(route.x)
        self.y = np.ascontiguousarray(route.y)
        self.heading = np.unwrap(route.heading)
        self.width = np.ascontiguousarray(route.width)
        self.speed_limit = np.ascontiguousarray(route.speed_limit)

    def position_at(self, s):
        """Centreline position at arc length(s) ``s``; shape (..., 2)."""
        s = np.asarray(s, dtype=float)
        return np.stack([np.interp(s, self.s, self.x), np.interp(s, self.s, self.y)], axis=-1)

    def heading_at(self, s):
        """Centreline heading at arc length(s) ``s`` [rad]."""
        s = np.asarray(s, dtype=float)
        return (np.asarray(np.interp(s, self.s, self.heading)) + np.pi) % (2.0 * np.pi) - np.pi

    def width_at(self, s):
        """Lane width at arc length(s) ``s`` [m]."""
        return np.interp(np.asarray(s, dtype=float), self.s, self.width)

    def speed_limit_at(self, s):
        """Speed limit in force at arc length(s) ``s`` [m/s]."""
        s = np.asarray(s, dtype=float)
        index = np.searchsorted(self.s, s, side="right") - 1
        return self.speed_limit[np.minimum(np.maximum(index, 0), self.s.size - 1)]

    def constant_speed_limit(self, s_from: float, s_to: float) -> float | None:
        """Return the speed limit in force all over ``[s_from, s_to]`` if it is one, else None."""
        first, last = (
            int(i) for i in np.clip(np.searchsorted(self.s, [s_from, s_to], "right") - 1, 0, None)
        )
        span = self.speed_limit[first : last + 1]
        if span.size == 0 or not (span == span[0]).all():
            return None
        return float(span[0])


def curve_speed_limit(
    tables: RouteTables, lateral_accel: float, decel: float, window: float = 20.0
) -> np.ndarray:
    """Speed limit of each route sample with the curves taken at ``lateral_accel``.

    The curvature is the heading change over ``window`` metres centred on the sample (a kink
    where two lanes join, or a short S-bend such as a roundabout entry, does not count as a
    tight curve); a curve's speed
    ``sqrt(lateral_accel / curvature)`` is brought forward so that reaching it from the samples
    before it needs no more than ``decel``. Speeds are rounded down to 0.25 m/s, and a sample
    on a straight keeps the lane's limit.

    Parameters
    ----------
    tables : RouteTables
        The route's samples.
    lateral_accel, decel : float
        Lateral acceleration in curves and deceleration towards them [m/s^2], both positive.
    window : float
        Length over which the heading change is measured [m].

    Returns
    -------
    ndarray, shape (S,)
        The speed limit per sample, at most the lane's [m/s].
    """
    if not (lateral_accel > 0.0 and decel > 0.0 and window > 0.0):
        raise ValueError(
            f"lateral_accel, decel and window must be positive, got {lateral_accel!r}, "
            f"{decel!r}, {window!r}"
        )
    s = tables.s
    ahead = np.interp(s + 0.5 * window, s, tables.heading)
    behind = np.interp(s - 0.5 * window, s, tables.heading)
    span = np.minimum(s + 0.5 * window, s[-1]) - np.maximum(s - 0.5 * window, s[0])
    curvature = np.abs(ahead - behind) / np.maximum(span, 1e-6)
    with np.errstate(divide="ignore"):
        curve = np.where(curvature > 1e-9, np.sqrt(lateral_accel / curvature), np.inf)
    limit = np.minimum(tables.speed_limit.astype(float), curve)
    # backwards: no faster than what can still slow to every later sample's limit
    v2 = limit * limit
    ds = np.diff(s)
    for i in range(s.size - 2, -1, -1):
        reach = v2[i + 1] + 2.0 * decel * ds[i]
        if reach < v2[i]:
            v2[i] = reach
    slowed = np.floor(4.0 * np.sqrt(v2)) / 4.0
    return np.where(slowed < tables.speed_limit, slowed, tables.speed_limit)
