"""``hydranext survey``: the traffic on its own and the baseline outcomes (hydranext.survey)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hydranext.commands.common import user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``survey`` parser."""
    sv = sub.add_parser("survey", help="survey the suite: traffic-only collisions, or outcomes")
    sv.add_argument("what", choices=("traffic", "outcomes"))
    sv.add_argument(
        "--scenarios", default="give_way,traffic_signs", help="groups or ids (%(default)s)"
    )
    sv.add_argument("--seeds", default="100000-100009", help="'A-B' or 'A,B,C' (%(default)s)")
    sv.add_argument("--policies", default="idm,constant", help="outcomes: idm and/or constant")
    sv.add_argument("--json", metavar="PATH", help="traffic: also write the counts here")
    sv.add_argument(
        "--env-config",
        default=None,
        metavar="KEY=VALUE[,KEY=VALUE]",
        help="traffic: environment config keys, values as JSON (e.g. "
        "other_vehicles_type='\"sim.scenarios.yielding.IntersectionJunctionVehicle\"')",
    )
    sv.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the survey and print its table."""
    from hydranext.envconfig import parse_env_config
    from hydranext.survey import POLICIES, format_traffic, survey, traffic_survey
    from sim.files import atomic_write_text
    from sim.scenarios import resolve_scenarios
    from sim.seeds import parse_seeds

    try:
        scenarios = resolve_scenarios(args.scenarios)
        seeds = parse_seeds(args.seeds)
        env_config = parse_env_config(args.env_config)
    except ValueError as exc:
        return user_error(f"hydranext survey: {exc}")
    if args.what == "outcomes":
        names = [name.strip() for name in args.policies.split(",")]
        unknown = [name for name in names if name not in POLICIES]
        if unknown:
            return user_error(f"--policies: unknown {unknown[0]!r}; choose from idm, constant")
        survey(scenarios, seeds, names)
        return 0
    try:
        results = traffic_survey(scenarios, seeds, env_config)
    except ValueError as exc:  # a key the environment does not have
        return user_error(f"hydranext survey: {exc}")
    print(format_traffic(results))
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(results, indent=2) + "\n")
    return 0
