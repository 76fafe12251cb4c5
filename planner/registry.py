"""Named policies, so that ``hydranext eval --policy NAME`` and notebooks build them by name."""

from __future__ import annotations

from collections.abc import Callable

from planner.policy import Policy


def _idm() -> Policy:
    from planner.idm import IDMPolicy

    return IDMPolicy()


def _lane(tracker: str) -> Callable[[], Policy]:
    def build() -> Policy:
        from planner.lane_follow import LaneFollowPolicy

        return LaneFollowPolicy(tracker)

    return build


def _expert() -> Policy:
    from planner.expert import ExpertPolicy

    return ExpertPolicy()


def _learned(kind: str) -> Callable[[], Policy]:
    def build() -> Policy:
        from learned import policies
        from planner import hydranext, mpc_projection

        builders: dict[str, Callable[[], Policy]] = {
            "traj+pid": policies.TrajectoryPIDPolicy,
            "ctrl": policies.ControlDecoderPolicy,
            "dp-rand": policies.DiffusionRandomPolicy,
            "dp-traj": hydranext.DiffusionTrajectoryPolicy,
            "traj+ctrl": hydranext.TrajectoryControlPolicy,
            "traj+lqr": lambda: hydranext.TrajectoryTrackerPolicy("lqr"),
            "traj+mpc": lambda: hydranext.TrajectoryTrackerPolicy("mpc-osqp"),
            "mpc-projection": lambda: mpc_projection.MPCProjectionPolicy("mpc-osqp"),
            "mpc-projection-matched": lambda: mpc_projection.MPCProjectionPolicy(
                "mpc-osqp", target="matched"
            ),
            "hydranext": hydranext.HydraNeXtPolicy,
        }
        return builders[kind]()

    return build


LEARNED_POLICIES: tuple[str, ...] = (
    "traj+pid",
    "traj+lqr",
    "traj+mpc",
    "ctrl",
    "dp-rand",
    "dp-traj",
    "traj+ctrl",
    "mpc-projection",
    "mpc-projection-matched",
    "hydranext",
)
"""Policies that load the checkpoint (``learned.policies.checkpoint_path``)."""


POLICIES: dict[str, Callable[[], Policy]] = {
    "idm": _idm,
    "lane-pid": _lane("pid"),
    "lane-lqr": _lane("lqr"),
    "lane-mpc": _lane("mpc-osqp"),
    "expert": _expert,
    **{name: _learned(name) for name in LEARNED_POLICIES},
}

POLICY_NAMES: tuple[str, ...] = tuple(POLICIES)


def policy_version(name: str) -> str:
    """Return what ``name``'s behaviour depends on beyond its code: the checkpoint's hash.

    Empty for rule-based policies and when no checkpoint exists yet (building the policy then
    fails with the message that says how to train one).
    """
    if name not in LEARNED_POLICIES:
        return ""
    import json

    from learned.policies import checkpoint_path

    config = checkpoint_path() / "config.json"
    try:
        return str(json.loads(config.read_text()).get("weights_sha256", ""))
    except (OSError, ValueError):
        return ""


def make_policy(name: str) -> Policy:
    """Build the policy registered under ``name``.

    Raises
    ------
    ValueError
        If ``name`` is unknown; the message lists the known names.
    """
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICY_NAMES)}")
    policy = POLICIES[name]()
    policy.name = name
    return policy
