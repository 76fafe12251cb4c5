"""``hydranext ablate``: the paper's ablations on the suite (:mod:`hydranext.studies`)."""

from __future__ import annotations

import argparse
import sys

from hydranext.commands.common import pin_threads, user_error
from hydranext.studies import ABLATIONS, FREQUENCY_CHECKPOINTS
from sim.seeds import SPLITS


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``ablate`` parser."""
    ab = sub.add_parser("ablate", help="the paper's ablations on the suite")
    ab.add_argument("study", choices=sorted(ABLATIONS), help="which comparison")
    ab.add_argument("--scenarios", default="all", help="'all', a group, an id, or a comma list")
    ab.add_argument("--episodes", type=int, default=5, help="episodes per scenario (%(default)s)")
    ab.add_argument(
        "--split",
        choices=SPLITS,
        default="validation",
        help="the seed range (sim.seeds); ablations judge settings, so validation by default",
    )
    ab.add_argument("--seeds", default=None, help="'A-B' or 'A,B,C'; overrides --split")
    ab.add_argument("--workers", type=int, default=2)
    ab.add_argument("--out", default="runs/ablate", help="output directory (%(default)s)")
    ab.add_argument(
        "--checkpoints",
        default=None,
        metavar="DIR_2_2,DIR_2_10,DIR_10_10",
        help="frequency study only: the pi_ctrl/pi_dp 2/2, 2/10 and 10/10 Hz checkpoints "
        f"(default: {','.join(FREQUENCY_CHECKPOINTS.values())}; train the first and last "
        "with `hydranext train --out DIR --ctrl-hz C --dp-hz D`)",
    )
    ab.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate the study's variants into ``--out/STUDY``."""
    pin_threads()
    from hydranext.evaluate import evaluate, format_table
    from hydranext.studies import frequency_study
    from sim.scenarios import resolve_scenarios
    from sim.seeds import parse_seeds, split_seeds

    if args.episodes < 1 or args.workers < 1:
        return user_error("--episodes and --workers must be at least 1")
    try:
        scenarios = resolve_scenarios(args.scenarios)
        seeds = parse_seeds(args.seeds) if args.seeds else split_seeds(args.split)
    except ValueError as exc:
        return user_error(str(exc))
    policies = ABLATIONS[args.study]
    if args.study == "frequency":
        try:
            policies, notes = frequency_study(args.checkpoints)
        except ValueError as exc:
            return user_error(f"hydranext ablate frequency: {exc}")
        for note in notes:
            print(f"hydranext ablate frequency: note: {note}", file=sys.stderr)
    elif args.checkpoints is not None:
        return user_error("--checkpoints applies to the frequency study only")
    out = f"{args.out}/{args.study}"
    results = evaluate(policies, scenarios, seeds, args.episodes, out, workers=args.workers)
    print(f"ablation {args.study!r}: {', '.join(policies)}")
    print(format_table(results))
    print(f"results written to {out}/results.json and {out}/report.md")
    return 0
