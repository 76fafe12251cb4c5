"""The collision guard's settings (:class:`GuardConfig`), checked where they enter.

The rules that read them are in :mod:`planner.guard`; the rollouts and forecasts they check
in :mod:`planner.collision_check`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.token_forecast import FORECASTS


def escape_steers(reach: float) -> tuple[float, ...]:
    """Return the escape steers from ``-reach`` to ``reach`` by 0.1 (normalised steers)."""
    count = round(float(reach) * 10)
    return tuple(round(0.1 * k, 1) for k in range(-count, count + 1))


ESCAPE_STEERS = escape_steers(0.5)
"""The guard's default escape steers (``hydranext@escape=off`` drops them): -0.5 to 0.5 by 0.1,
normalised (at most half the lateral acceleration the actuation map's full steer asks for)."""


LANE_CHANGE_ESCAPES = ("off", "after", "first")
"""When the guard tries a lane change out of a hit (:attr:`GuardConfig.lane_change_escape`)."""


@dataclass(frozen=True)
class GuardConfig:
    """Settings of :func:`planner.guard.guard_control`.

    Parameters
    ----------
    horizon_s : float
        How long the control is held and the agents extrapolated [s].
    dt : float
        Rollout step [s] (the policy period).
    margin_m : float
        Added to the ego's half length and half width [m].
    emergency_decel : float or None
        Deceleration of the emergency brake [m/s^2] (:func:`planner.guard.emergency_brake`);
        the default is highway-env's acceleration limit. ``None`` turns the emergency brake off.
    emergency_horizon_s : float
        How long the brakes are held when the emergency brake compares them [s].
    emergency_unavoidable : bool
        Brake at ``emergency_decel`` also when both brakes hit at the same step and what the
        harder one hits is a leader (ahead in the ego's way, driving its way,
        ``follow_lateral_m``): the impact is slower (on the dense highway's validation seeds
        94 -> 96 %; the suite's and roundabout-v0's unchanged). Off: only when the harder brake
        hits later or not at all.
    forecast : {"cv", "lane"}
        How the agents move over the horizon (:mod:`planner.token_forecast`): their observed
        velocity, or along the observed lane they drive on.
    escape_steers : tuple of float
        Normalised steers in [-1, 1] the guard tries when braking does not escape a hit, the
        closest to the held steer first (:data:`ESCAPE_STEERS`); empty: the guard only brakes.
    lane_half_width_m : float
        How far from the nearest observed lane centreline the ego's centre may be for an
        escape steer to count as on the road [m].
    lane_change_escape : {"off", "after", "first"}
        Whether the guard also tries a brisk change to an observed lane beside the ego
        (:func:`planner.collision_check.neighbour_lanes`; the steer set each step by
        :func:`planner.collision_check.lane_change_steer`, the throttle held or braking) when
        braking does not escape a hit: after the held steers of ``escape_steers`` fail, or
        before them. A held steer escapes for the horizon by the smallest change, which drifts
        slowly out of the way of a lead that brakes harder than the ego can; the lane change
        gets out of its way.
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
        speed, except in the crossing check with ``crossing_speed_up``; chosen on the
        validation seeds: the dense highway 90 -> 95 %, the suite 91.7 -> 95.0 %). Off: every
        agent keeps its observed speed.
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
    crossing_rear_gap_s : float
        The time gap the crossing check keeps behind each crossing agent: its box is also
        lengthened backward by its speed times this [s], so the ego does not pass just behind a
        car's tail (0: right behind it; 0.5 s: chosen on 200 junction validation episodes, where
        it took the yield junction's crashes from 3 to 1, +0.7 DS [-0.1, +1.8], and 1 s did
        no better).
    crossing_forecast : {"cv", "lane"}
        How the crossing agents move in that check (:mod:`planner.token_forecast`); ``"cv"``
        where the caller passes no lanes.
    crossing_brake_delay_s : float
        The crossing check brakes only when holding the control this much longer [s] and
        braking then would no longer stop short of the crossing agent's way: far from the
        crossing it does not brake for a car that will have passed (0: brake as soon as
        holding the control reaches a way that braking now stays clear of).
    crossing_hold_speed : float or None
        Once the crossing check brakes, it keeps braking while the ego is faster than this
        [m/s] and holding the control would still take a crossing agent's way (and braking
        stays clear of it), without waiting for the last moment again
        (``crossing_brake_delay_s`` applies to the first brake only): a moving ego does not
        creep up to the edge of the stop between brakes, and a slow one may still inch
        forward to a gap. The caller says whether the previous step was such a brake
        (:func:`planner.guard.crossing_braked`). ``None``: the delay applies at every step.
    crossing_margin_m : float or None
        The margin the crossing check adds to the ego's half length and half width [m], so
        that the ego stops that far clear of a crossing car's path; ``None``: ``margin_m``
        (0.5 m: the junction traffic counts whatever is within 0.4 m of its own width as on
        its path and brakes for it; chosen on 200 junction validation episodes, +0.7 DS
        [-0.0, +1.7], 10 won / 2 lost against 0.2 m, the left turn's failures to yield 7 -> 5;
        1 m did no better).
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
    lane_change_escape: str = "off"
    emergency_unavoidable: bool = True
    brake_unavoidable: bool = True
    follow_horizon_s: float | None = 3.0
    follow_lateral_m: float = 2.0
    agent_braking: bool = True
    follow_headway_s: float = 0.0
    crossing_horizon_s: float | None = 3.0
    crossing_gap_s: float = 1.0
    crossing_rear_gap_s: float = 0.5
    crossing_forecast: str = "lane"
    crossing_brake_delay_s: float = 0.5
    crossing_hold_speed: float | None = None
    crossing_margin_m: float | None = 0.5
    crossing_hard_stop: bool = False
    crossing_speed_up: bool = True
    road_half_width_m: float | None = 2.0

    def __post_init__(self) -> None:
        if not isinstance(self.agent_braking, bool):
            raise ValueError(f"agent_braking must be a bool, got {self.agent_braking!r}")
        bools = ("crossing_hard_stop", "crossing_speed_up", "brake_unavoidable")
        for name in (*bools, "emergency_unavoidable"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.lane_change_escape not in LANE_CHANGE_ESCAPES:
            raise ValueError(
                f"lane_change_escape must be one of {LANE_CHANGE_ESCAPES}, "
                f"got {self.lane_change_escape!r}"
            )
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
        _check_number(
            "crossing_hold_speed", self.crossing_hold_speed, optional=True, positive=False
        )
        _check_number("road_half_width_m", self.road_half_width_m, optional=True, positive=True)
        names = ("crossing_gap_s", "crossing_rear_gap_s", "follow_headway_s")
        for name in (*names, "crossing_brake_delay_s"):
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
