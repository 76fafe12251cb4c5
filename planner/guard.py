"""A collision guard on the planner's final control: brake when holding it hits someone soon.

Not part of the paper's method (an extension, off in ``hydranext@guard=off``). The final
control tuple is held for ``horizon_s`` through the same bicycle and actuation map the
refinement rolls its candidates through, and so is a full brake with the same steer; the other
agents keep their observed velocity (constant-velocity boxes from their tokens), or follow the
observed lane they drive on (``GuardConfig.forecast = "lane"``,
:mod:`planner.token_forecast`). If the held control overlaps an agent's box within the horizon
and braking would not hit anyone as soon, the guard replaces the control by the brake. An agent
that would hit the ego however it brakes (from behind) is no reason to brake.

Braking does not help when the ego drifts into the side of a car beside it (a lane change into
an occupied lane, where a ramp joins): the brake keeps the steer, and the overlap comes as soon.
With ``GuardConfig.escape_steers`` the guard then also tries the held control and the brake
with each of those steers in turn, the closest to the held steer first, and takes the first that
hits nobody within the horizon and keeps the ego on the observed lanes: the smallest change of
steer that escapes. Only when none does, it brakes as before if that hits later, and also when
the brake hits as soon but what it hits is ahead of the ego (``brake_unavoidable``): an
unavoidable impact with a car ahead is slower for every step braked.

A leader that brakes hard is seen late by a one-second constant-velocity check: at 25 m/s, 10 m
behind a car that brakes at 6 m/s^2, the hit is inside one second only when braking no longer
avoids it. With ``GuardConfig.follow_horizon_s`` the guard also holds an unchanged control for
that longer horizon against the leaders alone (agents ahead of the ego, within
``follow_lateral_m`` of its heading line, driving its way) and brakes when that hits one and the
brake hits it later, or not at all (or as soon, with ``brake_unavoidable``). Only the leaders:
held for long, the control's steer is a poor forecast of the ego's own lane change, and the cars
of a target lane along that arc would make it brake behind a slow car it is overtaking.

At a junction the leaders are not the agents in the way: a car on the priority road crosses the
ego's path, and a one-second check sees it only when the ego is already in front of it (the car
then brakes hard for the ego: a failure to give way). With ``GuardConfig.crossing_horizon_s`` an
unchanged control is also held for that horizon against the crossing agents alone (moving, and
heading more than 45 degrees away from the ego: crossing, circulating in a ring ahead of its
entry, or oncoming), each forecast along its observed lane with its box lengthened forward by
``crossing_gap_s`` of its own travel, the ego driving the held speeds along its route; the
guard brakes when the control reaches one of those boxes, braking now keeps the ego clear of
the cars themselves, and braking ``crossing_brake_delay_s`` later would no longer keep it out of
their gaps: it stops short of a crossing car's way, but never stops in it.

The road-keeping rule (``GuardConfig.road_half_width_m``) is the one rule about the road: when
the ego is on the observed lanes and holding the control for ``horizon_s`` takes it farther than
that from every lane centreline, the smallest steer change that keeps it on them (and hits nobody
within the horizon) replaces the steer. The learned planner pulls away from a roundabout's yield
line and turns into the ring late and wide; this catches the turn-in.

The tokens carry no acceleration: with ``GuardConfig.agent_braking`` the caller passes each
agent's change of speed since the previous observation
(:func:`planner.token_forecast.observed_accelerations`), and an agent that slowed is forecast to
brake on at that rate, to a stop, in every check here (the emergency brake's too).

The emergency brake (:func:`emergency_brake`) decides how hard a brake is: the actuation map's
``brake = 1`` decelerates at 4 m/s^2, inside the comfort bound the learned decoders were trained
with, while the vehicle (and highway-env's ``ContinuousAction``) can decelerate at 5 m/s^2. When
the planner or the guard brakes and a brake at 4 m/s^2 held for ``emergency_horizon_s`` still
hits an agent, but one at ``emergency_decel`` hits later or not at all, the step brakes at
``emergency_decel``. It lives here, not in the actuation map, so that the control tuples (and the
labels the decoders learned) keep their meaning.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from dynamics import ActuationMap, Control, KinematicBicycle, VehicleParams
from dynamics.geometry import boxes_overlap
from planner.token_forecast import FORECASTS, AgentPaths, constant_velocity, lane_following
from sim.observation import AGENT_FEATURES

_X, _Y, _COS, _SIN, _VX, _VY, _LEN, _WID = (
    AGENT_FEATURES.index(name)
    for name in ("x", "y", "cos_yaw", "sin_yaw", "vx", "vy", "length", "width")
)

ESCAPE_STEERS = tuple(round(0.1 * k, 1) for k in range(-5, 6))
"""The guard's default escape steers (``hydranext@escape=off`` drops them): -0.5 to 0.5 by 0.1,
normalised (at most half the lateral acceleration the actuation map's full steer asks for)."""


@dataclass(frozen=True)
class GuardConfig:
    """Settings of :func:`guard_control`.

    Parameters
    ----------
    horizon_s : float
        How long the control is held and the agents extrapolated [s].
    dt : float
        Rollout step [s] (the policy period).
    margin_m : float
        Added to the ego's half length and half width [m].
    emergency_decel : float or None
        Deceleration of the emergency brake [m/s^2] (:func:`emergency_brake`); the default is
        highway-env's acceleration limit. ``None`` turns the emergency brake off.
    emergency_horizon_s : float
        How long the brakes are held when the emergency brake compares them [s].
    forecast : {"cv", "lane"}
        How the agents move over the horizon (:mod:`planner.token_forecast`): their observed
        velocity, or along the observed lane they drive on.
    escape_steers : tuple of float
        Normalised steers in [-1, 1] the guard tries when braking does not escape a hit, the
        closest to the held steer first (:data:`ESCAPE_STEERS`); empty: the guard only brakes.
    lane_half_width_m : float
        How far from the nearest observed lane centreline the ego's centre may be for an
        escape steer to count as on the road [m].
    brake_unavoidable : bool
        When neither braking nor an escape steer avoids a hit, brake also if braking hits as
        soon as holding does, provided what the brake hits is ahead of the ego (braking lowers
        the impact speed there; from behind it would raise it). Off: brake only when braking
        hits later (the guard then released the brake just before an unavoidable impact).
    follow_horizon_s : float or None
        How long the control is held against the leaders alone, when the check of
        ``horizon_s`` leaves it unchanged [s] (3 s: chosen on the validation seeds of the
        dense highway, where it took 60 % success to 90 %); ``None``: no such check.
    follow_lateral_m : float
        How far from the ego's heading line (ego frame, ``|y|``) an agent ahead may be to count
        as a leader [m]; a leader also heads within 45 degrees of the ego.
    agent_braking : bool
        Forecast an agent that slowed since the previous observation as braking on at that
        rate, to a stop (the caller passes the accelerations of
        :func:`planner.token_forecast.observed_accelerations`; one that sped up keeps its
        speed; chosen on the validation seeds: the dense highway 90 -> 95 %, the suite 91.7 ->
        95.0 %). Off: every agent keeps its observed speed.
    follow_headway_s : float
        The time headway the leaders' check keeps behind each leader: the leaders' boxes are
        lengthened backward by the ego's speed times this [s], so that holding a control that
        closes in to within that headway counts as reaching the leader (0: their boxes alone).
    crossing_horizon_s : float or None
        How long the control is held against the crossing agents alone (moving, heading more
        than 45 degrees away from the ego's heading: crossing, entering a ring ahead of it, or
        oncoming), when the checks above leave it unchanged [s] (3 s, with road keeping:
        chosen on the junctions' validation seeds, 82.5 -> 90.0 % success, no failure to yield
        left at the yield junction); ``None``: no such check.
    crossing_gap_s : float
        The time gap the crossing check keeps in front of each crossing agent: its box is
        lengthened forward by its speed times this [s], so the ego may not pass through where
        the agent will be within that time (a post-encroachment time).
    crossing_forecast : {"cv", "lane"}
        How the crossing agents move in that check (:mod:`planner.token_forecast`); ``"cv"``
        where the caller passes no lanes.
    crossing_brake_delay_s : float
        The crossing check brakes only when holding the control this much longer [s] and
        braking then would no longer stop short of the crossing agent's way: far from the
        crossing it does not brake for a car that will have passed (0: brake as soon as
        holding the control reaches a way that braking now stays clear of).
    crossing_margin_m : float or None
        The margin the crossing check adds to the ego's half length and half width [m], so
        that the ego stops that far clear of a crossing car's path; ``None``: ``margin_m``.
    crossing_speed_up : bool
        In the crossing check, an agent that sped up since the previous observation (with
        ``agent_braking``'s accelerations and the lane forecast) is forecast to speed up on at
        that rate along its lane, to the lane's speed limit, and one pulling away from a stop
        counts as crossing: a priority car that waited for other traffic and moves off. Off:
        it keeps its observed speed.
    crossing_hard_stop : bool
        Whether the crossing check asks if a brake at ``emergency_decel`` (rather than the
        actuation map's) still stops the ego clear of a crossing car before it gives up
        braking.
    road_half_width_m : float or None
        Road keeping: when the ego's centre is within this of an observed lane centreline [m]
        and holding the control for ``horizon_s`` takes it farther from all of them, the
        smallest steer change that keeps it on them (and hits nobody) replaces the steer (2 m:
        highway-env's lanes are 4 m wide; chosen with the crossing check, it took the
        roundabout entry's off-road stretches from 2 to 0 in 40 validation episodes);
        ``None``: no such rule.

    Raises
    ------
    ValueError
        For a non-positive horizon or step, a step longer than a horizon, a negative margin or
        a non-positive emergency deceleration; the message names the value.
    """

    horizon_s: float = 1.0
    dt: float = 0.1
    margin_m: float = 0.2
    emergency_decel: float | None = 5.0
    emergency_horizon_s: float = 3.0
    forecast: str = "cv"
    escape_steers: tuple[float, ...] = ESCAPE_STEERS
    lane_half_width_m: float = 2.5
    brake_unavoidable: bool = True
    follow_horizon_s: float | None = 3.0
    follow_lateral_m: float = 2.0
    agent_braking: bool = True
    follow_headway_s: float = 0.0
    crossing_horizon_s: float | None = 3.0
    crossing_gap_s: float = 1.0
    crossing_forecast: str = "lane"
    crossing_brake_delay_s: float = 0.5
    crossing_margin_m: float | None = None
    crossing_hard_stop: bool = False
    crossing_speed_up: bool = True
    road_half_width_m: float | None = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.agent_braking, bool):
            raise ValueError(f"agent_braking must be a bool, got {self.agent_braking!r}")
        for name in ("crossing_hard_stop", "crossing_speed_up", "brake_unavoidable"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("forecast", "crossing_forecast"):
            if getattr(self, name) not in FORECASTS:
                raise ValueError(f"{name} must be one of {FORECASTS}, got {getattr(self, name)!r}")
        steers = tuple(self.escape_steers)
        for value in steers:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"escape_steers must hold numbers, got {value!r}")
            if not (np.isfinite(value) and -1 <= value <= 1):
                raise ValueError(f"escape_steers must lie in [-1, 1], got {value!r}")
        object.__setattr__(self, "escape_steers", steers)
        _check_number("emergency_decel", self.emergency_decel, optional=True, positive=True)
        for name in ("follow_horizon_s", "crossing_horizon_s"):
            value = getattr(self, name)
            _check_number(name, value, optional=True, positive=True)
            if value is not None and self.dt > value:
                raise ValueError(f"dt ({self.dt}) must not exceed {name} ({value})")
        _check_number("crossing_margin_m", self.crossing_margin_m, optional=True, positive=False)
        _check_number("road_half_width_m", self.road_half_width_m, optional=True, positive=True)
        for name in ("crossing_gap_s", "follow_headway_s", "crossing_brake_delay_s"):
            _check_number(name, getattr(self, name), optional=False, positive=False)
        names = ("horizon_s", "dt", "margin_m", "emergency_horizon_s", "lane_half_width_m")
        for name in (*names, "follow_lateral_m"):
            _check_number(name, getattr(self, name), optional=False, positive=name != "margin_m")
        for name in ("horizon_s", "emergency_horizon_s"):
            if self.dt > getattr(self, name):
                raise ValueError(f"dt ({self.dt}) must not exceed {name} ({getattr(self, name)})")

    @property
    def steps(self) -> int:
        """Rollout steps."""
        return max(1, round(self.horizon_s / self.dt))


def _check_number(name: str, value: object, *, optional: bool, positive: bool) -> None:
    """Raise a ``ValueError`` naming ``name`` unless ``value`` is a finite number (or None).

    ``positive``: it must be above zero, else at least zero.
    """
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "a number or None" if optional else "a number"
        raise ValueError(f"{name} must be {kind}, got {value!r}")
    if positive and not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    if not positive and not (np.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be finite and non-negative, got {value!r}")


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
) -> np.ndarray:
    """Roll one control tuple held for ``steps`` from the ego-frame origin, in plain floats.

    With ``brake_after`` the control's throttle gives way to a full brake (the same steer)
    from that step on.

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
        wheel = control.steer * min(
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


def guard_control(
    control: Control,
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    config: GuardConfig,
    actuation: ActuationMap,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray] | None = None,
    accelerations: np.ndarray | None = None,
    route: np.ndarray | None = None,
) -> tuple[Control, str | None]:
    """Return the control to apply and, when the guard brakes or steers, why.

    Parameters
    ----------
    control : Control
        The planner's final control tuple.
    agents, agent_mask
        The observation's agent tokens and mask (ego frame).
    speed : float
        Current speed [m/s].
    config : GuardConfig
    actuation, model
        The actuation map and bicycle the refinement rolls through.
    lanes : (ndarray, ndarray), optional
        The observation's lane tokens and mask, for ``config.forecast == "lane"`` and for
        ``config.escape_steers`` (without them the guard never steers).
    accelerations : ndarray, shape (K,), optional
        The agents' observed accelerations along their heading [m/s^2], for
        ``config.agent_braking``.
    route : ndarray, shape (R, 2), optional
        The observation's route points ahead (ego frame), for the crossing check: there the
        ego drives the held control's speeds along the route (:func:`along_route`), since the
        steer of the moment is no forecast of a turn across a junction; without a route, the
        held control's own path.

    Returns
    -------
    (Control, str or None)
        The control (the planner's when nothing is in the way) and the guard's reason.
    """
    near = _collision_check(agents, agent_mask, speed, config, model, lanes, accelerations)
    guarded, reason = _near_guard(control, near, agents, config, actuation, lanes)
    longer = reason is None and not control.brake
    if longer and config.follow_horizon_s is not None:
        follow = dataclasses.replace(config, horizon_s=config.follow_horizon_s)
        mask = leaders(agents, agent_mask, config.follow_lateral_m)
        headway = config.follow_headway_s * max(float(speed), 0.0)
        check = _collision_check(
            agents, mask, speed, follow, model, lanes, accelerations, headway_m=headway
        )
        guarded, reason = _follow_guard(control, check, follow, actuation)
    if longer and reason is None and config.crossing_horizon_s is not None:
        forecast = config.crossing_forecast if lanes is not None else "cv"
        margin = config.margin_m if config.crossing_margin_m is None else config.crossing_margin_m
        crossing = dataclasses.replace(
            config, horizon_s=config.crossing_horizon_s, forecast=forecast, margin_m=margin
        )
        speed_up = crossing.crossing_speed_up and forecast == "lane"
        mask = crossers(agents, agent_mask, accelerations=accelerations if speed_up else None)
        check = _collision_check(
            agents,
            mask,
            speed,
            crossing,
            model,
            lanes,
            accelerations,
            config.crossing_gap_s,
            route=route,
            speed_up=speed_up,
        )
        guarded, reason = _crossing_guard(control, check, crossing, actuation)
    if reason is None and config.road_half_width_m is not None and lanes is not None:
        guarded, reason = _road_guard(control, near, speed, config, actuation, model, lanes)
    return guarded, reason


ROAD_STEER_CHANGES = tuple(round(0.05 * k * sign, 2) for k in range(1, 11) for sign in (1, -1))
"""Steer changes the road-keeping rule tries, the smallest first: +-0.05 to +-0.5."""


def _road_guard(
    control: Control,
    near,
    speed: float,
    config: GuardConfig,
    actuation: ActuationMap,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray],
) -> tuple[Control, str | None]:
    """Apply the road-keeping rule of :func:`guard_control` over ``config.horizon_s``.

    When the ego is on the observed lanes (within ``road_half_width_m`` of a centreline) and
    holding the control leaves them, the smallest steer change (:data:`ROAD_STEER_CHANGES`)
    that keeps it on them and hits nobody in the 1 s check (``near``) replaces the steer.
    """
    half = config.road_half_width_m
    held = hold_rollout(control, speed, config.steps, actuation, model, config.dt)
    if not on_lanes(held[:1], *lanes, half) or on_lanes(held, *lanes, half):
        return control, None
    for change in ROAD_STEER_CHANGES:
        steer = min(max(control.steer + change, -1.0), 1.0)
        if steer == control.steer:
            continue
        candidate = Control(control.brake, control.throttle, steer)
        if near is not None:
            states, hit, _ = near(candidate, actuation)
        else:
            states = hold_rollout(candidate, speed, config.steps, actuation, model, config.dt)
            hit = None
        if hit is None and on_lanes(states, *lanes, half):
            return candidate, f"guard: holding the control leaves the road; steering {change:+g}"
    return control, None


def leaders(agents: np.ndarray, agent_mask: np.ndarray, lateral_m: float) -> np.ndarray:
    """Return the mask of the agents ahead in the ego's way (ego-frame tokens).

    Ahead (``x > 0``), within ``lateral_m`` of the ego's heading line and heading within 45
    degrees of the ego's own heading.
    """
    tokens = np.asarray(agents, dtype=float)
    return (
        np.asarray(agent_mask, dtype=bool)
        & (tokens[:, _X] > 0)
        & (np.abs(tokens[:, _Y]) <= lateral_m)
        & (tokens[:, _COS] >= math.cos(math.pi / 4))
    )


def crossers(
    agents: np.ndarray,
    agent_mask: np.ndarray,
    min_speed: float = 0.5,
    accelerations: np.ndarray | None = None,
) -> np.ndarray:
    """Return the mask of the moving agents whose heading crosses the ego's (ego-frame tokens).

    Moving at ``min_speed`` [m/s] or faster (or, with ``accelerations`` (K,) [m/s^2], speeding
    up from below it), heading more than 45 degrees away from the ego's heading (crossing
    traffic, a ring's traffic at an entry, oncoming traffic).
    """
    tokens = np.asarray(agents, dtype=float)
    moving = np.hypot(tokens[:, _VX], tokens[:, _VY]) >= min_speed
    if accelerations is not None:
        moving |= np.asarray(accelerations, dtype=float) > 0
    return np.asarray(agent_mask, dtype=bool) & moving & (tokens[:, _COS] < math.cos(math.pi / 4))


def _crossing_guard(
    control: Control, check, crossing: GuardConfig, actuation: ActuationMap
) -> tuple[Control, str | None]:
    """Apply the crossing rule of :func:`guard_control`: brake only where braking stays clear.

    ``check`` holds controls against the crossing agents' boxes with their time gaps, or
    (``gap=False``) against the boxes alone. A brake that still reaches a crossing agent's box (the
    ego is in its way already) is no better than going on: then the control is kept. So is
    a control after which a brake ``crossing_brake_delay_s`` later still keeps out of every
    time gap: the ego need not brake yet.
    """
    if check is None:
        return control, None
    _, hit, agent = check(control, actuation)
    if hit is None:
        return control, None
    stop = Control(1, 0.0, control.steer)
    stop_map = actuation
    if crossing.crossing_hard_stop and crossing.emergency_decel is not None:
        # the emergency brake then takes the step to that deceleration if it must
        stop_map = dataclasses.replace(
            actuation, brake_decel=max(actuation.brake_decel, crossing.emergency_decel)
        )
    if check(stop, stop_map, gap=False)[1] is not None:
        return control, None
    delay = round(crossing.crossing_brake_delay_s / crossing.dt)
    if delay > 0 and check(control, actuation, delay)[1] is None:
        return control, None  # the ego can still stop short after holding the control longer
    return stop, (
        f"guard: holding the control takes crossing agent {agent}'s way in "
        f"{hit * crossing.dt:.1f} s; braking"
    )


def _follow_guard(
    control: Control, check, follow: GuardConfig, actuation: ActuationMap
) -> tuple[Control, str | None]:
    """Apply the leaders' rule of :func:`guard_control` with their ``check`` over ``follow``."""
    if check is None:
        return control, None
    _, hit, agent = check(control, actuation)
    if hit is None:
        return control, None
    stop = Control(1, 0.0, control.steer)
    _, hit_stop, _ = check(stop, actuation)
    if hit_stop is None or hit_stop > hit or (follow.brake_unavoidable and hit_stop == hit):
        return stop, (
            f"guard: holding the control reaches leader {agent} in {hit * follow.dt:.1f} s; braking"
        )
    return control, None


def _near_guard(
    control: Control,
    check,
    agents: np.ndarray,
    config: GuardConfig,
    actuation: ActuationMap,
    lanes: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[Control, str | None]:
    """Apply :func:`guard_control`'s rules over ``config.horizon_s`` (``check``: every agent)."""
    if check is None:
        return control, None
    _, hit, agent = check(control, actuation)
    if hit is None:
        return control, None
    when = f"holding the control hits agent {agent} in {hit * config.dt:.1f} s"
    stop = Control(1, 0.0, control.steer)
    _, hit_stop, agent_stop = check(stop, actuation)
    if not control.brake and hit_stop is None:
        return stop, f"guard: {when}; braking"
    if lanes is not None:
        steers = sorted(config.escape_steers, key=lambda value: abs(value - control.steer))
        for steer in steers:
            tries = [Control(1, 0.0, steer)]
            if not control.brake:
                tries.insert(0, Control(0, control.throttle, steer))
            for candidate in tries:
                states, hit_escape, _ = check(candidate, actuation)
                if hit_escape is None and on_lanes(states, *lanes, config.lane_half_width_m):
                    action = "braking" if candidate.brake else "holding the throttle"
                    return candidate, f"guard: {when}; {action}, steering {steer:+g}"
    if not control.brake and hit_stop > hit:
        return stop, f"guard: {when}; braking"
    ahead = agents[agent_stop, _X] > 0
    if not control.brake and config.brake_unavoidable and hit_stop == hit and ahead:
        return stop, f"guard: {when}; braking (unavoidable: a slower impact)"
    return control, None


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


def _escaped_hit(
    held: Control,
    alternative: Control,
    held_map: ActuationMap,
    alternative_map: ActuationMap,
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    config: GuardConfig,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray] | None = None,
    accelerations: np.ndarray | None = None,
) -> tuple[int, int] | None:
    """Return ``(step, agent)`` of the hit of holding ``held`` when ``alternative`` avoids it.

    Both are held for ``config.steps`` through their actuation maps, against the agents as
    ``config.forecast`` moves them; ``None`` when ``held`` hits nobody, or ``alternative``
    hits someone as soon or sooner.
    """
    check = _collision_check(agents, agent_mask, speed, config, model, lanes, accelerations)
    if check is None:
        return None
    _, hit, agent = check(held, held_map)
    if hit is None:
        return None
    _, hit_alternative, _ = check(alternative, alternative_map)
    if hit_alternative is not None and hit_alternative <= hit:
        return None
    return hit, agent


def _collision_check(
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    config: GuardConfig,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray] | None,
    accelerations: np.ndarray | None = None,
    gap_s: float = 0.0,
    headway_m: float = 0.0,
    route: np.ndarray | None = None,
    speed_up: bool = False,
):
    """Return ``check(control, actuation, brake_after=None, gap=True)``, or ``None``.

    ``check`` holds the control for ``config.steps`` (:func:`hold_rollout`, braking from
    ``brake_after`` on if given) and returns ``(states, step, agent)``: the rollout with its
    first collision (:func:`first_collision`) against the agents the ego can reach, moved as
    ``config.forecast`` says (forecast once, shared by every call), braking agents braking on
    with ``config.agent_braking``. With ``gap_s`` each agent's box reaches forward by its
    observed speed times ``gap_s``, and backward by ``headway_m`` (``gap=False``: against the
    boxes alone, on the same forecast). With ``route`` the ego drives the rollout's speeds
    along the route (:func:`along_route`). With ``speed_up`` (and ``config.agent_braking``,
    the lane forecast) agents that sped up speed up on along their lanes to the lanes' limits
    (:func:`planner.token_forecast.lane_following`). ``None`` when no agent is within reach.
    """
    plain_agents = np.asarray(agents, dtype=float)
    agents, shift = plain_agents, None
    if gap_s > 0 or headway_m > 0:
        agents = plain_agents.copy()
        ahead = gap_s * np.hypot(agents[:, _VX], agents[:, _VY])
        agents[:, _LEN] += ahead + headway_m
        # the box grows forward by ``ahead`` and backward by ``headway_m``: its centre moves
        shift = 0.5 * (ahead - headway_m)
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
        control: Control, actuation: ActuationMap, brake_after: int | None = None, gap: bool = True
    ):
        states = hold_rollout(
            control, speed, config.steps, actuation, model, config.dt, brake_after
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


def emergency_brake(
    control: Control,
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    config: GuardConfig,
    actuation: ActuationMap,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray] | None = None,
    accelerations: np.ndarray | None = None,
) -> str | None:
    """Return why a braking step must brake at ``config.emergency_decel``, or ``None``.

    Both brakes (the actuation map's ``brake = 1`` and one at ``emergency_decel``, the same
    steer) are held for ``emergency_horizon_s`` through the same rollout as the guard's, the
    agents forecast as ``config.forecast`` says. The harder brake is chosen only when the
    ordinary one hits an agent and the harder one hits nobody, or hits later (a follower that
    would hit the ego sooner under the harder brake keeps the ordinary one).

    Parameters
    ----------
    control : Control
        The step's final control tuple; only a braking one can become an emergency brake.
    agents, agent_mask
        The observation's agent tokens and mask (ego frame).
    speed : float
        Current speed [m/s].
    config : GuardConfig
    actuation, model
        The actuation map and bicycle the refinement rolls through.
    lanes : (ndarray, ndarray), optional
        The observation's lane tokens and mask, for ``config.forecast == "lane"``.
    accelerations : ndarray, shape (K,), optional
        The agents' observed accelerations, for ``config.agent_braking``.
    """
    if not control.brake or config.emergency_decel is None:
        return None
    if config.emergency_decel <= actuation.brake_decel:
        return None
    long = dataclasses.replace(config, horizon_s=config.emergency_horizon_s)
    brake = Control(1, 0.0, control.steer)
    hard = dataclasses.replace(actuation, brake_decel=config.emergency_decel)
    found = _escaped_hit(
        brake, brake, actuation, hard, agents, agent_mask, speed, long, model, lanes, accelerations
    )
    if found is None:
        return None
    return (
        f"emergency: a {actuation.brake_decel:g} m/s^2 brake hits agent {found[1]} in "
        f"{found[0] * long.dt:.1f} s; braking at {config.emergency_decel:g} m/s^2"
    )


def emergency_accel(speed: float, config: GuardConfig, actuation: ActuationMap) -> float:
    """Return the acceleration of the emergency brake at ``speed`` [m/s^2].

    The actuation map's full brake with ``brake_decel = emergency_decel``: faded to zero near
    standstill and within the vehicle's acceleration limit, as every brake is.
    """
    if config.emergency_decel is None:
        raise ValueError("the emergency brake is off (emergency_decel is None)")
    hard = dataclasses.replace(actuation, brake_decel=config.emergency_decel)
    return float(hard.to_physical(np.array([1.0, 0.0, 0.0]), speed)[0])
