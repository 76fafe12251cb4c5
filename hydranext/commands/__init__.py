"""The ``hydranext`` commands, one module each: ``register`` adds its parser, ``run`` runs it.

Each module imports what its command needs inside ``run``, so that ``hydranext --help`` and
argument errors answer without loading torch.
"""

from __future__ import annotations

from hydranext.commands import (
    ablate,
    bench,
    calibrate,
    collect,
    data_stats,
    demo,
    evaluate,
    figures,
    heads,
    info,
    openloop,
    survey,
    train,
)

COMMANDS = (
    bench,
    evaluate,
    collect,
    data_stats,
    calibrate,
    train,
    info,
    heads,
    openloop,
    ablate,
    demo,
    figures,
    survey,
)
"""In the order ``hydranext --help`` lists them."""
