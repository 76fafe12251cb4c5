"""Expert data collection: shards, manifest, resume, validation, label alignment."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import hydranext.collect as collect_mod
import learned.collection as collection_mod
from dynamics import Control
from hydranext.collect import ARRIVAL_RUNOUT_S, CollectConfig, collect
from hydranext.recorder import EpisodeLog, PerturbationConfig, _Step, episode_samples
from learned.collection import load_collection, load_shard, shard_name
from learned.schema import FUTURE_STEPS, sample_fields, validate_sample_arrays

SCENARIO = "hydranext/signs-yield-v0"


def small_config() -> CollectConfig:
    return CollectConfig(scenarios=(SCENARIO,), seeds=(3, 6), shard_episodes=1, sample_every=3)


def test_collection_is_complete_and_valid(collection):
    out, manifest = collection
    assert manifest["complete"] and manifest["shards_total"] == 2
    arrays, loaded = load_collection(out)
    assert loaded["content_hash"] == manifest["content_hash"]
    assert arrays["step"].shape[0] == manifest["samples"] > 0
    assert set(np.unique(arrays["seed"])) == {3, 6}  # both episodes yield samples
    assert np.all(arrays["step"] % 3 == 0)
    # brake and throttle are exclusive, values in range
    ctrl = arrays["ctrl_seq"]
    assert set(np.unique(ctrl[..., 0])) <= {0.0, 1.0}
    assert np.all((ctrl[..., 1] >= 0) & (ctrl[..., 1] <= 1))
    assert np.all(np.abs(ctrl[..., 2]) <= 1)


def test_labels_are_the_realised_future(collection):
    out, _ = collection
    arrays, _ = load_collection(out)
    # traj is the 2 Hz subsample of the 10 Hz future
    np.testing.assert_array_equal(arrays["traj"], arrays["ego_future"][:, 4::5, :3])
    np.testing.assert_array_equal(arrays["ctrl"][:, 0], arrays["ctrl_seq"][:, 0])
    # a sample's future, taken back to the world frame, is a later sample's present state
    pairs = zip(arrays["seed"], arrays["step"], strict=True)
    by_step = {(int(s), int(t)): i for i, (s, t) in enumerate(pairs)}
    checked = 0
    for (seed, step), i in by_step.items():
        j = by_step.get((seed, step + 3))
        if j is None:
            continue
        x, y, yaw, _ = arrays["ego_state_world"][i]
        fx, fy = arrays["ego_future"][i, 2, :2]
        c, s = np.cos(yaw), np.sin(yaw)
        world = np.array([x + fx * c - fy * s, y + fx * s + fy * c])
        np.testing.assert_allclose(world, arrays["ego_state_world"][j, :2], atol=1e-3)
        checked += 1
    assert checked > 5


def test_resume_redoes_only_missing_shards(collection, tmp_path, monkeypatch):
    src, manifest = collection
    out = tmp_path / "resume"
    shutil.copytree(src, out)
    # interrupt: shard 1 never finished, the manifest lists only shard 0
    (out / shard_name(1)).unlink()
    data = json.loads((out / "manifest.json").read_text())
    data["shards"] = [e for e in data["shards"] if e["name"] == shard_name(0)]
    data["complete"] = False
    (out / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="incomplete"):
        load_collection(out)
    calls = []
    real = collect_mod.collect_shard

    def counting(config_json, index, out_dir):
        calls.append(index)
        return real(config_json, index, out_dir)

    monkeypatch.setattr(collect_mod, "collect_shard", counting)
    resumed = collect(small_config(), out, workers=1, progress=False)
    assert calls == [1]
    # deterministic: the redone shard is byte-identical, so the content hash is the same
    assert resumed["content_hash"] == manifest["content_hash"]
    assert resumed["samples"] == manifest["samples"]


def test_finished_but_unlisted_shard_is_adopted(collection, tmp_path, monkeypatch):
    src, manifest = collection
    out = tmp_path / "adopt"
    shutil.copytree(src, out)
    data = json.loads((out / "manifest.json").read_text())
    data["shards"] = data["shards"][:1]
    (out / "manifest.json").write_text(json.dumps(data))
    monkeypatch.setattr(collect_mod, "collect_shard", lambda *a: pytest.fail("should not rerun"))
    adopted = collect(small_config(), out, workers=1, progress=False)
    assert adopted["complete"] and adopted["content_hash"] == manifest["content_hash"]


def test_corrupt_shard_is_named(collection, tmp_path):
    src, _ = collection
    out = tmp_path / "corrupt"
    shutil.copytree(src, out)
    shard = out / shard_name(1)
    shard.write_bytes(shard.read_bytes()[:1000])
    with pytest.raises(ValueError, match=shard_name(1)):
        load_collection(out)
    with pytest.raises(ValueError, match="unreadable shard"):
        load_shard(shard)


def test_other_config_in_same_directory_is_refused(collection, tmp_path):
    src, _ = collection
    out = tmp_path / "other"
    shutil.copytree(src, out)
    other = CollectConfig(scenarios=(SCENARIO,), seeds=(3, 5), shard_episodes=1, sample_every=3)
    with pytest.raises(ValueError, match="different config"):
        collect(other, out, workers=1, progress=False)


def test_config_validation():
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        CollectConfig(scenarios=("nope",), seeds=(1,))
    with pytest.raises(ValueError, match="repeat"):
        CollectConfig(scenarios=(SCENARIO,), seeds=(1, 1))
    with pytest.raises(ValueError, match="sample_every"):
        CollectConfig(scenarios=(SCENARIO,), seeds=(1,), sample_every=0)
    with pytest.raises(ValueError, match="start_probability"):
        PerturbationConfig(start_probability=2.0)


def test_schema_validation_names_the_field(collection):
    out, _ = collection
    arrays = load_shard(out / shard_name(0))
    bad = dict(arrays)
    bad["traj"] = bad["traj"].copy()
    bad["traj"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="'traj' has NaN"):
        validate_sample_arrays(bad, "x")
    bad = dict(arrays)
    bad["agents"] = bad["agents"][:, :3]
    with pytest.raises(ValueError, match="'agents' has shape"):
        validate_sample_arrays(bad, "x")
    bad = dict(arrays)
    del bad["ctrl"]
    with pytest.raises(ValueError, match="missing fields"):
        validate_sample_arrays(bad, "x")


def _synthetic_log(n: int, perturbed: set[int]) -> EpisodeLog:
    from sim.observation import ObservationConfig

    cfg = ObservationConfig()
    fields = sample_fields()
    log = EpisodeLog()
    for t in range(n):
        obs = type("Obs", (), {})()
        obs.ego_state = np.array([2.0 * t, 0.0, 0.0, 20.0])
        obs.ego = np.zeros(fields["ego"].shape)
        obs.agents = np.zeros((cfg.num_agents, 9))
        obs.agent_mask = np.zeros(cfg.num_agents, dtype=bool)
        obs.lanes = np.zeros(fields["lanes"].shape)
        obs.lane_mask = np.zeros(fields["lane_mask"].shape, dtype=bool)
        obs.route = np.zeros(fields["route"].shape)
        keys = [-1] * cfg.num_agents
        keys[0] = 11  # one agent, 10 m ahead, exists until step 20
        world = {11: (2.0 * t + 10.0, 0.0, 0.0)} if t < 20 else {}
        obs.agent_mask[0] = True
        lanes = (
            np.zeros(fields["label_lanes"].shape),
            np.zeros(fields["label_lane_mask"].shape, dtype=bool),
            np.zeros(fields["label_lane_width"].shape),
        )
        clean = Control(0, t / 100.0, 0.0).as_array()
        log.steps.append(_Step(obs, clean, t in perturbed, keys, world, lanes, np.zeros((40, 2))))
    return log


def test_episode_samples_skip_perturbed_windows_and_align_labels():
    n = 80
    log = _synthetic_log(n, perturbed={45})
    arrays = episode_samples(log, 0, 9, sample_every=1)
    steps = arrays["step"]
    # windows [t, t+30] touching step 45 are dropped; the last 30 steps have no full future
    expected = [t for t in range(n - FUTURE_STEPS) if not (t <= 45 <= t + FUTURE_STEPS)]
    np.testing.assert_array_equal(steps, expected)
    i = 0  # t = 0
    np.testing.assert_allclose(arrays["traj"][i, :, 0], 2.0 * np.arange(5, 31, 5))
    np.testing.assert_allclose(arrays["ctrl"][i, :, 1], np.arange(0, 20, 5) / 100.0, atol=1e-7)
    np.testing.assert_allclose(arrays["ctrl_seq"][i, :, 1], np.arange(10) / 100.0, atol=1e-7)
    # the agent's future is in the ego frame of t, masked once it has left
    future = arrays["agent_future"][i, 0]
    mask = arrays["agent_future_mask"][i, 0]
    assert mask[:19].all() and not mask[19:].any()
    np.testing.assert_allclose(future[:19, 0], 10.0 + 2.0 * np.arange(1, 20))


def _split_collection(out, tmp_path):
    """Two one-shard collections made from the two-shard fixture."""
    manifest = json.loads((out / "manifest.json").read_text())
    parts = []
    for k, entry in enumerate(manifest["shards"]):
        part = tmp_path / f"part{k}"
        part.mkdir()
        shutil.copy(out / entry["name"], part / entry["name"])
        seeds = [e["seed"] for e in entry["episodes"]]
        single = dict(
            manifest,
            shards=[entry],
            shards_total=1,
            samples=sum(e["samples"] for e in entry["episodes"]),
            content_hash=collection_mod.content_hash([entry]),
            config=dict(manifest["config"], seeds=seeds),
        )
        (part / "manifest.json").write_text(json.dumps(single))
        parts.append(part)
    return parts


def test_several_collections_load_as_one(collection, tmp_path):
    out, manifest = collection
    whole, _ = load_collection(out)
    first, second = _split_collection(out, tmp_path)
    arrays, merged = collection_mod.load_collections(f"{first},{second}")
    for name in whole:
        np.testing.assert_array_equal(arrays[name], whole[name], err_msg=name)
    assert merged["samples"] == manifest["samples"]
    assert merged["config"]["seeds"] == [3, 6]
    assert [p["directory"] for p in merged["parts"]] == [str(first), str(second)]
    # the hash names the combination and its order
    _, swapped = collection_mod.load_collections([second, first])
    one = load_collection(first)[1]["content_hash"]
    assert len({merged["content_hash"], swapped["content_hash"], one}) == 3
    # one directory is load_collection exactly
    assert collection_mod.load_collections(str(out))[1] == load_collection(out)[1]


def test_several_collections_reject_repeats(collection, tmp_path):
    out, _ = collection
    first, _ = _split_collection(out, tmp_path)
    twin = tmp_path / "twin"
    shutil.copytree(first, twin)
    with pytest.raises(ValueError, match="seed 3 is in both"):
        collection_mod.load_collections([first, twin])
    with pytest.raises(ValueError, match="named twice"):
        collection_mod.load_collections(f"{first},{first}")
    with pytest.raises(ValueError, match="non-empty"):
        collection_mod.load_collections(f"{first},")
    with pytest.raises(ValueError, match="no manifest"):
        collection_mod.load_collections([first, tmp_path / "missing"])


@pytest.mark.parametrize("seed", [5_000, 100_000, 200_000])
def test_collection_refuses_held_out_seeds_unless_allowed(seed, tmp_path):
    with pytest.raises(ValueError, match=f"seed {seed} lies in the .* split.*--allow-eval-seeds"):
        CollectConfig(scenarios=(SCENARIO,), seeds=(1, seed))
    allowed = CollectConfig(scenarios=(SCENARIO,), seeds=(1, seed), allow_held_out=True)
    assert allowed.to_json()["allow_held_out"] is True
    assert CollectConfig.from_json(allowed.to_json()) == allowed


def test_collect_command_refuses_validation_seeds(capsys, tmp_path):
    from hydranext.cli import main

    assert main(["collect", "--seeds", "5000-5001", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "seed 5000 lies in the validation split" in err and "Traceback" not in err


def test_stock_environments_are_collected_in_randomised_configurations(tmp_path):
    """A stock episode is driven in the configuration its seed draws, stored under its
    DATA_IDS index, and the manifest says which keys it had."""
    from sim.scenarios import DATA_IDS, make_env
    from sim.scenarios.stock_random import randomised_config

    env_id, seed = "highway-fast-v0", 7
    drawn = randomised_config(env_id, seed)
    assert drawn == randomised_config(env_id, seed)  # a pure function of id and seed
    assert set(drawn) == {"lanes_count", "vehicles_density", "vehicles_count", "speed_limit"}
    assert 2 <= drawn["lanes_count"] <= 5 and 10 <= drawn["vehicles_count"] <= 50
    assert 20.0 <= drawn["speed_limit"] <= 40.0
    assert randomised_config("roundabout-v0", seed) == {}
    env = make_env(env_id, **drawn)
    env.reset(seed=seed)
    lanes = env.unwrapped.road.network.all_side_lanes(env.unwrapped.ego.lane_index)
    assert len(lanes) == drawn["lanes_count"]
    env.close()

    config = CollectConfig(scenarios=(env_id,), seeds=(seed,), sample_every=10)
    manifest = collect(config, tmp_path / "stock", workers=1, progress=False)
    (episode,) = manifest["shards"][0]["episodes"]
    assert episode["env_config"] == {**drawn, "arrival_runout_s": ARRIVAL_RUNOUT_S}
    assert episode["scenario"] == env_id
    arrays, _ = load_collection(tmp_path / "stock")
    assert arrays["step"].shape[0] == episode["samples"] > 0
    assert set(arrays["scenario"].tolist()) == {DATA_IDS.index(env_id)}
    with pytest.raises(ValueError, match="parking"):
        CollectConfig(scenarios=("parking-v0",), seeds=(1,))
    defaults = CollectConfig(scenarios=(env_id,), seeds=(seed,), randomise_stock=False)
    assert defaults.env_config(env_id, seed) == {"arrival_runout_s": ARRIVAL_RUNOUT_S}
    roundabout = CollectConfig(scenarios=("roundabout-v0",), seeds=(seed,))
    assert roundabout.env_config("roundabout-v0", seed)["duration"] == 25.0  # its 11 s is short
    assert roundabout.env_config("intersection-v1", seed)["duration"] == 25.0  # and its 13 s
    assert CollectConfig.from_json(config.to_json()) == config


def test_samples_hold_their_junction_situation_and_data_stats_counts_them(collection, tmp_path):
    import types

    from hydranext.cli import main
    from hydranext.data_stats import sample_counts
    from sim.situations import SITUATIONS, situation

    zone = types.SimpleNamespace(conflict_zone_s=(100.0, 120.0))
    assert SITUATIONS[situation(zone, 50.0, 8.0)] == "free"
    assert SITUATIONS[situation(zone, 80.0, 8.0)] == "approaching"
    assert SITUATIONS[situation(zone, 97.0, 0.1)] == "waiting"
    assert SITUATIONS[situation(zone, 110.0, 3.0)] == "crossing"
    assert SITUATIONS[situation(zone, 121.0, 3.0)] == "free"
    assert SITUATIONS[situation(types.SimpleNamespace(), 110.0, 3.0)] == "free"

    data_dir, manifest = collection
    arrays, _ = load_collection(data_dir)
    counts = sample_counts(arrays)
    row = counts["scenarios"][SCENARIO]
    assert counts["samples"] == row["total"] == manifest["samples"]
    assert row.get("approaching", 0) > 0 and row.get("crossing", 0) > 0
    assert "ring_entry" not in row  # the yield junction is no roundabout
    assert counts["groups"]["traffic_signs"] == row
    out = tmp_path / "counts.json"
    assert main(["data-stats", "--data", str(data_dir), "--json", str(out)]) == 0
    assert json.loads(out.read_text()) == counts
    assert main(["data-stats", "--data", str(tmp_path / "none")]) == 2


def test_samples_reach_the_goal_and_record_right_of_way(collection):
    from sim.scenarios import make_env

    data_dir, _ = collection
    arrays, _ = load_collection(data_dir)
    for seed in (3, 6):
        env = make_env(SCENARIO)
        env.reset(seed=seed)
        route = env.unwrapped.route
        mine = arrays["seed"] == seed
        s = [float(route.project(p[:2])[0]) for p in arrays["ego_state_world"][mine]]
        env.close()
        # the collection's run-out gives the steps just before the goal their 3 s of future
        assert max(s) >= route.goal_s - 5.0, (seed, max(s), route.goal_s)
    zone = arrays["conflict_zone"]
    assert (zone[:, 0] < zone[:, 1]).all() and (zone[:, 0] < 100.0).any()
    assert arrays["agent_priority"].any()  # the yield junction's priority streams
    assert not (arrays["agent_priority"] & ~arrays["agent_mask"]).any()


def test_a_physical_command_is_applied_and_labelled_as_its_tuple():
    """The expert's emergency brake is a physical command: recorded as a full brake, applied."""
    from dynamics import ActuationMap
    from hydranext.recorder import RecordingPolicy
    from sim.policy import Policy, PolicyOutput
    from sim.runner import Episode

    class HardBrake(Policy):
        name = "hard-brake"

        def act(self, observation, context):
            return PolicyOutput(accel=-5.0, wheel_angle=0.01, info={"emergency": "test"})

    quiet = PerturbationConfig(burst_rate=0.0, start_probability=0.0)
    recorder = RecordingPolicy(HardBrake(), quiet, seed=1)
    episode = Episode(recorder, SCENARIO, 3)
    for _ in range(3):
        observation = episode.observe()
        speed = float(observation.ego_state[3])
        out = recorder.act(observation, episode.context)
        assert out.control is None and out.accel == -5.0 and out.wheel_angle == 0.01
        episode.apply(out, 0.0)
        label = recorder.log.steps[-1].clean
        budget = float(ActuationMap().wheel_angle_budget(np.array(speed)))
        np.testing.assert_allclose(label, [1.0, 0.0, 0.01 / budget], atol=1e-12)
