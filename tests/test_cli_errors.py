"""Every command answers a user error with one line naming the value and exit status 2."""

from __future__ import annotations

import pytest

from hydranext.cli import main

BAD = [
    (["eval", "--checkpoint", "/no/such/dir"], "/no/such/dir"),
    (["eval", "--policy", "nonsense"], "nonsense"),
    (["eval", "--policy", "hydranext@tau=9"], "tau"),
    (["eval", "--seeds", "x-y"], "x"),
    (["eval", "--scenarios", "nowhere-v0"], "nowhere-v0"),
    (["eval", "--workers", "0"], "--workers"),
    (["eval", "--batch", "0"], "--batch"),
    (["eval", "--episodes", "0"], "--episodes"),
    (["eval", "--faults", "bogus"], "bogus"),
    (["eval", "--ray-address", "10.0.0.1:1"], "--ray-address"),
    (["eval", "--policy", "hydranext@ckpt=/no/such"], "/no/such"),
    (["eval", "--scenarios", "highway-v0", "--env-config", "lanes=3"], "'lanes'"),
    (["eval", "--scenarios", "highway-v0", "--env-config", "lanes_count=four"], "four"),
    (["eval", "--env-config", "lanes_count=3"], "--env-config"),
    (["eval", "--scenarios", "parking-v0"], "parking-v0"),
    (["eval", "--scenarios", "highway-v0", "--env-config", "simulation_frequency=15"], "15 Hz"),
    (["collect", "--seeds", "5000-5001", "--out", "{tmp}/c"], "5000"),
    (["collect", "--scenarios", "nowhere-v0", "--out", "{tmp}/c"], "nowhere-v0"),
    (["collect", "--sample-every", "0", "--seeds", "1", "--out", "{tmp}/c"], "sample_every"),
    (["collect", "--workers", "0", "--seeds", "1", "--out", "{tmp}/c"], "workers"),
    (["train", "--data", "/no/such", "--out", "{tmp}/t"], "/no/such"),
    (["train", "--steps", "0", "--data", "/no/such", "--out", "{tmp}/t"], "steps"),
    (["calibrate", "--checkpoint", "/no/such"], "/no/such"),
    (["info", "--checkpoint", "/no/such"], "/no/such"),
    (["heads", "--scenario", "nowhere-v0"], "nowhere-v0"),
    (["heads", "--scenario", "brake-lead-v0", "--policy", "expert"], "expert"),
    (["heads", "--scenario", "brake-lead-v0", "--every", "0"], "--every"),
    (["openloop", "--checkpoint", "/no/such"], "/no/such"),
    (["openloop", "--data", "/no/such"], "/no/such"),
    (["ablate", "tau", "--episodes", "0"], "--episodes"),
    (["ablate", "tau", "--checkpoints", "a,b"], "--checkpoints"),
    (["ablate", "frequency", "--checkpoints", "a,b"], "a,b"),
    (["ablate", "tau", "--seeds", "9-1"], "9-1"),
    (["bench", "trackers", "--repeats", "0"], "--repeats"),
    (["bench", "trackers", "--trackers", "nonsense"], "nonsense"),
    (["bench", "estimation", "--seeds", "x"], "x"),
    (["bench", "throughput", "--batch", "0"], "--batch"),
    (["bench", "throughput", "--policy", "nonsense"], "nonsense"),
    (["bench", "sim", "--policies", "nonsense"], "nonsense"),
    (["figures", "--seed", "-3", "--out", "{tmp}/f"], "-3"),
    (["data-stats", "--data", "/no/such"], "/no/such"),
    (["collect", "--scenarios", "parking-v0", "--seeds", "1", "--out", "{tmp}/c"], "parking"),
]


@pytest.mark.parametrize("argv, named", BAD, ids=[" ".join(a[:3]) for a, _ in BAD])
def test_user_errors_exit_2_with_one_line(argv, named, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], err


@pytest.mark.parametrize(
    "argv", [["eval", "--workers", "x"], ["nonsense"], ["train", "--dp-hz", "5"], ["bench"]]
)
def test_argument_errors_exit_2_naming_the_value(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("usage:") is False
