"""Which of highway-env's own environments the harness drives, and how they are grouped.

Kept apart from the adapter (:mod:`sim.scenarios.stock`) so that scenario selection can
recognise a stock id without building anything.
"""

from __future__ import annotations

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)

UNSUPPORTED: dict[str, str] = {
    "parking": "a goal-conditioned parking task in a car park, not driving a road network",
    "intersection-multi-agent": "it controls several vehicles; the harness drives one ego",
    "random-road": (
        "its procedural road generation needs the optional dependency highway-env[random-road], "
        "which the project does not install"
    ),
    "lane-keeping": (
        "its ego is a dynamical bicycle (BicycleVehicle) steered by a lateral-only action, "
        "it takes no render_mode and returns the pre-step observation"
    ),
}
"""Stock environment families the harness refuses, with the reason."""

GROUPS: dict[str, str] = {
    "highway": "overtaking",
    "two-way": "overtaking",
    "racetrack": "overtaking",
    "random-road": "overtaking",
    "merge": "merging",
    "exit": "merging",
    "roundabout": "give_way",
    "intersection": "give_way",
    "u-turn": "give_way",
}
"""The ability group each stock family counts in (Bench2Drive's groups)."""

DEFAULT_TIME_LIMIT_S = 40.0
"""Time limit of a stock environment that has none (merge-v0)."""


def stock_ids() -> list[str]:
    """Return every registered highway-env environment id, in registration order."""
    return [
        env_id
        for env_id, spec in gym.registry.items()
        if isinstance(spec.entry_point, str) and spec.entry_point.startswith("highway_env.")
    ]


def family(env_id: str) -> str:
    """Return the family of a stock id: ``"highway-fast-v0"`` -> ``"highway"``."""
    name = env_id.rsplit("-v", 1)[0]
    for known in sorted({*GROUPS, *UNSUPPORTED}, key=len, reverse=True):
        if name == known or name.startswith(known + "-"):
            return known
    return name


def stock_group(env_id: str) -> str:
    """Return the ability group a stock id counts in (:data:`GROUPS`; overtaking otherwise)."""
    return GROUPS.get(family(env_id), "overtaking")


def is_stock(env_id: str) -> bool:
    """Return whether ``env_id`` is a registered highway-env environment."""
    return env_id in stock_ids()


def check_supported(env_id: str) -> None:
    """Raise a ``ValueError`` naming ``env_id`` and why, unless the harness can drive it."""
    if not is_stock(env_id):
        raise ValueError(f"{env_id!r} is not a registered highway-env environment")
    reason = UNSUPPORTED.get(family(env_id))
    if reason is not None:
        raise ValueError(f"{env_id} is not supported: {reason}")


STOCK_DEFAULT: tuple[str, ...] = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v1")
"""What ``--scenarios stock`` selects."""


STOCK_DATA_IDS: tuple[str, ...] = (
    "exit-v0",
    "exit-v1",
    "highway-v0",
    "highway-fast-v0",
    "intersection-v0",
    "intersection-v1",
    "intersection-v2",
    "merge-v0",
    "merge-v1",
    "merge-generic-v0",
    "merge-generic-v1",
    "racetrack-v0",
    "racetrack-v1",
    "racetrack-large-v0",
    "racetrack-large-v1",
    "racetrack-oval-v0",
    "racetrack-oval-v1",
    "roundabout-v0",
    "roundabout-v1",
    "roundabout-generic-v0",
    "roundabout-generic-v1",
    "two-way-v0",
    "u-turn-v0",
    "u-turn-v1",
)
"""The stock ids a collection can hold, in a fixed order: a sample stores its environment as
an index (``sim.scenarios.DATA_IDS``), which must not move when highway-env registers more."""
