"""``hydranext openloop``: a checkpoint's open-loop report (:mod:`learned.openloop`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hydranext.commands.common import pin_threads, user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``openloop`` parser."""
    ol = sub.add_parser("openloop", help="open-loop report of a checkpoint on held-out samples")
    ol.add_argument("--checkpoint", default=None, help="checkpoint directory (default: shipped)")
    ol.add_argument("--data", default="data/eval", help="held-out collection (%(default)s)")
    ol.add_argument("--json", metavar="PATH", help="also write the JSON report here")
    ol.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the report (and write it as JSON)."""
    pin_threads()
    from learned.checkpoint import checkpoint_path, load_model
    from learned.collection import load_collections
    from learned.openloop import format_report, openloop_report
    from sim.files import atomic_write_text

    try:
        model, _ = load_model(checkpoint_path(args.checkpoint))
        arrays, _ = load_collections(args.data)
    except ValueError as exc:
        return user_error(f"hydranext openloop: {exc}")
    report = openloop_report(model, arrays)
    print(format_report(report))
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(report, indent=2) + "\n")
    return 0
