"""Gap acceptance at junctions: the expert's stop-line go/no-go decision.

Where the route crosses priority traffic, the scenario marks the stretch of route arc length
in which the ego is in the way (``env.conflict_zone_s``). A priority vehicle that brakes hard
with the ego close in front of it on its heading line, while the ego is in that stretch, is a
vehicle the ego failed to give way to (``sim.infractions``).

Before the zone the expert asks, a few times a second: "if I drive through now, briskly, do
I clear the zone without any priority vehicle braking hard for me, and without a collision?"
It answers with the privilege it has: it copies the road (the vehicles with their own IDM,
MOBIL and right-of-way rules; the network is shared, not copied), replaces its own driving by
that go profile along the route, steps the copy until the ego has left the zone, and watches
the priority vehicles as the infraction monitor does, with a margin (a lower deceleration
threshold, a longer reach, a wider band). Priority vehicles are those whose lane has a higher
priority than the lowest one of the route's lanes in the zone.

The answer drives three states:

- ``"stop"``: no; the ego gets a stop line just before the zone (all proposals stop there).
- ``"go"``: yes; no line. While the ego could still stop comfortably, it asks again (with
  the margins scaled by ``keep_scale``: hysteresis, so that it does not dither).
- ``"committed"``: it went and is too close to stop comfortably, or is in the zone: it never
  stops at the line again before it has left the zone.

After waiting (stopped before the zone) for ``relax_s``, the check narrows its margins
(``relax_scale``): in dense priority traffic the full ones may leave no gap at all.
``patience_s`` (off by default) lets it go after that long whatever the priority vehicles
do, at the first chance the copy says is collision-free; that is a failure to give way
whenever a priority vehicle then brakes hard.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from planner.local_path import RouteTables
from sim.infractions import priority_vehicles

ROLLING_SPEED = 1.0
"""Below this speed [m/s] the ego is waiting at the line (``JunctionConfig.zone_brake``)."""


@dataclass(frozen=True)
class JunctionConfig:
    """Parameters of the gap acceptance.

    Parameters
    ----------
    reach, band, yield_decel : float
        The failure-to-give-way test: a priority vehicle braking harder than ``yield_decel``
        [m/s^2] with the ego less than ``reach`` [m] ahead of it and within ``band`` [m] of
        its heading line (``sim.infractions``: 25, 3.5, 3).
    yield_min_speed : float
        Only a priority vehicle moving at least this fast [m/s] can brake for the ego
        (``sim.infractions``: 0.5).
    reach_margin, band_margin, decel_margin : float
        Added to ``reach`` and ``band``, subtracted from ``yield_decel``.
    keep_scale : float
        Factor on the margins while the ego goes (hysteresis): a going ego that can still stop
        comfortably stops again only for a priority vehicle that the copy says would brake
        for it about as hard as the infraction test counts (a vehicle that came into view
        since the first check, say); 0: only for a predicted collision.
    accel : float
        Maximum acceleration of the go profile [m/s^2] (IDM towards the speed limit); the
        expert uses it too near the zone, so that it clears the zone as the check assumed.
        Below nuPlan's comfort bound (2.4) by the expert's tracking overshoot: a go proposal
        that breaks the comfort term loses to slower ones in the middle of the junction.
    horizon_s, dt : float
        Longest look-ahead of the check, and its step [s].
    check_every : int
        Policy steps between two checks while the answer stands.
    decide_distance : float
        The checks start this far before the zone entry [m].
    stop_margin : float
        The stop line lies this far before the zone entry [m]. Far enough that the ego, going
        from the line, is no longer slow where the route forks at the zone entry: a slow ego
        whose heading still points straight on there is on the straight-on lane for highway-env
        (the closest lane by position and heading), which a second of counts as a route
        deviation.
    commit_decel : float
        A going ego that would need more than this to stop before the zone commits [m/s^2].
    max_stop_decel : float
        A ``"stop"`` answer gives a stop line only if the ego can stop before the zone within
        this deceleration; otherwise it commits [m/s^2].
    relax_s, relax_scale : float
        Waiting time after which the check scales its margins by ``relax_scale`` (0: it lets
        the ego go as soon as no priority vehicle would brake for it as hard as the infraction
        test counts) [s]; negative: never.
    patience_s : float
        Waiting time after which the priority vehicles' braking no longer vetoes going [s];
        negative: never.
    radius : float
        Vehicles farther than this from the ego are left out of the copy [m].
    clearance, time_gap : float
        A go that puts the ego, inside the zone, less than ``clearance + time_gap * v`` [m, s]
        ahead of a priority vehicle moving at ``v`` (within ``band`` of its heading line) is
        refused as ``"yield"`` (scaled like the margins): that vehicle is about to brake hard,
        as it did in the roundabout's failures to yield that the braking test alone let go.
    zone_brake : float
        A go whose profile brakes harder than this inside the zone (it entered close behind
        a priority vehicle it then follows) is refused as ``"brake"``: the expert's own
        proposals brake harder still there (their collision check is stricter than IDM), and
        the priority vehicle behind it has to brake for it [m/s^2]. Only for an ego still
        rolling (at least ``ROLLING_SPEED``) with the full margins: from a standstill at the
        line the profile brakes for the car that has just crossed in front of it, which
        clears before the ego gets there; 0 or less: never.
    """

    reach: float = 25.0
    band: float = 3.5
    yield_decel: float = 3.0
    yield_min_speed: float = 0.5
    reach_margin: float = 3.0
    band_margin: float = 0.5
    decel_margin: float = 0.5
    keep_scale: float = 0.01
    accel: float = 2.2
    horizon_s: float = 8.0
    dt: float = 0.1
    check_every: int = 5
    decide_distance: float = 25.0
    stop_margin: float = 2.5
    commit_decel: float = 3.0
    max_stop_decel: float = 4.0
    relax_s: float = 3.0
    relax_scale: float = 0.5
    patience_s: float = -1.0
    radius: float = 120.0
    zone_brake: float = 1.5
    clearance: float = 5.0
    time_gap: float = 1.0


def _steering_for(curvature: float, wheelbase: float) -> float:
    """Front wheel angle of highway-env's bicycle that follows ``curvature`` [rad]."""
    beta = math.asin(min(max(0.5 * wheelbase * curvature, -0.99), 0.99))
    return math.atan(2.0 * math.tan(beta))


def simulate_go(
    env,
    route,
    s0: float,
    v0: float,
    config: JunctionConfig,
    scale: float = 1.0,
    yielding: bool = True,
    tables: RouteTables | None = None,
) -> str | None:
    """Drive through the conflict zone in a copy of the road; return what went wrong, if any.

    The ego follows the route's centreline with IDM towards the speed limit (maximum
    acceleration ``config.accel``), behind vehicles ahead on the route that go its way; the
    copy's other vehicles drive themselves.

    Parameters
    ----------
    env : highway_env.envs.common.abstract.AbstractEnv
        The unwrapped environment (``road``, ``ego``, ``conflict_zone_s``). It is not changed.
    route : sim.route.Route
        The ego's route.
    s0, v0 : float
        The ego's route arc length [m] and speed [m/s].
    config : JunctionConfig
        Parameters.
    scale : float
        Factor on the margins.
    yielding : bool
        If false, only collisions count.
    tables : RouteTables, optional
        The route's tables, whose speed limits the ego aims at (the expert's, with its curve
        speeds); the route's own by default.

    Returns
    -------
    str or None
        ``"collision"``, ``"yield"`` (a priority vehicle braked hard for the ego), ``"brake"``
        (the ego brakes harder than ``config.zone_brake`` in the zone), ``"late"`` (still in
        the zone at the horizon), or ``None``.
    """
    cfg = config
    zone = env.conflict_zone_s
    source = env.road
    # copy the vehicles (and the road that holds them), not the network
    memo = {id(source.network): source.network}
    road = copy.deepcopy(source, memo)
    ego = memo[id(env.ego)]
    road.vehicles = [
        v for v in road.vehicles if v is ego or np.hypot(*(v.position - ego.position)) <= cfg.radius
    ]
    watched = {
        id(memo[id(v)]) for v in priority_vehicles(source, env.ego, route, zone) if id(v) in memo
    }
    reach = cfg.reach + scale * cfg.reach_margin
    band = cfg.band + scale * cfg.band_margin
    threshold = cfg.yield_decel - scale * cfg.decel_margin
    rolling = float(v0) >= ROLLING_SPEED and scale >= 1.0
    brake_limit = cfg.zone_brake if cfg.zone_brake > 0.0 and rolling else math.inf
    wheelbase = float(getattr(ego, "LENGTH", 5.0))
    dt = cfg.dt
    tables = tables if tables is not None else RouteTables(route)
    s, v = float(s0), max(float(v0), 0.0)
    prev = {id(o): float(o.speed) for o in road.vehicles}
    for _ in range(round(cfg.horizon_s / dt)):
        # the ego's command: IDM on the route, behind what drives its way ahead of it
        target = max(float(tables.speed_limit_at(s)), 1.0)
        accel = cfg.accel * (1.0 - (v / target) ** 4)
        heading = float(tables.heading_at(s))
        direction = np.array([math.cos(heading), math.sin(heading)])
        for other in road.vehicles:
            if other is ego:
                continue
            rel = other.position - ego.position
            ahead = float(rel @ direction)
            side = float(rel[0] * direction[1] - rel[1] * direction[0])
            along = float(other.speed) * math.cos(other.heading - heading)
            if 0.0 < ahead < 60.0 and abs(side) < 2.5 and along > 0.3 * max(v, 1.0):
                gap = max(ahead - 0.5 * (other.LENGTH + ego.LENGTH), 0.1)
                star = 2.0 + 1.5 * v + v * (v - along) / (2.0 * math.sqrt(cfg.accel * 3.0))
                accel = min(accel, cfg.accel * (1.0 - (v / target) ** 4 - (star / gap) ** 2))
        accel = max(accel, -5.0)
        if yielding and zone[0] <= s <= zone[1] and accel < -brake_limit:
            return "brake"
        v_next = max(v + accel * dt, 0.0)
        s_next = s + 0.5 * (v + v_next) * dt
        curvature = (float(tables.heading_at(s_next + 1.0)) - heading + math.pi) % (
            2.0 * math.pi
        ) - math.pi
        ego.action = {"steering": _steering_for(curvature, wheelbase), "acceleration": accel}
        road.act()
        ego.action = {"steering": _steering_for(curvature, wheelbase), "acceleration": accel}
        road.step(dt)
        # put the ego where the profile says
        s, v = s_next, v_next
        ego.position = tables.position_at(s).astype(float)
        ego.heading = float(tables.heading_at(s))
        ego.speed = v
        ego.on_state_update()
        if ego.crashed:
            return "collision"
        inside = zone[0] <= s <= zone[1]
        if yielding and inside:
            for other in road.vehicles:
                if id(other) not in watched or prev.get(id(other), 0.0) < cfg.yield_min_speed:
                    continue
                c, sn = math.cos(other.heading), math.sin(other.heading)
                off = ego.position - other.position
                ahead = c * off[0] + sn * off[1]
                if not (0.0 < ahead < reach and abs(-sn * off[0] + c * off[1]) < band):
                    continue
                if (prev[id(other)] - float(other.speed)) / dt > threshold:
                    return "yield"
                if ahead < scale * (cfg.clearance + cfg.time_gap * float(other.speed)):
                    return "yield"  # in front of it within its time gap: it must brake soon
        if s > zone[1]:
            return None
        prev = {id(o): float(o.speed) for o in road.vehicles}
    return "late" if zone[0] <= s <= zone[1] else None


class GapAcceptance:
    """The go/no-go decision of one episode.

    Parameters
    ----------
    config : JunctionConfig, optional
        Parameters.
    """

    def __init__(self, config: JunctionConfig | None = None) -> None:
        self.config = config if config is not None else JunctionConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the episode."""
        self.state = "free"  # free | stop | go | committed | done
        self.reason: str | None = None
        self.waited = 0.0
        self._since_check = 0

    def near(self, env, s0: float) -> bool:
        """Whether the ego at route arc length ``s0`` is close to or inside the zone."""
        zone = getattr(env, "conflict_zone_s", None)
        if zone is None:
            return False
        return zone[0] - self.config.decide_distance <= s0 <= zone[1]

    def update(
        self, env, route, s0: float, v0: float, dt: float, tables: RouteTables | None = None
    ) -> float | None:
        """Decide for this step; return the arc length the ego's centre must stop at, if any.

        Parameters
        ----------
        env : highway_env.envs.common.abstract.AbstractEnv
            The unwrapped environment.
        route : sim.route.Route
            The ego's route.
        s0, v0 : float
            The ego's route arc length [m] and speed [m/s].
        dt : float
            Policy period [s].
        tables : RouteTables, optional
            The route's tables for the check (:func:`simulate_go`).

        Returns
        -------
        float or None
            The stop line, or ``None`` when the ego may drive on.
        """
        cfg = self.config
        zone = getattr(env, "conflict_zone_s", None)
        if zone is None or self.state == "done":
            return None
        if s0 > zone[1]:
            self.state = "done"
            return None
        if self.state == "committed":
            return None
        if s0 < zone[0] - cfg.decide_distance:
            self.state = "free"
            return None
        if s0 >= zone[0]:
            self.state = "committed"  # inside without a decision (it started there)
            return None
        line = zone[0] - cfg.stop_margin
        # deceleration that stops the centre just before the zone entry
        needed = v0 * v0 / (2.0 * max(zone[0] - 0.25 - s0, 0.05))
        if self.state == "stop" and v0 < 1.0:
            self.waited += dt
        self._since_check += 1
        due = self.state == "free" or self._since_check >= cfg.check_every
        if due:
            self._since_check = 0
            patient = cfg.patience_s < 0 or self.waited <= cfg.patience_s
            # once going, only a collision or a clear failure to give way stops it again: the
            # copy's traffic is not the real one to the letter, and stopping half-way costs
            # more than a tight gap
            yielding = patient and (self.state != "go" or cfg.keep_scale > 0.0)
            scale = cfg.keep_scale if self.state == "go" else 1.0
            if self.state == "stop" and 0.0 <= cfg.relax_s < self.waited:
                scale = cfg.relax_scale
            self.reason = simulate_go(
                env, route, s0, v0, cfg, scale, yielding=yielding, tables=tables
            )
            go = self.reason is None
            if go or needed > cfg.max_stop_decel:
                self.state = "committed" if needed > cfg.commit_decel else "go"
            else:
                self.state = "stop"
        elif self.state == "go" and needed > cfg.commit_decel:
            self.state = "committed"
        return line if self.state == "stop" else None
