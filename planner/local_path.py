"""A short stretch of the route as a dense polyline, with fast vectorised projection.

The expert projects hundreds of forecast points per step; projecting them against a window of
a few hundred metres of the route, instead of the whole route, keeps that cheap.
"""

from __future__ import annotations

import numpy as np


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

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return route arc length and signed lateral offset (positive right) of ``points``.

        Points beyond the window ends are projected on the extended end segments.
        """
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 2)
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
        s = self._s0[best] + tc[rows, best] * self._ds[best]
        o = off[rows, best]
        d = self._dir[best]
        cross = d[:, 0] * o[:, 1] - d[:, 1] * o[:, 0]
        lateral = np.sign(cross + 1e-300) * np.sqrt(d2[rows, best])
        return s.reshape(points.shape[:-1]), lateral.reshape(points.shape[:-1])
