"""The evaluation driver: determinism across runs, workers and executors; resume; outputs.

The cheap policies ("idm", "lane-pid") on two short scenarios with one evaluation seed keep
every run to a few episodes. The planning latency (``latency_ms`` in ``results.json``) is wall
time and the only output allowed to differ between runs.
"""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

import hydranext.evaluate
import hydranext.jobs
from hydranext.evaluate import build_jobs, evaluate, format_table
from hydranext.executors import RayExecutor
from hydranext.jobs import RECORD_KEYS
from sim.metrics import ABILITY_GROUPS, EpisodeMetrics
from sim.seeds import EVAL_SEEDS

POLICIES = ["idm", "lane-pid"]
SCENARIOS = ["hydranext/brake-lead-v0", "hydranext/overtake-slow-v0"]
SEEDS = [EVAL_SEEDS[0]]
N_EPISODES = len(POLICIES) * len(SCENARIOS) * len(SEEDS)


def _run(out: Path, **kwargs) -> dict:
    return evaluate(POLICIES, SCENARIOS, SEEDS, None, str(out), show_progress=False, **kwargs)


def _without_latency(data):
    """``data`` with every ``latency_ms`` entry removed (the wall-clock part of the outputs)."""
    if isinstance(data, dict):
        return {k: _without_latency(v) for k, v in data.items() if k != "latency_ms"}
    if isinstance(data, list):
        return [_without_latency(v) for v in data]
    return data


def _canonical(path: Path) -> str:
    # Compare as text so that NaN (efficiency without traffic) compares equal to itself.
    return json.dumps(_without_latency(json.loads(path.read_text())), sort_keys=True)


def assert_same_outputs(a: Path, b: Path) -> None:
    """Assert two evaluation directories hold the same results apart from the latency."""
    assert _canonical(a / "results.json") == _canonical(b / "results.json")
    # episodes.json holds no wall time at all: byte-identical.
    assert (a / "episodes.json").read_bytes() == (b / "episodes.json").read_bytes()


def _cache_files(out: Path) -> list[Path]:
    return sorted((out / "episodes").glob("*/*.json"))


@pytest.fixture(scope="module")
def baseline(tmp_path_factory) -> Path:
    """One inline evaluation whose outputs the other tests compare against."""
    out = tmp_path_factory.mktemp("baseline")
    _run(out, workers=1)
    return out


@pytest.fixture(scope="module")
def ray_module():
    """Ray, shut down after the module if these tests started it (one start per module)."""
    ray = pytest.importorskip(
        "ray", reason="the ray executor needs the optional dependency: pip install -e '.[ray]'"
    )
    started = not ray.is_initialized()
    yield ray, started
    if started and ray.is_initialized():
        ray.shutdown()


# ----------------------------------------------------------------------------- determinism


def test_same_inputs_same_outputs(baseline, tmp_path):
    _run(tmp_path, workers=1)
    assert_same_outputs(baseline, tmp_path)
    # Only the latency may differ, and it is there.
    for res in json.loads((tmp_path / "results.json").read_text())["policies"].values():
        assert set(res["latency_ms"]) == {"median", "p95"}


def test_episodes_json_has_no_wall_clock_fields(baseline):
    episodes = json.loads((baseline / "episodes.json").read_text())
    assert len(episodes) == N_EPISODES
    for episode in episodes:
        expected = set(EpisodeMetrics.__dataclass_fields__) | {"events", "policy_version"}
        expected |= {"code_version"}
        assert set(episode) == expected
    assert [(e["policy"], e["scenario_id"], e["seed"]) for e in episodes] == [
        (p, s, seed) for p in POLICIES for s in SCENARIOS for seed in SEEDS
    ]


def test_worker_count_does_not_change_outputs(baseline, tmp_path):
    _run(tmp_path, workers=2, executor="local")
    assert_same_outputs(baseline, tmp_path)


def test_batched_path_gives_the_same_outputs(baseline, tmp_path):
    """Rule-based policies in lock-step batches: the same episodes, bit for bit."""
    _run(tmp_path, workers=1, batch=2)
    assert_same_outputs(baseline, tmp_path)


def test_batched_chunks_keep_one_policy_each():
    from hydranext.jobs import chunks_for

    jobs = build_jobs(POLICIES, SCENARIOS, [EVAL_SEEDS[0], EVAL_SEEDS[1], EVAL_SEEDS[2]], None)
    units = chunks_for(jobs, 2)
    assert sorted(k for unit in units for k in unit) == list(range(len(jobs)))
    assert all(len({jobs[k].policy for k in unit}) == 1 and len(unit) <= 4 for unit in units)
    assert chunks_for(jobs, 1) == [[k] for k in range(len(jobs))]


def test_ray_executor_gives_the_same_outputs(baseline, tmp_path, ray_module):
    ray, started = ray_module
    _run(tmp_path, workers=2, executor="ray")
    assert ray.is_initialized()
    if started:  # the executor started a local instance restricted to the workers
        assert ray.cluster_resources().get("CPU") == 2
    assert_same_outputs(baseline, tmp_path)


def test_ray_executor_rejects_zero_workers():
    # Checked before ray.init: a Ray instance with no CPUs would never run a task.
    with pytest.raises(ValueError, match="got 0"):
        RayExecutor(0)


# ----------------------------------------------------------------------------- intervals


def test_results_carry_intervals_and_paired_differences(baseline):
    results = json.loads((baseline / "results.json").read_text())
    for res in results["policies"].values():
        low, high = res["driving_score_ci"]
        assert low <= res["driving_score"] <= high
        low, high = res["success_rate_ci"]
        assert 0.0 <= low <= res["success_rate"] <= high <= 100.0
        assert set(res["groups"]) == {"emergency_brake", "overtaking"}
    (pair,) = results["paired"]
    assert (pair["first"], pair["second"]) == tuple(POLICIES)
    assert pair["won"] + pair["lost"] + pair["tied"] == pair["episodes"] == len(SCENARIOS)
    by_policy = {
        p: [
            e["driving_score"]
            for e in json.loads((baseline / "episodes.json").read_text())
            if e["policy"] == p
        ]
        for p in POLICIES
    }
    assert pair["mean_difference"] == pytest.approx(
        np.mean(by_policy["idm"]) - np.mean(by_policy["lane-pid"])
    )
    report = (baseline / "report.md").read_text()
    assert f"0 of {N_EPISODES} episodes came from the cache" in report


# ----------------------------------------------------------------------------- resume


@pytest.fixture
def resumable(baseline, tmp_path) -> Path:
    """A copy of the baseline run with results.json deleted, as after an interruption."""
    out = tmp_path / "run"
    shutil.copytree(baseline, out)
    (out / "results.json").unlink()
    return out


def _counting_runs(monkeypatch) -> list:
    real, calls = hydranext.jobs.run_episode, []

    def counting(policy, scenario_id, seed, **kwargs):
        calls.append((policy.name, scenario_id, seed))
        return real(policy, scenario_id, seed, **kwargs)

    monkeypatch.setattr(hydranext.jobs, "run_episode", counting)
    return calls


def test_changed_code_recomputes_every_episode(resumable, monkeypatch):
    calls = _counting_runs(monkeypatch)
    monkeypatch.setattr(hydranext.evaluate, "code_version", lambda: "edited-tree")
    _run(resumable, workers=1)
    assert len(calls) == N_EPISODES
    records = [json.loads(p.read_text()) for p in _cache_files(resumable)]
    assert {r["code_version"] for r in records} == {"edited-tree"}


def test_no_cache_recomputes_and_the_report_counts_the_cache(resumable, monkeypatch):
    calls = _counting_runs(monkeypatch)
    _run(resumable, workers=1, use_cache=False)
    assert len(calls) == N_EPISODES
    _run(resumable, workers=1)
    assert len(calls) == N_EPISODES  # the second run reused all of them
    report = (resumable / "report.md").read_text()
    assert f"{N_EPISODES} of {N_EPISODES} episodes came from the cache" in report


def test_code_version_follows_every_source_file(tmp_path):
    for package in hydranext.jobs.EPISODE_PACKAGES:
        shutil.copytree(
            hydranext.jobs.PROJECT_ROOT / package,
            tmp_path / package,
            ignore=shutil.ignore_patterns("__pycache__"),
        )
    before = hydranext.jobs.code_version(tmp_path)
    assert before == hydranext.jobs.code_version(hydranext.jobs.PROJECT_ROOT)
    scenario = tmp_path / "sim" / "scenarios" / "overtaking.py"
    scenario.write_text(scenario.read_text() + "\n# an edit\n")
    hydranext.jobs.code_version.cache_clear()
    assert hydranext.jobs.code_version(tmp_path) != before
    hydranext.jobs.code_version.cache_clear()


def test_resume_reuses_the_episode_cache(baseline, resumable, monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("run_episode called although every episode is cached")

    monkeypatch.setattr(hydranext.jobs, "run_episode", must_not_run)
    mtimes = {p: p.stat().st_mtime_ns for p in _cache_files(resumable)}
    assert len(mtimes) == N_EPISODES
    _run(resumable, workers=1)
    # The cache holds the planning times too, so even the latency is reproduced.
    assert (resumable / "results.json").read_text() == (baseline / "results.json").read_text()
    assert_same_outputs(baseline, resumable)
    assert {p: p.stat().st_mtime_ns for p in _cache_files(resumable)} == mtimes


@pytest.mark.parametrize(
    "corruption",
    [
        pytest.param(lambda text: text[: len(text) // 2], id="truncated"),
        pytest.param(lambda text: "", id="empty"),
        pytest.param(lambda text: "[1, 2]", id="not-an-object"),
        pytest.param(
            lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "steps"}),
            id="missing-key",
        ),
        pytest.param(
            lambda text: json.dumps(json.loads(text) | {"seed": -1}),
            id="other-episode",
        ),
    ],
)
def test_corrupted_cache_is_recomputed(baseline, resumable, monkeypatch, corruption):
    victim = resumable / "episodes" / "idm" / f"hydranext_brake-lead-v0__{SEEDS[0]}.json"
    victim.write_text(corruption(victim.read_text()))
    real, calls = hydranext.jobs.run_episode, []

    def counting(policy, scenario_id, seed, **kwargs):
        calls.append((policy.name, scenario_id, seed))
        return real(policy, scenario_id, seed, **kwargs)

    monkeypatch.setattr(hydranext.jobs, "run_episode", counting)
    _run(resumable, workers=1)
    assert calls == [("idm", "hydranext/brake-lead-v0", SEEDS[0])]
    assert_same_outputs(baseline, resumable)
    repaired = json.loads(victim.read_text())
    original = json.loads((baseline / victim.relative_to(resumable)).read_text())
    assert set(repaired) == set(original) == RECORD_KEYS
    assert len(repaired.pop("planning_ms")) == len(original.pop("planning_ms"))
    assert json.dumps(repaired, sort_keys=True) == json.dumps(original, sort_keys=True)


# ----------------------------------------------------------------------------- outputs


def test_results_schema(baseline):
    results = json.loads((baseline / "results.json").read_text())
    assert set(results) == {"policies", "paired", "config"}
    assert list(results["policies"]) == POLICIES
    for res in results["policies"].values():
        assert set(res) == {
            "driving_score",
            "driving_score_ci",
            "success_rate",
            "success_rate_ci",
            "efficiency",
            "comfort",
            "abilities",
            "groups",
            "latency_ms",
            "episodes",
        }
        assert res["episodes"] == len(SCENARIOS) * len(SEEDS)
        assert 0.0 <= res["driving_score"] <= 100.0
        assert 0.0 <= res["success_rate"] <= 100.0
        assert 0.0 <= res["comfort"] <= 100.0
        assert math.isnan(res["efficiency"]) or res["efficiency"] >= 0.0
        assert set(res["abilities"]) == {"emergency_brake", "overtaking", "mean"}
        assert set(res["abilities"]) - {"mean"} <= set(ABILITY_GROUPS)
        groups = [v for k, v in res["abilities"].items() if k != "mean"]
        assert all(0.0 <= v <= 100.0 for v in groups)
        assert res["abilities"]["mean"] == pytest.approx(np.mean(groups))
        assert set(res["latency_ms"]) == {"median", "p95"}
        assert 0.0 < res["latency_ms"]["median"] <= res["latency_ms"]["p95"]
    assert results["config"] == {
        "policies": POLICIES,
        "scenarios": SCENARIOS,
        "seeds": SEEDS,
        "episodes_per_scenario": len(SEEDS),
    }


def test_report_and_plot(baseline):
    results = json.loads((baseline / "results.json").read_text())
    report = (baseline / "report.md").read_text()
    assert format_table(results) in report
    header = report.splitlines()[2]
    assert header.startswith("| policy | DS | SR % |") and "emergency_brake" in header
    for name in POLICIES:
        assert f"\n| {name} | " in report
    assert "![abilities](plots/abilities.png)" in report
    plot = baseline / "plots" / "abilities.png"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot.stat().st_size > 1000


def test_video_is_written_and_not_black(baseline, tmp_path):
    iio = pytest.importorskip("imageio.v3", reason="videos need imageio")
    # lane-pid crashes early on this scenario: a short episode, few frames.
    scenario = "hydranext/overtake-slow-v0"
    evaluate(["lane-pid"], [scenario], SEEDS, None, str(tmp_path), videos=1, show_progress=False)
    gif = tmp_path / "videos" / f"lane-pid__hydranext_overtake-slow-v0__{SEEDS[0]}.gif"
    assert gif.exists()
    frames = iio.imread(gif)
    (episode,) = json.loads((tmp_path / "episodes.json").read_text())
    assert frames.ndim == 4 and len(frames) == episode["steps"]
    assert all(frame.max() > 0 for frame in frames)
    assert len(np.unique(frames[0].reshape(-1, frames.shape[-1]), axis=0)) > 2
    # Rendering does not change the episode.
    expected = next(
        e
        for e in json.loads((baseline / "episodes.json").read_text())
        if (e["policy"], e["scenario_id"]) == ("lane-pid", scenario)
    )
    assert json.dumps(episode, sort_keys=True) == json.dumps(expected, sort_keys=True)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"policies": ["nonsense"]}, "nonsense"),
        ({"scenarios": ["hydranext/nowhere-v0"]}, "nowhere-v0"),
        ({"policies": []}, "no policies"),
        ({"seeds": [SEEDS[0], SEEDS[0]]}, "duplicated seeds"),
        ({"policies": ["idm", "idm"]}, "duplicated policies"),
        ({"episodes": 0}, "got 0"),
        ({"episodes": -1}, "got -1"),
        ({"executor": "slurm"}, "slurm"),
        ({"workers": 0}, "got 0"),
    ],
)
def test_invalid_arguments_fail_before_running(kwargs, match, tmp_path, monkeypatch):
    def must_not_run(*args, **kw):
        raise AssertionError("run_episode called for an invalid evaluation")

    monkeypatch.setattr(hydranext.jobs, "run_episode", must_not_run)
    args = {
        "policies": ["idm"],
        "scenarios": SCENARIOS[:1],
        "seeds": SEEDS,
        "episodes": None,
        "out_dir": str(tmp_path),
        "show_progress": False,
    } | kwargs
    with pytest.raises(ValueError, match=match):
        evaluate(**args)
    assert not any(tmp_path.iterdir())


def test_build_jobs_takes_the_first_seeds():
    jobs = build_jobs(["idm"], SCENARIOS, [3, 1, 2], 2, videos=1)
    assert [(j.scenario_id, j.seed, j.video) for j in jobs] == [
        (s, seed, seed == 3) for s in SCENARIOS for seed in (3, 1)
    ]


def test_scenario_namespace_is_optional_and_shares_the_cache(resumable, monkeypatch):
    def must_not_run(*args, **kwargs):
        raise AssertionError("run_episode called although the episode is cached")

    monkeypatch.setattr(hydranext.jobs, "run_episode", must_not_run)
    results = evaluate(["idm"], ["brake-lead-v0"], SEEDS, None, str(resumable), show_progress=False)
    assert results["config"]["scenarios"] == ["hydranext/brake-lead-v0"]
    (episode,) = json.loads((resumable / "episodes.json").read_text())
    assert episode["scenario_id"] == "hydranext/brake-lead-v0"


def test_cache_of_another_policy_version_is_recomputed(tmp_path):
    from hydranext.jobs import Job, load_cached_record

    record = {key: 0 for key in RECORD_KEYS}
    record.update(policy="ctrl", scenario_id="s", seed=1, policy_version="abc", code_version="")
    path = tmp_path / "r.json"
    path.write_text(json.dumps(record))
    assert load_cached_record(path, Job("ctrl", "s", 1, version="abc")) is not None
    assert load_cached_record(path, Job("ctrl", "s", 1, version="def")) is None
    assert load_cached_record(path, Job("ctrl", "s", 1, version="abc", code="edited")) is None


def test_sensor_is_part_of_the_cache_key_and_the_config(tmp_path):
    from hydranext.jobs import Job, load_cached_record

    assert Job("idm", "s", 1, sensor="occluded").key == "s__1__occluded"
    record = {key: 0 for key in RECORD_KEYS}
    record.update(policy="idm", scenario_id="s", seed=1, policy_version="", code_version="")
    path = tmp_path / "r.json"
    path.write_text(json.dumps(record))
    assert load_cached_record(path, Job("idm", "s", 1)) is not None
    assert load_cached_record(path, Job("idm", "s", 1, sensor="occluded")) is None
    with pytest.raises(ValueError, match="unknown sensor 'lidar'"):
        evaluate(["idm"], SCENARIOS, SEEDS, None, None, sensor="lidar", show_progress=False)
