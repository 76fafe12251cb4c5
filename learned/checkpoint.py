"""Checkpoints: safetensors weights plus a JSON config, checked on load.

A checkpoint is a directory::

    config.json          format and code version, model configs, vocabulary size, training
                         config, data manifest hash, weights file SHA-256, tensor inventory
    model.safetensors    every tensor of the model (weights, normaliser buffers, vocabulary)

Loading verifies the format version, the weights' SHA-256 (a truncated or modified file is
caught before it is parsed), and that the tensors present are exactly those the config's
model expects, with the same shapes; every failure names the file and the mismatch.

:func:`load_model` builds the :class:`~learned.model.HydraModel` a checkpoint describes;
:func:`load_cached_model` does so once per process and file version (the policies of one
evaluation worker share it, and never change it).
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from learned.model import HydraModel, ModelConfig
from learned.normalizer import FeatureNormalizer
from sim.files import atomic_write, atomic_write_text, file_sha256, read_json

FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "hydranext"
"""The shipped checkpoint."""


_SHIPPED: dict[str, Path] = {}
"""Checkpoint directories received by content (a Ray worker), by the path the driver named."""


def checkpoint_path(path: str | os.PathLike | None = None) -> Path:
    """Return where the checkpoint named ``path`` is (the shipped one when ``path`` is None).

    A checkpoint this process received by content (:func:`use_shipped`) is found under the
    name the sender gave it; any other path is returned as it is.
    """
    name = str(DEFAULT_CHECKPOINT if path is None else path)
    return _SHIPPED.get(name, Path(name))


def use_shipped(name: str, directory: str | os.PathLike) -> None:
    """Make :func:`checkpoint_path` resolve ``name`` to ``directory`` in this process.

    Parameters
    ----------
    name : str
        The path the sender knows the checkpoint by.
    directory : path
        Where its content was written here.
    """
    _SHIPPED[str(name)] = Path(directory)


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
    atomic_write(weights, lambda tmp: save_file(tensors, tmp, metadata={"format": "pt"}))
    record = dict(config)
    record["format_version"] = FORMAT_VERSION
    record["weights_sha256"] = file_sha256(weights)
    record["tensors"] = {k: list(v.shape) for k, v in sorted(tensors.items())}
    write_config(out, record)
    return out


def write_config(directory: str | os.PathLike, record: dict) -> Path:
    """Write a checkpoint's ``config.json`` (atomically), leaving its weights as they are.

    Parameters
    ----------
    directory : path
        The checkpoint directory.
    record : dict
        The whole JSON-serialisable config, as :func:`read_config` returns it.

    Returns
    -------
    pathlib.Path
        The config file.
    """
    text = json.dumps(record, indent=2, sort_keys=True) + "\n"
    return atomic_write_text(Path(directory) / CONFIG_NAME, text)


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
    config = read_json(path, "checkpoint config")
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
    digest = file_sha256(weights)
    if digest != config.get("weights_sha256"):
        raise ValueError(
            f"{weights}: SHA-256 {digest[:12]}... does not match the config's "
            f"{str(config.get('weights_sha256'))[:12]}... (corrupt or modified weights)"
        )
    state = load_file(str(weights))
    expected = {k: tuple(v) for k, v in config.get("tensors", {}).items()}
    shapes = {k: tuple(v.shape) for k, v in state.items()}
    if shapes != expected:
        raise ValueError(
            f"{weights}: tensors differ from {CONFIG_NAME} ({_difference(expected, shapes)})"
        )
    return state, config


def check_state_matches(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Raise ``ValueError`` naming ``where`` unless ``state`` fits ``model`` exactly."""
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    theirs = {k: tuple(v.shape) for k, v in state.items()}
    if own != theirs:
        raise ValueError(
            f"{where}: checkpoint does not fit the model its config describes "
            f"({_difference(own, theirs)})"
        )


def _difference(expected: dict[str, tuple], found: dict[str, tuple]) -> str:
    """Describe how the tensor inventory ``found`` differs from ``expected`` (first 5 each)."""
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    changed = sorted(k for k in set(found) & set(expected) if found[k] != expected[k])
    return f"missing {missing[:5]}, unexpected {extra[:5]}, reshaped {changed[:5]}"


def load_model(directory: str | os.PathLike) -> tuple[HydraModel, dict]:
    """Load a checkpoint into a :class:`HydraModel` (in eval mode).

    Returns
    -------
    model : HydraModel
    record : dict
        The checkpoint's config.

    Raises
    ------
    ValueError
        If the checkpoint is corrupt, of another format, or does not fit its own config.
    """
    state, record = load_checkpoint(directory)
    model = HydraModel(ModelConfig.from_json(record["model"]))
    state = _add_missing_ranges(model, state)
    check_state_matches(model, state, str(directory))
    model.load_state_dict(state)
    model.eval()
    return model, record


def _add_missing_ranges(model: HydraModel, state: dict[str, torch.Tensor]) -> dict:
    """Complete a checkpoint saved before the normaliser kept its ranges with "none known"."""
    state = dict(state)
    for name, module in model.named_modules():
        if isinstance(module, FeatureNormalizer) and f"{name}.range_fitted" not in state:
            for key in module.range_buffer_names():
                state[f"{name}.{key}"] = getattr(module, key).clone()
    return state


@functools.lru_cache(maxsize=4)
def _cached_model(path: str, mtime: float) -> tuple[HydraModel, dict]:
    return load_model(path)


def load_cached_model(path: str | os.PathLike | None = None) -> tuple[HydraModel, dict]:
    """Load (once per process and file version) the model of a checkpoint directory.

    The model is shared by every caller in the process: treat it as read-only.

    Parameters
    ----------
    path : path, optional
        The checkpoint directory (the shipped one by default).

    Raises
    ------
    ValueError
        If there is no checkpoint at ``path``, or it fails its checks.
    """
    root = checkpoint_path(path)
    config = root / CONFIG_NAME
    if not config.exists():
        raise ValueError(f"no checkpoint at {root}: train one with `hydranext train --out {root}`")
    return _cached_model(str(root), config.stat().st_mtime)
