"""``hydranext demo``: the main job on the shipped defaults (what ``make demo`` runs)."""

from __future__ import annotations

import argparse

from hydranext.commands.common import pin_threads, user_error
from hydranext.studies import DEMO_POLICIES


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``demo`` parser."""
    demo = sub.add_parser("demo", help="the main job on the shipped defaults")
    demo.add_argument("--workers", type=int, default=2, help="parallel episodes (%(default)s)")
    demo.add_argument("--out", default="runs/demo", help="output directory (%(default)s)")
    demo.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Drive the shipped checkpoint and the expert for one evaluation episode per scenario."""
    pin_threads()
    from hydranext.evaluate import evaluate, format_table
    from learned.checkpoint import DEFAULT_CHECKPOINT
    from sim.scenarios import resolve_scenarios
    from sim.seeds import EVAL_SEEDS

    if not (DEFAULT_CHECKPOINT / "config.json").exists():
        return user_error(f"hydranext demo: no checkpoint at {DEFAULT_CHECKPOINT}")
    print(
        f"hydranext demo: the shipped checkpoint ({DEFAULT_CHECKPOINT.name}) and the expert in "
        f"closed loop, one evaluation episode per scenario, {args.workers} workers"
    )
    results = evaluate(
        list(DEMO_POLICIES),
        resolve_scenarios("all"),
        list(EVAL_SEEDS),
        1,
        args.out,
        workers=args.workers,
    )
    print(format_table(results))
    print(f"results written to {args.out}/results.json and {args.out}/report.md")
    return 0
