"""Ray at scale: a running cluster on loopback gives the local executor's results.

The checkpoint and tuning travel to the workers by content (hydranext.shipping); the cluster is
started with ``ray start --head`` and stopped at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from hydranext.evaluate import evaluate
from hydranext.jobs import Job, code_version
from hydranext.shipping import bundle_for, materialise
from learned.checkpoint import DEFAULT_CHECKPOINT, checkpoint_path
from planner.tuning import DEFAULT_TUNING_FILE, TUNING_ENV, tuning_path
from sim.seeds import EVAL_SEEDS

POLICIES = ["idm", "traj+pid"]
SCENARIOS = ["hydranext/brake-lead-v0"]
SEEDS = [EVAL_SEEDS[0]]


def _without_latency(data):
    if isinstance(data, dict):
        return {k: _without_latency(v) for k, v in data.items() if k != "latency_ms"}
    if isinstance(data, list):
        return [_without_latency(v) for v in data]
    return data


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    ray = pytest.importorskip("ray")
    executable = Path(sys.executable).parent / "ray"
    if not executable.exists():
        pytest.skip("the ray command is not installed beside this interpreter")
    if ray.is_initialized():
        ray.shutdown()
    port = _free_port()
    start = [
        str(executable),
        "start",
        "--head",
        "--node-ip-address=127.0.0.1",
        f"--port={port}",
        "--num-cpus=2",
        "--include-dashboard=false",
        "--disable-usage-stats",
    ]
    subprocess.run(start, check=True, capture_output=True, timeout=180)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        if ray.is_initialized():
            ray.shutdown()
        subprocess.run([str(executable), "stop", "--force"], capture_output=True, timeout=180)


def test_cluster_gives_the_local_results(cluster, tmp_path):
    local, remote = tmp_path / "local", tmp_path / "cluster"
    common = {"show_progress": False, "workers": 2}
    evaluate(POLICIES, SCENARIOS, SEEDS, None, str(local), **common)
    evaluate(
        POLICIES, SCENARIOS, SEEDS, None, str(remote), executor="ray", ray_address=cluster, **common
    )
    for name in ("results.json", "episodes.json"):
        a = _without_latency(json.loads((local / name).read_text()))
        b = _without_latency(json.loads((remote / name).read_text()))
        assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True), name
    # the driver wrote the cluster's episodes into its own cache: a rerun reuses them all
    evaluate(
        POLICIES, SCENARIOS, SEEDS, None, str(remote), executor="ray", ray_address=cluster, **common
    )
    assert (
        f"{len(POLICIES)} of {len(POLICIES)} episodes came from the cache"
        in (remote / "report.md").read_text()
    )


def test_bundle_travels_by_content_and_is_checked(tmp_path, monkeypatch):
    monkeypatch.setenv(TUNING_ENV, str(tuning_path()))  # materialise points it at its copy
    job = Job("traj+pid", SCENARIOS[0], SEEDS[0], code=code_version())
    bundle = bundle_for([job])
    name = str(DEFAULT_CHECKPOINT)
    assert set(bundle["checkpoints"][name]) >= {"config.json", "model.safetensors"}
    copy = tmp_path / "shipped-checkpoint"
    shutil.copytree(DEFAULT_CHECKPOINT, copy, ignore=shutil.ignore_patterns("work"))
    moved = {**bundle, "checkpoints": {str(copy): bundle["checkpoints"][name]}}
    moved["sha256"] = {k.replace(name, str(copy)): v for k, v in bundle["sha256"].items()}
    placed = materialise(moved, tmp_path / "worker")
    assert checkpoint_path(copy) == placed[str(copy)] != copy
    for file, data in bundle["checkpoints"][name].items():
        assert (placed[str(copy)] / file).read_bytes() == data
    assert (
        Path(os.environ[TUNING_ENV]).read_bytes() == tuning_path(DEFAULT_TUNING_FILE).read_bytes()
    )
    tampered = {**moved, "checkpoints": {str(copy): {"config.json": b"{}"}}}
    with pytest.raises(ValueError, match="does not match its SHA-256"):
        materialise(tampered, tmp_path / "other")
