"""The comparisons the command line runs: default policy lists and the paper's ablations."""

from __future__ import annotations

import json
from pathlib import Path

DEFAULT_COMPARISON = "expert,traj+pid,traj+ctrl,dp-traj,mpc-projection,hydranext"
"""What ``hydranext eval`` compares without ``--policy``."""

DEFAULT_BATCH = 16
"""Episodes a worker of ``hydranext eval`` steps in lock-step unless ``--batch`` says.

Chosen by ``hydranext bench throughput --batch 16`` (docs/results.md, "Evaluation
throughput"): 1.37x the single path's env-steps per second for ``hydranext`` with both workers
busy. Rule-based episodes are bit-identical either way; learned ones agree to float rounding
(DS within 3e-7 in that run), so ``--batch 1`` is the path that reproduces a single episode.
"""

DEFAULT_REFERENCE = "traj+pid"
"""The policy the paired tables compare with (Hydra-MDP's way of driving)."""

FULL_TABLE_EXTRA = ("hydranext@tracker=pid,guard=off", "hydranext@paper")
"""Rows of ``eval --full`` beyond the named policies: the paper's candidate set (PID(T), no
guard), and the paper's inference settings (:data:`planner.registry.PRESETS`)."""

DEMO_POLICIES = ("expert", "traj+pid", "ctrl", "dp-rand", "hydranext")
"""What ``hydranext demo`` drives: the expert, each learned branch alone, the full planner."""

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


def train_command(path: str, ctrl_hz: int, dp_hz: int) -> str:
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
        create = train_command(path, ctrl_hz, dp_hz)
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
