"""``hydranext train``: train pi_traj, pi_ctrl and pi_dp into a checkpoint (:mod:`learned.train`).

The recipe's defaults are :class:`learned.train.TrainConfig`'s: an option left out keeps the
config's value, so the two cannot disagree.
"""

from __future__ import annotations

import argparse

from hydranext.commands.common import user_error

DEFAULT = argparse.SUPPRESS
"""An option left out does not reach :class:`TrainConfig`, which then keeps its default."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``train`` parser."""
    tr = sub.add_parser(
        "train",
        help="train pi_traj, pi_ctrl and pi_dp on a collection",
        description="Train the three branches; options left out take learned.train.TrainConfig's "
        "defaults (5000 steps, batch 128 with 32 for pi_traj, lr 1e-3, 1024 anchors, width 64, "
        "seed 0, one thread, pi_ctrl 2 Hz, pi_dp 10 Hz, all five metric heads); --recipe "
        "paper starts from the paper's training settings instead (learned.train.RECIPES).",
    )
    tr.add_argument(
        "--recipe",
        choices=("release", "paper"),
        default="release",
        help="the settings options left out take: release (TrainConfig's defaults) or paper "
        "(4096 anchors without stop anchors, three metric heads, progress against the expert, "
        "speed and command as ego status, every loss weight 1, throttle over every step) "
        "(%(default)s)",
    )
    tr.add_argument(
        "--data",
        default="data/train",
        help="collection directory, or a comma list of them trained on as one (%(default)s)",
    )
    tr.add_argument(
        "--out", default="checkpoints/hydranext", help="checkpoint directory (%(default)s)"
    )
    tr.add_argument("--steps", type=int, default=DEFAULT, help="optimiser steps")
    tr.add_argument("--batch-size", type=int, default=DEFAULT)
    tr.add_argument(
        "--traj-batch-size",
        type=int,
        default=DEFAULT,
        help="samples per step for pi_traj (at most --batch-size)",
    )
    tr.add_argument("--lr", type=float, default=DEFAULT)
    tr.add_argument("--vocab-size", type=int, default=DEFAULT)
    tr.add_argument("--d-model", type=int, default=DEFAULT)
    tr.add_argument("--seed", type=int, default=DEFAULT)
    tr.add_argument("--threads", type=int, default=DEFAULT, help="torch threads")
    tr.add_argument(
        "--exclude-failed",
        action="store_true",
        default=DEFAULT,
        help="train only on episodes the expert completed (validation keeps all)",
    )
    tr.add_argument(
        "--no-stop-anchors",
        dest="stop_anchors",
        action="store_false",
        default=DEFAULT,
        help="a vocabulary of k-means clusters only, without the straight stop anchors",
    )
    tr.add_argument(
        "--progress-reference",
        choices=("best", "expert"),
        default=DEFAULT,
        help="progress label against the best safe anchor (NAVSIM, the default) or the expert "
        "(the paper)",
    )
    tr.add_argument(
        "--metrics",
        default=DEFAULT,
        help="pi_traj's metric heads, comma-separated, in this order (default: "
        "no_collision,lane_keeping,progress,speed_limit,right_of_way)",
    )
    tr.add_argument(
        "--ego-status",
        choices=("status", "all", "paper"),
        default=DEFAULT,
        help="ego features the encoder reads: status (speed, navigation, target, speed limit; "
        "the default), all (also acceleration, yaw rate, wheel angle) or paper (speed and "
        "navigation)",
    )
    rates = {
        "--ctrl-hz": "pi_ctrl rate: 2 (4 queries, 0.5 s apart; default) or 10 (10, 0.1 s apart)",
        "--dp-hz": "pi_dp rate: 10 (10 steps, 1 s; the default) or 2 (4 steps, 2 s)",
    }
    for flag, text in rates.items():
        tr.add_argument(flag, type=int, choices=(2, 10), default=DEFAULT, help=text)
    tr.add_argument(
        "--allow-eval-seeds",
        dest="allow_held_out",
        action="store_true",
        default=DEFAULT,
        help="train on a collection holding validation, evaluation or test seeds (for reports "
        "only; recorded in the checkpoint)",
    )
    tr.set_defaults(func=run)


def config_from_args(args: argparse.Namespace):
    """Return the :class:`TrainConfig` of the options given (the config's defaults for the rest).

    The logging, validation and checkpoint periods shrink to ``steps`` for short runs, and
    pi_traj's batch to the batch size.
    """
    from learned.train import TrainConfig

    given = {
        name: value
        for name, value in vars(args).items()
        if name in TrainConfig.__dataclass_fields__
    }
    if "metrics" in given:
        given["metrics"] = tuple(m.strip() for m in given["metrics"].split(",") if m.strip())
    recipe = getattr(args, "recipe", "release")
    base = TrainConfig.from_recipe(recipe, **given)
    steps = base.steps
    return TrainConfig.from_recipe(
        recipe,
        **{
            **given,
            "traj_batch_size": min(base.traj_batch_size, base.batch_size),
            "log_every": min(base.log_every, steps),
            "eval_every": min(base.eval_every, steps),
            "checkpoint_every": min(base.checkpoint_every, steps),
        },
    )


def run(args: argparse.Namespace) -> int:
    """Train into ``--out``."""
    from learned.train import train

    try:
        out = train(args.data, args.out, config_from_args(args))
    except ValueError as exc:
        return user_error(f"hydranext train: {exc}")
    print(f"checkpoint written to {out}")
    return 0
