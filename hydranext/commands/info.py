"""``hydranext info``: what a checkpoint is, printed from the checkpoint itself."""

from __future__ import annotations

import argparse
import json

from hydranext.commands.common import pin_threads, user_error


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``info`` parser."""
    info = sub.add_parser(
        "info",
        help="a checkpoint's size, parameter count, data hash, calibration and recipe",
    )
    info.add_argument(
        "--checkpoint", default=None, help="checkpoint directory (default: the shipped one)"
    )
    info.add_argument("--json", action="store_true", help="print the facts as JSON")
    info.set_defaults(func=run)


def checkpoint_facts(directory) -> dict:
    """Return the facts ``hydranext info`` prints, read from the checkpoint at ``directory``.

    The parameter count is counted on the loaded model (the config's ``parameters`` is what
    training counted, and the two are compared).

    Raises
    ------
    ValueError
        If there is no valid checkpoint there.
    """
    from learned.checkpoint import WEIGHTS_NAME, checkpoint_path, load_model

    root = checkpoint_path(directory)
    model, record = load_model(root)
    size = sum(p.stat().st_size for p in root.iterdir() if p.is_file())
    model_cfg = record["model"]
    return {
        "checkpoint": str(root),
        "size_bytes": size,
        "weights_bytes": (root / WEIGHTS_NAME).stat().st_size,
        "weights_sha256": record["weights_sha256"],
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "parameters_recorded": record.get("parameters"),
        "vocabulary": int(record["vocab_size"]),
        "metric_heads": list(model_cfg["traj"].get("metrics", [])),
        "rates_hz": {
            "pi_ctrl": model_cfg.get("ctrl", {}).get("frequency_hz", 2),
            "pi_dp": model_cfg.get("dp", {}).get("frequency_hz", 10),
        },
        "data_content_hash": record["data"]["content_hash"],
        "data_samples": record["data"]["samples"],
        "data_seeds": record["data"].get("seeds"),
        "brake_threshold": model_cfg["ctrl"]["brake_threshold"],
        "score_weights": model_cfg["traj"]["score"],
        "input_ranges": bool(model.encoder.normalizer.range_fitted),
        "train": record.get("train", {}),
    }


def run(args: argparse.Namespace) -> int:
    """Print the checkpoint's facts."""
    pin_threads()
    try:
        facts = checkpoint_facts(args.checkpoint)
    except ValueError as exc:
        return user_error(f"hydranext info: {exc}")
    if args.json:
        print(json.dumps(facts, indent=2, sort_keys=True))
        return 0
    train = facts["train"]
    lines = [
        f"checkpoint        {facts['checkpoint']}",
        f"size              {facts['size_bytes'] / 1e6:.2f} MB "
        f"(weights {facts['weights_bytes'] / 1e6:.2f} MB, SHA-256 {facts['weights_sha256'][:12]})",
        f"parameters        {facts['parameters']:,}".replace(",", " "),
        f"vocabulary        {facts['vocabulary']} anchors; metric heads "
        f"{', '.join(facts['metric_heads'])}",
        f"rates             pi_ctrl {facts['rates_hz']['pi_ctrl']} Hz, "
        f"pi_dp {facts['rates_hz']['pi_dp']} Hz",
        f"data              {facts['data_samples']} samples, seeds {facts['data_seeds']}, "
        f"content hash {facts['data_content_hash'][:12]}",
        f"brake threshold   {facts['brake_threshold']} (calibrated)",
        f"score weights     {facts['score_weights']}",
        "input ranges      "
        + (
            "kept (report.md lists inputs outside them)"
            if facts["input_ranges"]
            else "not kept (trained before the normaliser kept them)"
        ),
        f"recipe            {train.get('steps')} steps, batch {train.get('batch_size')}, "
        f"lr {train.get('lr')}, seed {train.get('seed')}",
    ]
    print("\n".join(lines))
    return 0
