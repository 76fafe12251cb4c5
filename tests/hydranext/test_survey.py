"""``hydranext survey traffic``: traffic-only collisions with the ego parked."""

from __future__ import annotations

import json

from hydranext.cli import main
from hydranext.survey import parked_episode, traffic_survey


def test_a_parked_ego_episode_reports_traffic_collisions():
    run = parked_episode("hydranext/giveway-left-turn-v0", 100_000)
    assert set(run) == {"traffic_collision", "ego_hit", "time", "steps"}
    assert run["steps"] > 0 and not run["ego_hit"]


def test_the_command_writes_counts_per_scenario(tmp_path, capsys):
    out = tmp_path / "traffic.json"
    argv = ["survey", "traffic", "--scenarios", "signs-yield-v0", "--seeds", "100000-100001"]
    assert main([*argv, "--json", str(out)]) == 0
    counts = json.loads(out.read_text())
    assert counts["hydranext/signs-yield-v0"]["seeds"] == 2
    assert 0 <= counts["hydranext/signs-yield-v0"]["traffic_collisions"] <= 2
    assert "| hydranext/signs-yield-v0 | 2 |" in capsys.readouterr().out
    direct = traffic_survey(["hydranext/signs-yield-v0"], [100_000, 100_001])
    assert direct == counts
