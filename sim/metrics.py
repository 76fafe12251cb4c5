"""Bench2Drive-style driving metrics of closed-loop episodes and their aggregates.

Driving score per episode = route completion (percent) x the product of the infraction
penalties; success = route completed with no infraction. Efficiency is the ego's speed over the
mean speed of the traffic around it, averaged over 1 s checkpoints (x100); comfort is the
fraction of 20-frame windows inside nuPlan's bounds.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from sim.comfort import comfort_signals, comfort_violations, windowed_comfort
from sim.stats import bootstrap_mean_ci, wilson_interval

PENALTIES: dict[str, float] = {
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "collision_pedestrian": 0.50,
    # Our choices where Bench2Drive has no direct counterpart: leaving the drivable area is
    # treated like hitting a static object, speeding in a limit zone like running a stop sign.
    "offroad": 0.65,
    "speeding": 0.80,
    "failure_to_yield": 0.70,
    "timeout": 0.70,
    # nuPlan's driving-direction compliance scores 0.5 for driving against the traffic
    # direction over a short distance (0 beyond 6 m); Bench2Drive has no counterpart.
    "wrong_way": 0.50,
    # CARLA leaderboard 2.0 ends the route at a route deviation; its score is the route
    # completion up to there, with no multiplier of its own.
    "offroute": 1.00,
}

ABILITY_GROUPS = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_signs")


@dataclass(frozen=True)
class Infraction:
    """One infraction: its kind (a key of :data:`PENALTIES`), time [s] and a detail text.

    ``at_fault`` is False for a collision the ego did not cause (it was standing, or was hit
    from behind): the penalty applies all the same, and the reports show it apart, as the
    CARLA leaderboard's analysis separates them.
    """

    kind: str
    time: float
    detail: str = ""
    at_fault: bool = True

    def __post_init__(self) -> None:
        if self.kind not in PENALTIES:
            raise ValueError(f"unknown infraction {self.kind!r}; known: {sorted(PENALTIES)}")

    @property
    def penalty(self) -> float:
        """Return the multiplicative penalty of this infraction."""
        return PENALTIES[self.kind]


@dataclass
class EpisodeTrace:
    """Everything recorded about one closed-loop episode, for scoring and plotting.

    Attributes
    ----------
    scenario_id, group, policy : str
        What was driven, by whom.
    seed : int
        Reset seed.
    dt : float
        Policy period [s].
    states : ndarray, shape (T+1, 4)
        Ego states ``[x, y, yaw, v]`` (world frame).
    controls : ndarray, shape (T, 3)
        Applied control tuples.
    route_s : ndarray, shape (T+1,)
        Ego progress along the route [m].
    goal_s : float
        Route length to the goal [m].
    traffic_speed : ndarray, shape (T+1,)
        Mean speed of the vehicles near the ego (NaN where none).
    planning_ms : ndarray, shape (T,)
        Wall time of each policy call [ms].
    infractions : list of Infraction
    termination : str
        "arrived", "crashed", "timeout", "offroad", "offroute" or (stock environments) "ended".
    events : list of dict
        Fallbacks and other notes the policy reported.
    on_route : ndarray of bool, shape (T+1,), optional
        Whether the ego was on a lane of the route's roads at each state (progress made off
        them does not count towards the route completion); all true when not recorded.
    env_return : float
        The environment's own summed reward (NaN when not recorded).
    """

    scenario_id: str
    group: str
    policy: str
    seed: int
    dt: float
    states: np.ndarray
    controls: np.ndarray
    route_s: np.ndarray
    goal_s: float
    traffic_speed: np.ndarray
    planning_ms: np.ndarray
    infractions: list[Infraction] = field(default_factory=list)
    termination: str = "timeout"
    events: list[dict] = field(default_factory=list)
    on_route: np.ndarray | None = None
    env_return: float = math.nan

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Return the numeric parts, for ``np.savez``."""
        arrays = {
            "states": self.states,
            "controls": self.controls,
            "route_s": self.route_s,
            "traffic_speed": self.traffic_speed,
            "planning_ms": self.planning_ms,
        }
        if self.on_route is not None:
            arrays["on_route"] = self.on_route
        return arrays


@dataclass(frozen=True)
class EpisodeMetrics:
    """Scores of one episode."""

    scenario_id: str
    group: str
    policy: str
    seed: int
    route_completion: float
    penalty: float
    driving_score: float
    success: bool
    efficiency: float
    comfort: float
    termination: str
    infractions: list[dict]
    steps: int
    mean_speed: float = math.nan
    env_return: float = math.nan

    def to_dict(self) -> dict:
        """Return a JSON-ready dictionary."""
        return asdict(self)


def efficiency(trace: EpisodeTrace, checkpoint_s: float = 1.0) -> float:
    """Return mean ego speed / traffic speed x 100 over checkpoints with traffic (NaN if none)."""
    every = max(1, round(checkpoint_s / trace.dt))
    ego = trace.states[::every, 3]
    traffic = trace.traffic_speed[::every]
    valid = np.isfinite(traffic) & (traffic > 0.5)
    if not valid.any():
        return math.nan
    return float(100.0 * np.mean(np.maximum(ego[valid], 0.0) / traffic[valid]))


def score_episode(trace: EpisodeTrace) -> EpisodeMetrics:
    """Score one episode."""
    if trace.goal_s <= 0:
        raise ValueError(f"goal_s must be positive, got {trace.goal_s}")
    # As on the CARLA leaderboard, the completion is of the route from where the ego started:
    # the stretch of the route's first lane behind the start is not credited.
    start = float(trace.route_s[0]) if len(trace.route_s) else 0.0
    if trace.goal_s <= start:
        raise ValueError(f"goal_s ({trace.goal_s}) must lie ahead of the start (s = {start})")
    progress = credited_progress(trace.route_s, trace.on_route)
    completion = 100.0 * min(max((progress - start) / (trace.goal_s - start), 0.0), 1.0)
    if trace.termination == "arrived":
        completion = 100.0
    infractions = list(trace.infractions)
    penalty = float(np.prod([i.penalty for i in infractions])) if infractions else 1.0
    if len(trace.states) >= 3:
        comfort = windowed_comfort(comfort_violations(comfort_signals(trace.states, trace.dt)))
    else:
        comfort = 1.0
    return EpisodeMetrics(
        scenario_id=trace.scenario_id,
        group=trace.group,
        policy=trace.policy,
        seed=trace.seed,
        route_completion=completion,
        penalty=penalty,
        driving_score=completion * penalty,
        success=bool(trace.termination == "arrived" and not infractions),
        efficiency=efficiency(trace),
        comfort=100.0 * comfort,
        termination=trace.termination,
        infractions=[asdict(i) | {"penalty": i.penalty} for i in infractions],
        steps=len(trace.controls),
        mean_speed=float(np.mean(trace.states[:, 3])) if len(trace.states) else math.nan,
        env_return=float(trace.env_return),
    )


def credited_progress(route_s: np.ndarray, on_route: np.ndarray | None = None) -> float:
    """Return the route progress that counts: forward progress made off the route is not.

    As the CARLA leaderboard 2.0 does, the route completion does not count the part of the
    route driven outside the route's lanes (the lanes of its roads, which a lane change may
    use): each step's forward progress counts only where the ego ends it on them.

    Parameters
    ----------
    route_s : ndarray, shape (T+1,)
        Route arc length of the ego per state [m].
    on_route : ndarray of bool, shape (T+1,), optional
        Whether the ego was on the route's roads (all true when None).

    Returns
    -------
    float
        The farthest arc length reached, less the forward progress made off the route [m].
    """
    route_s = np.asarray(route_s, dtype=float)
    if route_s.size == 0:
        return 0.0
    if on_route is None:
        return float(np.max(route_s))
    on_route = np.asarray(on_route, dtype=bool)
    forward = np.maximum(np.diff(route_s), 0.0) * ~on_route[1:]
    off = np.concatenate([[0.0], np.cumsum(forward)])
    return float(np.max(route_s - off))


def aggregate(episodes: list[EpisodeMetrics], planning_ms: np.ndarray | None = None) -> dict:
    """Aggregate episode scores of one policy.

    Returns
    -------
    dict
        ``driving_score`` and ``driving_score_ci`` (its 95 % percentile-bootstrap interval
        over episodes), ``success_rate`` and ``success_rate_ci`` (percent; Wilson interval),
        ``efficiency``, ``comfort``, ``abilities`` (group -> success rate in percent, plus
        ``mean`` over the groups present), ``groups`` (group -> ``driving_score``,
        ``driving_score_ci``, ``success_rate``, ``success_rate_ci``, ``episodes``),
        ``latency_ms`` (``median``, ``p95``) and ``episodes`` (count). See :mod:`sim.stats`.
    """
    if not episodes:
        raise ValueError("no episodes to aggregate")
    ds = np.array([e.driving_score for e in episodes])
    success = np.array([e.success for e in episodes], dtype=float)
    eff = np.array([e.efficiency for e in episodes])
    comfort = np.array([e.comfort for e in episodes])
    abilities: dict[str, float] = {}
    for group in ABILITY_GROUPS:
        members = [e.success for e in episodes if e.group == group]
        if members:
            abilities[group] = 100.0 * float(np.mean(members))
    if abilities:
        abilities["mean"] = float(np.mean(list(abilities.values())))
    latency = {"median": math.nan, "p95": math.nan}
    if planning_ms is not None and np.asarray(planning_ms).size:
        latency = {
            "median": float(np.median(planning_ms)),
            "p95": float(np.percentile(planning_ms, 95)),
        }
    groups = {}
    for group in ABILITY_GROUPS:
        members = [e for e in episodes if e.group == group]
        if members:
            groups[group] = _intervals(members)
    return {
        "driving_score": float(ds.mean()),
        "success_rate": 100.0 * float(success.mean()),
        "efficiency": float(np.nanmean(eff)) if np.isfinite(eff).any() else math.nan,
        "comfort": float(comfort.mean()),
        "abilities": abilities,
        "latency_ms": latency,
        "episodes": len(episodes),
        **{k: v for k, v in _intervals(episodes).items() if k.endswith("_ci")},
        "groups": groups,
    }


def _intervals(episodes: list[EpisodeMetrics]) -> dict:
    """Driving score and success rate of ``episodes`` with their 95 % intervals."""
    ds = np.array([e.driving_score for e in episodes], dtype=float)
    wins = int(sum(bool(e.success) for e in episodes))
    low, high = wilson_interval(wins, len(episodes))
    return {
        "driving_score": float(ds.mean()),
        "driving_score_ci": list(bootstrap_mean_ci(ds)),
        "success_rate": 100.0 * wins / len(episodes),
        "success_rate_ci": [100.0 * low, 100.0 * high],
        "episodes": len(episodes),
    }
