"""``hydranext eval``: argument validation (exit code 2, the bad value named) and a small run."""

import json

import pytest

import hydranext.evaluate
import hydranext.jobs
from hydranext.cli import main
from sim.seeds import EVAL_SEEDS

SEED = str(EVAL_SEEDS[0])


@pytest.fixture
def no_episodes(monkeypatch):
    """Fail the test if an episode runs (validation must reject the arguments first)."""

    def must_not_run(*args, **kwargs):
        raise AssertionError("run_episode called for invalid arguments")

    monkeypatch.setattr(hydranext.jobs, "run_episode", must_not_run)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--policy", "idm,warp-drive"], "'warp-drive'"),
        (["--policy", ""], "empty policy"),
        (["--policy", "idm,idm"], "duplicated policy 'idm'"),
        (["--scenarios", "brake-nowhere-v0"], "'brake-nowhere-v0'"),
        (["--scenarios", "all,teleporting"], "'teleporting'"),
        (["--seeds", "5-2"], "'5-2'"),
        (["--seeds", "x"], "'x'"),
        (["--seeds", "1,1"], "'1,1'"),
        (["--workers", "0"], "--workers must be at least 1, got 0"),
        (["--episodes", "0"], "--episodes must be at least 1, got 0"),
        (["--episodes", "-3", "--seeds", SEED], "--episodes must be at least 1, got -3"),
        (["--video", "-1"], "--video must be at least 0, got -1"),
    ],
)
def test_bad_eval_arguments_exit_2_naming_the_value(args, named, tmp_path, capsys, no_episodes):
    out = tmp_path / "out"
    base = ["eval", "--policy", "idm", "--scenarios", "brake-lead-v0", "--out", str(out)]
    assert main(base + args) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()


def test_unknown_executor_is_an_argparse_error(capsys, no_episodes):
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--policy", "idm", "--executor", "slurm"])
    assert exc.value.code == 2
    assert "slurm" in capsys.readouterr().err


def test_small_eval_writes_results(tmp_path, capsys):
    out = tmp_path / "eval"
    # lane-pid crashes early on this scenario: one short episode.
    code = main(
        [
            "eval",
            "--policy",
            "lane-pid",
            "--scenarios",
            "overtake-slow-v0",
            "--seeds",
            SEED,
            "--out",
            str(out),
        ]
    )
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results["policies"]) == ["lane-pid"]
    assert results["policies"]["lane-pid"]["episodes"] == 1
    assert results["config"]["scenarios"] == ["hydranext/overtake-slow-v0"]
    assert results["config"]["seeds"] == [int(SEED)]
    assert (out / "report.md").exists() and (out / "episodes.json").exists()
    stdout = capsys.readouterr().out
    assert "| lane-pid |" in stdout
    assert f"{out}/results.json" in stdout
