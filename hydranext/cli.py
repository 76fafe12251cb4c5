"""``hydranext``: benchmarks, evaluation, data collection and training from one command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

PENDING = {
    "eval": "closed-loop evaluation in highway-env (the harness issue)",
    "collect": "expert data collection (the learned-decoders issue)",
    "train": "training of the learned decoders (the learned-decoders issue)",
    "ablate": "the paper's ablations (the planner issue)",
}


def _pin_threads() -> None:
    import torch

    torch.set_num_threads(1)


def _not_yet(name: str) -> int:
    print(
        f"hydranext {name}: not yet available: {PENDING.get(name, name)} has not landed.",
        file=sys.stderr,
    )
    return 2


def _bench(args: argparse.Namespace) -> int:
    _pin_threads()
    if args.target == "trackers":
        from bench import trackers

        names = args.trackers.split(",") if args.trackers else None
        trackers.main(args.json, names, args.repeats)
        return 0
    return _not_yet(f"bench {args.target}")


def _demo(args: argparse.Namespace) -> int:
    _pin_threads()
    from bench import trackers

    print("hydranext demo: closed-loop tracker benchmark on the bicycle (shipped defaults)")
    trackers.main(args.json, None, 1)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``hydranext`` command."""
    parser = argparse.ArgumentParser(prog="hydranext", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="benchmarks that print JSON and a table")
    bench.add_argument("target", choices=["trackers", "planner", "sim"])
    bench.add_argument("--json", metavar="PATH", help="also write the JSON results here")
    bench.add_argument("--trackers", help="comma-separated subset (trackers benchmark)")
    bench.add_argument("--repeats", type=int, default=3, help="runs per reference")
    bench.set_defaults(func=_bench)

    demo = sub.add_parser("demo", help="the main job on the shipped defaults")
    demo.add_argument("--json", metavar="PATH", help="also write the JSON results here")
    demo.set_defaults(func=_demo)

    for name, text in PENDING.items():
        pending = sub.add_parser(name, help=f"{text} (not yet available)")
        pending.set_defaults(func=lambda args, name=name: _not_yet(name), pending=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hydranext`` command line."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra and not getattr(args, "pending", False):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "repeats", 1) < 1:
        print(f"--repeats must be at least 1, got {args.repeats}", file=sys.stderr)
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
