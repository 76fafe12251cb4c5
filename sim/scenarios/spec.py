"""The static description of a scenario: what the harness needs to know before running it."""

from __future__ import annotations

from dataclasses import dataclass

GROUP_NAMES: tuple[str, ...] = (
    "merging",
    "overtaking",
    "emergency_brake",
    "give_way",
    "traffic_signs",
)
"""Bench2Drive's multi-ability groups, in its order."""


@dataclass(frozen=True)
class SpeedLimitZone:
    """A stretch of the route with its own speed limit.

    Parameters
    ----------
    s_start, s_end : float
        Route arc lengths where the zone begins and ends [m].
    speed_limit : float
        The limit inside the zone [m/s].
    """

    s_start: float
    s_end: float
    speed_limit: float

    def __post_init__(self) -> None:
        if not self.s_start < self.s_end:
            raise ValueError(f"zone must have s_start < s_end, got {self.s_start}, {self.s_end}")
        if not self.speed_limit > 0:
            raise ValueError(f"speed_limit must be positive, got {self.speed_limit}")


@dataclass(frozen=True)
class ScenarioSpec:
    """One registered closed-loop scenario.

    Parameters
    ----------
    id : str
        The gymnasium id, e.g. ``"hydranext/merge-onramp-v0"``.
    group : str
        One of :data:`GROUP_NAMES`.
    description : str
        One sentence on the event the ego must handle.
    time_limit_s : float
        Episode time limit [s]; reaching it truncates the episode (``"timeout"``). The
        project's scenarios keep it within 10..25 s (one event each); a stock environment has
        its own.
    entry_point : str
        ``"module:Class"`` of the environment.
    speed_limit_zones : tuple of SpeedLimitZone
        Stretches of the route whose limit is below the road's, for a speeding check.
    priority_traffic : bool
        Whether the ego must give way to traffic at a junction on its route (for a
        failure-to-yield check); the env's ``conflict_zone_s`` gives the stretch of route.
    """

    id: str
    group: str
    description: str
    time_limit_s: float
    entry_point: str
    speed_limit_zones: tuple[SpeedLimitZone, ...] = ()
    priority_traffic: bool = False

    def __post_init__(self) -> None:
        if self.group not in GROUP_NAMES:
            raise ValueError(f"group must be one of {GROUP_NAMES}, got {self.group!r}")
        if self.id.startswith("hydranext/") and not 10.0 <= self.time_limit_s <= 25.0:
            raise ValueError(f"time_limit_s must lie in [10, 25] s, got {self.time_limit_s}")
        if not self.time_limit_s > 0:
            raise ValueError(f"time_limit_s must be positive, got {self.time_limit_s}")
        if ":" not in self.entry_point:
            raise ValueError(f"entry_point must be 'module:Class', got {self.entry_point!r}")
