"""``hydranext``: benchmarks, evaluation, data collection and training from one command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

DEFAULT_COMPARISON = "expert,traj+pid,traj+ctrl,dp-traj,mpc-projection,hydranext"
"""What ``hydranext eval`` compares without ``--policy``."""

ABLATIONS: dict[str, list[str]] = {
    "tau": [f"hydranext@tau={tau}" for tau in (1, 2, 3, 4)],
    "proposals": [f"hydranext@n={n}" for n in (5, 10, 20)],
    "sampler": [
        "hydranext@sampler=ddpm,steps=100",
        "hydranext@sampler=ddim,steps=20",
        "hydranext@sampler=ddim,steps=10",
    ],
    "matching": ["hydranext@matching=trajectory", "hydranext@matching=release"],
    "policy": ["hydranext@proposals=dp", "hydranext@proposals=ctrl"],
    "branches": ["traj+pid", "ctrl", "dp-rand", "dp-traj", "traj+ctrl", "hydranext"],
}
"""The studies of ``hydranext ablate``: the policy variants each one compares."""


def _pin_threads() -> None:
    import torch

    torch.set_num_threads(1)


def _bench(args: argparse.Namespace) -> int:
    _pin_threads()
    if args.target == "trackers":
        from bench import trackers

        names = args.trackers.split(",") if args.trackers else None
        trackers.main(args.json, names, args.repeats)
        return 0
    if args.target == "sim":
        from bench import sim

        policies = args.policies.split(",") if args.policies else ["idm", "expert"]
        sim.main(args.json, policies, args.repeats)
        return 0
    if args.target == "planner":
        from bench import planner

        planner.main(args.json, args.repeats)
        return 0
    raise AssertionError(f"unhandled bench target {args.target!r}")  # argparse restricts it


def _eval(args: argparse.Namespace) -> int:
    _pin_threads()
    from planner.registry import POLICY_NAMES, parse_policy_name
    from sim.evaluate import evaluate, format_table
    from sim.scenarios import resolve_scenarios
    from sim.seeds import EVAL_SEEDS, parse_seeds

    if args.policy is None:
        args.policy = ",".join(POLICY_NAMES) if args.full else DEFAULT_COMPARISON
    policies = [p.strip() for p in args.policy.split(",") if p.strip()]
    if not policies:
        print(
            f"empty policy selection {args.policy!r}; choose from {', '.join(POLICY_NAMES)}",
            file=sys.stderr,
        )
        return 2
    duplicated = sorted({p for p in policies if policies.count(p) > 1})
    if duplicated:
        print(f"duplicated policy {duplicated[0]!r} in {args.policy!r}", file=sys.stderr)
        return 2
    for name in policies:
        try:
            parse_policy_name(name)
        except ValueError as exc:
            print(str(exc), file=sys.stderr)
            return 2
    try:
        scenarios = resolve_scenarios(args.scenarios)
        seeds = parse_seeds(args.seeds) if args.seeds else list(EVAL_SEEDS)
    except ValueError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    if args.episodes is not None and args.episodes < 1:
        print(f"--episodes must be at least 1, got {args.episodes}", file=sys.stderr)
        return 2
    if args.workers < 1:
        print(f"--workers must be at least 1, got {args.workers}", file=sys.stderr)
        return 2
    if args.video < 0:
        print(f"--video must be at least 0, got {args.video}", file=sys.stderr)
        return 2
    if args.checkpoint:
        import os

        from learned.policies import CHECKPOINT_ENV

        os.environ[CHECKPOINT_ENV] = str(Path(args.checkpoint).resolve())  # workers inherit it
    results = evaluate(
        policies,
        scenarios,
        seeds,
        args.episodes,
        args.out,
        workers=args.workers,
        executor=args.executor,
        videos=args.video,
    )
    print(format_table(results))
    if args.out:
        print(f"results written to {args.out}/results.json and {args.out}/report.md")
    return 0


def _collect(args: argparse.Namespace) -> int:
    _pin_threads()
    from learned.collect import CollectConfig, collect
    from learned.recorder import PerturbationConfig
    from sim.scenarios import resolve_scenarios
    from sim.seeds import parse_seeds, seed_split

    try:
        scenarios = tuple(resolve_scenarios(args.scenarios))
        seeds = tuple(parse_seeds(args.seeds))
        evaluation = [s for s in seeds if seed_split(s) == "eval"]
        if evaluation and not args.allow_eval_seeds:
            raise ValueError(
                f"seeds {evaluation[:3]}... lie in the evaluation range; pass "
                "--allow-eval-seeds to collect held-out data for open-loop reports"
            )
        config = CollectConfig(
            scenarios=scenarios,
            seeds=seeds,
            sample_every=args.sample_every,
            shard_episodes=args.shard_episodes,
            perturbation=PerturbationConfig.none() if args.no_perturb else PerturbationConfig(),
        )
        manifest = collect(config, args.out, workers=args.workers)
    except ValueError as exc:
        print(f"hydranext collect: {exc}", file=sys.stderr)
        return 2
    episodes = [e for shard in manifest["shards"] for e in shard["episodes"]]
    ok = sum(1 for e in episodes if e.get("success"))
    print(
        f"collected {manifest['samples']} samples from {len(episodes)} episodes "
        f"({ok} expert successes) into {args.out}; content hash {manifest['content_hash'][:12]}"
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from learned.train import TrainConfig, train

    try:
        config = TrainConfig(
            steps=args.steps,
            batch_size=args.batch_size,
            traj_batch_size=min(args.traj_batch_size, args.batch_size),
            lr=args.lr,
            vocab_size=args.vocab_size,
            d_model=args.d_model,
            seed=args.seed,
            threads=args.threads,
            log_every=min(25, args.steps),
            eval_every=min(250, args.steps),
            checkpoint_every=min(250, args.steps),
        )
        out = train(args.data, args.out, config)
    except ValueError as exc:
        print(f"hydranext train: {exc}", file=sys.stderr)
        return 2
    print(f"checkpoint written to {out}")
    return 0


def _openloop(args: argparse.Namespace) -> int:
    _pin_threads()
    import json

    from learned.collect import load_collection
    from learned.openloop import format_report, openloop_report
    from learned.policies import checkpoint_path
    from learned.train import load_model

    try:
        model, record = load_model(checkpoint_path(args.checkpoint))
        arrays, _ = load_collection(args.data)
    except ValueError as exc:
        print(f"hydranext openloop: {exc}", file=sys.stderr)
        return 2
    report = openloop_report(model, arrays)
    print(format_report(report))
    if args.json:
        from sim.files import atomic_write_text

        atomic_write_text(Path(args.json), json.dumps(report, indent=2) + "\n")
    return 0


DEMO_POLICIES = "expert,traj+pid,ctrl,dp-rand,hydranext"


def _ablate(args: argparse.Namespace) -> int:
    _pin_threads()
    from sim.evaluate import evaluate, format_table
    from sim.scenarios import resolve_scenarios
    from sim.seeds import EVAL_SEEDS, parse_seeds

    if args.episodes < 1 or args.workers < 1:
        print("--episodes and --workers must be at least 1", file=sys.stderr)
        return 2
    try:
        scenarios = resolve_scenarios(args.scenarios)
        seeds = parse_seeds(args.seeds) if args.seeds else list(EVAL_SEEDS)
    except ValueError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    out = f"{args.out}/{args.study}"
    results = evaluate(
        ABLATIONS[args.study], scenarios, seeds, args.episodes, out, workers=args.workers
    )
    print(f"ablation {args.study!r}: {', '.join(ABLATIONS[args.study])}")
    print(format_table(results))
    print(f"results written to {out}/results.json and {out}/report.md")
    return 0


def _demo(args: argparse.Namespace) -> int:
    _pin_threads()
    from learned.policies import checkpoint_path
    from sim.evaluate import evaluate, format_table
    from sim.scenarios import resolve_scenarios
    from sim.seeds import EVAL_SEEDS

    checkpoint = checkpoint_path()
    if not (checkpoint / "config.json").exists():
        print(f"hydranext demo: no checkpoint at {checkpoint}", file=sys.stderr)
        return 2
    print(
        f"hydranext demo: the shipped checkpoint ({checkpoint.name}) and the expert in closed "
        f"loop, one evaluation episode per scenario, {args.workers} workers"
    )
    results = evaluate(
        DEMO_POLICIES.split(","),
        resolve_scenarios("all"),
        list(EVAL_SEEDS),
        1,
        args.out,
        workers=args.workers,
    )
    print(format_table(results))
    print(f"results written to {args.out}/results.json and {args.out}/report.md")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``hydranext`` command."""
    parser = argparse.ArgumentParser(prog="hydranext", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="benchmarks that print JSON and a table")
    bench.add_argument("target", choices=["trackers", "planner", "sim"])
    bench.add_argument("--json", metavar="PATH", help="also write the JSON results here")
    bench.add_argument("--trackers", help="comma-separated subset (trackers benchmark)")
    bench.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs per reference (trackers) or episodes per scenario (sim)",
    )
    bench.add_argument("--policies", help="comma-separated policies (sim benchmark)")
    bench.set_defaults(func=_bench)

    ev = sub.add_parser("eval", help="closed-loop evaluation in highway-env")
    ev.add_argument(
        "--policy",
        default=None,
        help=f"comma-separated policy names (default: {DEFAULT_COMPARISON})",
    )
    ev.add_argument(
        "--full",
        action="store_true",
        help="the full table: every named policy, 10 episodes per scenario (>= 20 per group)",
    )
    ev.add_argument("--scenarios", default="all", help="'all', a group, an id, or a comma list")
    ev.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per scenario (the first K of --seeds; default 2 without --seeds)",
    )
    ev.add_argument(
        "--seeds", default=None, help="'A-B' (inclusive) or 'A,B,C'; default: the evaluation range"
    )
    ev.add_argument("--workers", type=int, default=1, help="parallel episodes")
    ev.add_argument("--executor", choices=["local", "ray"], default="local")
    ev.add_argument("--out", default="runs/eval", help="output directory (default: %(default)s)")
    ev.add_argument(
        "--video",
        type=int,
        default=0,
        metavar="N",
        help="save videos of the first N episodes per policy and scenario",
    )
    ev.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint of the learned policies (default: $HYDRANEXT_CHECKPOINT or the shipped)",
    )
    ev.set_defaults(func=_eval)

    col = sub.add_parser("collect", help="record expert demonstrations (sharded, resumable)")
    col.add_argument("--out", default="data/train", help="collection directory (%(default)s)")
    col.add_argument("--scenarios", default="all", help="'all', a group, an id, or a comma list")
    col.add_argument("--seeds", default="0-29", help="'A-B' or 'A,B,C' (default: %(default)s)")
    col.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    col.add_argument("--sample-every", type=int, default=1, help="keep every n-th step")
    col.add_argument("--shard-episodes", type=int, default=8, help="episodes per shard")
    col.add_argument("--no-perturb", action="store_true", help="record without perturbations")
    col.add_argument(
        "--allow-eval-seeds",
        action="store_true",
        help="allow evaluation-range seeds (held-out data for open-loop reports only)",
    )
    col.set_defaults(func=_collect)

    tr = sub.add_parser("train", help="train pi_traj, pi_ctrl and pi_dp on a collection")
    tr.add_argument("--data", default="data/train", help="collection directory (%(default)s)")
    tr.add_argument(
        "--out", default="checkpoints/hydranext", help="checkpoint directory (%(default)s)"
    )
    tr.add_argument("--steps", type=int, default=5000, help="optimiser steps (%(default)s)")
    tr.add_argument("--batch-size", type=int, default=128)
    tr.add_argument("--traj-batch-size", type=int, default=32, help="samples per step for pi_traj")
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--vocab-size", type=int, default=1024)
    tr.add_argument("--d-model", type=int, default=64)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=1, help="torch threads (%(default)s)")
    tr.set_defaults(func=_train)

    ol = sub.add_parser("openloop", help="open-loop report of a checkpoint on held-out samples")
    ol.add_argument("--checkpoint", default=None, help="checkpoint directory (default: shipped)")
    ol.add_argument("--data", default="data/eval", help="held-out collection (%(default)s)")
    ol.add_argument("--json", metavar="PATH", help="also write the JSON report here")
    ol.set_defaults(func=_openloop)

    ab = sub.add_parser("ablate", help="the paper's ablations on the suite")
    ab.add_argument("study", choices=sorted(ABLATIONS), help="which comparison")
    ab.add_argument("--scenarios", default="all", help="'all', a group, an id, or a comma list")
    ab.add_argument("--episodes", type=int, default=5, help="episodes per scenario (%(default)s)")
    ab.add_argument("--seeds", default=None, help="default: the evaluation range")
    ab.add_argument("--workers", type=int, default=2)
    ab.add_argument("--out", default="runs/ablate", help="output directory (%(default)s)")
    ab.set_defaults(func=_ablate)

    demo = sub.add_parser("demo", help="the main job on the shipped defaults")
    demo.add_argument("--workers", type=int, default=2, help="parallel episodes (%(default)s)")
    demo.add_argument("--out", default="runs/demo", help="output directory (%(default)s)")
    demo.set_defaults(func=_demo)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``hydranext`` command line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "eval" and args.episodes is None and args.seeds is None:
        args.episodes = 10 if args.full else 2
    if getattr(args, "repeats", 1) < 1:
        print(f"--repeats must be at least 1, got {args.repeats}", file=sys.stderr)
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
