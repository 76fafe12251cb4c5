"""``hydranext``: benchmarks, evaluation, data collection and training from one command.

Each command is a module of :mod:`hydranext.commands` with its parser and its handler side by
side; this module only assembles them.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hydranext.commands import COMMANDS


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``hydranext`` command."""
    parser = argparse.ArgumentParser(prog="hydranext", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hydranext`` command line; return its exit status (2 for a user error)."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
