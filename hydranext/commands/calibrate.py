"""``hydranext calibrate``: redo a checkpoint's calibration (:func:`learned.train.recalibrate`)."""

from __future__ import annotations

import argparse

from hydranext.commands.common import user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``calibrate`` parser."""
    cal = sub.add_parser(
        "calibrate",
        help="redo a checkpoint's brake-threshold and score-weight calibration on its "
        "validation episodes",
    )
    cal.add_argument(
        "--checkpoint", default="checkpoints/hydranext", help="checkpoint (%(default)s)"
    )
    cal.add_argument(
        "--data", default="data/train", help="its collection(s), comma list (%(default)s)"
    )
    cal.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Recalibrate the checkpoint in place."""
    from learned.train import recalibrate

    try:
        recalibrate(args.checkpoint, args.data)
    except (ValueError, FileNotFoundError) as exc:
        return user_error(f"hydranext calibrate: {exc}")
    return 0
