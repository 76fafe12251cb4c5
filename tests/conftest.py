"""Shared fixtures: one tiny expert collection for the data, training and policy tests."""

from __future__ import annotations

import pytest

from hydranext.collect import CollectConfig, collect

SCENARIO = "hydranext/signs-yield-v0"


def small_config() -> CollectConfig:
    """Two short episodes, one shard each, every third step kept."""
    return CollectConfig(scenarios=(SCENARIO,), seeds=(3, 6), shard_episodes=1, sample_every=3)


@pytest.fixture(scope="session")
def collection(tmp_path_factory):
    out = tmp_path_factory.mktemp("collection")
    manifest = collect(small_config(), out, workers=1, progress=False)
    yielding = [e for shard in manifest["shards"] for e in shard["episodes"] if e["samples"]]
    if len(yielding) < 2:  # the split and resume tests need two episodes with samples
        pytest.fail(f"the fixture's episodes must both yield samples: {manifest['shards']}")
    return out, manifest
