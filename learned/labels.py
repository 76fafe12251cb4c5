"""Per-sample, per-anchor metric labels for the vocabulary scorer (vectorised).

Every label is a float32 array of shape ``(S, V)`` (samples by anchors); 1.0 is good and 0.0
is bad. All geometry is in the ego frame of each sample (x forward, y to the ego's right, yaw
positive from +x towards +y), as the sample arrays of :mod:`learned.schema` are.

Definitions
-----------
Anchor timing
    Anchor waypoint ``k`` (k = 0 .. 5) is reached at ``t = 0.5 (k + 1)`` s; the ego starts at
    the origin with yaw 0 at ``t = 0``. The anchor is interpolated linearly in time onto the
    10 Hz grid ``t = 0.1 .. 3.0`` s (30 points). The heading at each point is the direction of
    motion on that polyline, that is of the anchor segment the point lies on (the step from
    waypoint ``k - 1``, or the origin, to waypoint ``k``); a segment shorter than
    :data:`learned.vocabulary.HEADING_EPS` keeps the previous heading, 0 at the start
    (:func:`learned.vocabulary.anchor_headings`).
no_collision
    0 if at any of the 30 times the ego footprint, an oriented box ``ego_length`` x
    ``ego_width`` grown by ``collision_margin`` on every side, centred on the interpolated point
    with its heading, overlaps the footprint of an agent present at that time
    (``agent_mask & agent_future_mask``): a box centred on ``agent_future`` x, y with yaw
    ``agent_future`` yaw and size ``agents[..., 6:8]`` (length, width). Overlap is decided by
    the separating axis theorem (strict: boxes that only touch do not collide), after a coarse
    pre-filter by bounding circles per 0.5 s block and then per time step.
lane_keeping
    0 if at any of the 6 anchor waypoints the point is off the drivable area or heads the wrong
    way. A label-lane segment joins two consecutive valid points of one lane. For the segment
    nearest to the point (Euclidean distance to the segment, not to its vertices), the point is
    on the road if that distance is at most half the lane width there (linearly interpolated
    between the segment's end points) plus ``lane_margin``, and if the waypoint's heading
    differs from the segment's direction by at most ``max_heading_error`` (angles wrapped; a
    zero-length segment takes the lane's ``cos_yaw``, ``sin_yaw`` there). Only the six
    waypoints are checked, not the 10 Hz points between them.
    Where several segments are nearest within :data:`TIE_TOLERANCE` (for instance the two
    segments that meet at the vertex nearest to a point outside a bend) the point passes if one
    of them passes. A point with no valid lane at all is off-road.
progress
    The final waypoint of each anchor is projected onto the ``label_route`` polyline: ``s`` is
    the arc length of its nearest point on the route's segments (the first one on an exact
    tie), and progress is ``s - s(origin)``. An anchor gets 1 if its progress is at least
    ``progress_ratio * reference``, and every anchor gets 1 where ``reference < min_progress``.
    The reference is set by ``progress_reference``:

    - ``"best"`` (default, NAVSIM's): the largest progress over the anchors of the sample with
      no_collision = 1 and lane_keeping = 1, over all anchors if none qualifies. At a give-way
      line this fails every waiting anchor whenever some anchor that goes is clear of the
      traffic for 3 s, however close the traffic is to the conflict after that.
    - ``"expert"`` (the paper's: "normalize the ego distance by the expert's"): the progress
      of the expert's own position at 3.0 s (the sample's ``traj``). Where the expert waits,
      every anchor passes. It did not drive better here (docs/results.md), so it is an option
      (``hydranext train --progress-reference expert``).
speed_limit
    0 if a segment of the anchor is faster than the posted limit where it ends (the nearest
    label-lane point's ``speed_limit``) by more than ``speed_tolerance``, unless the anchor is
    slowing at ``speed_decel`` or harder from the ego's speed; see :mod:`learned.speed_labels`.
right_of_way
    0 if the anchor, inside the sample's conflict zone, is somewhere that a priority agent's
    logged future reaches (within ``yield_radius``) 0 to ``yield_gap`` seconds later: it
    enters the zone while a priority vehicle is within its time gap; see
    :mod:`learned.right_of_way_labels`.

Computation
-----------
Torch, float32, a chunk of samples at a time (memory stays bounded), every stage exact:

- collisions: per 0.5 s block a bound on the agent-to-ego distance (mean positions, minus the
  relative velocity of a linear fit over the block, minus the fit's residual) against the sum
  of the bounding-circle radii keeps the few (agent, anchor) pairs that may touch; then the
  bounding circles per 10 Hz step, then the separating axis test; pairs already in collision
  are dropped.
- lane keeping: the waypoints of the vocabulary are grouped by 5 m cell and 0.2 rad heading
  bin. The distances from a group's centre to every segment bound the candidate segments of
  its points (those that can be nearest, within the widest half width plus margin); a group
  whose candidates all pass or all fail is decided at once, then a waypoint passes at once if
  the segment nearest to its group's centre is within every candidate's half width, and only
  the rest are tested against all of their group's candidates.
- progress: the distance to every route segment, through one matrix product per sample.

On one CPU core this labels 20000 samples at V = 1024, K = 16, 16 label lanes of 32 points in
about 40 s (the ``threads`` argument of :func:`metric_labels`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from numbers import Real

import numpy as np
import torch

from dynamics.geometry import boxes_overlap
from learned.right_of_way_labels import right_of_way_labels
from learned.schema import (
    FUTURE_STEPS,
    LABEL_ROUTE_SPACING,
    POLICY_DT,
    TRAJ_DT,
    TRAJ_STEPS,
    sample_fields,
)
from learned.speed_labels import speed_limit_labels
from learned.vocabulary import anchor_headings
from sim.observation import AGENT_FEATURES, EGO_FEATURES, LANE_FEATURES

LABEL_KEYS = ("no_collision", "lane_keeping", "progress", "speed_limit", "right_of_way")
"""The keys of :func:`metric_labels`' result."""
LABEL_INPUTS = (
    "ego",
    "traj",
    "agents",
    "agent_mask",
    "agent_future",
    "agent_future_mask",
    "label_lanes",
    "label_lane_mask",
    "label_lane_width",
    "label_route",
    "conflict_zone",
    "agent_priority",
)
"""The sample fields :func:`metric_labels` reads."""
PROGRESS_REFERENCES = ("best", "expert")
"""What the progress label measures against (:class:`LabelConfig`)."""
TIE_TOLERANCE = 1e-3
"""Segments this close [m] to the nearest distance count as nearest too (lane keeping)."""

_SUB = round(TRAJ_DT / POLICY_DT)  # 10 Hz steps per anchor segment (5)
_CELL = 5.0  # grid cell [m] grouping the anchors' waypoints for the lane-keeping search
_HEADING_BIN = 0.2  # heading bin [rad] of those groups
_MAX_OFFSET = (_SUB - 1) / 2  # the 10 Hz steps of a block lie -2 .. 2 steps from its middle
_EPS = 1e-3  # [m] and [rad]: margin that keeps the group-level decisions conservative
_SLACK = 0.05  # [m] added to the coarse collision bounds (float32 rounding of cdist)
_SCHEMA = sample_fields()  # each input's dtype (bool inputs are checked as masks)
_IDX = {name: i for i, name in enumerate(AGENT_FEATURES)}
_LANE_IDX = {name: i for i, name in enumerate(LANE_FEATURES)}


@dataclass(frozen=True)
class LabelConfig:
    """Parameters of the metric labels.

    Parameters
    ----------
    ego_length, ego_width : float
        Ego footprint [m] (highway-env's vehicle by default).
    collision_margin : float
        Grows the ego box on every side [m].
    lane_margin : float
        Added to the half lane width [m].
    max_heading_error : float
        Largest heading difference to the nearest lane segment [rad], in (0, pi].
    progress_ratio : float
        Fraction of the reference progress an anchor must reach, in [0, 1].
    min_progress : float
        Below this reference progress [m] every anchor counts as progressing.
    progress_reference : {"expert", "best"}
        What progress is measured against: the best safe anchor's (NAVSIM's) or the
        expert's (the paper's).
    speed_tolerance : float
        Relative margin above a speed limit that still passes (the infraction monitor allows
        0.1 for 1 s; the label is stricter so that a passing anchor stays clear of it).
    speed_decel : float
        Deceleration [m/s^2] that excuses an anchor above the limit (it is slowing down).
    yield_gap : float
        Largest post-encroachment time [s] with a priority agent that fails right of way.
    yield_radius : float
        Distance [m] between the ego's point and a priority agent's centre that counts as the
        same place (right of way).
    """

    ego_length: float = 5.0
    ego_width: float = 2.0
    collision_margin: float = 0.0
    lane_margin: float = 0.5
    max_heading_error: float = 0.6
    progress_ratio: float = 0.8
    min_progress: float = 1.0
    speed_tolerance: float = 0.05
    speed_decel: float = 3.0
    progress_reference: str = "best"
    yield_gap: float = 2.0
    yield_radius: float = 2.5

    def __post_init__(self) -> None:
        if self.progress_reference not in PROGRESS_REFERENCES:
            raise ValueError(
                f"progress_reference must be one of {PROGRESS_REFERENCES}, "
                f"got {self.progress_reference!r}"
            )
        for f in fields(self):
            if f.name == "progress_reference":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, Real):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value!r}")
        for name in ("ego_length", "ego_width"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("collision_margin", "lane_margin", "min_progress", "speed_tolerance"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.max_heading_error <= math.pi:
            raise ValueError(
                f"max_heading_error must be in (0, pi], got {self.max_heading_error!r}"
            )
        for name in ("speed_decel", "yield_gap", "yield_radius"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not 0 <= self.progress_ratio <= 1:
            raise ValueError(f"progress_ratio must be in [0, 1], got {self.progress_ratio!r}")


# ------------------------------------------------------------------------------ validation


def _check_anchors(anchors: np.ndarray) -> np.ndarray:
    a = np.asarray(anchors)
    if a.ndim != 3 or a.shape[1:] != (TRAJ_STEPS, 2) or a.shape[0] < 1:
        raise ValueError(f"anchors must have shape (V, {TRAJ_STEPS}, 2) with V >= 1, got {a.shape}")
    if a.dtype.kind not in "fiu" or not np.isfinite(a).all():
        raise ValueError("anchors must be finite numbers")
    return a.astype(np.float64)


def _check_arrays(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    missing = [name for name in LABEL_INPUTS if name not in arrays]
    if missing:
        raise ValueError(f"metric_labels: missing fields {missing}")
    out = {name: np.asarray(arrays[name]) for name in LABEL_INPUTS}
    expected = {
        "ego": ("S", len(EGO_FEATURES)),
        "traj": ("S", TRAJ_STEPS, 3),
        "agents": ("S", "K", len(AGENT_FEATURES)),
        "agent_mask": ("S", "K"),
        "agent_future": ("S", "K", FUTURE_STEPS, 3),
        "agent_future_mask": ("S", "K", FUTURE_STEPS),
        "label_lanes": ("S", "M", "P", len(LANE_FEATURES)),
        "label_lane_mask": ("S", "M", "P"),
        "label_lane_width": ("S", "M", "P"),
        "label_route": ("S", "R", 2),
        "conflict_zone": ("S", 2),
        "agent_priority": ("S", "K"),
    }
    sizes: dict[str, int] = {}
    for name, spec in expected.items():
        arr = out[name]
        ok = arr.ndim == len(spec)
        if ok:
            for dim, want in zip(arr.shape, spec, strict=True):
                if isinstance(want, int):
                    ok = ok and dim == want
                elif sizes.setdefault(want, dim) != dim:
                    ok = False
        if not ok:
            raise ValueError(
                f"metric_labels: field {name!r} has shape {arr.shape}, expected {spec} "
                f"with sizes so far {sizes}"
            )
        if _SCHEMA[name].dtype == "bool":
            if arr.dtype.kind not in "biu":
                raise ValueError(f"metric_labels: field {name!r} must be boolean, got {arr.dtype}")
            out[name] = arr.astype(bool)
        else:
            if arr.dtype.kind not in "fiu":
                raise ValueError(f"metric_labels: field {name!r} must be numeric, got {arr.dtype}")
            if not np.isfinite(arr).all():
                bad = int((~np.isfinite(arr)).reshape(arr.shape[0], -1).any(axis=1).argmax())
                raise ValueError(
                    f"metric_labels: field {name!r} has NaN or infinity (sample {bad})"
                )
    if sizes["P"] < 2:
        raise ValueError(f"metric_labels: field 'label_lanes' needs >= 2 points, got {sizes['P']}")
    if sizes["R"] < 2:
        raise ValueError(f"metric_labels: field 'label_route' needs >= 2 points, got {sizes['R']}")
    if (out["label_lane_width"][out["label_lane_mask"]] < 0).any():
        raise ValueError("metric_labels: field 'label_lane_width' is negative at a valid point")
    sizes_ok = out["agents"][..., _IDX["length"] : _IDX["width"] + 1][out["agent_mask"]]
    if (sizes_ok < 0).any():
        raise ValueError("metric_labels: field 'agents' has a negative length or width")
    return out


# ------------------------------------------------------------------------------ anchors


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def anchor_states_10hz(anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate anchors onto the 10 Hz grid 0.1 .. 3.0 s.

    Parameters
    ----------
    anchors : ndarray, shape (V, 6, 2)
        Waypoints at 0.5 .. 3.0 s; the ego is at the origin with yaw 0 at t = 0.

    Returns
    -------
    positions : ndarray, shape (V, 30, 2)
        Linear interpolation in time.
    headings : ndarray, shape (V, 30)
        Direction of motion on the interpolated polyline [rad].
    """
    a = _check_anchors(anchors)
    knots = np.concatenate([np.zeros_like(a[:, :1]), a], axis=1)  # (V, 7, 2)
    j = np.arange(1, TRAJ_STEPS * _SUB + 1)
    seg = (j - 1) // _SUB
    frac = (j - _SUB * seg) / _SUB
    pos = knots[:, seg] + frac[None, :, None] * (knots[:, seg + 1] - knots[:, seg])
    head = anchor_headings(a).astype(np.float64)[:, seg]
    return pos, head


class _Anchors:
    """Per-vocabulary tensors, computed once per :func:`metric_labels` call."""

    def __init__(self, anchors: np.ndarray, cfg: LabelConfig, device: torch.device):
        v = anchors.shape[0]
        knots = np.concatenate([np.zeros_like(anchors[:, :1]), anchors], axis=1)
        pos, _ = anchor_states_10hz(anchors)
        head = anchor_headings(anchors).astype(np.float64)  # (V, 6)
        f32 = {"dtype": torch.float32, "device": device}
        i64 = {"dtype": torch.long, "device": device}
        self.v = v
        # ---- collisions: 0.5 s blocks; the points of block b lie on knots b -> b+1 at
        # fractions 0.2 .. 1.0 and share the heading of that anchor segment
        self.block_pos = [
            torch.as_tensor(pos[:, _SUB * b : _SUB * (b + 1)].copy(), **f32)
            for b in range(TRAJ_STEPS)
        ]  # 6 x (V, 5, 2)
        self.block_cos = [torch.as_tensor(np.cos(head[:, b]), **f32) for b in range(TRAJ_STEPS)]
        self.block_sin = [torch.as_tensor(np.sin(head[:, b]), **f32) for b in range(TRAJ_STEPS)]
        self.half_l = 0.5 * cfg.ego_length + cfg.collision_margin
        self.half_w = 0.5 * cfg.ego_width + cfg.collision_margin
        self.radius = math.hypot(self.half_l, self.half_w)
        step = knots[:, 1:] - knots[:, :-1]  # (V, 6, 2)
        centre = knots[:, :-1] + 0.6 * step
        self.block_centre = [torch.as_tensor(centre[:, b], **f32) for b in range(TRAJ_STEPS)]
        self.step_offsets = torch.arange(_SUB, **f32) - _MAX_OFFSET
        self.block_vel = [torch.as_tensor(step[:, b] / _SUB, **f32) for b in range(TRAJ_STEPS)]
        # ---- lane keeping: the 6 waypoints (N = 6 V), grouped by grid cell and heading bin
        pts = anchors.reshape(-1, 2)  # anchor-major: point 6 v + k is waypoint k of anchor v
        psi = head.reshape(-1)
        keys = np.concatenate(
            [np.floor(pts / _CELL), np.floor((psi[:, None] + math.pi) / _HEADING_BIN)], axis=1
        ).astype(np.int64)
        _, group_of = np.unique(keys, axis=0, return_inverse=True)
        group_of = group_of.reshape(-1)
        n_groups = int(group_of.max()) + 1
        lo = np.full((n_groups, 2), np.inf)
        hi = np.full((n_groups, 2), -np.inf)
        np.minimum.at(lo, group_of, pts)
        np.maximum.at(hi, group_of, pts)
        centre = 0.5 * (lo + hi)
        reach = np.zeros(n_groups)
        np.maximum.at(reach, group_of, np.hypot(*(pts - centre[group_of]).T))
        mean_c = np.zeros(n_groups)
        mean_s = np.zeros(n_groups)
        np.add.at(mean_c, group_of, np.cos(psi))
        np.add.at(mean_s, group_of, np.sin(psi))
        psi_c = np.arctan2(mean_s, mean_c)
        spread = np.zeros(n_groups)
        np.maximum.at(spread, group_of, np.abs(_wrap(psi - psi_c[group_of])))
        self.n_pts = pts.shape[0]
        self.n_groups = n_groups
        self.pts_x = torch.as_tensor(pts[:, 0], **f32)
        self.pts_y = torch.as_tensor(pts[:, 1], **f32)
        self.pts_cos = torch.as_tensor(np.cos(psi), **f32)
        self.pts_sin = torch.as_tensor(np.sin(psi), **f32)
        self.pts_lo = pts.min(axis=0)
        self.pts_hi = pts.max(axis=0)
        self.group_of = torch.as_tensor(group_of, **i64)  # (N,)
        self.group_xy1 = torch.as_tensor(
            np.concatenate([centre, np.ones((n_groups, 1))], axis=1), **f32
        )  # (C, 3): x, y, 1
        self.group_reach = torch.as_tensor(reach + _EPS, **f32)  # (C,)
        self.group_cos = torch.as_tensor(np.cos(psi_c), **f32)
        self.group_sin = torch.as_tensor(np.sin(psi_c), **f32)
        self.group_spread = torch.as_tensor(spread + _EPS, **f32)  # (C,) [rad]
        # ---- progress: the final waypoints and the origin
        ends = np.concatenate([anchors[:, -1], np.zeros((1, 2))], axis=0)
        self.ends_xy1 = torch.as_tensor(np.concatenate([ends, np.ones((v + 1, 1))], 1), **f32)


# ------------------------------------------------------------------------------ geometry


class _Segments:
    """Segments in the form the distance computations use, each tensor (..., G).

    With the unit direction ``u`` and normal ``n = (-u_y, u_x)`` of a segment from ``a`` of
    length ``2 h``, a point ``p`` has ``along = p.u - (a.u + h)`` (measured from the
    segment's middle) and ``perp = p.n - a.n``; its squared distance to the segment is
    ``max(|along| - h, 0)^2 + perp^2``. A zero-length segment keeps the direction it is given,
    which leaves that formula exact.
    """

    def __init__(
        self,
        ax: torch.Tensor,
        ay: torch.Tensor,
        dx: torch.Tensor,
        dy: torch.Tensor,
        ux0: torch.Tensor,
        uy0: torch.Tensor,
    ):
        length = torch.hypot(dx, dy)
        degenerate = length < 1e-6
        safe = length.clamp_min(1e-6)
        ux = torch.where(degenerate, ux0, dx / safe)
        uy = torch.where(degenerate, uy0, dy / safe)
        norm = torch.hypot(ux, uy)
        flat = norm < 1e-6  # no direction at all: take +x
        norm = norm.clamp_min(1e-6)
        self.ux = torch.where(flat, 1.0, ux / norm)
        self.uy = torch.where(flat, 0.0, uy / norm)
        self.h = torch.where(degenerate, 0.0, 0.5 * length)
        self.m = ax * self.ux + ay * self.uy + self.h
        self.q = ay * self.ux - ax * self.uy
        self.length = 2.0 * self.h

    def weights(self, invalid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Matrices (..., 3, G) that map points (x, y, 1) to ``along`` and ``perp``."""
        m = self.m if invalid is None else self.m.masked_fill(invalid, -1e6)
        w_along = torch.stack([self.ux, self.uy, -m], dim=-2)
        w_perp = torch.stack([-self.uy, self.ux, -self.q], dim=-2)
        return w_along, w_perp


# ------------------------------------------------------------------------------ collisions


def _collisions(anc: _Anchors, ch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Collision flags (Sc, V) of one chunk of samples."""
    fut, valid = ch["agent_future"], ch["agent_valid"]  # (Sc, K, 30, 3), (Sc, K, 30)
    sc, k = valid.shape[:2]
    n, v_count = sc * k, anc.v
    fut = fut.reshape(n, TRAJ_STEPS, _SUB, 3)
    valid = valid.reshape(n, TRAJ_STEPS, _SUB)
    half_l = 0.5 * ch["agents"][..., _IDX["length"]].reshape(n)
    half_w = 0.5 * ch["agents"][..., _IDX["width"]].reshape(n)
    r_agent = torch.hypot(half_l, half_w)
    hit = torch.zeros(sc * v_count, dtype=torch.bool, device=valid.device)
    for b in range(TRAJ_STEPS):
        rows = valid[:, b].any(dim=1).nonzero().squeeze(1)
        if rows.numel() == 0:
            continue
        vb = valid[:, b].index_select(0, rows)  # (r, 5)
        fb = fut[:, b].index_select(0, rows)  # (r, 5, 3)
        # bound on the distance over the block: mean position, mean velocity of a linear
        # fit, and the residual of that fit (an agent seen only part of the block: no fit)
        w = vb.to(fb.dtype)
        centre = (fb[..., :2] * w[..., None]).sum(1) / w.sum(1, keepdim=True)
        full = vb.all(1, keepdim=True)
        vel = ((fb[:, -1, :2] - fb[:, 0, :2]) / (_SUB - 1)).masked_fill_(~full, 0.0)
        fit = centre[:, None] + anc.step_offsets.view(1, -1, 1) * vel[:, None]
        resid = torch.hypot(fb[..., 0] - fit[..., 0], fb[..., 1] - fit[..., 1])
        rb = r_agent.index_select(0, rows)
        rad = resid.masked_fill_(~vb, 0.0).amax(1) + rb + (anc.radius + _SLACK)
        gap = torch.cdist(centre, anc.block_centre[b])  # (r, V)
        gap -= torch.cdist(vel, anc.block_vel[b]).mul_(_MAX_OFFSET)
        flat = (gap < rad[:, None]).view(-1).nonzero().squeeze(1)
        del gap
        i, v = flat // v_count, flat % v_count
        pair = (rows.index_select(0, i) // k) * v_count + v
        todo = (~hit.index_select(0, pair)).nonzero().squeeze(1)  # pairs already hit are done
        if todo.numel() == 0:
            continue
        i, v, pair = i.index_select(0, todo), v.index_select(0, todo), pair.index_select(0, todo)
        # per time step: bounding circles, then the exact test
        ego = anc.block_pos[b].index_select(0, v)  # (c, 5, 2)
        ag = fb.index_select(0, i)  # (c, 5, 3)
        dx = ag[..., 0] - ego[..., 0]
        dy = ag[..., 1] - ego[..., 1]
        near = torch.hypot(dx, dy) < (rb.index_select(0, i) + (anc.radius + _SLACK))[:, None]
        near &= vb.index_select(0, i)
        sel = near.view(-1).nonzero().squeeze(1)  # c * 5 + time
        if sel.numel() == 0:
            continue
        ci = sel // _SUB
        yaw = ag[..., 2].reshape(-1).index_select(0, sel)
        vi = v.index_select(0, ci)
        ri = rows.index_select(0, i.index_select(0, ci))
        overlap = boxes_overlap(
            dx.view(-1).index_select(0, sel),
            dy.view(-1).index_select(0, sel),
            anc.block_cos[b].index_select(0, vi),
            anc.block_sin[b].index_select(0, vi),
            anc.half_l,
            anc.half_w,
            torch.cos(yaw),
            torch.sin(yaw),
            half_l.index_select(0, ri),
            half_w.index_select(0, ri),
        )
        hit.index_fill_(0, pair.index_select(0, ci[overlap]), True)
    return hit.view(sc, v_count)


# ------------------------------------------------------------------------------ lanes


def _lane_keeping(anc: _Anchors, ch: dict[str, torch.Tensor], cfg: LabelConfig) -> torch.Tensor:
    """Lane-keeping flags (Sc, V) of one chunk of samples.

    A group of nearby waypoints with similar headings is decided at once where the bounds
    allow it (every point of the group passes, or every one fails); the waypoints of the other
    groups are tested one by one against the group's candidate segments, those that can be
    nearest to one of its points.
    """
    lanes, mask, width = ch["label_lanes"], ch["label_lane_mask"], ch["label_lane_width"]
    sc = lanes.shape[0]
    dev = lanes.device
    n_pts, n_groups = anc.n_pts, anc.n_groups
    off_road = torch.zeros(sc, anc.v, dtype=torch.bool, device=dev)  # no lane near at all
    a, b = lanes[:, :, :-1], lanes[:, :, 1:]
    ax, ay = a[..., 0].reshape(sc, -1), a[..., 1].reshape(sc, -1)
    bx, by = b[..., 0].reshape(sc, -1), b[..., 1].reshape(sc, -1)
    wa = width[:, :, :-1].reshape(sc, -1)
    wb = width[:, :, 1:].reshape(sc, -1)
    keep = (mask[:, :, :-1] & mask[:, :, 1:]).reshape(sc, -1)  # (Sc, G0)
    if not bool(keep.any()):
        return off_road
    reach = float(torch.maximum(wa, wb)[keep].max()) * 0.5 + cfg.lane_margin
    # segments out of reach of every waypoint play no part
    pad = reach + float(anc.group_reach.max()) + _EPS
    keep &= (torch.minimum(ax, bx) <= anc.pts_hi[0] + pad) & (
        torch.maximum(ax, bx) >= anc.pts_lo[0] - pad
    )
    keep &= (torch.minimum(ay, by) <= anc.pts_hi[1] + pad) & (
        torch.maximum(ay, by) >= anc.pts_lo[1] - pad
    )
    g = int(keep.sum(1).max())
    if g == 0:
        return off_road
    # compact: the kept segments first (stable), the first g of them
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :g]
    keep = torch.gather(keep, 1, order)
    ax, ay, bx, by, wa, wb = (torch.gather(x, 1, order) for x in (ax, ay, bx, by, wa, wb))
    cos_f = torch.gather(a[..., _LANE_IDX["cos_yaw"]].reshape(sc, -1), 1, order)
    sin_f = torch.gather(a[..., _LANE_IDX["sin_yaw"]].reshape(sc, -1), 1, order)
    seg = _Segments(ax, ay, bx - ax, by - ay, cos_f, sin_f)
    slope = torch.where(seg.length > 0, (wb - wa) / seg.length.clamp_min(1e-6), 0.0)
    # stage 1: group centre to segment distances bound the candidates of the group's points
    w_along, w_perp = seg.weights(~keep)
    along = torch.matmul(anc.group_xy1, w_along)  # (Sc, C, G)
    d2 = along.abs_().sub_(seg.h[:, None]).clamp_min_(0.0).square_()
    del along
    d2 += torch.matmul(anc.group_xy1, w_perp).square_()
    dmin, nearest = d2.min(2)  # (Sc, C)
    dmin = dmin.sqrt_()
    cr = anc.group_reach[None]
    limit = torch.minimum(dmin + 2 * cr, reach + cr).add_(2 * TIE_TOLERANCE + _EPS).square_()
    kk = int((d2 <= limit[..., None]).sum(2).max())
    if kk == 0:
        return off_road
    vals, idx = torch.topk(d2, kk, dim=2, largest=False, sorted=False)  # (Sc, C, kk)
    del d2
    cand = vals <= limit[..., None]
    dist_c = vals.sqrt_()
    base = (torch.arange(sc, device=dev) * g).view(-1, 1)
    idx += base[..., None]  # flat segment index
    nearest += base
    flat_idx = idx.view(-1)
    # group-level decisions
    half_lo = (0.5 * torch.minimum(wa, wb) + cfg.lane_margin).view(-1)
    half_hi = (0.5 * torch.maximum(wa, wb) + cfg.lane_margin).view(-1)
    ux, uy = seg.ux.reshape(-1), seg.uy.reshape(-1)
    sm, sq, sh = seg.m.reshape(-1), seg.q.reshape(-1), seg.h.reshape(-1)

    def take(x: torch.Tensor) -> torch.Tensor:
        return x.index_select(0, flat_idx).view(idx.shape)

    c_ux, c_uy = take(ux), take(uy)
    gc, gs = anc.group_cos.view(1, -1, 1), anc.group_sin.view(1, -1, 1)
    ang = torch.atan2(c_uy * gc - c_ux * gs, c_ux * gc + c_uy * gs).abs_()
    spread = anc.group_spread.view(1, -1, 1)
    head_pass = ((ang + spread <= cfg.max_heading_error - _EPS) | ~cand).all(2)  # (Sc, C)
    head_fail = ang - spread > cfg.max_heading_error + _EPS
    dist_fail = dist_c - cr[..., None] > take(half_hi) + _EPS
    tightest = take(half_lo).masked_fill_(~cand, math.inf).amin(2)
    tightest.masked_fill_(~head_pass | ~cand.any(2), -math.inf)  # -inf: no quick pass
    all_pass = dmin + cr + _EPS <= tightest
    all_fail = (head_fail | dist_fail | ~cand).all(2)
    ok = all_pass.index_select(1, anc.group_of)  # (Sc, N)
    bad = all_fail.index_select(1, anc.group_of)
    fail = bad.view(sc, anc.v, TRAJ_STEPS).any(2)
    todo = ~(ok | bad)
    todo &= ~fail.repeat_interleave(TRAJ_STEPS, dim=1)  # an anchor that already fails is done
    flat = todo.view(-1).nonzero().squeeze(1)  # s * N + point
    if flat.numel() == 0:
        return ok.view(sc, anc.v, TRAJ_STEPS).all(2)
    # point-level quick pass: the segment nearest to the group's centre is close enough
    s_i, pt = flat // n_pts, flat % n_pts
    row = s_i * n_groups + anc.group_of.index_select(0, pt)
    near_seg = nearest.view(-1).index_select(0, row)
    px = anc.pts_x.index_select(0, pt)
    py = anc.pts_y.index_select(0, pt)
    nux, nuy = ux.index_select(0, near_seg), uy.index_select(0, near_seg)
    along = (px * nux + py * nuy - sm.index_select(0, near_seg)).abs_()
    along = along.sub_(sh.index_select(0, near_seg)).clamp_min_(0.0)
    perp = py * nux - px * nuy - sq.index_select(0, near_seg)
    quick = torch.hypot(along, perp).add_(_EPS) <= tightest.view(-1).index_select(0, row)
    ok.view(-1).index_fill_(0, flat[quick], True)
    rest = (~quick).nonzero().squeeze(1)
    if rest.numel() == 0:
        return ok.view(sc, anc.v, TRAJ_STEPS).all(2)
    flat, pt, row = flat[rest], pt[rest], row[rest]
    # stage 2: each undecided waypoint against its group's candidates
    cidx = idx.view(-1, kk).index_select(0, row).view(-1)  # (T * kk,)
    valid = cand.view(-1, kk).index_select(0, row)  # (T, kk)
    shape = valid.shape
    params = torch.stack([ux, uy, sm, sq, sh, wa.reshape(-1), slope.reshape(-1)])
    pux, puy, pm, pq, ph, pwa, psl = params.index_select(1, cidx).view(7, *shape).unbind(0)
    px = anc.pts_x.index_select(0, pt)[:, None]
    py = anc.pts_y.index_select(0, pt)[:, None]
    along = px * pux + py * puy - pm
    perp = py * pux - px * puy - pq
    dist = torch.hypot((along.abs() - ph).clamp_min_(0.0), perp).masked_fill_(~valid, math.inf)
    half = along.add_(ph).clamp_(min=torch.zeros_like(ph), max=2 * ph).mul_(psl).add_(pwa)
    half = half.mul_(0.5).add_(cfg.lane_margin)
    cos_err = pux * anc.pts_cos.index_select(0, pt)[:, None]
    cos_err += puy * anc.pts_sin.index_select(0, pt)[:, None]
    passed = (dist <= half) & (cos_err >= math.cos(cfg.max_heading_error))
    passed &= dist <= dist.amin(1, keepdim=True) + TIE_TOLERANCE
    ok.view(-1).index_copy_(0, flat, passed.any(1))
    return ok.view(sc, anc.v, TRAJ_STEPS).all(2)


# ------------------------------------------------------------------------------ progress


def _progress(
    anc: _Anchors,
    route: torch.Tensor,
    good: torch.Tensor,
    expert_end: torch.Tensor,
    cfg: LabelConfig,
) -> torch.Tensor:
    """Progress flags (Sc, V).

    From the route (Sc, R, 2), the safe anchors ``good`` (Sc, V) and the expert's position at
    3.0 s ``expert_end`` (Sc, 2).
    """
    a = route[:, :-1]
    seg = _Segments(
        a[..., 0],
        a[..., 1],
        route[:, 1:, 0] - a[..., 0],
        route[:, 1:, 1] - a[..., 1],
        torch.ones_like(a[..., 0]),
        torch.zeros_like(a[..., 0]),
    )
    s0 = torch.cumsum(seg.length, dim=1) - seg.length  # (Sc, R-1)
    w_along, w_perp = seg.weights()

    def arc_length(points_xy1: torch.Tensor) -> torch.Tensor:
        along = torch.matmul(points_xy1, w_along)  # (Sc, P, R-1)
        d2 = (along.abs() - seg.h[:, None]).clamp_min_(0.0).square_()
        d2 += torch.matmul(points_xy1, w_perp).square_()
        nearest = d2.argmin(2, keepdim=True)  # the first one on a tie
        h = torch.gather(seg.h[:, None].expand_as(d2), 2, nearest)
        s_along = (torch.gather(along, 2, nearest) + h).clamp_(min=torch.zeros_like(h), max=2 * h)
        return (torch.gather(s0[:, None].expand_as(d2), 2, nearest) + s_along).squeeze(2)

    s = arc_length(anc.ends_xy1)  # (Sc, V+1): the anchors' ends, then the origin
    prog = s[:, :-1] - s[:, -1:]  # (Sc, V)
    if cfg.progress_reference == "expert":
        end_xy1 = torch.cat([expert_end, torch.ones_like(expert_end[:, :1])], dim=1)
        reference = arc_length(end_xy1[:, None]) - s[:, -1:]  # (Sc, 1)
    else:
        any_good = good.any(1, keepdim=True)
        reference = torch.where(good | ~any_good, prog, -math.inf).amax(1, keepdim=True)
    return (prog >= cfg.progress_ratio * reference) | (reference < cfg.min_progress)


# ------------------------------------------------------------------------------ entry point


def metric_labels(
    anchors: np.ndarray,
    arrays: dict[str, np.ndarray],
    config: LabelConfig | None = None,
    chunk: int = 16,
    device: str | torch.device = "cpu",
    threads: int | None = 1,
) -> dict[str, np.ndarray]:
    """Label every anchor of a vocabulary in every sample (see the module docstring).

    Parameters
    ----------
    anchors : ndarray, shape (V, 6, 2)
        Vocabulary waypoints at 0.5 .. 3.0 s in the ego frame.
    arrays : dict of str to ndarray
        Sample fields stacked over ``S`` samples; reads :data:`LABEL_INPUTS`.
    config : LabelConfig, optional
        Parameters (the defaults otherwise).
    chunk : int
        Samples processed together; bounds the memory (a few MB per sample at ``V = 1024``).
        Small chunks keep the intermediate arrays in the CPU caches.
    device : str or torch.device
        Where torch computes.
    threads : int or None
        Torch intra-op threads during the call, restored afterwards. One by default: the work
        is many small operations, for which more threads mostly add synchronisation (and stall
        badly on a busy machine). None keeps torch's setting.

    Returns
    -------
    dict of str to ndarray
        ``"no_collision"``, ``"lane_keeping"``, ``"progress"``, ``"speed_limit"`` and
        ``"right_of_way"``, each float32 of shape ``(S, V)``, 1.0 = good.

    Raises
    ------
    ValueError
        On bad anchors, a missing field, a wrong shape, a non-finite value, or a bad ``chunk``
        or ``threads``; the message names the field.

    Notes
    -----
    About 40 s for 20000 samples, 1024 anchors and 16 agents on one CPU core (see the module
    docstring); the samples are processed in the order of their lane-segment counts, which
    does not change the results.
    """
    cfg = config if config is not None else LabelConfig()
    if not isinstance(cfg, LabelConfig):
        raise ValueError(f"config must be a LabelConfig, got {type(cfg).__name__}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if threads is not None and (
        isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
    ):
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    a = _check_anchors(anchors)
    arr = _check_arrays(arrays)
    dev = torch.device(device)
    anc = _Anchors(a, cfg, dev)
    s_total = arr["agents"].shape[0]
    out = {key: np.zeros((s_total, anc.v), dtype=np.float32) for key in LABEL_KEYS}

    def tensor(x: np.ndarray) -> torch.Tensor:
        dtype = torch.bool if x.dtype == bool else torch.float32
        return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype, device=dev)

    # samples with similar numbers of lane segments share a chunk (less padding)
    lane_mask = arr["label_lane_mask"]
    segments = (lane_mask[:, :, :-1] & lane_mask[:, :, 1:]).sum(axis=(1, 2))
    order = np.argsort(segments, kind="stable")
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            _label_chunks(anc, arr, order, chunk, cfg, tensor, out)
            out["speed_limit"][:] = speed_limit_labels(
                a,
                arr["ego"],
                arr["label_lanes"],
                arr["label_lane_mask"],
                cfg.speed_tolerance,
                cfg.speed_decel,
            )
            out["right_of_way"][:] = right_of_way_labels(
                anchor_states_10hz(a)[0],
                arr["conflict_zone"],
                arr["label_route"],
                LABEL_ROUTE_SPACING,
                arr["agent_future"],
                arr["agent_mask"][..., None] & arr["agent_future_mask"],
                arr["agent_priority"],
                cfg.yield_gap,
                cfg.yield_radius,
            )
    finally:
        torch.set_num_threads(previous)
    return out


def _label_chunks(
    anc: _Anchors,
    arr: dict[str, np.ndarray],
    order: np.ndarray,
    chunk: int,
    cfg: LabelConfig,
    tensor: Callable[[np.ndarray], torch.Tensor],
    out: dict[str, np.ndarray],
) -> None:
    """Fill ``out`` chunk by chunk, the samples taken in ``order``."""
    for s0 in range(0, len(order), chunk):
        sl = order[s0 : s0 + chunk]
        ch = {name: tensor(arr[name][sl]) for name in LABEL_INPUTS}
        ch["agent_valid"] = ch["agent_mask"][..., None] & ch["agent_future_mask"]
        no_col = ~_collisions(anc, ch)
        lane = _lane_keeping(anc, ch, cfg)
        prog = _progress(anc, ch["label_route"], no_col & lane, ch["traj"][:, -1, :2], cfg)
        out["no_collision"][sl] = no_col.cpu().numpy()
        out["lane_keeping"][sl] = lane.cpu().numpy()
        out["progress"][sl] = prog.cpu().numpy()


__all__ = [
    "LABEL_INPUTS",
    "LABEL_KEYS",
    "PROGRESS_REFERENCES",
    "TIE_TOLERANCE",
    "LabelConfig",
    "anchor_states_10hz",
    "metric_labels",
]
