"""Checkpoints: safetensors weights plus a JSON config, checked on load.

A checkpoint is a directory::

    config.json          format and code version, model configs, vocabulary size, training
                         config, data manifest hash, weights file SHA-256, tensor inventory
    model.safetensors    every tensor of the model (weights, normaliser buffers, vocabulary)

Loading verifies the format version, the weights' SHA-256 (a truncated or modified file is
caught before it is parsed), and that the tensors present are exactly those the config's
model expects, with the same shapes; every failure names the file and the mismatch.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}-")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(directory: str | os.PathLike, state: dict[str, torch.Tensor], config: dict):
    """Write ``state`` and ``config`` as a checkpoint directory (atomically per file).

    Parameters
    ----------
    directory : path
        Created if needed; existing files are replaced.
    state : dict of str to Tensor
        The tensors (a ``state_dict``); made contiguous and moved to the CPU.
    config : dict
        JSON-serialisable description of the model and its provenance.

    Returns
    -------
    pathlib.Path
        The checkpoint directory.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    weights = out / WEIGHTS_NAME
    _atomic(weights, lambda tmp: save_file(tensors, tmp, metadata={"format": "pt"}))
    record = dict(config)
    record["format_version"] = FORMAT_VERSION
    record["weights_sha256"] = _sha256(weights)
    record["tensors"] = {k: list(v.shape) for k, v in sorted(tensors.items())}
    text = json.dumps(record, indent=2, sort_keys=True) + "\n"

    def write(tmp: str) -> None:
        with open(tmp, "w") as handle:
            handle.write(text)

    _atomic(out / CONFIG_NAME, write)
    return out


def read_config(directory: str | os.PathLike) -> dict:
    """Read and check a checkpoint's ``config.json``.

    Raises
    ------
    ValueError
        If the directory or config is missing, unparsable or of another format version.
    """
    root = Path(directory)
    path = root / CONFIG_NAME
    if not path.exists():
        raise ValueError(
            f"{root}: not a checkpoint (no {CONFIG_NAME}); train one with `hydranext train`"
        )
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: corrupt checkpoint config ({exc})") from exc
    if config.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format {config.get('format_version')!r}, this code reads "
            f"{FORMAT_VERSION}"
        )
    return config


def load_checkpoint(directory: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """Load a checkpoint's tensors and config after verifying them.

    Returns
    -------
    state : dict of str to Tensor
    config : dict

    Raises
    ------
    ValueError
        On a missing file, a SHA-256 mismatch (corrupt or modified weights) or tensors that
        differ from the inventory in the config.
    """
    root = Path(directory)
    config = read_config(root)
    weights = root / WEIGHTS_NAME
    if not weights.exists():
        raise ValueError(f"{weights}: missing checkpoint weights")
    digest = _sha256(weights)
    if digest != config.get("weights_sha256"):
        raise ValueError(
            f"{weights}: SHA-256 {digest[:12]}... does not match the config's "
            f"{str(config.get('weights_sha256'))[:12]}... (corrupt or modified weights)"
        )
    state = load_file(str(weights))
    expected = config.get("tensors", {})
    shapes = {k: list(v.shape) for k, v in state.items()}
    if shapes != expected:
        missing = sorted(set(expected) - set(shapes))
        extra = sorted(set(shapes) - set(expected))
        changed = sorted(k for k in set(shapes) & set(expected) if shapes[k] != expected[k])
        raise ValueError(
            f"{weights}: tensors differ from {CONFIG_NAME} (missing {missing[:5]}, "
            f"unexpected {extra[:5]}, reshaped {changed[:5]})"
        )
    return state, config


def check_state_matches(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Raise ``ValueError`` naming ``where`` unless ``state`` fits ``model`` exactly."""
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in state.items()}
    if own != theirs:
        missing = sorted(set(own) - set(theirs))
        extra = sorted(set(theirs) - set(own))
        changed = sorted(k for k in set(own) & set(theirs) if own[k] != theirs[k])
        raise ValueError(
            f"{where}: checkpoint does not fit the model its config describes (missing "
            f"{missing[:5]}, unexpected {extra[:5]}, reshaped {changed[:5]})"
        )
