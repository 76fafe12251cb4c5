"""What the command modules share."""

from __future__ import annotations

import sys


def pin_threads() -> None:
    """Use one torch thread (episodes run one per core)."""
    import torch

    torch.set_num_threads(1)


def user_error(message: str) -> int:
    """Print ``message`` on stderr and return the exit status of a user error (2)."""
    print(message, file=sys.stderr)
    return 2
