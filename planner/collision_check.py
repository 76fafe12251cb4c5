"""What the collision guard checks: held-control rollouts against the forecast agents' boxes.

:func:`hold_rollout` rolls one control tuple held (optionally braking from a step on) through
the refinement's bicycle and actuation map; :func:`first_collision` finds the first step at
which the ego's box overlaps an agent's, the agents moved by a forecast of
:mod:`planner.token_forecast`; :func:`collision_check` binds both to one scene (forecast once,
the agents' boxes optionally lengthened by a time gap or a headway, the ego optionally driven
along its route by :func:`along_route`) for the rules of :mod:`planner.guard` to call with
the controls they compare. :func:`reachable` is the cheap bound that drops agents out of
reach, :func:`on_lanes` the test that a rollout stays on the observed lanes,
:func:`neighbour_lanes` and :func:`lane_change_steer` the lanes beside the ego and the steer
of a lane change towards one.
"""

from __future__ import annotations

import math

import numpy as np

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from dynamics.geometry import boxes_overlap
from planner.guard_config import GuardConfig
from planner.token_forecast import AgentPaths, constant_velocity, lane_following
from sim.observation import AGENT_FEATURES

_X, _Y, _VX, _VY, _LEN, _WID = (
    AGENT_FEATURES.index(name) for name in ("x", "y", "vx", "vy", "length", "width")
)


def first_collision(
    ego_states: np.ndarray,
    agents: np.ndarray,
    agent_mask: np.ndarray,
    params: VehicleParams,
    config: GuardConfig,
    paths: AgentPaths | None = None,
) -> tuple[int | None, int | None]:
    """Return the first rollout step at which the ego's box overlaps an agent's, and the agent.

    Parameters
    ----------
    ego_states : ndarray, shape (T+1, 4)
        Ego-frame ``[x, y, yaw, v]`` from t = 0 (step 0 is not checked).
    agents : ndarray, shape (K, F)
        Agent tokens (:data:`sim.observation.AGENT_FEATURES`), ego frame at t = 0.
    agent_mask : ndarray of bool, shape (K,)
    params : dynamics.VehicleParams
        The ego's size.
    config : GuardConfig
    paths : AgentPaths, optional
        The agents' forecast poses for at least the rollout's steps (all K rows); their
        observed velocity otherwise.

    Returns
    -------
    (int or None, int or None)
        The step (1 .. T) and the agent's row, or ``(None, None)``.
    """
    valid = np.asarray(agent_mask, dtype=bool)
    tokens = np.asarray(agents, dtype=float)[valid]
    rows = np.flatnonzero(valid)
    if tokens.size == 0:
        return None, None
    steps = ego_states.shape[0] - 1
    if paths is None:
        paths = constant_velocity(np.asarray(agents, dtype=float), steps, config.dt)
    centers = paths.centers[:steps, valid]
    agent_cos, agent_sin = paths.cos[:steps, valid], paths.sin[:steps, valid]
    half_b = 0.5 * tokens[:, [_LEN, _WID]]
    ego = ego_states[1:]
    half_a = np.array([0.5 * params.length + config.margin_m, 0.5 * params.width + config.margin_m])
    # only pairs whose circumscribed circles meet can overlap: the SAT runs on those alone
    gap = centers - ego[:, None, :2]
    reach = np.hypot(*half_a) + np.hypot(half_b[:, 0], half_b[:, 1])
    steps_k, agents_k = np.nonzero((gap * gap).sum(-1) <= reach * reach)  # time-major order
    if steps_k.size == 0:
        return None, None
    d = gap[steps_k, agents_k]
    yaw = ego[steps_k, 2]
    hit = boxes_overlap(
        d[:, 0],
        d[:, 1],
        np.cos(yaw),
        np.sin(yaw),
        half_a[0],
        half_a[1],
        agent_cos[steps_k, agents_k],
        agent_sin[steps_k, agents_k],
        half_b[agents_k, 0],
        half_b[agents_k, 1],
    )
    if not hit.any():
        return None, None
    first = int(np.flatnonzero(hit)[0])
    return int(steps_k[first]) + 1, int(rows[agents_k[first]])


def reachable(
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    params: VehicleParams,
    config: GuardConfig,
    accelerations: np.ndarray | None = None,
) -> np.ndarray:
    """Return the mask of agents the ego could touch within the horizon (a cheap bound).

    An agent is dropped when its distance exceeds what both can cover in ``horizon_s`` (the
    ego at most at ``speed + max_accel * horizon_s``, an agent at its speed, or speeding up at
    its positive ``accelerations`` (K,) where given) plus both half diagonals and the margin.
    """
    tokens = np.asarray(agents, dtype=float)
    mask = np.asarray(agent_mask, dtype=bool).copy()
    horizon = config.steps * config.dt
    ego_reach = (abs(speed) + params.max_accel * horizon) * horizon
    ego_half = np.hypot(0.5 * params.length, 0.5 * params.width) + config.margin_m
    agent_reach = np.hypot(tokens[:, _VX], tokens[:, _VY]) * horizon
    if accelerations is not None:
        agent_reach += 0.5 * np.maximum(np.asarray(accelerations, dtype=float), 0.0) * horizon**2
    agent_half = 0.5 * np.hypot(tokens[:, _LEN], tokens[:, _WID])
    distance = np.hypot(tokens[:, _X], tokens[:, _Y])
    return mask & (distance <= ego_reach + agent_reach + ego_half + agent_half)


def hold_rollout(
    control: Control,
    speed: float,
    steps: int,
    actuation: ActuationMap,
    model: KinematicBicycle,
    dt: float = 0.1,
    brake_after: int | None = None,
    lateral_target: float | None = None,
) -> np.ndarray:
    """Roll one control tuple held for ``steps`` from the ego-frame origin, in plain floats.

    With ``brake_after`` the control's throttle gives way to a full brake (the same steer)
    from that step on. With ``lateral_target`` the steer is not held but set each step by
    :func:`lane_change_steer` towards that ego-frame ``y`` (a lane change; the control's
    throttle or brake is held).

    The same arithmetic as :func:`planner.refinement.rollout_batch` (the actuation map per
    step, the bicycle's Euler step; tests check equality), without numpy's per-call overhead on
    a batch of one: about a tenth of the time.

    Returns
    -------
    ndarray, shape (steps + 1, 4)
        Ego-frame ``[x, y, yaw, v]`` from t = 0.
    """
    if model.integrator != "euler":
        raise ValueError(f"hold_rollout integrates with Euler, the model uses {model.integrator!r}")
    a, p = actuation, model.params
    braking = control.brake > 0.5
    drive = control.throttle * a.max_throttle_accel
    limit = a.vehicle.max_accel
    x = y = yaw = 0.0
    v = float(speed)
    out = np.empty((steps + 1, 4))
    out[0] = (x, y, yaw, v)
    for k in range(steps):
        fade = min(max(v / a.stop_speed, -1.0), 1.0)
        if brake_after is not None and k >= brake_after:
            braking = True
        if braking:
            accel = -a.brake_decel * fade
        else:
            accel = drive - (a.rolling_decel * fade + a.drag_coeff * v * abs(v))
        accel = min(max(accel, -limit), limit)
        steer = control.steer
        if lateral_target is not None:
            steer = lane_change_steer(lateral_target - y, yaw, v, a.lateral_accel_ref)
        wheel = steer * min(
            a.vehicle.max_wheel_angle, math.atan2(a.lateral_accel_ref * a.vehicle.wheelbase, v * v)
        )
        if v > p.max_speed:
            accel = min(accel, p.max_speed - v)
        elif v < p.min_speed:
            accel = max(accel, p.min_speed - v)
        beta = math.atan(p.lr_ratio * math.tan(wheel))
        heading = yaw + beta
        x, y, yaw, v = (
            x + dt * v * math.cos(heading),
            y + dt * v * math.sin(heading),
            yaw + dt * v * math.sin(beta) / p.rear_to_cg,
            v + dt * accel,
        )
        out[k + 1] = (x, y, yaw, v)
    return out


LANE_CHANGE_OMEGA = 1.5
"""Natural frequency of :func:`lane_change_steer`'s lateral law [rad/s] (damping 0.9): a 4 m
move asks for the full steer at first, then counter-steers onto the lane."""


def lane_change_steer(error_y: float, yaw: float, speed: float, lateral_accel_ref: float) -> float:
    """Return the normalised steer that moves the ego ``error_y`` sideways (ego frame).

    A second-order law on the lateral offset: lateral acceleration ``w^2 e - 2 z w v sin(yaw)``
    (``w`` = :data:`LANE_CHANGE_OMEGA`, ``z`` = 0.9) as a fraction of the actuation map's
    ``lateral_accel_ref`` (the lateral acceleration of a full steer), clipped to [-1, 1].
    """
    omega = LANE_CHANGE_OMEGA
    wanted = omega * omega * error_y - 1.8 * omega * speed * math.sin(yaw)
    return min(max(wanted / lateral_accel_ref, -1.0), 1.0)


def neighbour_lanes(
    lanes: np.ndarray, lane_mask: np.ndarray, nearest_m: float = 1.5, farthest_m: float = 6.5
) -> list[float]:
    """Return the ego-frame ``y`` of the observed lanes beside the ego, nearest first.

    A lane counts where it runs the ego's way (its heading within about 18 degrees of the
    ego's) at a point within 10 m of the ego's longitudinal position, with its centreline
    ``nearest_m`` to ``farthest_m`` to the side; lanes within 1 m of each other count once.
    """
    tokens = np.asarray(lanes, dtype=float)
    valid = np.asarray(lane_mask, dtype=bool) & (tokens[..., 2] > 0.95)
    valid &= np.abs(tokens[..., 0]) < 10.0
    found: list[float] = []
    for m in range(tokens.shape[0]):
        points = np.flatnonzero(valid[m])
        if points.size == 0:
            continue
        y = float(tokens[m, points[np.argmin(np.abs(tokens[m, points, 0]))], 1])
        if nearest_m <= abs(y) <= farthest_m and all(abs(y - other) > 1.0 for other in found):
            found.append(y)
    return sorted(found, key=abs)


def on_lanes(
    states: np.ndarray, lanes: np.ndarray, lane_mask: np.ndarray, half_width: float
) -> bool:
    """Return whether every rollout position lies within ``half_width`` of an observed lane.

    Parameters
    ----------
    states : ndarray, shape (T+1, >= 2)
        Ego-frame positions first.
    lanes : ndarray, shape (M, P, F)
        Lane polyline tokens (:data:`sim.observation.LANE_FEATURES`), points in driving order.
    lane_mask : ndarray of bool, shape (M, P)
    half_width : float
        Largest distance from a lane's centreline [m].
    """
    points = np.asarray(lanes, dtype=float)[..., :2]
    valid = np.asarray(lane_mask, dtype=bool)
    segment = valid[:, :-1] & valid[:, 1:]
    if not segment.any():
        return False
    start, end = points[:, :-1][segment], points[:, 1:][segment]  # (S, 2)
    direction = end - start
    length2 = np.maximum((direction * direction).sum(-1), 1e-9)
    xy = np.asarray(states, dtype=float)[:, None, :2]  # (T+1, 1, 2)
    along = np.clip(((xy - start) * direction).sum(-1) / length2, 0.0, 1.0)
    nearest = start + along[..., None] * direction
    distance = np.sqrt(((xy - nearest) ** 2).sum(-1)).min(axis=1)
    return bool((distance <= half_width).all())


def collision_check(
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    config: GuardConfig,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray] | None,
    accelerations: np.ndarray | None = None,
    gap_s: float = 0.0,
    headway_m: float = 0.0,
    rear_gap_s: float = 0.0,
    route: np.ndarray | None = None,
    speed_up: bool = False,
):
    """Return ``check(control, actuation, brake_after=None, gap=True, lateral_target=None)``.

    ``check`` holds the control for ``config.steps`` (:func:`hold_rollout`, braking from
    ``brake_after`` on if given, steering towards ``lateral_target`` if given) and returns
    ``(states, step, agent)``: the rollout with its first collision (:func:`first_collision`)
    against the agents the ego can reach, moved as ``config.forecast`` says (forecast once,
    shared by every call), braking agents braking on with ``config.agent_braking``. With
    ``gap_s`` each agent's box reaches forward by its observed speed times ``gap_s``, and
    backward by ``headway_m`` plus its speed times ``rear_gap_s`` (``gap=False``: against the
    boxes alone, on the same forecast). With ``route`` the ego drives the rollout's speeds
    along the route (:func:`along_route`). With ``speed_up`` (and ``config.agent_braking``,
    the lane forecast) agents that sped up speed up on along their lanes to the lanes' limits
    (:func:`planner.token_forecast.lane_following`). ``None`` (instead of ``check``) when no
    agent is within reach.
    """
    plain_agents = np.asarray(agents, dtype=float)
    agents, shift = plain_agents, None
    if gap_s > 0 or headway_m > 0 or rear_gap_s > 0:
        agents = plain_agents.copy()
        agent_speed = np.hypot(agents[:, _VX], agents[:, _VY])
        ahead, behind = gap_s * agent_speed, headway_m + rear_gap_s * agent_speed
        agents[:, _LEN] += ahead + behind
        # the box grows forward by ``ahead`` and backward by ``behind``: its centre moves
        shift = 0.5 * (ahead - behind)
    braking = None
    if config.agent_braking and accelerations is not None:
        braking = np.asarray(accelerations, dtype=float)
        if braking.shape != (len(plain_agents),) or not np.isfinite(braking).all():
            raise ValueError(
                f"accelerations must be {(len(plain_agents),)} finite values, got {braking!r}"
            )
        speed_up = speed_up and config.forecast == "lane"
        if not speed_up:
            braking = np.minimum(braking, 0.0)
    rising = braking if speed_up and braking is not None else None
    mask = reachable(agents, agent_mask, speed, model.params, config, rising)
    if not mask.any():
        return None
    paths = None
    if config.forecast == "lane":
        if lanes is None:
            raise ValueError("the lane-following forecast needs the observation's lanes")
        paths = lane_following(
            agents,
            mask,
            *lanes,
            config.steps,
            config.dt,
            accelerations=braking,
            speed_up=rising is not None,
        )
    elif braking is not None or shift is not None:
        paths = constant_velocity(agents, config.steps, config.dt, braking)
    plain = (plain_agents, mask, paths)
    if shift is not None:
        # the agents the plain boxes can reach are among those the lengthened ones can
        plain = (
            plain_agents,
            reachable(plain_agents, agent_mask, speed, model.params, config, rising),
            paths,
        )
        paths = AgentPaths(
            paths.centers + shift[None, :, None] * np.stack([paths.cos, paths.sin], axis=-1),
            paths.cos,
            paths.sin,
        )
    lengthened = (agents, mask, paths)

    def check(
        control: Control,
        actuation: ActuationMap,
        brake_after: int | None = None,
        gap: bool = True,
        lateral_target: float | None = None,
    ):
        states = hold_rollout(
            control, speed, config.steps, actuation, model, config.dt, brake_after, lateral_target
        )
        if route is not None:
            states = along_route(states, route)
        tokens, valid, forecast = lengthened if gap else plain
        return (states, *first_collision(states, tokens, valid, model.params, config, forecast))

    return check


def along_route(states: np.ndarray, route: np.ndarray) -> np.ndarray:
    """Return the rollout ``states`` moved onto the route: the same distances, along the route.

    Parameters
    ----------
    states : ndarray, shape (T+1, 4)
        Ego-frame ``[x, y, yaw, v]`` from the origin (:func:`hold_rollout`).
    route : ndarray, shape (R, 2)
        Route points ahead of the ego (ego frame, in driving order); the path runs from the
        ego's position through them, and on straight past the last.

    Returns
    -------
    ndarray, shape (T+1, 4)
        Positions and headings along that path at each step's distance driven; speeds kept.
    """
    points = np.asarray(route, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or not np.isfinite(points).all():
        raise ValueError(f"route must be (R, 2) finite points, got shape {points.shape}")
    path = np.vstack([np.zeros((1, 2)), points])
    step = np.hypot(*np.diff(path, axis=0).T)
    path = path[np.concatenate([[True], step > 1e-6])]
    out = np.array(states, dtype=float, copy=True)
    if len(path) < 2:
        return out
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    driven = np.concatenate(
        [[0.0], np.cumsum(np.hypot(*np.diff(out[:, :2], axis=0).T) * np.sign(out[1:, 3]))]
    )
    driven = np.maximum(driven, 0.0)
    segment = np.clip(np.searchsorted(arc, driven, side="right") - 1, 0, len(arc) - 2)
    heading = np.arctan2(*(path[segment + 1] - path[segment]).T[::-1])
    along = driven - arc[segment]
    out[:, 0] = path[segment, 0] + along * np.cos(heading)
    out[:, 1] = path[segment, 1] + along * np.sin(heading)
    out[:, 2] = heading
    return out
