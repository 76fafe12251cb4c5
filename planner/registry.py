"""Named policies, so that ``hydranext eval --policy NAME`` and notebooks build them by name."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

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
            "hydranext": lambda: _variant({}),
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


def _checkpoint_dir(value: str) -> str:
    """Check a ``ckpt=`` value: a non-empty directory (its checkpoint is checked on build)."""
    if not value:
        raise ValueError("empty checkpoint directory")
    return value


def _int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    """Return a converter to an integer in ``[low, high]`` (no upper bound for ``None``)."""

    def convert(value: str) -> int:
        number = int(value)
        if number < low or (high is not None and number > high):
            upper = "" if high is None else f" and <= {high}"
            raise ValueError(f"must be >= {low}{upper}")
        return number

    return convert


def _one_of(*choices: str) -> Callable[[str], str]:
    """Return a converter that accepts only ``choices``."""

    def convert(value: str) -> str:
        if value not in choices:
            raise ValueError(f"must be one of {', '.join(choices)}")
        return value

    return convert


def _probability(value: str) -> float:
    """Convert ``value`` to a float strictly between 0 and 1."""
    number = float(value)
    if not 0.0 < number < 1.0:
        raise ValueError("must lie in (0, 1)")
    return number


VARIANT_KEYS: dict[str, Callable[[str], object]] = {
    "tau": _int_in(1, 4),
    "n": _int_in(1),
    "sampler": _one_of("ddim", "ddpm"),
    "steps": _int_in(1),
    "matching": _one_of("trajectory", "release"),
    "proposals": _one_of("dp", "ctrl"),
    "brake": _probability,
    "ckpt": _checkpoint_dir,
    "tracker": _one_of("pid", "lqr", "mpc"),
    "tbrake": _one_of("tracker", "tcp"),
    "guard": _one_of("on", "off"),
}
"""Settings a ``hydranext@key=value,...`` variant may change (ablations): brake votes, number of
proposals, diffusion sampler and its steps, matching distance, where proposals come from
(``dp``: the diffusion policy, ``ctrl``: the control decoder's top-N tuples), pi_ctrl's brake
probability threshold, what tracks T for its candidate (``tracker=pid``, the paper's; ``lqr``
or ``mpc``: the OSQP MPC), how T's candidate votes to brake under such a tracker (``tbrake=
tracker``, its control tuple; ``tcp``: also by TCP's brake rule on T, as PID(T) votes), the
collision guard on the final control (``guard=on``, :mod:`planner.guard`), and the checkpoint
directory (``ckpt=checkpoints/freq-2-2``: relative to
the working directory, without commas; its weights' SHA-256 is the variant's
:func:`policy_version`, so cached episodes of another checkpoint are recomputed). ``tau`` and
``brake`` default to the tuning file (:mod:`planner.tuning`), ``ckpt`` to
:func:`learned.policies.checkpoint_path`, the others to the checkpoint and
:class:`RefinementConfig`."""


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
    base, at, spec = str(name).partition("@")
    if base not in POLICIES:
        raise ValueError(f"unknown policy {base!r}; choose from {', '.join(POLICY_NAMES)}")
    if at and not spec.strip():
        raise ValueError(f"empty variant in {name!r}; use {base}@key=value[,key=value]")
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
        if key in settings:
            raise ValueError(f"variant setting {key!r} given twice in {name!r}")
        try:
            settings[key] = VARIANT_KEYS[key](value.strip())
        except ValueError as exc:
            raise ValueError(f"bad value for {key!r} in {name!r}: {value!r} ({exc})") from exc
    return base, settings


def split_policy_list(text: str) -> list[str]:
    """Split a comma list of policy names, keeping a variant's own settings together.

    ``"idm,hydranext@ckpt=a,tracker=lqr,hydranext@tau=1"`` gives ``["idm",
    "hydranext@ckpt=a,tracker=lqr", "hydranext@tau=1"]``: an item that names no registered
    policy but holds ``key=value`` continues the variant before it. Empty items are dropped;
    the names are checked by :func:`parse_policy_name` where they are used.
    """
    names: list[str] = []
    for item in (part.strip() for part in str(text).split(",")):
        if not item:
            continue
        base = item.partition("@")[0]
        if names and "@" in names[-1] and "=" in item and "@" not in item and base not in POLICIES:
            names[-1] = f"{names[-1]},{item}"
        else:
            names.append(item)
    return names


_TRACKER_NAMES = {"pid": "pid", "lqr": "lqr", "mpc": "mpc-osqp"}
DEFAULT_TRACKER = "lqr"
"""T's tracker in ``hydranext`` unless ``@tracker=`` says otherwise.

The paper tracks T with TCP's PID (``hydranext@tracker=pid`` is that exact candidate set). Our
port of that PID steers a third of what a junction turn at 5-9 m/s needs (it reads the
heading angle to a waypoint 4-5 m ahead with gains made for CARLA's wheelbase and steering
range); raising its gain 2.7-fold fixes the turns and overshoots the motorway lane changes.
The LQR tracker follows T's curvature at every speed. Chosen on closed-loop validation seeds
(5000-5003, not the evaluation range): docs/results.md, "T's tracker".
"""


DEFAULT_GUARD = "on"
"""Whether ``hydranext`` runs the collision guard (:mod:`planner.guard`) unless ``@guard=`` says.

Not in the paper (``hydranext@tracker=pid,guard=off`` is the paper's system to the letter). On
the validation seeds 5000-5007 (88 episodes, not the evaluation range) it turned two failures
into successes and no success into a failure (89.7 DS / 80.7 % against 88.4 / 78.4 %):
docs/results.md, "The collision guard".
"""


def _variant(settings: dict) -> Policy:
    """Build ``hydranext`` with the tuning file's tau and brake threshold, ``settings`` first."""
    from planner.hydranext import HydraNeXtPolicy
    from planner.refinement import RefinementConfig
    from planner.tuning import load_tuning

    checkpoint = settings.get("ckpt")
    if checkpoint is not None and not (Path(checkpoint) / "config.json").is_file():
        raise ValueError(
            f"hydranext@ckpt={checkpoint}: no checkpoint in {checkpoint!r}; create it with "
            f"`hydranext train --data data/train --out {checkpoint}` (with --ctrl-hz / --dp-hz "
            "for the frequency study, see `hydranext ablate frequency --help`)"
        )
    tuning = load_tuning()
    refinement = RefinementConfig(
        tau=settings.get("tau", tuning.tau), matching=settings.get("matching", "trajectory")
    )
    return HydraNeXtPolicy(
        checkpoint=checkpoint,
        refinement=refinement,
        num_proposals=settings.get("n"),
        sampler=settings.get("sampler"),
        inference_steps=settings.get("steps"),
        proposal_source=settings.get("proposals", "dp"),
        brake_threshold=settings.get("brake", tuning.brake_threshold),
        trajectory_tracker=_TRACKER_NAMES[settings.get("tracker", DEFAULT_TRACKER)],
        t_brake=settings.get("tbrake", "tracker"),
        guard=settings.get("guard", DEFAULT_GUARD) == "on",
    )


def _tuning_version(settings: dict) -> str:
    """Return the tuned settings ``hydranext@settings`` uses that differ from the defaults.

    Empty when the tuning file leaves the policy as it was before the file existed (tau 2,
    the checkpoint's threshold), so that cached episodes of that behaviour stay valid.
    """
    from planner.tuning import load_tuning

    tuning = load_tuning()
    parts = []
    if "tau" not in settings and tuning.tau != 2:
        parts.append(f"tau={tuning.tau}")
    if "brake" not in settings and tuning.brake_threshold is not None:
        parts.append(f"brake={tuning.brake_threshold}")
    return f"+tuning({','.join(parts)})" if parts else ""


def _defaults_version(settings: dict) -> str:
    """Name the default T-tracker and guard when ``hydranext@settings`` takes them.

    Both defaults changed after episodes had been cached under the old ones (PID(T), no guard).
    """
    version = "" if "tracker" in settings else f"+tracker({DEFAULT_TRACKER})"
    if "guard" not in settings and DEFAULT_GUARD == "on":
        version += "+guard(on)"
    return version


def policy_version(name: str) -> str:
    """Return what ``name``'s behaviour depends on beyond its code: the checkpoint's hashes.

    The weights' SHA-256 and a hash of the model config (which holds the calibrated brake
    threshold and inference-score weights, changed by ``hydranext calibrate``).

    Empty for rule-based policies and when no checkpoint exists yet (building the policy then
    fails with the message that says how to train one). ``hydranext`` and its variants add the
    tuned settings they take from the tuning file when these are not the defaults, and the
    default T-tracker and collision guard when they take them.
    """
    base, settings = parse_policy_name(name)
    if base not in LEARNED_POLICIES:
        return ""
    import hashlib
    import json

    from learned.policies import checkpoint_path

    config = checkpoint_path(settings.get("ckpt")) / "config.json"
    try:
        record = json.loads(config.read_text())
    except (OSError, ValueError):
        return ""
    sha = str(record.get("weights_sha256", ""))
    # the calibrated brake threshold and score weights live in the config, not the weights
    model = json.dumps(record.get("model", {}), sort_keys=True).encode()
    version = f"{sha}+model-{hashlib.sha256(model).hexdigest()[:12]}"
    if base != "hydranext":
        return version
    return version + _tuning_version(settings) + _defaults_version(settings)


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
