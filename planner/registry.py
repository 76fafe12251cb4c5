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


VARIANT_KEYS: dict[str, type] = {
    "tau": int,
    "n": int,
    "sampler": str,
    "steps": int,
    "matching": str,
    "proposals": str,
}
"""Settings a ``hydranext@key=value,...`` variant may change (ablations): brake votes, number of
proposals, diffusion sampler and its steps, matching distance, where proposals come from
(``dp``: the diffusion policy, ``ctrl``: the control decoder's top-N tuples)."""


def parse_policy_name(name: str) -> tuple[str, dict]:
    """Split ``name`` into a registered policy and its variant settings.

    ``"hydranext@tau=1,n=5"`` gives ``("hydranext", {"tau": 1, "n": 5})``; a plain name gives
    an empty dict.

    Raises
    ------
    ValueError
        For an unknown policy, a variant of a policy other than ``hydranext``, an unknown key
        or a value of the wrong type; the message names it.
    """
    base, _, spec = str(name).partition("@")
    if base not in POLICIES:
        raise ValueError(f"unknown policy {base!r}; choose from {', '.join(POLICY_NAMES)}")
    if not spec:
        return base, {}
    if base != "hydranext":
        raise ValueError(f"only hydranext takes @variant settings, got {name!r}")
    settings: dict = {}
    for item in spec.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in VARIANT_KEYS:
            raise ValueError(
                f"bad variant setting {item!r} in {name!r}; use key=value with key in "
                f"{', '.join(VARIANT_KEYS)}"
            )
        try:
            settings[key] = VARIANT_KEYS[key](value.strip())
        except ValueError as exc:
            raise ValueError(f"bad value for {key!r} in {name!r}: {value!r}") from exc
    return base, settings


def _variant(settings: dict) -> Policy:
    from planner.hydranext import HydraNeXtPolicy
    from planner.refinement import RefinementConfig

    refinement = RefinementConfig(
        tau=settings.get("tau", 2), matching=settings.get("matching", "trajectory")
    )
    return HydraNeXtPolicy(
        refinement=refinement,
        num_proposals=settings.get("n"),
        sampler=settings.get("sampler"),
        inference_steps=settings.get("steps"),
        proposal_source=settings.get("proposals", "dp"),
    )


def policy_version(name: str) -> str:
    """Return what ``name``'s behaviour depends on beyond its code: the checkpoint's hash.

    Empty for rule-based policies and when no checkpoint exists yet (building the policy then
    fails with the message that says how to train one).
    """
    if parse_policy_name(name)[0] not in LEARNED_POLICIES:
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
        If ``name`` is unknown (the message lists the known names) or a bad variant (see
        :func:`parse_policy_name`).
    """
    base, settings = parse_policy_name(name)
    policy = _variant(settings) if settings else POLICIES[base]()
    policy.name = name
    return policy
