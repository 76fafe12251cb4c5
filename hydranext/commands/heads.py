"""``hydranext heads``: trace pi_traj along one episode (:mod:`hydranext.head_trace`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hydranext.commands.common import pin_threads, user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``heads`` parser."""
    hd = sub.add_parser(
        "heads",
        help="trace pi_traj along one episode: the imitation head's anchor against the selected",
    )
    hd.add_argument("--policy", default="traj+pid", help="a learned policy (%(default)s)")
    hd.add_argument("--scenario", required=True, help="one scenario id (namespace optional)")
    hd.add_argument("--seed", type=int, default=100000, help="episode seed (%(default)s)")
    hd.add_argument("--every", type=int, default=1, help="print every k-th step (%(default)s)")
    hd.add_argument("--json", metavar="PATH", help="also write the whole trace here")
    hd.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Drive the episode, print the trace (and write it as JSON)."""
    pin_threads()
    from hydranext.head_trace import format_trace, head_trace, trace_json
    from sim.files import atomic_write_text
    from sim.scenarios import resolve_scenarios

    try:
        if args.every < 1:
            raise ValueError(f"--every must be at least 1, got {args.every}")
        scenarios = resolve_scenarios(args.scenario)
        if len(scenarios) != 1:
            raise ValueError(f"--scenario must name one scenario, got {args.scenario!r}")
        steps = head_trace(args.policy, scenarios[0], args.seed)
    except ValueError as exc:
        return user_error(f"hydranext heads: {exc}")
    print(format_trace(steps, args.every))
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(trace_json(steps), indent=2) + "\n")
    return 0
