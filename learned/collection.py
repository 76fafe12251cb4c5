"""Reading a collection of expert samples: manifests, shards and their hashes, checked.

A collection is a directory that ``hydranext collect`` writes::

    manifest.json        config, schema version, code version, per-shard hashes, content hash
    shard-00000.npz      samples of a fixed group of episodes (uncompressed npz)
    ...

:func:`load_collections` reads one or several of them as one training set, checking every
shard's SHA-256 and schema; every failure names the file.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import numpy as np

from learned.schema import SCHEMA_VERSION, sample_fields, validate_sample_arrays
from sim.files import file_sha256, read_json
from sim.scenarios import DATA_IDS

MANIFEST = "manifest.json"
CODE_VERSION = "hydranext-0.1.0"


def shard_name(index: int) -> str:
    """File name of shard ``index``."""
    return f"shard-{index:05d}.npz"


def content_hash(shards: list[dict]) -> str:
    """Hash of the shard hashes in shard order: identifies a collection's content."""
    digest = hashlib.sha256()
    for entry in sorted(shards, key=lambda e: e["name"]):
        digest.update(f"{entry['name']}:{entry['sha256']}\n".encode())
    return digest.hexdigest()


def load_shard(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Load and validate one shard.

    Raises
    ------
    ValueError
        If the file cannot be read or violates the schema; the message names the shard.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except Exception as exc:  # zip, header and truncation errors all mean a corrupt shard
        raise ValueError(f"{path}: unreadable shard ({type(exc).__name__}: {exc})") from exc
    validate_sample_arrays(arrays, str(path))
    return arrays


def load_collection(
    directory: str | os.PathLike, verify: bool = True, allow_partial: bool = False
) -> tuple[dict[str, np.ndarray], dict]:
    """Load every shard of a collection.

    Parameters
    ----------
    directory : path
        The collection directory.
    verify : bool
        Check every shard's SHA-256 against the manifest.
    allow_partial : bool
        Accept an unfinished collection.

    Returns
    -------
    arrays : dict of str to ndarray
        All samples, concatenated in shard order.
    manifest : dict

    Raises
    ------
    ValueError
        On a missing or incomplete manifest, a schema version mismatch, a missing shard or a
        hash mismatch (naming the shard).
    """
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.exists():
        raise ValueError(f"{directory}: no {MANIFEST}; run `hydranext collect --out {directory}`")
    manifest = read_json(path, "manifest")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema version {manifest.get('schema_version')} but this code reads "
            f"{SCHEMA_VERSION}; collect the data again"
        )
    if not manifest.get("complete") and not allow_partial:
        raise ValueError(
            f"{directory}: collection incomplete ({len(manifest['shards'])} of "
            f"{manifest['shards_total']} shards); rerun the same collect command to finish it"
        )
    chunks = []
    for entry in manifest["shards"]:
        shard = directory / entry["name"]
        if not shard.exists():
            raise ValueError(f"{shard}: listed in the manifest but missing")
        if verify and file_sha256(shard) != entry["sha256"]:
            raise ValueError(f"{shard}: SHA-256 does not match the manifest (corrupt or modified)")
        chunks.append(load_shard(shard))
    fields = sample_fields()
    if not chunks:
        raise ValueError(f"{directory}: the collection holds no shards")
    arrays = {name: np.concatenate([c[name] for c in chunks]) for name in fields}
    if math.prod(arrays["step"].shape) == 0:
        raise ValueError(f"{directory}: the collection holds no samples")
    return arrays, manifest


def parse_collection_dirs(value: str | os.PathLike | list) -> list[Path]:
    """Read ``--data``: one collection directory, a comma list of them, or a list.

    Raises
    ------
    ValueError
        If no directory is named or one is named twice.
    """
    if isinstance(value, (str, os.PathLike)):
        parts = [p.strip() for p in str(value).split(",")]
    else:
        parts = [str(p).strip() for p in value]
    if not parts or any(not p for p in parts):
        raise ValueError(f"collection directories must be non-empty names, got {value!r}")
    paths = [Path(p) for p in parts]
    if len({p.resolve() for p in paths}) != len(paths):
        raise ValueError(f"a collection directory is named twice in {value!r}")
    return paths


def load_collections(
    directories: str | os.PathLike | list, verify: bool = True
) -> tuple[dict[str, np.ndarray], dict]:
    """Load one collection, or several as one training set.

    One directory gives exactly :func:`load_collection`'s result. Several are concatenated in
    the order given; their manifest lists every shard (with its episodes), the union of the
    scenarios and seeds, and the parts. Its ``content_hash`` is the SHA-256 of the parts'
    hashes in order, so it names the combination. Episodes must not repeat across the parts
    (the same scenario and seed in two collections would leak between the training and the
    validation episodes).

    Parameters
    ----------
    directories : path, comma list of paths, or list of paths
        The collection directories.
    verify : bool
        Check every shard's SHA-256 against its manifest.

    Returns
    -------
    arrays : dict of str to ndarray
    manifest : dict

    Raises
    ------
    ValueError
        On a bad directory list, any error of :func:`load_collection` (naming the directory),
        or an episode held by two of the collections.
    """
    paths = parse_collection_dirs(directories)
    if len(paths) == 1:
        return load_collection(paths[0], verify=verify)
    loaded = [load_collection(p, verify=verify) for p in paths]
    seen: dict[tuple[str, int], Path] = {}
    for path, (_, manifest) in zip(paths, loaded, strict=True):
        for shard in manifest["shards"]:
            for episode in shard["episodes"]:
                key = (episode["scenario"], int(episode["seed"]))
                if key in seen:
                    raise ValueError(
                        f"episode {key[0]} seed {key[1]} is in both {seen[key]} and {path}"
                    )
                seen[key] = path
    arrays = {name: np.concatenate([a[name] for a, _ in loaded]) for name in loaded[0][0]}
    manifests = [m for _, m in loaded]
    scenarios = {s for m in manifests for s in m["config"]["scenarios"]}
    digest = hashlib.sha256("+".join(m["content_hash"] for m in manifests).encode())
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "complete": True,
        "content_hash": digest.hexdigest(),
        "samples": int(sum(m["samples"] for m in manifests)),
        "shards": [s for m in manifests for s in m["shards"]],
        "config": {
            "scenarios": [s for s in DATA_IDS if s in scenarios],
            "seeds": sorted({int(s) for m in manifests for s in m["config"]["seeds"]}),
        },
        "parts": [
            {"directory": str(p), "content_hash": m["content_hash"], "samples": m["samples"]}
            for p, m in zip(paths, manifests, strict=True)
        ],
    }
    return arrays, manifest
