"""The layout of one training sample: field names, shapes, dtypes, frames and rates.

Every array is in the ego frame of the sample's time step (x forward, y to the ego's right)
unless its name says otherwise. A batch of samples stacks these shapes on a leading axis ``S``.
The collector writes exactly these fields; the loader validates them against this table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.observation import AGENT_FEATURES, EGO_FEATURES, LANE_FEATURES, ObservationConfig

NO_CONFLICT_ZONE = 1.0e4
"""``conflict_zone`` of a sample without one [m]: far beyond any anchor."""
SCHEMA_VERSION = 3
"""2: samples hold their junction ``situation``; 3: ``conflict_zone``, ``agent_priority``."""

POLICY_DT = 0.1
"""Period of the closed loop and of the 10 Hz sequences [s]."""
TRAJ_STEPS = 6
"""Waypoints of a trajectory (pi_traj, vocabulary): 3 s at 2 Hz."""
TRAJ_DT = 0.5
CTRL_STEPS = 4
"""Control steps of pi_ctrl: 2 Hz, the first one applies now."""
CTRL_DT = 0.5
DP_STEPS = 10
"""Control steps of a pi_dp sequence: 1 s at 10 Hz, the first one applies now."""
FUTURE_STEPS = 30
"""10 Hz future states kept for labels (ego and agents): 0.1 s .. 3.0 s."""
LABEL_ROUTE_POINTS = 40
LABEL_ROUTE_SPACING = 3.0
"""The route centreline kept for progress labels: 40 points, 3 m apart, from the ego's
projection onto the route (covers 117 m, more than 3 s at the fastest scenario speed)."""
LABEL_LANES = ObservationConfig(
    num_lanes=16, lane_points=32, lane_spacing=5.0, lane_behind_points=6, lane_radius=60.0
)
"""Lane polylines kept for lane-keeping labels: longer than the model's (130 m ahead), so that a
3 s anchor at motorway speed still lies on them."""


@dataclass(frozen=True)
class Field:
    """One array of a sample: its per-sample shape, dtype and meaning."""

    shape: tuple[int, ...]
    dtype: str
    doc: str


def sample_fields(obs: ObservationConfig | None = None) -> dict[str, Field]:
    """Return the sample layout for the observation sizes ``obs``.

    Parameters
    ----------
    obs : ObservationConfig, optional
        Token set sizes (the default configuration otherwise).

    Returns
    -------
    dict of str to Field
    """
    o = obs if obs is not None else ObservationConfig()
    k, m, p, r = o.num_agents, o.num_lanes, o.lane_points, o.route_points
    return {
        # ---- model inputs (what a learned policy sees)
        "ego": Field((len(EGO_FEATURES),), "float32", "ego status, command, target point"),
        "agents": Field((k, len(AGENT_FEATURES)), "float32", "K nearest agents"),
        "agent_mask": Field((k,), "bool", "valid agents"),
        "lanes": Field((m, p, len(LANE_FEATURES)), "float32", "lane polylines"),
        "lane_mask": Field((m, p), "bool", "valid lane points"),
        "route": Field((r, 2), "float32", "route centreline ahead"),
        # ---- imitation targets (the expert's realised future, noise-free windows only)
        "traj": Field((TRAJ_STEPS, 3), "float32", "ego x, y, yaw at 0.5 .. 3.0 s"),
        "ego_future": Field((FUTURE_STEPS, 4), "float32", "ego x, y, yaw, v at 0.1 .. 3.0 s"),
        "ctrl": Field((CTRL_STEPS, 3), "float32", "control tuples at 0, 0.5, 1.0, 1.5 s"),
        "ctrl_seq": Field((DP_STEPS, 3), "float32", "control tuples at 0 .. 0.9 s, 10 Hz"),
        # ---- label inputs (privileged; never fed to a model)
        "label_lanes": Field(
            (LABEL_LANES.num_lanes, LABEL_LANES.lane_points, len(LANE_FEATURES)),
            "float32",
            "wider, longer lane polylines for lane-keeping labels",
        ),
        "label_lane_mask": Field(
            (LABEL_LANES.num_lanes, LABEL_LANES.lane_points), "bool", "valid label lane points"
        ),
        "label_lane_width": Field(
            (LABEL_LANES.num_lanes, LABEL_LANES.lane_points), "float32", "lane width there [m]"
        ),
        "label_route": Field((LABEL_ROUTE_POINTS, 2), "float32", "route from the ego, 3 m apart"),
        "agent_future": Field((k, FUTURE_STEPS, 3), "float32", "agent x, y, yaw at 0.1 .. 3.0 s"),
        "agent_future_mask": Field((k, FUTURE_STEPS), "bool", "agent exists at that time"),
        "agent_priority": Field((k,), "bool", "agent has right of way over the ego"),
        "conflict_zone": Field(
            (2,), "float32", "route arc length from the ego to the conflict zone's start, end [m]"
        ),
        "ego_state_world": Field((4,), "float64", "ego x, y, yaw, v in the world frame"),
        # ---- bookkeeping
        "scenario": Field((), "int16", "index into sim.scenarios.DATA_IDS"),
        "situation": Field((), "int8", "index into sim.situations.SITUATIONS"),
        "seed": Field((), "int64", "episode reset seed"),
        "step": Field((), "int32", "policy step within the episode"),
    }


MODEL_INPUTS = ("ego", "agents", "agent_mask", "lanes", "lane_mask", "route")


def validate_sample_arrays(arrays: dict[str, np.ndarray], where: str) -> int:
    """Check a dict of stacked sample arrays against the schema.

    Parameters
    ----------
    arrays : dict of str to ndarray
        Field name to array of shape ``(S, *field.shape)``.
    where : str
        Name of the source (a shard path), put into every error message.

    Returns
    -------
    int
        The number of samples ``S``.

    Raises
    ------
    ValueError
        On a missing field, a wrong shape or dtype, inconsistent sample counts, or a non-finite
        float value; the message names ``where`` and the field.
    """
    fields = sample_fields()
    missing = sorted(set(fields) - set(arrays))
    if missing:
        raise ValueError(f"{where}: missing fields {missing}")
    count = None
    for name, spec in fields.items():
        arr = arrays[name]
        if arr.ndim != 1 + len(spec.shape) or tuple(arr.shape[1:]) != spec.shape:
            raise ValueError(
                f"{where}: field {name!r} has shape {arr.shape}, expected (S, *{spec.shape})"
            )
        if arr.dtype != np.dtype(spec.dtype):
            raise ValueError(
                f"{where}: field {name!r} has dtype {arr.dtype}, expected {spec.dtype}"
            )
        if count is None:
            count = arr.shape[0]
        elif arr.shape[0] != count:
            raise ValueError(
                f"{where}: field {name!r} holds {arr.shape[0]} samples, others hold {count}"
            )
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).reshape(arr.shape[0], -1).any(axis=1).argmax())
            raise ValueError(f"{where}: field {name!r} has NaN or infinity (sample {bad})")
    return int(count or 0)
