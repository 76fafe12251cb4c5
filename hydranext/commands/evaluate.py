"""``hydranext eval``: closed-loop evaluation of named policies (:mod:`hydranext.evaluate`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hydranext.commands.common import pin_threads, user_error
from hydranext.envconfig import parse_env_config
from hydranext.studies import (
    DEFAULT_BATCH,
    DEFAULT_COMPARISON,
    DEFAULT_REFERENCE,
    FULL_TABLE_EXTRA,
)
from sim.seeds import SPLITS
from sim.sensor import SENSORS


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` parser."""
    ev = sub.add_parser("eval", help="closed-loop evaluation in highway-env")
    ev.add_argument(
        "--policy",
        default=None,
        help=f"comma-separated policy names (default: {DEFAULT_COMPARISON})",
    )
    ev.add_argument(
        "--full",
        action="store_true",
        help="the full table: every named policy, 10 episodes per scenario (>= 20 per group)",
    )
    ev.add_argument("--scenarios", default="all", help="'all', a group, an id, or a comma list")
    ev.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per scenario (the first K of --seeds; default 2 without --seeds)",
    )
    ev.add_argument(
        "--split",
        choices=SPLITS,
        default="eval",
        help="the seed range by use (sim.seeds): train, validation (choosing settings), eval "
        "(development), test (the published table only) (default: %(default)s)",
    )
    ev.add_argument("--seeds", default=None, help="'A-B' (inclusive) or 'A,B,C'; overrides --split")
    ev.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    ev.add_argument(
        "--batch",
        type=int,
        default=DEFAULT_BATCH,
        help="episodes each worker steps in lock-step, their policies deciding together "
        "(1: one at a time; default: %(default)s)",
    )
    ev.add_argument("--executor", choices=["local", "ray"], default="local")
    ev.add_argument(
        "--ray-address",
        default=None,
        metavar="auto|HOST:PORT",
        help="with --executor ray: a running Ray cluster (default: $RAY_ADDRESS, else a local "
        "instance with --workers CPUs); checkpoints and tuning travel by content",
    )
    ev.add_argument(
        "--no-cache",
        action="store_true",
        help="recompute every episode (cached ones are reused only when the code, policy, "
        "checkpoint and settings are the same)",
    )
    ev.add_argument(
        "--reference",
        default=DEFAULT_REFERENCE,
        help="the policy report.md's paired table compares every other one with "
        "(default: %(default)s)",
    )
    ev.add_argument("--out", default="runs/eval", help="output directory (default: %(default)s)")
    ev.add_argument(
        "--video",
        type=int,
        default=0,
        metavar="N",
        help="save videos of the first N episodes per policy and scenario",
    )
    ev.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint of the learned policies (default: the shipped checkpoints/hydranext)",
    )
    ev.add_argument(
        "--faults",
        default="none",
        help="comma-separated fault settings, each none|noise|drop|delay|all (or names joined "
        "by '+'): sensor noise, 10%% dropped observations, 100 ms actuation delay; several "
        "settings run one after the other into OUT/SETTING/ with a summary table (default: "
        "%(default)s)",
    )
    ev.add_argument(
        "--ekf",
        choices=["on", "off", "both"],
        default="off",
        help="settings with noise: the policy sees the EKF estimate (on), the raw measurement "
        "(off), or both runs (default: %(default)s)",
    )
    ev.add_argument(
        "--sensor",
        choices=SENSORS,
        default="full",
        help="what the policies observe: every agent within 80 m (full), or only those in line "
        "of sight past the other vehicles (occluded) (default: %(default)s)",
    )
    ev.add_argument(
        "--env-config",
        default=None,
        metavar="KEY=VALUE[,KEY=VALUE]",
        help="config keys of every stock environment of the run, values as JSON "
        "(e.g. lanes_count=4,vehicles_density=2); recorded in results.json",
    )
    ev.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check the selection, run the episodes and print the table."""
    pin_threads()
    from hydranext.evaluate import evaluate, format_table
    from planner.registry import POLICY_NAMES, parse_policy_name, split_policy_list
    from sim.faults import parse_fault_settings
    from sim.scenarios import resolve_scenarios
    from sim.seeds import parse_seeds, split_seeds

    if args.episodes is None and args.seeds is None:
        args.episodes = 10 if args.full else 2
    if args.policy is None:
        args.policy = ",".join(POLICY_NAMES + FULL_TABLE_EXTRA) if args.full else DEFAULT_COMPARISON
    policies = split_policy_list(args.policy)
    if not policies:
        return user_error(
            f"empty policy selection {args.policy!r}; choose from {', '.join(POLICY_NAMES)}"
        )
    duplicated = sorted({p for p in policies if policies.count(p) > 1})
    if duplicated:
        return user_error(f"duplicated policy {duplicated[0]!r} in {args.policy!r}")
    for name in policies:
        try:
            parse_policy_name(name)
        except ValueError as exc:
            return user_error(str(exc))
    try:
        scenarios = resolve_scenarios(args.scenarios)
        seeds = parse_seeds(args.seeds) if args.seeds else split_seeds(args.split)
    except ValueError as exc:
        return user_error(str(exc))
    for flag, value, low in (
        ("--episodes", args.episodes, 1),
        ("--workers", args.workers, 1),
        ("--batch", args.batch, 1),
        ("--video", args.video, 0),
    ):
        if value is not None and value < low:
            return user_error(f"{flag} must be at least {low}, got {value}")
    try:
        fault_settings = parse_fault_settings(args.faults, args.ekf)
    except ValueError as exc:
        return user_error(f"--faults/--ekf: {exc}")
    try:
        env_config = parse_env_config(args.env_config)
    except ValueError as exc:
        return user_error(str(exc))
    checkpoint = str(Path(args.checkpoint).resolve()) if args.checkpoint else None
    common = {
        "workers": args.workers,
        "executor": args.executor,
        "videos": args.video,
        "checkpoint": checkpoint,
        "use_cache": not args.no_cache,
        "batch": args.batch,
        "ray_address": args.ray_address,
        "sensor": args.sensor,
        "env_config": env_config,
        "reference": args.reference,
    }
    if fault_settings != [None]:
        return _run_faults(args, policies, scenarios, seeds, fault_settings, common)
    try:
        results = evaluate(policies, scenarios, seeds, args.episodes, args.out, **common)
    except ValueError as exc:
        return user_error(f"hydranext eval: {exc}")
    print(format_table(results))
    if args.out:
        print(f"results written to {args.out}/results.json and {args.out}/report.md")
    return 0


def _run_faults(args, policies, scenarios, seeds, settings, common) -> int:
    """Run once per fault setting; print one table each and the summary."""
    from hydranext.evaluate import evaluate_faults, format_fault_summary, format_table

    try:
        summary = evaluate_faults(
            policies, scenarios, seeds, args.episodes, args.out, settings, **common
        )
    except ValueError as exc:
        return user_error(f"hydranext eval: {exc}")
    for label, results in summary["faults"]["results"].items():
        print(f"\nfaults: {label}")
        print(format_table(results))
    print("\ndriving score per fault setting (change against no faults in brackets)")
    print(format_fault_summary(summary))
    if args.out:
        print(f"results written to {args.out}/results.json and {args.out}/report.md")
    return 0
