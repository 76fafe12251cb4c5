"""pi_traj's head trace along a closed-loop episode."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hydranext.cli import main
from hydranext.head_trace import format_trace, head_trace, trace_json
from learned.checkpoint import load_cached_model


@pytest.fixture(scope="module")
def trace():
    return head_trace("traj+pid", "hydranext/merge-onramp-v0", 100000)


def test_one_step_per_policy_step_with_the_anchors_speeds(trace):
    model, _ = load_cached_model()
    anchors = model.pi_traj.anchors.numpy().astype(float)
    assert len(trace) >= 50
    assert [s.time for s in trace] == pytest.approx(0.1 * np.arange(len(trace)))
    for step in trace[::10]:
        knots = np.vstack([np.zeros((1, 2)), anchors[step.selected_anchor]])
        speeds = np.linalg.norm(np.diff(knots, axis=0), axis=1) / 0.5
        assert step.selected_speed_1s == pytest.approx(speeds[1])
        assert step.selected_speed_3s == pytest.approx(speeds[-1])
        assert set(step.selected_pass) == set(model.pi_traj.cfg.metrics)
        assert all(0.0 <= p <= 1.0 for p in step.selected_pass.values())
    assert np.isfinite([s.route_s for s in trace]).all()
    # merging at 25 m/s: the selected anchor keeps close to the ego's speed
    assert np.median([abs(s.selected_speed_1s - s.speed) for s in trace]) < 3.0


def test_table_and_json(trace):
    table = format_trace(trace, every=10)
    lines = table.splitlines()
    assert lines[0].startswith("| t s | route s m | v |") and "speed_limit" in lines[0]
    assert len(lines) == 2 + len(trace[::10])
    first = json.loads(json.dumps(trace_json(trace)))[0]
    assert first["selected_anchor"] == trace[0].selected_anchor
    with pytest.raises(ValueError, match="every"):
        format_trace(trace, every=0)


def test_bad_input_is_named(capsys):
    with pytest.raises(ValueError, match="'idm' has no learned model"):
        head_trace("idm", "hydranext/merge-onramp-v0", 100000)
    assert main(["heads", "--scenario", "all"]) == 2
    assert "one scenario" in capsys.readouterr().err
    assert main(["heads", "--scenario", "merge-onramp-v0", "--every", "0"]) == 2
