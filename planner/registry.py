"""Named policies, so that ``hydranext eval --policy NAME`` and notebooks build them by name.

``hydranext`` also takes variants, ``hydranext@key=value,...`` (:data:`VARIANT_KEYS`): each
setting replaces one field of the shipped :class:`~planner.hydranext.HydraNeXtConfig` (after
the tuning file's tau and brake threshold, :mod:`planner.tuning`), and the result is validated
once, by the config itself. :func:`policy_version` names what a policy's episodes depend on
beyond its name and code: the checkpoint's hashes and, for the Hydra-NeXt policies, a hash of
the whole config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass

from learned.checkpoint import CONFIG_NAME, checkpoint_path
from learned.pi_traj import ScoreWeights
from planner.branches import ControlDecoderPolicy, DiffusionRandomPolicy, TrajectoryPIDPolicy
from planner.comfort import ComfortConfig
from planner.expert import ExpertPolicy
from planner.guard import ESCAPE_STEERS, GuardConfig
from planner.guard_config import escape_steers
from planner.hydranext import (
    DiffusionTrajectoryPolicy,
    HydraNeXtConfig,
    HydraNeXtPolicy,
    TrajectoryControlPolicy,
    TrajectoryTrackerPolicy,
)
from planner.idm import IDMPolicy
from planner.lane_follow import LaneFollowPolicy
from planner.mpc_projection import MPCProjectionPolicy
from planner.tuning import load_tuning
from sim.policy import Policy

Checkpoint = str | os.PathLike | None
Builder = Callable[[Checkpoint], Policy]

RULE_BASED: dict[str, Builder] = {
    "idm": lambda checkpoint: IDMPolicy(),
    "lane-pid": lambda checkpoint: LaneFollowPolicy("pid"),
    "lane-lqr": lambda checkpoint: LaneFollowPolicy("lqr"),
    "lane-mpc": lambda checkpoint: LaneFollowPolicy("mpc-osqp"),
    "expert": lambda checkpoint: ExpertPolicy(),
}
"""Policies that read no checkpoint."""

LEARNED: dict[str, Builder] = {
    "traj+pid": TrajectoryPIDPolicy,
    "traj+lqr": lambda checkpoint: TrajectoryTrackerPolicy("lqr", checkpoint),
    "traj+mpc": lambda checkpoint: TrajectoryTrackerPolicy("mpc-osqp", checkpoint),
    "ctrl": ControlDecoderPolicy,
    "dp-rand": DiffusionRandomPolicy,
    "dp-traj": lambda checkpoint: DiffusionTrajectoryPolicy(checkpoint=checkpoint),
    "traj+ctrl": lambda checkpoint: TrajectoryControlPolicy(checkpoint=checkpoint),
    "mpc-projection": lambda checkpoint: MPCProjectionPolicy("mpc-osqp", checkpoint=checkpoint),
    "mpc-projection-matched": lambda checkpoint: MPCProjectionPolicy(
        "mpc-osqp", target="matched", checkpoint=checkpoint
    ),
    "hydranext": lambda checkpoint: HydraNeXtPolicy(hydranext_config({}), checkpoint),
}
"""Policies that load a checkpoint (the shipped one unless one is named)."""

LEARNED_POLICIES: tuple[str, ...] = tuple(LEARNED)
POLICIES: dict[str, Builder] = {**RULE_BASED, **LEARNED}
POLICY_NAMES: tuple[str, ...] = tuple(POLICIES)

_HYDRANEXT_CONFIGS: dict[str, Callable[[], HydraNeXtConfig]] = {
    "traj+ctrl": TrajectoryControlPolicy.default_config,
    "dp-traj": DiffusionTrajectoryPolicy.default_config,
}
"""The fixed configs of the named Hydra-NeXt ablations (``hydranext`` itself: a variant)."""


def _on_off(value: str) -> bool:
    if value not in ("on", "off"):
        raise ValueError("must be on or off")
    return value == "on"


def _number_or_off(unit: str) -> Callable[[str], float | None]:
    """Return a parser of ``off`` (``None``) or a number, whose error names ``unit``."""

    def parse(value: str) -> float | None:
        if value == "off":
            return None
        try:
            return float(value)
        except ValueError:
            raise ValueError(f"must be a number of {unit} or off") from None

    return parse


_seconds_or_off = _number_or_off("seconds")
_metres_or_off = _number_or_off("metres")
_speed_or_off = _number_or_off("m/s")


def _escape_reach(value: str) -> float:
    reach = float(value)
    if not 0.1 <= reach <= 1.0 or abs(round(reach * 10) - reach * 10) > 1e-9:
        raise ValueError("must be a multiple of 0.1 from 0.1 to 1")
    return reach


def _checkpoint_dir(value: str) -> str:
    if not value:
        raise ValueError("empty checkpoint directory")
    return value


def _refinement(name: str) -> Callable[[HydraNeXtConfig, object], HydraNeXtConfig]:
    def apply(config: HydraNeXtConfig, value: object) -> HydraNeXtConfig:
        refinement = dataclasses.replace(config.refinement, **{name: value})
        return dataclasses.replace(config, refinement=refinement)

    return apply


def _sampling(name: str) -> Callable[[HydraNeXtConfig, object], HydraNeXtConfig]:
    def apply(config: HydraNeXtConfig, value: object) -> HydraNeXtConfig:
        sampling = dataclasses.replace(config.sampling, **{name: value})
        return dataclasses.replace(config, sampling=sampling)

    return apply


def _field(name: str) -> Callable[[HydraNeXtConfig, object], HydraNeXtConfig]:
    def apply(config: HydraNeXtConfig, value: object) -> HydraNeXtConfig:
        return dataclasses.replace(config, **{name: value})

    return apply


def _smooth(value: str) -> ComfortConfig | None:
    if value not in ("ruckig", "off"):
        raise ValueError("must be ruckig or off")
    return ComfortConfig() if value == "ruckig" else None


def _score(value: str) -> ScoreWeights | None:
    if value not in ("release", "checkpoint"):
        raise ValueError("must be release or checkpoint")
    return ScoreWeights() if value == "release" else None


def _score_weight(name: str) -> Callable[[HydraNeXtConfig, object], HydraNeXtConfig]:
    def apply(config: HydraNeXtConfig, weight: object) -> HydraNeXtConfig:
        kept = tuple(pair for pair in config.score_overrides if pair[0] != name)
        return dataclasses.replace(config, score_overrides=(*kept, (name, weight)))

    return apply


def _guard(config: HydraNeXtConfig, on: object) -> HydraNeXtConfig:
    guard = (config.guard or GuardConfig()) if on else None
    return dataclasses.replace(config, guard=guard)


def _guard_field(
    name: str, off_error: str, value: Callable[[object], object] = lambda parsed: parsed
) -> Callable[[HydraNeXtConfig, object], HydraNeXtConfig]:
    """Set the guard's field ``name`` to ``value(parsed)``; ``off_error`` when the guard is off."""

    def apply(config: HydraNeXtConfig, parsed: object) -> HydraNeXtConfig:
        if config.guard is None:
            raise ValueError(off_error)
        guard = dataclasses.replace(config.guard, **{name: value(parsed)})
        return dataclasses.replace(config, guard=guard)

    return apply


@dataclass(frozen=True)
class VariantKey:
    """One ``key=value`` of a ``hydranext@...`` variant.

    Attributes
    ----------
    parse : callable
        Turns the text into a value (raising ``ValueError``).
    apply : callable or None
        Returns the config with the value set (its own validation then checks it); ``None``
        for ``ckpt``, which names the checkpoint rather than a setting.
    help : str
    """

    parse: Callable[[str], object]
    apply: Callable[[HydraNeXtConfig, object], HydraNeXtConfig] | None
    help: str


VARIANT_KEYS: dict[str, VariantKey] = {
    "tau": VariantKey(int, _refinement("tau"), "brake votes that make the ensemble brake"),
    "n": VariantKey(int, _sampling("num_proposals"), "N, pi_dp's proposals"),
    "sampler": VariantKey(str, _sampling("sampler"), "pi_dp's scheduler: ddim or ddpm"),
    "steps": VariantKey(int, _sampling("inference_steps"), "pi_dp's denoising steps"),
    "matching": VariantKey(
        str, _refinement("matching"), "matching distance: trajectory or release"
    ),
    "proposals": VariantKey(
        str, _field("proposal_source"), "dp (pi_dp) or ctrl (pi_ctrl's top-N tuples)"
    ),
    "brake": VariantKey(float, _field("brake_threshold"), "pi_ctrl's brake threshold"),
    "tracker": VariantKey(
        str, _field("tracker"), "T's tracker, a controllers.registry name (pid: TCP's)"
    ),
    "tbrake": VariantKey(str, _field("t_brake"), "T's brake vote: tracker or tcp"),
    "guard": VariantKey(_on_off, _guard, "the collision guard: on or off"),
    "emergency": VariantKey(
        _on_off,
        _guard_field(
            "emergency_decel",
            "the emergency brake is part of the guard, which is off",
            lambda on: GuardConfig().emergency_decel if on else None,
        ),
        "the guard's 5 m/s^2 emergency brake: on or off (needs the guard)",
    ),
    "emergency_unavoidable": VariantKey(
        _on_off,
        _guard_field(
            "emergency_unavoidable", "the emergency brake is part of the guard, which is off"
        ),
        "the emergency brake also into a hit ahead that it only slows: on or off",
    ),
    "escape": VariantKey(
        _on_off,
        _guard_field(
            "escape_steers",
            "the escape steer is part of the guard, which is off",
            lambda on: ESCAPE_STEERS if on else (),
        ),
        "the guard steers out of a hit that braking cannot escape: on or off (needs the guard)",
    ),
    "escape_steer": VariantKey(
        _escape_reach,
        _guard_field(
            "escape_steers",
            "the escape steer is part of the guard, which is off",
            escape_steers,
        ),
        "the largest escape steer (normalised, 0.1 to 1; the steers run from -S to S by 0.1)",
    ),
    "escape_change": VariantKey(
        str,
        _guard_field(
            "lane_change_escape", "the lane-change escape is part of the guard, which is off"
        ),
        "the guard's lane change out of a hit braking cannot escape: off, after (the escape "
        "steers) or first",
    ),
    "escape_lane": VariantKey(
        float,
        _guard_field("lane_half_width_m", "the escape steer is part of the guard, which is off"),
        "how far from an observed lane centreline an escape steer may take the ego [m]",
    ),
    "unavoidable": VariantKey(
        _on_off,
        _guard_field(
            "brake_unavoidable", "the brake for an unavoidable hit is the guard's, which is off"
        ),
        "the guard brakes for a car ahead it cannot escape (a slower impact): on or off",
    ),
    "guard_horizon": VariantKey(
        float,
        _guard_field("horizon_s", "the horizon is the guard's, which is off"),
        "how long the guard holds the control against the agents [s]",
    ),
    "follow": VariantKey(
        _seconds_or_off,
        _guard_field("follow_horizon_s", "the leaders' check is the guard's, which is off"),
        "how long the guard holds the control against the leaders in the ego's way [s], or off",
    ),
    "headway": VariantKey(
        float,
        _guard_field("follow_headway_s", "the leaders' check is the guard's, which is off"),
        "the time headway the leaders' check keeps behind a leader [s] (0: none)",
    ),
    "braking": VariantKey(
        _on_off,
        _guard_field("agent_braking", "the agents' braking is the guard's forecast, which is off"),
        "the guard forecasts an agent that slowed since the last step as braking on: on or off",
    ),
    "crossing": VariantKey(
        _seconds_or_off,
        _guard_field("crossing_horizon_s", "the crossing check is the guard's, which is off"),
        "how long the guard holds the control against crossing and oncoming agents [s], or off",
    ),
    "crossing_gap": VariantKey(
        float,
        _guard_field("crossing_gap_s", "the crossing check is the guard's, which is off"),
        "the time gap the crossing check keeps in front of each crossing agent [s]",
    ),
    "crossing_hold": VariantKey(
        _speed_or_off,
        _guard_field("crossing_hold_speed", "the crossing check is the guard's, which is off"),
        "above this speed the crossing check keeps braking once it brakes [m/s], or off",
    ),
    "crossing_rear": VariantKey(
        float,
        _guard_field("crossing_rear_gap_s", "the crossing check is the guard's, which is off"),
        "the time gap the crossing check keeps behind each crossing agent [s]",
    ),
    "crossing_delay": VariantKey(
        float,
        _guard_field("crossing_brake_delay_s", "the crossing check is the guard's, which is off"),
        "how much longer the crossing check lets a control run before braking must begin [s]",
    ),
    "crossing_hard": VariantKey(
        _on_off,
        _guard_field("crossing_hard_stop", "the crossing check is the guard's, which is off"),
        "the crossing check judges the stop with the emergency brake's deceleration: on or off",
    ),
    "crossing_speedup": VariantKey(
        _on_off,
        _guard_field("crossing_speed_up", "the crossing check is the guard's, which is off"),
        "the crossing check forecasts a car seen speeding up to speed up on: on or off",
    ),
    "crossing_margin": VariantKey(
        float,
        _guard_field("crossing_margin_m", "the crossing check is the guard's, which is off"),
        "how far clear of a crossing car's path the crossing check keeps the ego [m]",
    ),
    "road": VariantKey(
        _metres_or_off,
        _guard_field("road_half_width_m", "road keeping is the guard's, which is off"),
        "road keeping: how far from a lane centreline the guard keeps the ego [m], or off",
    ),
    "forecast": VariantKey(
        str,
        _guard_field("forecast", "the forecast is the guard's, which is off"),
        "the guard's forecast of the agents: cv or lane (needs the guard)",
    ),
    "score": VariantKey(
        _score, _field("score_weights"), "pi_traj's score weights: release or checkpoint"
    ),
    **{
        f"w_{weight.name}": VariantKey(
            float,
            _score_weight(weight.name),
            f"pi_traj's {weight.name.replace('_', ' ')} score weight (replaces the one in use)",
        )
        for weight in dataclasses.fields(ScoreWeights)
    },
    "sync": VariantKey(
        _on_off, _field("sync_tracker"), "feed the applied input back to T's tracker: on or off"
    ),
    "smooth": VariantKey(
        _smooth, _field("comfort"), "comfort stage on the final control: ruckig or off"
    ),
    "ckpt": VariantKey(_checkpoint_dir, None, "checkpoint directory (no commas)"),
}
"""Settings a ``hydranext@key=value,...`` variant may change (the ablations). ``tau`` and
``brake`` default to the tuning file (:mod:`planner.tuning`), ``ckpt`` to the run's checkpoint
(the shipped one unless ``--checkpoint`` names another), the others to the shipped
:class:`~planner.hydranext.HydraNeXtConfig` and the checkpoint."""


PRESETS: dict[str, str] = {
    "paper": "tracker=pid,guard=off,sampler=ddpm,steps=100,brake=0.6,score=release",
}
"""Named groups of variant settings: ``hydranext@paper`` is the paper's planner as far as its
inference settings go (PID(T), no guard, DDPM with 100 steps, the release's brake threshold and
score weights, tau 2, trajectory matching). The checkpoint's training settings (anchors, heads,
ego status, losses) are the checkpoint's: ``hydranext@paper,ckpt=checkpoints/paper`` pairs the
preset with a checkpoint trained the paper's way. Settings given after a preset override it."""


def _apply(config: HydraNeXtConfig, settings: dict) -> HydraNeXtConfig:
    for key, value in settings.items():
        apply = VARIANT_KEYS[key].apply
        if apply is not None:
            config = apply(config, value)
    return config


def parse_policy_name(name: str) -> tuple[str, dict]:
    """Split ``name`` into a registered policy and its variant settings, validated.

    ``"hydranext@tau=1,n=5"`` gives ``("hydranext", {"tau": 1, "n": 5})``; a plain name gives
    an empty dict.

    Raises
    ------
    ValueError
        For an unknown policy, a variant of a policy other than ``hydranext``, an unknown key
        or a value the config refuses; the message names it.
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
    items = [item.strip() for item in spec.split(",")]
    presets = [item for item in items if item in PRESETS]
    if presets and items[: len(presets)] != presets:
        raise ValueError(f"a preset must come before the settings in {name!r}")
    for preset in presets:
        for item in PRESETS[preset].split(","):
            key, _, value = item.partition("=")
            settings[key] = VARIANT_KEYS[key].parse(value)
    explicit: set[str] = set()
    for item in items[len(presets) :]:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in VARIANT_KEYS:
            raise ValueError(
                f"bad variant setting {item!r} in {name!r}; use key=value with key in "
                f"{', '.join(VARIANT_KEYS)}, or a preset first ({', '.join(PRESETS)})"
            )
        if key in explicit:
            raise ValueError(f"variant setting {key!r} given twice in {name!r}")
        explicit.add(key)
        try:
            settings[key] = VARIANT_KEYS[key].parse(value.strip())
            _apply(HydraNeXtConfig(), {key: settings[key]})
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


def hydranext_config(settings: dict) -> HydraNeXtConfig:
    """Return the config of ``hydranext@settings``: the shipped one, the tuning file, then these.

    Parameters
    ----------
    settings : dict
        Parsed variant settings (:func:`parse_policy_name`).
    """
    tuning = load_tuning()
    config = _apply(HydraNeXtConfig(), {"tau": tuning.tau})
    config = dataclasses.replace(config, brake_threshold=tuning.brake_threshold)
    return _apply(config, settings)


def policy_config(name: str) -> HydraNeXtConfig | None:
    """Return the :class:`HydraNeXtConfig` policy ``name`` runs, or None if it has none."""
    base, settings = parse_policy_name(name)
    if base == "hydranext":
        return hydranext_config(settings)
    builder = _HYDRANEXT_CONFIGS.get(base)
    return None if builder is None else builder()


def _checkpoint_of(settings: dict, checkpoint: Checkpoint) -> Checkpoint:
    return settings.get("ckpt", checkpoint)


def policy_version(name: str, checkpoint: Checkpoint = None) -> str:
    """Return what ``name``'s behaviour depends on beyond its code.

    For a learned policy: the checkpoint weights' SHA-256, a hash of its model config (which
    holds the calibrated brake threshold and inference-score weights, changed by ``hydranext
    calibrate``) and, for the Hydra-NeXt policies, :meth:`HydraNeXtConfig.version` (every
    setting, the tuning file's included). Empty for rule-based policies and when no checkpoint
    exists yet (building the policy then fails with the message that says how to train one).

    Parameters
    ----------
    name : str
        A registered policy name, with its variant.
    checkpoint : path, optional
        The run's checkpoint (the shipped one by default); ``@ckpt=`` overrides it.
    """
    base, settings = parse_policy_name(name)
    if base not in LEARNED:
        return ""
    config_file = checkpoint_path(_checkpoint_of(settings, checkpoint)) / CONFIG_NAME
    try:
        record = json.loads(config_file.read_text())
    except (OSError, ValueError):
        return ""
    sha = str(record.get("weights_sha256", ""))
    model = json.dumps(record.get("model", {}), sort_keys=True).encode()
    version = f"{sha}+model-{hashlib.sha256(model).hexdigest()[:12]}"
    config = policy_config(name)
    return version if config is None else f"{version}+config-{config.version()}"


def make_policy(name: str, checkpoint: Checkpoint = None) -> Policy:
    """Build the policy registered under ``name``.

    Parameters
    ----------
    name : str
        A registered name (:data:`POLICY_NAMES`), ``hydranext`` with its variant settings.
    checkpoint : path, optional
        The checkpoint the learned policies load (the shipped one by default); ``@ckpt=``
        overrides it.

    Raises
    ------
    ValueError
        If ``name`` is unknown (the message lists the known names), a bad variant (see
        :func:`parse_policy_name`) or names a checkpoint directory without a checkpoint.
    """
    base, settings = parse_policy_name(name)
    checkpoint = _checkpoint_of(settings, checkpoint)
    if "ckpt" in settings and not (checkpoint_path(checkpoint) / CONFIG_NAME).is_file():
        raise ValueError(
            f"{name}: no checkpoint in {checkpoint!r}; create it with `hydranext train --data "
            f"data/train --out {checkpoint}` (with --ctrl-hz / --dp-hz for the frequency study, "
            "see `hydranext ablate frequency --help`)"
        )
    if base == "hydranext" and settings:
        policy = HydraNeXtPolicy(hydranext_config(settings), checkpoint)
    else:
        policy = POLICIES[base](checkpoint)
    policy.name = name
    return policy
