"""bench.compare_runs: episodes of two runs paired by scenario and seed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.compare_runs import compare, episode_records, main
from hydranext.jobs import policy_dir, policy_file_name


def write_run(root: Path, policy: str, episodes: list[tuple[str, str, int, bool, float]]) -> Path:
    folder = root / "episodes" / policy
    folder.mkdir(parents=True)
    for i, (scenario, group, seed, success, ds) in enumerate(episodes):
        record = {
            "scenario_id": scenario,
            "group": group,
            "seed": seed,
            "success": success,
            "driving_score": ds,
        }
        (folder / f"{i}.json").write_text(json.dumps(record))
    return root


def test_pairs_shared_episodes_only(tmp_path: Path, capsys) -> None:
    new = write_run(
        tmp_path / "new",
        "hydranext",
        [("a", "g1", 1, True, 100.0), ("a", "g1", 2, True, 90.0), ("b", "g2", 1, False, 40.0)],
    )
    old = write_run(
        tmp_path / "old",
        "hydranext",
        [("a", "g1", 1, False, 60.0), ("a", "g1", 2, True, 90.0), ("c", "g2", 9, True, 100.0)],
    )
    result = compare(episode_records(new), episode_records(old))
    assert set(result) == {"all", "g1"}  # b/1 and c/9 are in one run only
    row = result["g1"]
    assert row["episodes"] == 2
    assert row["first"]["successes"] == 2 and row["second"]["successes"] == 1
    assert row["driving_score"]["mean_difference"] == pytest.approx(20.0)
    assert (row["driving_score"]["won"], row["driving_score"]["tied"]) == (1, 1)
    out = main([str(new), str(old)])
    assert out["groups"]["all"]["episodes"] == 2
    assert "| g1 | 2 |" in capsys.readouterr().out


def test_errors_name_the_run(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no episodes/"):
        episode_records(tmp_path)
    write_run(tmp_path / "two", "p", [("a", "g", 1, True, 1.0)])
    write_run(tmp_path / "two", "q", [("a", "g", 1, True, 1.0)])
    with pytest.raises(ValueError, match="name one"):
        episode_records(tmp_path / "two")
    with pytest.raises(ValueError, match="no policy 'r'"):
        episode_records(tmp_path / "two", "r")
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / "nope"), str(tmp_path / "two")])
    assert exit_info.value.code == 2


def test_a_variant_naming_a_checkpoint_path_has_one_flat_folder(tmp_path: Path) -> None:
    name = "hydranext@paper,ckpt=checkpoints/paper"
    folder = policy_dir(tmp_path, name)
    assert folder.parent == tmp_path / "episodes" and "/" not in folder.name
    assert policy_file_name("a%2Fb") != policy_file_name("a/b")  # the quoting is one-to-one
    write_run(tmp_path, folder.name, [("a", "g", 1, True, 80.0)])
    write_run(tmp_path, "hydranext", [("a", "g", 1, True, 90.0)])
    assert episode_records(tmp_path, name)[("a", 1)]["driving_score"] == 80.0
