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
``crossing_gap_s`` of its own travel (and backward by ``crossing_rear_gap_s``), the ego
driving the held speeds along its route; the guard brakes when the control reaches one of those
boxes, braking now keeps the ego clear of the cars themselves, and braking
``crossing_brake_delay_s`` later would no longer keep it out of their gaps: it stops short of a
crossing car's way, but never stops in it.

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
hits an agent, but one at ``emergency_decel`` hits later or not at all (or, with
``emergency_unavoidable``, hits a leader as soon, but slower), the step brakes at
``emergency_decel``. It lives here, not in the actuation map, so that the control tuples (and the
labels the decoders learned) keep their meaning.

A lane change out of a leader (``GuardConfig.lane_change_escape``, off by default): when the
brake of the checks above does not stop short of a leader within the leaders' horizon, the guard
tries a change to each observed lane beside the ego, steered each step towards its centreline
(:func:`planner.collision_check.lane_change_steer`), and takes the first that hits no agent
over that horizon; the held steers of ``escape_steers`` move the ego out of a lead's way too
slowly when the lead brakes harder than the ego can.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from dynamics import ActuationMap, Control, KinematicBicycle
from planner.collision_check import (
    collision_check,
    hold_rollout,
    lane_change_steer,
    neighbour_lanes,
    on_lanes,
)
from planner.guard_config import ESCAPE_STEERS, GuardConfig
from sim.observation import AGENT_FEATURES

__all__ = [
    "ESCAPE_STEERS",
    "ROAD_STEER_CHANGES",
    "GuardConfig",
    "crossers",
    "crossing_braked",
    "emergency_accel",
    "emergency_brake",
    "guard_control",
    "leaders",
]

_X, _Y, _COS = (AGENT_FEATURES.index(name) for name in ("x", "y", "cos_yaw"))
_VX, _VY = (AGENT_FEATURES.index(name) for name in ("vx", "vy"))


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
    crossing_braking: bool = False,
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
        ego drives the held control's speeds along the route
        (:func:`planner.collision_check.along_route`), since the steer of the moment is no
        forecast of a turn across a junction; without a route, the held control's own path.
    crossing_braking : bool
        Whether the previous step's control was the crossing check's brake
        (:func:`crossing_braked` of its reason), for ``config.crossing_hold_speed``.

    Returns
    -------
    (Control, str or None)
        The control (the planner's when nothing is in the way) and the guard's reason.
    """
    near = collision_check(agents, agent_mask, speed, config, model, lanes, accelerations)
    guarded, reason = _near_guard(control, near, agents, speed, config, actuation, lanes)
    longer = reason is None and not control.brake
    if longer and config.follow_horizon_s is not None:
        follow = dataclasses.replace(config, horizon_s=config.follow_horizon_s)
        mask = leaders(agents, agent_mask, config.follow_lateral_m)
        headway = config.follow_headway_s * max(float(speed), 0.0)
        check = collision_check(
            agents, mask, speed, follow, model, lanes, accelerations, headway_m=headway
        )
        guarded, reason = _follow_guard(control, check, follow, actuation)
    changing = lanes is not None and config.lane_change_escape != "off"
    if changing and reason is not None and guarded.brake and guarded.steer == control.steer:
        found = _lane_change_out(
            control, agents, agent_mask, speed, config, actuation, model, lanes, accelerations
        )
        if found is not None:
            guarded, reason = found[0], f"{reason}; but braking does not stop short: {found[1]}"
    if longer and reason is None and config.crossing_horizon_s is not None:
        forecast = config.crossing_forecast if lanes is not None else "cv"
        margin = config.margin_m if config.crossing_margin_m is None else config.crossing_margin_m
        crossing = dataclasses.replace(
            config, horizon_s=config.crossing_horizon_s, forecast=forecast, margin_m=margin
        )
        speed_up = crossing.crossing_speed_up and forecast == "lane"
        mask = crossers(agents, agent_mask, accelerations=accelerations if speed_up else None)
        check = collision_check(
            agents,
            mask,
            speed,
            crossing,
            model,
            lanes,
            accelerations,
            config.crossing_gap_s,
            rear_gap_s=config.crossing_rear_gap_s,
            route=route,
            speed_up=speed_up,
        )
        hold = config.crossing_hold_speed
        held = crossing_braking and hold is not None and float(speed) > hold
        guarded, reason = _crossing_guard(control, check, crossing, actuation, held)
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
    control: Control,
    check,
    crossing: GuardConfig,
    actuation: ActuationMap,
    braking: bool = False,
) -> tuple[Control, str | None]:
    """Apply the crossing rule of :func:`guard_control`: brake only where braking stays clear.

    ``check`` holds controls against the crossing agents' boxes with their time gaps, or
    (``gap=False``) against the boxes alone. A brake that still reaches a crossing agent's box (the
    ego is in its way already) is no better than going on: then the control is kept. So is
    a control after which a brake ``crossing_brake_delay_s`` later still keeps out of every
    time gap: the ego need not brake yet, unless it is ``braking`` for one already (a brake
    held, :attr:`GuardConfig.crossing_hold_speed`).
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
    delay = 0 if braking else round(crossing.crossing_brake_delay_s / crossing.dt)
    if delay > 0 and check(control, actuation, delay)[1] is None:
        return control, None  # the ego can still stop short after holding the control longer
    return stop, (f"{_CROSSING_REASON} {agent}'s way in {hit * crossing.dt:.1f} s; braking")


_CROSSING_REASON = "guard: holding the control takes crossing agent"


def crossing_braked(reason: str | None) -> bool:
    """Return whether ``reason`` (of :func:`guard_control`) is the crossing check's brake."""
    return reason is not None and reason.startswith(_CROSSING_REASON)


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


def _lane_change_out(
    control: Control,
    agents: np.ndarray,
    agent_mask: np.ndarray,
    speed: float,
    config: GuardConfig,
    actuation: ActuationMap,
    model: KinematicBicycle,
    lanes: tuple[np.ndarray, np.ndarray],
    accelerations: np.ndarray | None,
) -> tuple[Control, str] | None:
    """Return a lane change instead of a brake that does not stop short of a leader.

    Over ``config.follow_horizon_s`` (the guard's horizon without it): when the brake still
    hits a leader (:func:`leaders`, their plain boxes), the first lane change of
    :func:`_lane_change_escape` that hits no agent at all over that horizon.
    """
    horizon = config.follow_horizon_s if config.follow_horizon_s is not None else config.horizon_s
    longer = dataclasses.replace(config, horizon_s=max(horizon, config.horizon_s))
    mask = leaders(agents, agent_mask, config.follow_lateral_m)
    ahead = collision_check(agents, mask, speed, longer, model, lanes, accelerations)
    if ahead is None or ahead(Control(1, 0.0, control.steer), actuation)[1] is None:
        return None
    everyone = collision_check(agents, agent_mask, speed, longer, model, lanes, accelerations)
    return _lane_change_escape(control, everyone, speed, longer, actuation, lanes)


def _near_guard(
    control: Control,
    check,
    agents: np.ndarray,
    speed: float,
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
        order = {"first": ("lane", "steer"), "after": ("steer", "lane"), "off": ("steer",)}
        for kind in order[config.lane_change_escape]:
            if kind == "lane":
                found = _lane_change_escape(control, check, speed, config, actuation, lanes)
                if found is not None:
                    return found[0], f"guard: {when}; {found[1]}"
                continue
            steers = sorted(config.escape_steers, key=lambda value: abs(value - control.steer))
            for steer in steers:
                for candidate in _escape_tries(control, steer):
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


def _escape_tries(control: Control, steer: float) -> list[Control]:
    """Return the escapes to try with ``steer``: holding the throttle, then braking.

    Only braking when the held control brakes.
    """
    brake = Control(1, 0.0, steer)
    return [brake] if control.brake else [Control(0, control.throttle, steer), brake]


def _lane_change_escape(
    control: Control,
    check,
    speed: float,
    config: GuardConfig,
    actuation: ActuationMap,
    lanes: tuple[np.ndarray, np.ndarray],
) -> tuple[Control, str] | None:
    """Return the first lane change (the nearest lane first) that hits nobody, and its words.

    Holding the throttle is tried before braking (unless the held control brakes), as for the
    escape steers; the steer returned is the lane change's first.
    """
    if check is None:
        return None
    for target in neighbour_lanes(*lanes):
        for candidate in _escape_tries(control, 0.0):
            states, hit, _ = check(candidate, actuation, lateral_target=target)
            if hit is None and on_lanes(states, *lanes, config.lane_half_width_m):
                steer = lane_change_steer(target, 0.0, float(speed), actuation.lateral_accel_ref)
                action = "braking" if candidate.brake else "holding the throttle"
                chosen = Control(candidate.brake, candidate.throttle, steer)
                return chosen, f"{action}, changing to the lane at y = {target:+.1f} m"
    return None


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
    would hit the ego sooner under the harder brake keeps the ordinary one); with
    ``config.emergency_unavoidable`` also when both hit at the same step and what the harder
    one hits is a leader (:func:`leaders`: ahead in the ego's way, driving its way), whom the
    harder brake meets slower.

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
    check = collision_check(agents, agent_mask, speed, long, model, lanes, accelerations)
    if check is None:
        return None
    _, hit, agent = check(brake, actuation)
    if hit is None:
        return None
    _, hit_hard, agent_hard = check(brake, hard)
    why = ""
    if hit_hard is not None and hit_hard <= hit:
        ahead = leaders(agents, agent_mask, config.follow_lateral_m)[agent_hard]
        if not (config.emergency_unavoidable and hit_hard == hit and ahead):
            return None  # nothing gained, or a follower hits the ego sooner
        why = " (unavoidable: a slower impact)"
    return (
        f"emergency: a {actuation.brake_decel:g} m/s^2 brake hits agent {agent} in "
        f"{hit * long.dt:.1f} s; braking at {config.emergency_decel:g} m/s^2{why}"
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
