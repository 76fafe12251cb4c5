"""``hydranext data-stats``: a collection's samples per group, scenario and situation."""

from __future__ import annotations

import argparse
import json

from hydranext.commands.common import user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``data-stats`` parser."""
    stats = sub.add_parser(
        "data-stats",
        help="count a collection's samples per ability group, scenario and junction situation",
    )
    stats.add_argument("--data", default="data/train", help="collection directory(s), comma list")
    stats.add_argument("--json", default=None, help="also write the counts to this JSON file")
    stats.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print (and write) the counts."""
    from hydranext.data_stats import format_counts, sample_counts
    from learned.collection import load_collections
    from sim.files import atomic_write_text

    try:
        arrays, _ = load_collections(args.data)
    except ValueError as exc:
        return user_error(f"hydranext data-stats: {exc}")
    counts = sample_counts(arrays)
    print(format_counts(counts))
    if args.json:
        atomic_write_text(args.json, json.dumps(counts, indent=2, sort_keys=True) + "\n")
    return 0
