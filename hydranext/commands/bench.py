"""``hydranext bench``: the benchmarks that print JSON and a table (:mod:`bench`)."""

from __future__ import annotations

import argparse

from hydranext.commands.common import pin_threads, user_error

TARGETS = ("trackers", "planner", "sim", "estimation", "throughput")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` parser."""
    parser = sub.add_parser("bench", help="benchmarks that print JSON and a table")
    parser.add_argument("target", choices=TARGETS)
    parser.add_argument("--json", metavar="PATH", help="also write the JSON results here")
    parser.add_argument("--trackers", help="comma-separated subset (trackers benchmark)")
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs per reference (trackers) or episodes per scenario (sim)",
    )
    parser.add_argument("--policies", help="comma-separated policies (sim benchmark)")
    parser.add_argument(
        "--seeds", help="episode seeds, e.g. 5000-5002 (estimation benchmark; default 5000)"
    )
    parser.add_argument(
        "--policy", default="hydranext", help="throughput: the policy (%(default)s)"
    )
    parser.add_argument(
        "--batch", type=int, default=16, help="throughput: the batched path's batch (%(default)s)"
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="throughput: busy workers (%(default)s)"
    )
    parser.add_argument(
        "--episodes", type=int, default=2, help="throughput: seeds per scenario (%(default)s)"
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the chosen benchmark."""
    if args.repeats < 1:
        return user_error(f"--repeats must be at least 1, got {args.repeats}")
    pin_threads()
    if args.target == "trackers":
        from bench import trackers

        names = args.trackers.split(",") if args.trackers else None
        unknown = [n for n in names or [] if n not in trackers.TRACKERS]
        if unknown:
            return user_error(
                f"--trackers: unknown {unknown[0]!r}; choose from {', '.join(trackers.TRACKERS)}"
            )
        trackers.main(args.json, names, args.repeats)
    elif args.target == "sim":
        from bench import sim

        policies = args.policies.split(",") if args.policies else ["idm", "expert"]
        error = _bad_policy(policies)
        if error:
            return user_error(f"--policies: {error}")
        sim.main(args.json, policies, args.repeats)
    elif args.target == "planner":
        from bench import planner

        planner.main(args.json, args.repeats)
    elif args.target == "throughput":
        from bench import throughput

        for flag, value in (
            ("--batch", args.batch),
            ("--workers", args.workers),
            ("--episodes", args.episodes),
        ):
            if value < 1:
                return user_error(f"{flag} must be at least 1, got {value}")
        error = _bad_policy([args.policy])
        if error:
            return user_error(f"--policy: {error}")
        throughput.main(args.json, args.policy, args.batch, args.workers, args.episodes)
    else:
        from bench import estimation
        from sim.seeds import VALIDATION_SEEDS, parse_seeds

        try:
            seeds = parse_seeds(args.seeds) if args.seeds else [VALIDATION_SEEDS[0]]
        except ValueError as exc:
            return user_error(f"--seeds: {exc}")
        estimation.main(args.json, seeds)
    return 0


def _bad_policy(names: list[str]) -> str | None:
    """Return why one of ``names`` is not a policy name, or None."""
    from planner.registry import parse_policy_name

    for name in names:
        try:
            parse_policy_name(name)
        except ValueError as exc:
            return str(exc)
    return None
