"""The ``hydranext`` command line."""

import json

import pytest

from controllers.registry import TRACKER_NAMES, make_tracker
from hydranext.cli import main


def test_ablation_studies_name_valid_policies():
    from hydranext.studies import ABLATIONS
    from planner.registry import parse_policy_name

    for names in ABLATIONS.values():
        for name in names:
            parse_policy_name(name)


def test_bench_trackers_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert (
        main(["bench", "trackers", "--trackers", "pid", "--repeats", "1", "--json", str(out)]) == 0
    )
    data = json.loads(out.read_text())
    for key in (
        "lateral_error_mean_m",
        "lateral_error_max_m",
        "speed_error_mean_mps",
        "solve_ms_median",
        "solve_ms_p95",
    ):
        assert key in data["pid"]
    assert "lane_change" in capsys.readouterr().out


def test_unknown_tracker_is_named():
    with pytest.raises(ValueError, match="nonsense"):
        make_tracker("nonsense")
    assert "mpc-osqp" in TRACKER_NAMES


def test_bench_sim_reports_steps_per_second():
    from bench import sim

    res = sim.run(["idm"], episodes=1, scenarios=["hydranext/brake-lead-v0"])
    row = res["hydranext/brake-lead-v0"]
    assert set(row) == {"zero-action", "idm"}
    for entry in row.values():
        assert entry["steps_per_s"] > 0 and 0 < entry["simulator_share"] <= 1
    assert "brake-lead" in sim.format_table(res)


def test_bench_estimation_rows_and_errors(tmp_path, monkeypatch, capsys):
    import functools

    import sim.runner
    import sim.scenarios
    from bench import estimation

    monkeypatch.setattr(
        sim.runner, "make_env", functools.partial(sim.scenarios.make_env, time_limit_s=3.0)
    )
    out = tmp_path / "estimation.json"
    res = estimation.main(str(out), [5000], ["hydranext/brake-lead-v0"], show_progress=False)
    rows = res["rows"]
    assert list(rows)[:2] == ["raw measurement", "shipped"]
    assert len(rows) == 2 + len(estimation.EGO_CANDIDATES) + len(estimation.AGENT_CANDIDATES)
    raw, shipped = rows["raw measurement"], rows["shipped"]
    # 30 noisy steps: the filters are well below the raw noise on positions
    assert shipped["ego_position_error_rms"] < 0.5 * raw["ego_position_error_rms"]
    assert shipped["agent_position_error_rms"] < 0.6 * raw["agent_position_error_rms"]
    assert json.loads(out.read_text())["rows"] == rows
    assert "| shipped |" in capsys.readouterr().out


def test_bench_estimation_bad_seeds_exit_2(capsys):
    assert main(["bench", "estimation", "--seeds", "x-y"]) == 2
    assert "--seeds" in capsys.readouterr().err


def test_demo_without_checkpoint_says_how_to_get_one(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("learned.checkpoint.DEFAULT_CHECKPOINT", tmp_path / "none")
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
