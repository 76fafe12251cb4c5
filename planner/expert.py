"""A privileged rule-based expert in the spirit of PDM-Closed.

Each step it builds proposals = lateral targets (the route lane, the adjacent lanes, small
offsets, the current offset) x longitudinal profiles (IDM towards fractions of the speed limit,
and an emergency stop), rolls each one out for 4 s with a batched tracking law on the bicycle
against forecast traffic, scores them

    score = NC x DA x (5 EP + 5 TTC + 2 C + L) / 13

(no at-fault collision, drivable area, ego progress, time to collision, comfort, and staying in
the route lane), and tracks the best one with a tracker from :mod:`controllers`. It is the
teacher of the learned decoders and the upper bound of the comparison.

Where the route crosses priority traffic, :mod:`planner.junction` decides whether to go
through or to give way: giving way puts a stop line before the conflict zone into every
proposal's speed profile; going adds a brisk "go" profile (it follows only traffic that goes
the route's way) and raises the acceleration limit to the one the gap check assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from controllers.base import ReferenceTrajectory
from controllers.registry import make_tracker
from dynamics import KinematicBicycle, VehicleParams
from dynamics.bicycle import check_dt
from planner.forecast import AgentForecast, forecast_agents
from planner.junction import GapAcceptance, JunctionConfig
from planner.local_path import LocalPath, RouteTables, curve_speed_limit
from sim.observation import LanePolylines, Observation
from sim.policy import EpisodeContext, Policy, PolicyOutput


@dataclass(frozen=True)
class ExpertConfig:
    """Parameters of the expert (PDM-Closed's where it has them).

    Parameters
    ----------
    horizon_s, dt : float
        Proposal horizon and step [s].
    speed_fractions : tuple of float
        IDM target speeds as fractions of the speed limit.
    small_offsets : tuple of float
        Lateral offsets [m] from the route lane centre also proposed.
    lane_change_time : float
        A lateral move takes ``max(20 m, lane_change_time * v)`` of road [s], with ``v`` the
        speed expected during the move (the current one, plus up to 4 m/s if below the limit),
        which keeps its lateral acceleration near 3 m/s^2.
    evasive_times, evasive_min_length : tuple of float, float
        When no proposal is safe, moves to the lanes on either side of the ego's that take
        ``max(evasive_min_length, t * v)`` of road, for each ``t`` [s] of ``evasive_times``,
        are rolled out and scored too, before the expert brakes in its lane (a lead that
        brakes harder than the ego can, close ahead, is passed, not hit); empty: never.
    idm_min_gap, idm_headway, idm_accel, idm_decel : float
        IDM's minimum gap [m], time headway [s], maximum acceleration and comfortable
        deceleration [m/s^2].
    stop_decel : float
        Deceleration of the emergency-stop profile [m/s^2].
    emergency_decel : float or None
        When no proposal is safe, the brake is applied at this deceleration (PDM-Closed's
        emergency brake; the actuation map's full brake with this ``brake_decel``); None: at
        the actuation map's own brake level [m/s^2].
    line_decel : float
        At a stop line (:mod:`planner.junction`) the proposals brake once stopping at the
        line needs this deceleration, at the deceleration that stops them there [m/s^2].
    preview_s : float
        IDM aims at the lowest speed limit within this much time ahead [s].
    curve_lateral_accel, curve_decel : float
        On a curve IDM aims no faster than the speed that takes it at this lateral
        acceleration, slowing towards it at no more than ``curve_decel``
        (:func:`planner.local_path.curve_speed_limit`) [m/s^2]; 0: the lanes' limits only.
        highway-env's steering gives at most 6 m/s^2 of lateral acceleration at speed; a left
        turn of 13 m radius at the 10 m/s limit needs 7.7.
    collision_margin : float
        Added to every footprint circle radius [m].
    weights : tuple of float
        Weights of (progress, time to collision, comfort, route lane).
    progress_carry_s : float
        Progress counts the distance driven plus the final speed times this [s].
    go_bonus : float
        Added to the score of the junction's "go" proposals (brisk, behind traffic going the
        route's way only) once the gap check has let the ego go; while one of them is safe
        (no collision, on the road), only they are chosen from.
    stop_speed : float
        A chosen proposal whose speed falls below this within the horizon is a stop (behind a
        standing obstacle, or at a stop line): its first step's deceleration is applied
        whenever the tracker's is milder [m/s].
    tracker : str
        Registered tracker that follows the chosen proposal.
    junction : JunctionConfig
        Gap acceptance where the route crosses priority traffic (:mod:`planner.junction`).
    """

    horizon_s: float = 4.0
    dt: float = 0.1
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    small_offsets: tuple[float, ...] = (-1.0, 1.0)
    lane_change_time: float = 3.0
    evasive_times: tuple[float, ...] = (1.0, 1.5, 2.0)
    evasive_min_length: float = 8.0
    idm_min_gap: float = 2.0
    idm_headway: float = 1.5
    idm_accel: float = 2.0
    idm_decel: float = 3.0
    stop_decel: float = 4.0
    emergency_decel: float | None = 5.0
    line_decel: float = 2.5
    preview_s: float = 3.0
    curve_lateral_accel: float = 4.0
    curve_decel: float = 1.5
    collision_margin: float = 0.25
    ttc_times: tuple[float, ...] = (0.5, 1.0)
    weights: tuple[float, float, float, float] = (5.0, 5.0, 2.0, 1.0)
    progress_carry_s: float = 2.0
    go_bonus: float = 0.1
    hysteresis: float = 0.03
    stop_speed: float = 0.5
    tracker: str = "lqr"
    junction: JunctionConfig = field(default_factory=JunctionConfig)

    def __post_init__(self) -> None:
        times = self.evasive_times
        if not isinstance(times, tuple) or not all(
            isinstance(t, (int, float)) and math.isfinite(t) and t > 0 for t in times
        ):
            raise ValueError(f"evasive_times must be a tuple of positive seconds, got {times!r}")
        if not (math.isfinite(self.evasive_min_length) and self.evasive_min_length > 0):
            raise ValueError(
                f"evasive_min_length must be positive, got {self.evasive_min_length!r}"
            )
        decel = self.emergency_decel
        if decel is not None and not (math.isfinite(decel) and decel > 0):
            raise ValueError(f"emergency_decel must be positive or None, got {decel!r}")


@dataclass(frozen=True)
class _PlanInputs:
    """What one planning step's proposal sets share."""

    tables: RouteTables
    window: LocalPath
    forecast: AgentForecast
    s0: float
    v0: float
    steps: int
    near_junction: bool
    line: float | None
    profiles: list[str]


@dataclass
class Proposals:
    """Everything about one planning step's proposals (for plots and tests)."""

    lateral_targets: np.ndarray  # (P,)
    profiles: list[str]  # (P,)
    reference: np.ndarray  # (P, T+1, 4) reference states
    rollout: np.ndarray  # (P, T+1, 4) tracked states
    scores: np.ndarray  # (P,)
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    best: int = 0


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _smoothstep_slope(u: np.ndarray) -> np.ndarray:
    inside = (u > 0.0) & (u < 1.0)
    return np.where(inside, 30.0 * u * u * (1.0 - u) ** 2, 0.0)


def _circles(positions: np.ndarray, headings: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Centres of three circles covering a box, shape (..., 3, 2)."""
    offs = np.array([-1.0, 0.0, 1.0]) * (np.asarray(length)[..., None] / 3.0)
    direction = np.stack([np.cos(headings), np.sin(headings)], axis=-1)
    return positions[..., None, :] + offs[..., None] * direction[..., None, :]


_PRUNE_MARGIN = 1e-3
"""Slack of the collision check's agent pruning [m]; far above the rounding error."""


def _comes_within(ego_xy: np.ndarray, agent_xy: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Whether each agent (A, T, 2) comes within ``reach`` (A,) of a rollout (P, T, 2)."""
    dx = ego_xy[None, :, :, 0] - agent_xy[:, None, :, 0]
    dy = ego_xy[None, :, :, 1] - agent_xy[:, None, :, 1]
    return (dx * dx + dy * dy).min(axis=(1, 2)) < reach * reach


def _circle_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest distance between the circle centres (..., 3, 2) of ``a`` and ``b``.

    The same numbers as ``sqrt(((a - b) ** 2).sum(-1)).min()`` over the circle pairs (the
    square root is monotonic and correctly rounded), without the (..., 3, 3, 2) difference.
    """
    dx = a[..., :, None, 0] - b[..., None, :, 0]
    dy = a[..., :, None, 1] - b[..., None, :, 1]
    return np.sqrt((dx * dx + dy * dy).min(axis=(-1, -2)))


class ExpertPolicy(Policy):
    """The privileged PDM-Closed-style expert.

    Parameters
    ----------
    config : ExpertConfig, optional
        Parameters.
    params : VehicleParams, optional
        Ego vehicle (highway-env's by default).
    """

    name = "expert"

    def __init__(self, config: ExpertConfig | None = None, params: VehicleParams | None = None):
        self.config = config if config is not None else ExpertConfig()
        self.params = params if params is not None else VehicleParams.highway_env()
        self.model = KinematicBicycle(self.params)
        self.tracker = make_tracker(self.config.tracker, params=self.params, dt=self.config.dt)
        self.last: Proposals | None = None
        self._s: float | None = None
        self._last_target: float | None = None
        self._transition: tuple[float, float, float, float] | None = None
        self._lanes: LanePolylines | None = None
        self._network_id: int | None = None
        self._tables: RouteTables | None = None
        self.junction = GapAcceptance(self.config.junction)
        self._feedforward = bool(getattr(self.tracker, "acceleration_feedforward", False))
        self._near_junction = False
        self._line: float | None = None

    def reset(self, context: EpisodeContext) -> None:
        """Forget the previous plan."""
        self.tracker.reset()
        self.last = None
        self._s = None
        self._last_target = None
        self._transition = None
        self.junction.reset()
        self._near_junction = False
        self._line = None

    # ------------------------------------------------------------------ geometry
    def _route_tables(self, route) -> RouteTables:
        if self._tables is None or self._tables.route is not route:
            self._tables = RouteTables(route)
            cfg = self.config
            if cfg.curve_lateral_accel > 0.0:
                self._tables.speed_limit = curve_speed_limit(
                    self._tables, cfg.curve_lateral_accel, cfg.curve_decel
                )
        return self._tables

    def _lane_cache(self, network) -> LanePolylines:
        if self._lanes is None or self._network_id != id(network):
            self._lanes = LanePolylines(network, 2.0)
            self._network_id = id(network)
        return self._lanes

    def _drivable(self, points: np.ndarray, route, s_points: np.ndarray) -> np.ndarray:
        """Whether each point (..., 2) lies on a lane or on the route's own corridor."""
        lanes = self._lanes
        flat = points.reshape(-1, 2)
        # the route's own centreline counts, e.g. where it bridges a gap between lanes
        rp = route.position_at(s_points.reshape(-1))
        on_route = np.hypot(*(flat - rp).T) <= 0.5 * route.width_at(s_points.reshape(-1)) + 0.5
        on_lane = np.zeros(flat.shape[0], dtype=bool)
        todo = np.flatnonzero(~on_route)  # only these need a lane
        if todo.size:
            centre = flat.mean(axis=0)
            span = np.sqrt(((flat - centre) ** 2).sum(-1).max()) + 10.0
            near = np.flatnonzero(((lanes.points - centre) ** 2).sum(-1) <= span**2)
            if near.size:
                d2 = ((flat[todo, None, :] - lanes.points[near][None, :, :]) ** 2).sum(-1)
                nearest = d2.argmin(axis=1)
                dist = np.sqrt(d2[np.arange(todo.size), nearest])
                on_lane[todo] = dist <= 0.5 * lanes.widths[near][nearest] + 0.9
        return (on_lane | on_route).reshape(points.shape[:-1])

    def _lane_alongside(self, route, s0: float, offset: float) -> bool:
        """Whether a lane runs the route's way ``offset`` metres to its side, from ``s0`` on."""
        lanes = self._lanes
        s = s0 + np.array([0.0, 8.0, 16.0])
        heading = route.heading_at(s)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        points = route.position_at(s) + offset * normal
        d2 = ((points[:, None, :] - lanes.points[None, :, :]) ** 2).sum(-1)
        aligned = np.cos(lanes.headings[None, :] - heading[:, None]) > math.cos(0.5)
        return bool((np.where(aligned, d2, np.inf).min(axis=1) < 1.5**2).all())

    # ------------------------------------------------------------------ planning
    def plan(self, state: np.ndarray, context: EpisodeContext) -> Proposals:
        """Build, roll out and score the proposals of this step."""
        cfg = self.config
        env = context.env
        route = context.route
        tables = self._route_tables(route)
        road = env.road
        ego = env.ego
        self._lane_cache(road.network)
        steps = round(cfg.horizon_s / cfg.dt)
        if self._s is None:
            self._s = float(route.project(state[:2])[0])
        window = LocalPath(tables, self._s - 60.0, self._s + 260.0)
        s0, d0 = window.project(state[:2])
        s0, d0 = float(s0), float(d0)
        self._s = s0
        v0 = max(float(state[3]), 0.0)
        width = float(tables.width_at(s0))

        forecast = forecast_agents(road, ego, cfg.horizon_s, cfg.dt)
        # near a junction: give way (a stop line before it) unless going through is safe
        near_junction = self.junction.near(env, s0)
        line = self.junction.update(env, route, s0, v0, cfg.dt, tables=tables)
        self._near_junction = near_junction
        self._line = line

        # lateral targets, relative to the route lane centre (positive to the right); near a
        # junction an adjacent target only where a lane runs the route's way (single-lane
        # approaches have the kerb on one side and oncoming traffic on the other)
        adjacent = [width, -width]
        if near_junction:
            adjacent = [d for d in adjacent if self._lane_alongside(tables, s0, d)]
        targets = np.array(sorted({0.0, *adjacent, *cfg.small_offsets}))
        profiles = [f"idm{f:.1f}" for f in cfg.speed_fractions] + ["stop"]
        if near_junction and line is None:
            profiles.append("go")
        lat = np.repeat(targets, len(profiles))
        prof = profiles * len(targets)
        n = lat.size
        # each path blends from (start_s, start_d) to its target over `length` metres; the path
        # chosen last step keeps its blend, so that replanning does not restart a lane change
        start_s = np.full(n, s0)
        start_d = np.full(n, d0)
        v_move = max(v0, min(float(tables.speed_limit_at(s0)), v0 + 4.0))
        length = np.full(n, max(20.0, cfg.lane_change_time * v_move))
        if self._transition is not None:
            target, t_s, t_d, t_len = self._transition
            same = np.abs(lat - target) < 0.05
            u = np.clip((s0 - t_s) / t_len, 0.0, 1.0)
            expected = t_d + (target - t_d) * _smoothstep(u)
            if abs(expected - d0) < 1.0:
                start_s[same], start_d[same], length[same] = t_s, t_d, t_len

        inputs = _PlanInputs(tables, window, forecast, s0, v0, steps, near_junction, line, profiles)
        reference, rollout, terms = self._evaluate(
            state, inputs, lat, prof, start_s, start_d, length
        )
        scores = self._weigh(terms, lat, prof)
        if scores.max() <= 0.0 and cfg.evasive_times:
            # nothing safe: try brisk moves to a neighbouring lane before braking in this one
            # (a lead braking harder than the ego can, close ahead, is passed, not hit)
            e_lat, e_prof, e_len = self._evasive_set(tables, s0, d0, width, v_move, profiles)
            if e_lat.size:
                e_start_s, e_start_d = np.full(e_lat.size, s0), np.full(e_lat.size, d0)
                e_ref, e_roll, e_terms = self._evaluate(
                    state, inputs, e_lat, e_prof, e_start_s, e_start_d, e_len
                )
                e_scores = self._weigh(e_terms, e_lat, e_prof)
                if e_scores.max() > 0.0:
                    lat = np.concatenate([lat, e_lat])
                    prof = prof + e_prof
                    start_s = np.concatenate([start_s, e_start_s])
                    start_d = np.concatenate([start_d, e_start_d])
                    length = np.concatenate([length, e_len])
                    reference = np.concatenate([reference, e_ref])
                    rollout = np.concatenate([rollout, e_roll])
                    terms = {k: np.concatenate([terms[k], e_terms[k]]) for k in terms}
                    scores = np.concatenate([scores, e_scores])
        is_stop = np.array([p == "stop" for p in prof])
        if scores.max() <= 0.0:
            # nothing safe: brake (PDM's emergency brake) on the drivable path that hits
            # latest, when equal the one driven last step (a lane change under way goes on),
            # then the nearest
            keep = np.flatnonzero(is_stop)
            last = np.inf if self._last_target is None else self._last_target
            order = np.lexsort(
                (
                    -np.abs(lat[keep] - d0),
                    np.abs(lat[keep] - last) < 0.05,
                    terms["collision_time"][keep],
                    terms["drivable"][keep],
                )
            )
            best = int(keep[order[-1]])
        else:
            best = int(np.argmax(scores))
        self._last_target = float(lat[best])
        if (
            self._transition is None
            or abs(self._transition[0] - lat[best]) > 0.05
            or not (start_s[best] == self._transition[1])
        ):
            self._transition = (
                float(lat[best]),
                float(start_s[best]),
                float(start_d[best]),
                float(length[best]),
            )
        return Proposals(lat, prof, reference, rollout, scores, terms, best)

    def _evaluate(
        self,
        state: np.ndarray,
        inputs: _PlanInputs,
        lat: np.ndarray,
        prof: list[str],
        start_s: np.ndarray,
        start_d: np.ndarray,
        length: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Build, roll out and score one set of proposals (reference, rollout, score terms)."""
        cfg = self.config
        tables, window, forecast = inputs.tables, inputs.window, inputs.forecast
        s0, v0, steps, line = inputs.s0, inputs.v0, inputs.steps, inputs.line
        near_junction = inputs.near_junction
        n = lat.size

        def offset_at(s):  # (P, ...) lateral offset of each proposal's path at route s
            shape = (-1,) + (1,) * (np.ndim(s) - 1)
            u = (s - start_s.reshape(shape)) / length.reshape(shape)
            d_from = start_d.reshape(shape)
            return d_from + (lat.reshape(shape) - d_from) * _smoothstep(u)

        fraction_of = {
            name: cfg.speed_fractions[i] if i < len(cfg.speed_fractions) else 1.0
            for i, name in enumerate(inputs.profiles)
        }
        fractions = np.array([fraction_of[name] for name in prof])
        is_stop = np.array([p == "stop" for p in prof])
        is_go = np.array([p == "go" for p in prof])
        half_len = 0.5 * self.params.length
        # agent coordinates along the route, and what of the IDM's lead search does not depend
        # on the ego's own progress: each path's offset where each agent is (step, P, A)
        if forecast.count:
            a_s, a_d = window.project(forecast.positions)
            a_heading_rel = forecast.headings - tables.heading_at(a_s)
            a_speed_along = forecast.speeds * np.cos(a_heading_rel)
            path_d = offset_at(np.broadcast_to(a_s[:, :steps], (n, a_s.shape[0], steps)))
            corridor = 0.5 * (self.params.width + forecast.widths)[None, :, None] + 0.3
            in_lane = np.abs(a_d[None, :, :steps] - path_d) < corridor  # (P, A, T)
            if is_go.any():
                # "go" crosses the junction briskly: it follows traffic going its way only
                crossing = np.cos(a_heading_rel[:, :steps]) < math.cos(math.pi / 4)
                in_lane &= ~(is_go[:, None, None] & crossing[None, :, :])
            # only agents ever in a path's lane can lead (in their order: the same argmin)
            ever = np.flatnonzero(in_lane.any(axis=(0, 2)))
            in_lane = np.ascontiguousarray(in_lane[:, ever].transpose(2, 0, 1))  # (T, P, A)
            agent_s = np.ascontiguousarray(a_s[ever, :steps].T)  # (T, A)
            lead_speed = np.ascontiguousarray(a_speed_along[ever, :steps].T)
            agent_half = 0.5 * forecast.lengths[None, ever]
            # steps at which no agent is in any path's lane: no leader (IDM's free road)
            leads = in_lane.any(axis=(1, 2)).tolist()
        else:
            leads = [False] * steps
        # longitudinal simulation (IDM / stop) along each path, in route s
        s = np.full(n, s0)
        v = np.full(n, v0)
        s_hist = np.empty((steps + 1, n))
        v_hist = np.empty((steps + 1, n))
        s_hist[0], v_hist[0] = s, v
        # through a junction the ego drives on briskly, to clear it quickly
        a_max = max(cfg.idm_accel, cfg.junction.accel) if near_junction else cfg.idm_accel
        preview_times = np.linspace(0.0, cfg.preview_s, 4)[None, :]
        # the speed limit the proposals preview, if it is the same wherever they can get to
        a_top = max(a_max, -cfg.stop_decel)
        v_top = v0 + steps * cfg.dt * max(a_top, 0.0) + 1.0
        s_top = s0 + steps * cfg.dt * v_top + max(cfg.preview_s, 0.0) * max(v_top, 5.0) + 1.0
        fixed = tables.constant_speed_limit(s0, s_top) if cfg.preview_s >= 0.0 else None
        v_target_fixed = None if fixed is None else np.maximum(fractions * np.full(n, fixed), 0.5)
        rows = np.arange(n)
        idm_denominator = 2.0 * math.sqrt(cfg.idm_accel * cfg.idm_decel)
        for k in range(steps):
            if v_target_fixed is None:
                preview = s[:, None] + preview_times * np.maximum(v, 5.0)[:, None]
                limit = tables.speed_limit_at(preview).min(axis=1)
                v_target = np.maximum(fractions * limit, 0.5)
            else:
                v_target = v_target_fixed
            free = 1.0 - (v / v_target) ** 4
            if leads[k]:
                ahead = agent_s[k][None, :] - s[:, None]
                g = np.where(in_lane[k] & (ahead > 0.0), ahead - half_len - agent_half, np.inf)
                lead = g.argmin(axis=1)
                gap = g[rows, lead]
                led = np.isfinite(gap)
                v_lead = np.where(led, lead_speed[k][lead], 0.0)
                gap_c = np.maximum(gap, 0.1)
                s_star = cfg.idm_min_gap + v * cfg.idm_headway + v * (v - v_lead) / idm_denominator
                s_star = np.maximum(s_star, cfg.idm_min_gap)
                inter = np.where(led, (s_star / gap_c) ** 2, 0.0)
                acc = a_max * (free - inter)
            else:
                acc = a_max * free  # no leader: the interaction term is 0
            if line is not None:
                # stop the centre at the line: once stopping there needs `line_decel`, brake
                # at the deceleration that does it; on the line, hold still
                to_line = line - s
                needed = v * v / (2.0 * np.maximum(to_line, 0.05))
                acc = np.where(needed > cfg.line_decel, np.minimum(acc, -needed), acc)
                acc = np.where(to_line < 0.3, -cfg.stop_decel, acc)
            acc = np.minimum(np.maximum(acc, -cfg.stop_decel), a_max)
            acc = np.where(is_stop, -cfg.stop_decel, acc)
            v_new = np.maximum(v + acc * cfg.dt, 0.0)
            s = s + 0.5 * (v + v_new) * cfg.dt
            v = v_new
            s_hist[k + 1], v_hist[k + 1] = s, v
        s_hist = np.ascontiguousarray(s_hist.T)
        v_hist = np.ascontiguousarray(v_hist.T)

        u_hist = (s_hist - start_s[:, None]) / length[:, None]
        d_hist = start_d[:, None] + (lat - start_d)[:, None] * _smoothstep(u_hist)
        dd_ds = (lat - start_d)[:, None] * _smoothstep_slope(u_hist) / length[:, None]
        centre = tables.position_at(s_hist)
        heading = tables.heading_at(s_hist)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        ref_xy = centre + d_hist[..., None] * normal
        ref_yaw = heading + np.arctan(dd_ds)
        reference = np.concatenate([ref_xy, ref_yaw[..., None], v_hist[..., None]], axis=-1)

        rollout = self._track_batch(state, reference)
        terms = self._score(rollout, s_hist, forecast, tables, window, s0, lat, line)
        return reference, rollout, terms

    def _weigh(self, terms: dict[str, np.ndarray], lat: np.ndarray, prof: list[str]) -> np.ndarray:
        """Return the proposals' scores from their terms (0: unsafe)."""
        cfg = self.config
        is_go = np.array([p == "go" for p in prof])
        w = cfg.weights
        weighted = (
            w[0] * terms["progress"]
            + w[1] * terms["ttc"]
            + w[2] * terms["comfort"]
            + w[3] * terms["route_lane"]
        ) / sum(w)
        scores = terms["no_collision"] * terms["drivable"] * weighted
        if self.junction.state in ("go", "committed"):
            # the gap check drove this profile through the junction: keep to it while safe (a
            # slower profile that scores better leaves the ego in front of priority traffic
            # longer than the check assumed, and that traffic brakes for it)
            safe_go = is_go & (scores > 0)
            scores = np.where(safe_go, scores + cfg.go_bonus, 0.0) if safe_go.any() else scores
        if self._last_target is not None:
            scores = scores + cfg.hysteresis * (np.abs(lat - self._last_target) < 0.05) * (
                scores > 0
            )
        return scores

    def _evasive_set(
        self,
        tables: RouteTables,
        s0: float,
        d0: float,
        width: float,
        v_move: float,
        profiles: list[str],
    ) -> tuple[np.ndarray, list[str], np.ndarray]:
        """Return the evasive proposals: the lanes beside the ego's, reached in ``evasive_times``.

        Near a junction only a lane that runs the route's way counts (as for the ordinary
        adjacent targets); the rollout and the drivable-area term judge what the move achieves.
        """
        cfg = self.config
        lane = round(d0 / width) * width if width > 0.0 else 0.0
        targets = [lane - width, lane + width]
        if self._near_junction:
            targets = [d for d in targets if self._lane_alongside(tables, s0, d)]
        lengths = sorted({max(cfg.evasive_min_length, t * v_move) for t in cfg.evasive_times})
        combos = [(d, p, m) for d in targets for m in lengths for p in profiles]
        lat = np.array([c[0] for c in combos], dtype=float)
        return lat, [c[1] for c in combos], np.array([c[2] for c in combos], dtype=float)

    def _track_batch(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Roll all proposals out on the bicycle with a batched lateral/longitudinal law."""
        cfg = self.config
        p = self.params
        n, horizon = reference.shape[0], reference.shape[1] - 1
        if self.model.integrator != "euler":
            return self._track_batch_states(state, reference)
        dt = check_dt(cfg.dt)
        omega, zeta = 1.2, 0.9
        # the law and the bicycle's arithmetic element by element, on (x; y), yaw and speed
        # rows, with the reference's trigonometry done at once: e = (e_lat; e_lon)
        ref = np.ascontiguousarray(reference[:, 1:].transpose(1, 2, 0))  # (T, 4, P)
        ref_pos, ref_yaw, ref_v = ref[:, :2], ref[:, 2], ref[:, 3]
        ref_sin, ref_cos = np.sin(ref_yaw), np.cos(ref_yaw)
        along_dx = np.stack([-ref_sin, ref_cos], axis=1)  # (T, 2, P)
        along_dy = np.stack([ref_cos, ref_sin], axis=1)
        state = np.asarray(state, dtype=float)
        positions = np.empty((horizon + 1, 2, n))
        yaws = np.empty((horizon + 1, n))
        speeds = np.empty((horizon + 1, n))
        positions[0], yaws[0], speeds[0] = state[:2, None], state[2], state[3]
        wheels = np.empty((horizon, n))
        accels = np.empty((horizon, n))
        pos, yaw, speed = positions[0], yaws[0], speeds[0]
        # the speed rule of the bicycle acts only beyond its speed limits, which speeds that
        # start inside them and change by at most 2.5 or stop_decel m/s^2 may never reach
        reach = horizon * dt * max(2.5, abs(cfg.stop_decel)) + 1e-6
        saturate = not (p.min_speed + reach < float(state[3]) < p.max_speed - reach)
        gain_lat = omega**2
        gain_yaw = 2 * zeta * omega
        two_pi = 2 * np.pi
        for k in range(horizon):
            d = pos - ref_pos[k]
            e = along_dx[k] * d[0] + along_dy[k] * d[1]
            e_yaw = (yaw - ref_yaw[k] + np.pi) % two_pi - np.pi
            v = np.maximum(speed, 2.0)
            wheel = -(p.wheelbase / v**2) * (gain_lat * e[0] + gain_yaw * v * e_yaw)
            wheel = np.minimum(np.maximum(wheel, -p.max_wheel_angle), p.max_wheel_angle)
            accel = (ref_v[k] - speed) / cfg.dt - 0.5 * e[1]
            accel = np.minimum(np.maximum(accel, -cfg.stop_decel), 2.5)
            wheels[k], accels[k] = wheel, accel
            pos, yaw, speed = self.model.euler_step_planar(
                pos, yaw, speed, accel, wheel, dt, saturate
            )
            positions[k + 1], yaws[k + 1], speeds[k + 1] = pos, yaw, speed
        # what the bicycle's step checks on each of its inputs
        if not (
            np.isfinite(positions[:-1]).all()
            and np.isfinite(yaws[:-1]).all()
            and np.isfinite(speeds[:-1]).all()
            and np.isfinite(accels).all()
            and np.isfinite(wheels).all()
        ):
            raise ValueError("the tracked rollout contains NaN or infinity")
        if horizon and np.abs(wheels).max() >= math.pi / 2:
            raise ValueError("wheel_angle must satisfy |wheel_angle| < pi/2")
        out = np.empty((n, horizon + 1, 4))
        out[..., :2] = positions.transpose(2, 0, 1)
        out[..., 2] = yaws.T
        out[..., 3] = speeds.T
        return out

    def _track_batch_states(self, state: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """:meth:`_track_batch` on full states, for any integrator of the bicycle."""
        cfg = self.config
        p = self.params
        n, horizon = reference.shape[0], reference.shape[1] - 1
        x = np.broadcast_to(state, (n, 4)).copy()
        out = np.empty_like(reference)
        out[:, 0] = x
        omega, zeta = 1.2, 0.9
        for k in range(horizon):
            ref = reference[:, min(k + 1, horizon)]
            dx, dy = x[:, 0] - ref[:, 0], x[:, 1] - ref[:, 1]
            e_lat = -np.sin(ref[:, 2]) * dx + np.cos(ref[:, 2]) * dy
            e_lon = np.cos(ref[:, 2]) * dx + np.sin(ref[:, 2]) * dy
            e_yaw = (x[:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi
            v = np.maximum(x[:, 3], 2.0)
            wheel = -(p.wheelbase / v**2) * (omega**2 * e_lat + 2 * zeta * omega * v * e_yaw)
            wheel = np.clip(wheel, -p.max_wheel_angle, p.max_wheel_angle)
            v_ref_next = reference[:, k + 1, 3]
            accel = (v_ref_next - x[:, 3]) / cfg.dt - 0.5 * e_lon
            accel = np.clip(accel, -cfg.stop_decel, 2.5)
            x = self.model.step(x, accel, wheel, cfg.dt)
            out[:, k + 1] = x
        return out

    def _score(self, rollout, s_hist, forecast: AgentForecast, route, window, s0, lat, line=None):
        cfg = self.config
        p = self.params
        n, t1 = rollout.shape[0], rollout.shape[1]
        terms: dict[str, np.ndarray] = {}
        radius_ego = math.hypot(p.length / 6.0, p.width / 2.0)
        ego_c = _circles(rollout[..., :2], rollout[..., 2], np.full((n, t1), p.length))  # (P,T,3,2)
        collide_t = np.full(n, np.inf)
        ttc_bad = np.zeros(n, dtype=bool)
        projections = []  # time to collision: constant-velocity projections of the ego
        for tau in cfg.ttc_times:
            shift = round(tau / cfg.dt)
            if shift >= t1:
                continue
            vel = rollout[:, :-shift, 3:4] * np.stack(
                [np.cos(rollout[:, :-shift, 2]), np.sin(rollout[:, :-shift, 2])], -1
            )
            projections.append((shift, rollout[:, :-shift, :2] + tau * vel))
        if forecast.count:
            r_ag = np.hypot(forecast.lengths / 6.0, forecast.widths / 2.0)  # (A,)
            limit = radius_ego + r_ag + cfg.collision_margin  # (A,)
            # a box's circles lie within a third of its length of its centre: an agent that
            # stays farther than that from every rollout (and projection) cannot come close
            spread = (p.length + forecast.lengths) / 3.0 + _PRUNE_MARGIN
            relevant = _comes_within(rollout[..., :2], forecast.positions, limit + spread)
            for shift, proj in projections:
                reach = radius_ego + r_ag + spread
                relevant |= _comes_within(proj, forecast.positions[:, shift:], reach)
            near = np.flatnonzero(relevant)
        if forecast.count and near.size:
            positions = forecast.positions[near]
            headings = forecast.headings[near]
            lengths = forecast.lengths[near]
            ag_c = _circles(
                positions, headings, np.broadcast_to(lengths[:, None], headings.shape)
            )  # (A,T,3,2)
            r_ag, limit = r_ag[near], limit[near]
            dist = _circle_distance(ego_c[:, None, :], ag_c[None])  # P,A,T
            hit = dist < limit[None, :, None]
            # at-fault filter: agents behind the ego (rear-end by them) and a stopped ego
            rel = positions[None, :, :, :] - rollout[:, None, :, :2]
            yaw = rollout[:, None, :, 2]
            lon = np.cos(yaw) * rel[..., 0] + np.sin(yaw) * rel[..., 1]
            latr = -np.sin(yaw) * rel[..., 0] + np.cos(yaw) * rel[..., 1]
            behind = (lon < -0.5 * p.length) & (np.abs(latr) < p.width)
            stopped = rollout[:, None, :, 3] < 0.3
            at_fault = hit & ~behind & ~stopped
            at_fault[:, :, 0] = False
            any_t = at_fault.any(axis=1)  # P,T
            first = np.where(any_t.any(axis=1), any_t.argmax(axis=1), -1)
            collide_t = np.where(first >= 0, first * cfg.dt, np.inf)
            for shift, proj in projections:
                pc = _circles(proj, rollout[:, :-shift, 2], np.full(proj.shape[:2], p.length))
                dmin = _circle_distance(pc[:, None], ag_c[None, :, shift:])
                hit_ttc = (
                    (dmin < (radius_ego + r_ag)[None, :, None])
                    & ~behind[:, :, :-shift]
                    & ~stopped[:, :, :-shift]
                )
                ttc_bad |= hit_ttc.any(axis=(1, 2))
        terms["collision_time"] = collide_t
        terms["no_collision"] = (~np.isfinite(collide_t)).astype(float)
        terms["ttc"] = (~ttc_bad).astype(float)
        on = self._drivable(rollout[:, ::5, :2], route, s_hist[:, ::5])
        terms["drivable"] = on.all(axis=1).astype(float)
        prog_s, _ = window.project(rollout[:, -1, :2])
        # progress, plus the way the final speed carries on: a plan stuck behind a slow car
        # ends slow, one that has pulled out to pass ends fast
        progress = np.maximum(prog_s - s0 + cfg.progress_carry_s * rollout[:, -1, 3], 0.0)
        if line is not None:
            # before a stop line the proposals end at the line at best (a slow one only seems
            # to get farther, by its final speed): what counts is how soon they get there
            progress = np.maximum(np.minimum(s_hist, line).mean(axis=1) - s0, 0.0)
        safe = (terms["no_collision"] * terms["drivable"]) > 0
        best = progress[safe].max() if safe.any() else progress.max()
        terms["progress"] = np.clip(progress / max(best, 1.0), 0.0, 1.0)
        accel = np.diff(rollout[..., 3], axis=1) / cfg.dt
        yaw_rate = np.diff(np.unwrap(rollout[..., 2], axis=1), axis=1) / cfg.dt
        lat_acc = rollout[:, 1:, 3] * yaw_rate
        # jerk of the acceleration smoothed over 0.3 s, as the comfort metric filters its
        # signals: a plan that pulls out from behind a leader steps its acceleration up
        smooth = (accel[:, :-2] + accel[:, 1:-1] + accel[:, 2:]) / 3.0
        jerk = np.diff(smooth, axis=1) / cfg.dt
        comfort = (
            (accel.min(axis=1) >= -4.05 - 1e-6)
            & (accel.max(axis=1) <= 2.4 + 1e-6)
            & (np.abs(lat_acc).max(axis=1) <= 4.89)
            & (np.abs(yaw_rate).max(axis=1) <= 0.95)
            & (np.abs(jerk).max(axis=1) <= 8.37 * 2)
        )
        terms["comfort"] = comfort.astype(float)
        terms["route_lane"] = (np.abs(lat) < 0.05).astype(float)
        return terms

    # ------------------------------------------------------------------ policy
    def act(self, observation: Observation, context: EpisodeContext) -> PolicyOutput:
        """Plan, then track the best proposal."""
        state = observation.ego_state
        proposals = self.plan(state, context)
        self.last = proposals
        ref = proposals.reference[proposals.best]
        times = self.config.dt * np.arange(ref.shape[0])
        if hasattr(self.tracker, "acceleration_feedforward"):
            # near a junction the speed must follow the plan closely (stop at the line, clear
            # the zone on time): track the reference acceleration too
            self.tracker.acceleration_feedforward = self._feedforward or self._near_junction
        out = self.tracker.track(state, ReferenceTrajectory.from_states(times, ref))
        stops = self._line is not None or float(ref[:, 3].min()) < self.config.stop_speed
        if stops and out.control is None:
            # the speed tracker aims one horizon ahead, which under-brakes a stop a few metres
            # away (at a stop line, behind a cone or a stopped car; and the binary brake turns
            # a moderate request into coasting): brake as planned for the first step
            planned = float(ref[1, 3] - ref[0, 3]) / self.config.dt
            if planned < out.accel:
                out = replace(out, accel=planned)
        info = {
            "profile": proposals.profiles[proposals.best],
            "lateral_target": float(proposals.lateral_targets[proposals.best]),
            "score": float(proposals.scores[proposals.best]),
            "junction": self.junction.state,
        }
        if out.status.fallback:
            info["fallback"] = out.status.fallback
        control = self.tracker.control_tuple(out, state[3])
        decel = self.config.emergency_decel
        nothing_safe = proposals.scores.max() <= 0.0
        if nothing_safe and decel is not None and control.brake:
            hard = replace(self.tracker.actuation, brake_decel=decel)
            accel, wheel = hard.to_physical(control.as_array(), float(state[3]))
            info["emergency"] = f"no safe proposal; braking at {decel:g} m/s^2"
            return PolicyOutput(accel=float(accel), wheel_angle=float(wheel), info=info)
        return PolicyOutput(control, info=info)
