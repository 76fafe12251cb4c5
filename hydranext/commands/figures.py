"""``hydranext figures``: the README pictures (:mod:`bench.figures`)."""

from __future__ import annotations

import argparse

from hydranext.commands.common import user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``figures`` parser."""
    fig = sub.add_parser("figures", help="the README pictures (refinement, architecture)")
    fig.add_argument("--out", default="docs/figures", help="output directory (%(default)s)")
    fig.add_argument("--seed", type=int, default=100_000, help="evaluation seed (%(default)s)")
    fig.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Draw the figures into ``--out``."""
    from bench import figures

    if args.seed < 0:
        return user_error(f"--seed must be a non-negative integer, got {args.seed}")
    figures.main(args.out, args.seed)
    return 0
