"""``hydranext collect``: record expert demonstrations (:mod:`hydranext.collect`)."""

from __future__ import annotations

import argparse

from hydranext.commands.common import pin_threads, user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``collect`` parser."""
    col = sub.add_parser("collect", help="record expert demonstrations (sharded, resumable)")
    col.add_argument("--out", default="data/train", help="collection directory (%(default)s)")
    col.add_argument(
        "--scenarios",
        default="all",
        help="'all', a group, an id, 'stock', a highway-env id (highway-v0), or a comma list",
    )
    col.add_argument("--seeds", default="0-29", help="'A-B' or 'A,B,C' (default: %(default)s)")
    col.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    col.add_argument("--sample-every", type=int, default=1, help="keep every n-th step")
    col.add_argument("--shard-episodes", type=int, default=8, help="episodes per shard")
    col.add_argument("--no-perturb", action="store_true", help="record without perturbations")
    col.add_argument(
        "--no-randomise-stock",
        action="store_true",
        help="drive highway-env's own environments in their default configuration (by default "
        "each episode draws lanes and traffic from its seed: sim.scenarios.stock_random)",
    )
    col.add_argument(
        "--allow-eval-seeds",
        action="store_true",
        help="allow validation, evaluation and test seeds (held-out data for open-loop reports "
        "only; recorded in the manifest)",
    )
    col.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Collect (or finish collecting) into ``--out``."""
    pin_threads()
    from hydranext.collect import CollectConfig, collect
    from hydranext.recorder import PerturbationConfig
    from sim.scenarios import resolve_scenarios
    from sim.seeds import parse_seeds

    try:
        scenarios = tuple(resolve_scenarios(args.scenarios))
        seeds = tuple(parse_seeds(args.seeds))
        config = CollectConfig(
            scenarios=scenarios,
            seeds=seeds,
            sample_every=args.sample_every,
            shard_episodes=args.shard_episodes,
            perturbation=PerturbationConfig.none() if args.no_perturb else PerturbationConfig(),
            allow_held_out=args.allow_eval_seeds,
            randomise_stock=not args.no_randomise_stock,
        )
        manifest = collect(config, args.out, workers=args.workers)
    except ValueError as exc:
        return user_error(f"hydranext collect: {exc}")
    episodes = [e for shard in manifest["shards"] for e in shard["episodes"]]
    ok = sum(1 for e in episodes if e.get("success"))
    print(
        f"collected {manifest['samples']} samples from {len(episodes)} episodes "
        f"({ok} expert successes) into {args.out}; content hash {manifest['content_hash'][:12]}"
    )
    return 0
