"""``hydranext``: benchmarks, evaluation, data collection and training from one command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

DEFAULT_COMPARISON = "expert,traj+pid,traj+ctrl,dp-traj,mpc-projection,hydranext"
"""What ``hydranext eval`` compares without ``--policy``."""

FREQUENCY_CHECKPOINTS: dict[tuple[int, int], str] = {
    (2, 2): "checkpoints/freq-2-2",
    (2, 10): "checkpoints/hydranext",
    (10, 10): "checkpoints/freq-10-10",
}
"""Default checkpoint directory per (pi_ctrl Hz, pi_dp Hz) of ``hydranext ablate frequency``
(relative to the working directory; 2/10 is the default recipe, the shipped checkpoint)."""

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
    "frequency": [f"hydranext@ckpt={path}" for path in FREQUENCY_CHECKPOINTS.values()],
}
"""The studies of ``hydranext ablate``: the policy variants each one compares (for
``frequency``, the default checkpoints; ``--checkpoints`` replaces them, see
:func:`frequency_study`)."""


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
    if args.target == "estimation":
        from bench import estimation
        from sim.seeds import VALIDATION_SEEDS, parse_seeds

        try:
            seeds = parse_seeds(args.seeds) if args.seeds else [VALIDATION_SEEDS[0]]
        except ValueError as exc:
            print(f"--seeds: {exc}", file=sys.stderr)
            return 2
        estimation.main(args.json, seeds)
        return 0
    raise AssertionError(f"unhandled bench target {args.target!r}")  # argparse restricts it


def _eval(args: argparse.Namespace) -> int:
    _pin_threads()
    from planner.registry import POLICY_NAMES, parse_policy_name
    from sim.evaluate import evaluate, format_table
    from sim.scenarios import resolve_scenarios
    from sim.seeds import EVAL_SEEDS, parse_seeds

    if args.policy is None:
        args.policy = ",".join(POLICY_NAMES + FULL_TABLE_EXTRA) if args.full else DEFAULT_COMPARISON
    from planner.registry import split_policy_list

    policies = split_policy_list(args.policy)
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
    from sim.faults import parse_fault_settings

    try:
        fault_settings = parse_fault_settings(args.faults, args.ekf)
    except ValueError as exc:
        print(f"--faults/--ekf: {exc}", file=sys.stderr)
        return 2
    if args.checkpoint:
        import os

        from learned.policies import CHECKPOINT_ENV

        os.environ[CHECKPOINT_ENV] = str(Path(args.checkpoint).resolve())  # workers inherit it
    if fault_settings != [None]:
        return _eval_faults(args, policies, scenarios, seeds, fault_settings)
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


def _eval_faults(args: argparse.Namespace, policies, scenarios, seeds, settings) -> int:
    """Run ``hydranext eval`` once per fault setting; print one table each and the summary."""
    from sim.evaluate import evaluate_faults, format_fault_summary, format_table

    summary = evaluate_faults(
        policies,
        scenarios,
        seeds,
        args.episodes,
        args.out,
        settings,
        workers=args.workers,
        executor=args.executor,
        videos=args.video,
    )
    for label, results in summary["faults"]["results"].items():
        print(f"\nfaults: {label}")
        print(format_table(results))
    print("\ndriving score per fault setting (change against no faults in brackets)")
    print(format_fault_summary(summary))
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
            ctrl_hz=args.ctrl_hz,
            dp_hz=args.dp_hz,
            exclude_failed=args.exclude_failed,
            ego_status=args.ego_status,
            progress_reference=args.progress_reference,
            metrics=tuple(m.strip() for m in args.metrics.split(",") if m.strip()),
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

    from learned.collect import load_collections
    from learned.openloop import format_report, openloop_report
    from learned.policies import checkpoint_path
    from learned.train import load_model

    try:
        model, record = load_model(checkpoint_path(args.checkpoint))
        arrays, _ = load_collections(args.data)
    except ValueError as exc:
        print(f"hydranext openloop: {exc}", file=sys.stderr)
        return 2
    report = openloop_report(model, arrays)
    print(format_report(report))
    if args.json:
        from sim.files import atomic_write_text

        atomic_write_text(Path(args.json), json.dumps(report, indent=2) + "\n")
    return 0


def _heads(args: argparse.Namespace) -> int:
    _pin_threads()
    import json

    from learned.head_trace import format_trace, head_trace, trace_json
    from sim.scenarios.registry import resolve_scenarios

    try:
        if args.every < 1:
            raise ValueError(f"--every must be at least 1, got {args.every}")
        scenarios = resolve_scenarios(args.scenario)
        if len(scenarios) != 1:
            raise ValueError(f"--scenario must name one scenario, got {args.scenario!r}")
        steps = head_trace(args.policy, scenarios[0], args.seed)
    except ValueError as exc:
        print(f"hydranext heads: {exc}", file=sys.stderr)
        return 2
    print(format_trace(steps, args.every))
    if args.json:
        from sim.files import atomic_write_text

        atomic_write_text(Path(args.json), json.dumps(trace_json(steps), indent=2) + "\n")
    return 0


DEMO_POLICIES = "expert,traj+pid,ctrl,dp-rand,hydranext"
FULL_TABLE_EXTRA = ("hydranext@tracker=pid,guard=off",)
"""Rows of ``eval --full`` beyond the named policies: the paper's exact PID(T) candidate."""


def _calibrate(args: argparse.Namespace) -> int:
    from learned.train import recalibrate

    try:
        recalibrate(args.checkpoint, args.data)
    except (ValueError, FileNotFoundError) as exc:
        print(f"hydranext calibrate: {exc}", file=sys.stderr)
        return 2
    return 0


def _train_command(path: str, ctrl_hz: int, dp_hz: int) -> str:
    """Return the ``hydranext train`` command that writes a (ctrl_hz, dp_hz) checkpoint."""
    flags = f" --ctrl-hz {ctrl_hz} --dp-hz {dp_hz}" if (ctrl_hz, dp_hz) != (2, 10) else ""
    return f"hydranext train --data data/train --out {path}{flags}"


def frequency_study(checkpoints: str | None = None) -> tuple[list[str], list[str]]:
    """Return the policies of ``hydranext ablate frequency``: one checkpoint per rate pair.

    The paper's ablation of the control decoder's and the diffusion policy's rates (pi_ctrl /
    pi_dp = 2/2, 2/10 and 10/10 Hz; it finds 2/10 best). Each pair needs its own training, so
    the study runs ``hydranext@ckpt=DIR`` on three checkpoint directories, in that order:
    ``--checkpoints DIR_2_2,DIR_2_10,DIR_10_10``, by default :data:`FREQUENCY_CHECKPOINTS`
    (``checkpoints/freq-2-2``, ``checkpoints/hydranext``, ``checkpoints/freq-10-10``). Run
    from the repository root, with the same data and recipe for all three::

        hydranext train --data data/train --out checkpoints/freq-2-2 --ctrl-hz 2 --dp-hz 2
        hydranext train --data data/train --out checkpoints/freq-2-10
        hydranext train --data data/train --out checkpoints/freq-10-10 --ctrl-hz 10 --dp-hz 10
        hydranext ablate frequency \
            --checkpoints checkpoints/freq-2-2,checkpoints/freq-2-10,checkpoints/freq-10-10

    (the default 2/10 slot is the shipped ``checkpoints/hydranext``; a note is printed when
    the three checkpoints were trained on different data or with different recipes, which
    makes the comparison unfair). Each checkpoint's model config must hold the rates of its
    slot (a config without them is 2/10).

    Parameters
    ----------
    checkpoints : str, optional
        Three comma-separated checkpoint directories (the defaults otherwise).

    Returns
    -------
    policies : list of str
        ``hydranext@ckpt=DIR`` for 2/2, 2/10, 10/10.
    notes : list of str
        Differences in data or recipe between the checkpoints (empty when they match).

    Raises
    ------
    ValueError
        For a list that is not three directories, a missing or unreadable checkpoint (the
        message gives the training command that creates it) or a checkpoint trained at other
        rates than its slot's.
    """
    import json

    slots = list(FREQUENCY_CHECKPOINTS)
    if checkpoints is None:
        paths = list(FREQUENCY_CHECKPOINTS.values())
    else:
        paths = [p.strip() for p in checkpoints.split(",")]
        if len(paths) != len(slots) or not all(paths):
            raise ValueError(
                f"--checkpoints needs three directories DIR_2_2,DIR_2_10,DIR_10_10, got "
                f"{checkpoints!r}"
            )
    records = []
    for (ctrl_hz, dp_hz), path in zip(slots, paths, strict=True):
        config = Path(path) / "config.json"
        create = _train_command(path, ctrl_hz, dp_hz)
        if not config.is_file():
            raise ValueError(
                f"no {ctrl_hz}/{dp_hz} Hz checkpoint in {path!r}; create it with `{create}`"
            )
        try:
            record = json.loads(config.read_text())
            model = record["model"]
            found = (
                model.get("ctrl", {}).get("frequency_hz", 2),
                model.get("dp", {}).get("frequency_hz", 10),
            )
        except (OSError, ValueError, KeyError, AttributeError) as exc:
            raise ValueError(f"{config}: unreadable checkpoint config ({exc})") from exc
        if found != (ctrl_hz, dp_hz):
            raise ValueError(
                f"{path!r} holds a {found[0]}/{found[1]} Hz checkpoint, but its slot is "
                f"{ctrl_hz}/{dp_hz} Hz; pass DIR_2_2,DIR_2_10,DIR_10_10 in that order or "
                f"retrain it with `{create}`"
            )
        records.append(record)
    notes = []
    hashes = [str(r.get("data", {}).get("content_hash", ""))[:12] for r in records]
    if len(set(hashes)) > 1:
        notes.append(f"the checkpoints were trained on different data (content hashes {hashes})")
    recipes = []
    for r in records:
        recipe = dict(r.get("train", {}))
        for name in ("ctrl_hz", "dp_hz", "threads"):
            recipe.pop(name, None)
        recipes.append(json.dumps(recipe, sort_keys=True))
    if len(set(recipes)) > 1:
        notes.append("the checkpoints were trained with different recipes (config.json 'train')")
    return [f"hydranext@ckpt={path}" for path in paths], notes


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
    policies = ABLATIONS[args.study]
    if args.study == "frequency":
        try:
            policies, notes = frequency_study(args.checkpoints)
        except ValueError as exc:
            print(f"hydranext ablate frequency: {exc}", file=sys.stderr)
            return 2
        for note in notes:
            print(f"hydranext ablate frequency: note: {note}", file=sys.stderr)
    elif args.checkpoints is not None:
        print("--checkpoints applies to the frequency study only", file=sys.stderr)
        return 2
    out = f"{args.out}/{args.study}"
    results = evaluate(policies, scenarios, seeds, args.episodes, out, workers=args.workers)
    print(f"ablation {args.study!r}: {', '.join(policies)}")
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


def _figures(args: argparse.Namespace) -> int:
    from bench import figures

    figures.main(args.out, args.seed)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``hydranext`` command."""
    parser = argparse.ArgumentParser(prog="hydranext", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="benchmarks that print JSON and a table")
    bench.add_argument("target", choices=["trackers", "planner", "sim", "estimation"])
    bench.add_argument("--json", metavar="PATH", help="also write the JSON results here")
    bench.add_argument("--trackers", help="comma-separated subset (trackers benchmark)")
    bench.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="runs per reference (trackers) or episodes per scenario (sim)",
    )
    bench.add_argument("--policies", help="comma-separated policies (sim benchmark)")
    bench.add_argument(
        "--seeds", help="episode seeds, e.g. 5000-5002 (estimation benchmark; default 5000)"
    )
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
    ev.add_argument(
        "--faults",
        default="none",
        help="comma-separated fault settings, each none|noise|drop|delay|all (or names joined "
        "by '+'): sensor noise, 10%% dropped observations, 100 ms actuation delay; several "
        "settings run one after the other into OUT/SETTING/ with a summary table (default: "
        "%(default)s)",
    )
    ev.add_argument(
        "--ekf",
        choices=["on", "off", "both"],
        default="off",
        help="settings with noise: the policy sees the EKF estimate (on), the raw measurement "
        "(off), or both runs (default: %(default)s)",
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
    cal.set_defaults(func=_calibrate)

    tr = sub.add_parser("train", help="train pi_traj, pi_ctrl and pi_dp on a collection")
    tr.add_argument(
        "--data",
        default="data/train",
        help="collection directory, or a comma list of them trained on as one (%(default)s)",
    )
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
    tr.add_argument(
        "--exclude-failed",
        action="store_true",
        help="train only on episodes the expert completed (validation keeps all)",
    )
    tr.add_argument(
        "--progress-reference",
        choices=("best", "expert"),
        default="best",
        help="progress label against the best safe anchor (NAVSIM) or the expert (the paper)",
    )
    tr.add_argument(
        "--metrics",
        default="no_collision,lane_keeping,progress,speed_limit",
        help="pi_traj's metric heads, comma-separated, in this order (%(default)s)",
    )
    tr.add_argument(
        "--ego-status",
        choices=("status", "all"),
        default="status",
        help="ego features the encoder reads: status (speed, navigation, target, speed limit) "
        "or all (also acceleration, yaw rate, wheel angle) (%(default)s)",
    )
    tr.add_argument(
        "--ctrl-hz",
        type=int,
        choices=(2, 10),
        default=2,
        help="pi_ctrl rate: 2 (4 queries, 0.5 s apart) or 10 (10, 0.1 s apart) (%(default)s)",
    )
    tr.add_argument(
        "--dp-hz",
        type=int,
        choices=(2, 10),
        default=10,
        help="pi_dp rate: 10 (10 steps, 1 s) or 2 (4 steps, 2 s) (%(default)s)",
    )
    tr.set_defaults(func=_train)

    hd = sub.add_parser(
        "heads",
        help="trace pi_traj along one episode: the imitation head's anchor against the selected",
    )
    hd.add_argument("--policy", default="traj+pid", help="a learned policy (%(default)s)")
    hd.add_argument("--scenario", required=True, help="one scenario id (namespace optional)")
    hd.add_argument("--seed", type=int, default=100000, help="episode seed (%(default)s)")
    hd.add_argument("--every", type=int, default=1, help="print every k-th step (%(default)s)")
    hd.add_argument("--json", metavar="PATH", help="also write the whole trace here")
    hd.set_defaults(func=_heads)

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
    ab.add_argument(
        "--checkpoints",
        default=None,
        metavar="DIR_2_2,DIR_2_10,DIR_10_10",
        help="frequency study only: the pi_ctrl/pi_dp 2/2, 2/10 and 10/10 Hz checkpoints "
        f"(default: {','.join(FREQUENCY_CHECKPOINTS.values())}; train the first and last "
        "with `hydranext train --out DIR --ctrl-hz C --dp-hz D`)",
    )
    ab.set_defaults(func=_ablate)

    demo = sub.add_parser("demo", help="the main job on the shipped defaults")
    demo.add_argument("--workers", type=int, default=2, help="parallel episodes (%(default)s)")
    demo.add_argument("--out", default="runs/demo", help="output directory (%(default)s)")
    demo.set_defaults(func=_demo)

    fig = sub.add_parser("figures", help="the README pictures (refinement, architecture)")
    fig.add_argument("--out", default="docs/figures", help="output directory (%(default)s)")
    fig.add_argument("--seed", type=int, default=100_000, help="evaluation seed (%(default)s)")
    fig.set_defaults(func=_figures)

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
