"""Training, checkpoints and the learned policies, end to end on a tiny collection."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import learned.train as train_mod
from learned.checkpoint import WEIGHTS_NAME, load_cached_model, load_checkpoint, load_model
from learned.collection import load_collection
from learned.dataset import LABEL_KEYS, TrainingSet
from learned.train import TrainConfig, train
from learned.vocabulary import stop_anchors
from planner.branches import ControlDecoderPolicy, DiffusionRandomPolicy, TrajectoryPIDPolicy
from sim.runner import run_episode


def tiny_config(recipe: str = "release", **overrides) -> TrainConfig:
    base = dict(
        steps=6,
        batch_size=16,
        traj_batch_size=8,
        vocab_size=40,  # 14 k-means clusters and the 26 stop anchors
        d_model=32,
        threads=1,
        log_every=2,
        eval_every=3,
        checkpoint_every=3,
        warmup_steps=1,
    )
    return TrainConfig.from_recipe(recipe, **{**base, **overrides})


@pytest.fixture(scope="module")
def checkpoint(collection, tmp_path_factory):
    data_dir, _ = collection
    out = tmp_path_factory.mktemp("ckpt")
    return train(data_dir, out, tiny_config(), progress=False)


def test_checkpoint_holds_config_weights_and_provenance(checkpoint, collection):
    _, manifest = collection
    state, record = load_checkpoint(checkpoint)
    assert record["data"]["content_hash"] == manifest["content_hash"]
    assert record["vocab_size"] == 40 and record["model"]["encoder"]["d_model"] == 32
    assert state["pi_traj.anchors"].shape == (40, 6, 2)
    assert record["train"]["stop_anchors"] is True
    anchors = state["pi_traj.anchors"].numpy()
    for stop in stop_anchors():  # the vocabulary can wait at a line
        assert np.abs(anchors - stop).max(axis=(1, 2)).min() < 1e-6
    assert any(k.startswith("encoder.normalizer.") for k in state)
    model, _ = load_model(checkpoint)
    assert not model.training
    log = (checkpoint / "work" / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,split,lr,total") and any(",val," in row for row in log)


def test_same_seed_same_weights(collection, tmp_path, checkpoint):
    data_dir, _ = collection
    again = train(data_dir, tmp_path / "again", tiny_config(), progress=False)
    a, _ = load_checkpoint(checkpoint)
    b, _ = load_checkpoint(again)
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    # seed 1 holds out the longer episode: fewer trajectories left for k-means
    other = train(
        data_dir,
        tmp_path / "other",
        tiny_config(seed=1, vocab_size=8, stop_anchors=False),
        progress=False,
    )
    c, _ = load_checkpoint(other)
    assert any(not torch.equal(a[k], c[k]) for k in a if k.startswith("pi_ctrl."))


def test_joint_loss_decreases_on_a_fixed_batch(collection):
    data_dir, _ = collection
    torch.set_num_threads(1)
    arrays, _ = load_collection(data_dir)
    from learned.labels import metric_labels
    from learned.model import HydraModel, ModelConfig
    from learned.vocabulary import build_vocabulary

    anchors = build_vocabulary(arrays["traj"], 16, seed=0)
    labels = metric_labels(anchors, arrays)
    data = TrainingSet(arrays, labels)
    batch = data.batch(torch.arange(min(32, len(data))))
    torch.manual_seed(0)
    model = HydraModel(ModelConfig.sized(32, 16), torch.from_numpy(anchors))
    model.encoder.normalizer.fit(arrays)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    weights = TrainConfig().losses

    def loss() -> torch.Tensor:
        total, _ = train_mod._losses(model, batch, weights, 32, torch.Generator().manual_seed(5))
        return total

    with torch.no_grad():
        before = float(loss())
    for _ in range(40):
        opt.zero_grad()
        loss().backward()
        opt.step()
    with torch.no_grad():
        after = float(loss())
    assert after < 0.7 * before


def test_interrupted_training_resumes(collection, tmp_path, monkeypatch):
    data_dir, _ = collection
    real = train_mod._losses
    out = tmp_path / "resume"

    def flaky(*args, **kwargs):
        if (out / "work" / "train_state.pt").exists():  # the first step after the save
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(train_mod, "_losses", flaky)
    with pytest.raises(KeyboardInterrupt):
        train(data_dir, out, tiny_config(), progress=False)
    state = torch.load(out / "work" / "train_state.pt", weights_only=False)
    assert state["step"] == 3
    monkeypatch.setattr(train_mod, "_losses", real)
    train(data_dir, out, tiny_config(), progress=True)
    _, record = load_checkpoint(out)
    assert record["train"]["steps"] == 6


def test_a_training_state_that_cannot_resume_says_which_settings_differ():
    now = train_mod._resume_config(tiny_config(threads=1))
    saved = train_mod._resume_config(tiny_config(threads=2, lr=5e-4))
    why = train_mod.run_key_difference(
        {"train": saved, "data": "abc"}, {"train": now, "data": "abd"}
    )
    assert why == (
        "data: saved 'abc', now 'abd'; lr: saved 0.0005, now 0.001; threads: saved 2, now 1"
    )
    assert train_mod.run_key_difference(None, {"train": now}) == "it records no run key"


def test_corrupt_or_mismatched_checkpoint_is_refused(checkpoint, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(checkpoint, bad)
    weights = bad / WEIGHTS_NAME
    raw = bytearray(weights.read_bytes())
    raw[-10] ^= 0xFF
    weights.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="SHA-256"):
        load_checkpoint(bad)
    shutil.copy(checkpoint / WEIGHTS_NAME, weights)
    config = json.loads((bad / "config.json").read_text())
    config["model"]["encoder"]["d_model"] = 48
    config["model"]["traj"]["d_model"] = 48
    config["model"]["ctrl"]["d_model"] = 48
    config["model"]["dp"]["d_model"] = 48
    (bad / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="does not fit"):
        load_model(bad)
    with pytest.raises(ValueError, match="not a checkpoint"):
        load_model(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="no checkpoint"):
        load_cached_model(tmp_path / "nowhere")


def test_train_config_validation():
    with pytest.raises(ValueError, match="traj_batch_size"):
        TrainConfig(batch_size=8, traj_batch_size=16)
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


@pytest.mark.parametrize("kind", [TrajectoryPIDPolicy, ControlDecoderPolicy, DiffusionRandomPolicy])
def test_learned_policies_drive_in_closed_loop(kind, checkpoint):
    torch.set_num_threads(1)
    policy = kind(checkpoint)
    result = run_episode(policy, "hydranext/signs-yield-v0", 100_000)
    controls = result.trace.controls
    assert controls.shape[0] >= 5 and np.isfinite(controls).all()
    assert set(np.unique(controls[:, 0])) <= {0.0, 1.0}
    assert not any("fallback" in e for e in result.trace.events)


def test_dp_rand_is_seeded(checkpoint):
    from sim.observation import ObservationBuilder
    from sim.policy import EpisodeContext
    from sim.scenarios import make_env

    env = make_env("hydranext/signs-yield-v0")
    env.reset(seed=100_001)
    core = env.unwrapped
    obs = ObservationBuilder().build(core.road, core.ego, core.route)
    outs = []
    for _ in range(2):
        policy = DiffusionRandomPolicy(checkpoint)
        policy.reset(EpisodeContext("x", core.route, 0.1, 7, env=core))
        outs.append(policy.proposals(obs))
    env.close()
    np.testing.assert_array_equal(outs[0], outs[1])


def test_labels_cached_per_data_and_vocabulary(checkpoint):
    cached = list((checkpoint / "work").glob("labels-*.npz"))
    assert len(cached) == 1
    with np.load(cached[0]) as data:
        assert set(LABEL_KEYS) <= set(data.files) and data["anchors"].shape == (40, 6, 2)


def test_openloop_report(checkpoint, collection):
    from learned.openloop import format_report, openloop_report, rollout_controls

    data_dir, _ = collection
    arrays, _ = load_collection(data_dir)
    model, _ = load_model(checkpoint)
    report = openloop_report(model, arrays, batch_size=7)
    assert report["samples"] == arrays["step"].shape[0]
    for key in ("traj_l2_1s", "traj_l2_3s", "dp_min_l2", "dp_spread"):
        assert np.isfinite(report[key]) and report[key] >= 0
    for key in ("ctrl_acc_brake", "ctrl_acc_throttle", "ctrl_acc_steer"):
        assert 0.0 <= report[key] <= 1.0
    assert "pi_dp min-over-N" in format_report(report)
    # the expert's own 10 Hz controls, rolled out, reproduce its realised future closely
    states = rollout_controls(arrays["ctrl_seq"][:, None].astype(float), arrays["ego"][:, 0])
    err = np.linalg.norm(states[:, 0, 1:, :2] - arrays["ego_future"][:, :10, :2], axis=-1)
    assert np.median(err[:, -1]) < 0.05


def test_brake_threshold_is_calibrated_on_validation(checkpoint):
    _, record = load_checkpoint(checkpoint)
    calibration = record["brake_calibration"]
    assert record["model"]["ctrl"]["brake_threshold"] == calibration["threshold"]
    assert 0.0 < calibration["threshold"] < 1.0


def test_score_weights_are_calibrated_on_validation(checkpoint, collection):
    _, record = load_checkpoint(checkpoint)
    calibration = record["score_calibration"]
    assert record["model"]["traj"]["score"] == calibration["weights"]
    assert calibration["pass_rate"] >= calibration["release"]["pass_rate"]
    model, _ = load_model(checkpoint)
    assert model.pi_traj.cfg.score.no_collision == calibration["weights"]["no_collision"]


def test_score_calibration_matches_a_direct_count(checkpoint, collection):
    """The pass rate of the chosen weights, recounted sample by sample with ``select``."""
    from learned.pi_traj import ScoreWeights

    data_dir, _ = collection
    model, _ = load_model(checkpoint)
    arrays = load_collection(data_dir)[0]
    labels = {k: np.ones((arrays["step"].shape[0], 40), dtype=np.float32) for k in LABEL_KEYS}
    labels["no_collision"][:, ::2] = 0.0  # every even anchor collides
    data = TrainingSet(arrays, labels)
    result = train_mod.calibrate_score_weights(model, data)
    weights = ScoreWeights(**result["weights"])
    passed = 0
    for i in range(len(data)):
        batch = data.batch(torch.tensor([i]))
        index, _ = model.pi_traj.select(model.pi_traj(*model.encoder(batch)), weights)
        passed += int(index.item()) % 2 == 1
    assert result["pass_rate"] == pytest.approx(passed / len(data))
    assert result["pass_rate"] >= result["release"]["pass_rate"]


def test_score_calibration_stays_near_the_expert(checkpoint):
    calibration = load_checkpoint(checkpoint)[1]["score_calibration"]
    bound = calibration["max_l2_ratio"] * calibration["release"]["l2"]
    assert calibration["l2"] <= bound + 1e-6


def test_recalibrate_rewrites_the_config_only(checkpoint, collection, tmp_path):
    import shutil

    data_dir, _ = collection
    copy = tmp_path / "ckpt"
    shutil.copytree(checkpoint, copy)
    (copy / "config.json").write_text(
        (copy / "config.json").read_text().replace('"score_calibration"', '"old_score"')
    )
    weights_before = (copy / WEIGHTS_NAME).read_bytes()
    result = train_mod.recalibrate(copy, data_dir, progress=False)
    _, record = load_checkpoint(copy)
    assert record["score_calibration"] == result["score_calibration"]
    assert record["model"]["traj"]["score"] == result["score_calibration"]["weights"]
    assert record["model"]["ctrl"]["brake_threshold"] == result["brake_calibration"]["threshold"]
    assert (copy / WEIGHTS_NAME).read_bytes() == weights_before


def test_recalibrate_refuses_another_collection(checkpoint, collection, tmp_path):
    import shutil

    data_dir, _ = collection
    copy = tmp_path / "ckpt"
    shutil.copytree(checkpoint, copy)
    config = json.loads((copy / "config.json").read_text())
    config["data"]["content_hash"] = "0" * 64
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="trained on 000000000000"):
        train_mod.recalibrate(copy, data_dir, progress=False)


def test_exclude_failed_keeps_only_completed_episodes(collection):
    import copy

    data_dir, manifest = collection
    arrays = load_collection(data_dir)[0]
    marked = copy.deepcopy(manifest)
    episodes = [e for shard in marked["shards"] for e in shard["episodes"]]
    for k, episode in enumerate(episodes):
        episode["success"] = k == 0  # only the first episode counts as completed
    first_seed = int(episodes[0]["seed"])
    everything = np.arange(arrays["step"].shape[0])
    kept = train_mod.successful_samples(arrays, marked, everything)
    np.testing.assert_array_equal(kept, everything[arrays["seed"] == first_seed])
    for episode in episodes:
        episode["success"] = False
    with pytest.raises(ValueError, match="no training sample"):
        train_mod.successful_samples(arrays, marked, everything)
    with pytest.raises(ValueError, match="exclude_failed must be a bool"):
        TrainConfig(exclude_failed="yes")


def test_vocabulary_is_fitted_on_the_training_episodes_only(checkpoint, collection):
    from learned.dataset import episode_split
    from learned.vocabulary import build_vocabulary

    data_dir, _ = collection
    arrays = load_collection(data_dir)[0]
    config = tiny_config()
    train_idx, val_idx = episode_split(arrays, config.val_fraction, config.seed)
    assert val_idx.size > 0
    state, record = load_checkpoint(checkpoint)
    assert record["vocabulary_fit"] == "train"
    expected = build_vocabulary(
        arrays["traj"][train_idx], config.vocab_size, seed=config.seed, extra=stop_anchors()
    )
    np.testing.assert_array_equal(state["pi_traj.anchors"].numpy(), expected)


def _with_seed(collection, tmp_path, seed):
    """A copy of the collection whose manifest claims to hold ``seed`` too."""
    import shutil

    data_dir, _ = collection
    copy = tmp_path / f"data-{seed}"
    shutil.copytree(data_dir, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["config"]["seeds"].append(seed)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    return copy


@pytest.mark.parametrize("seed", [5_003, 100_001, 200_002])
def test_training_refuses_a_collection_with_held_out_seeds(collection, tmp_path, seed):
    data = _with_seed(collection, tmp_path, seed)
    with pytest.raises(ValueError, match=f"hydranext train: seed {seed} lies in the"):
        train(data, tmp_path / "ckpt", tiny_config(steps=1), progress=False)


def test_calibration_refuses_evaluation_seeds(checkpoint, collection, tmp_path):
    data = _with_seed(collection, tmp_path, 100_001)
    with pytest.raises(ValueError, match="hydranext calibrate: seed 100001 lies in the eval"):
        train_mod.recalibrate(checkpoint, data, progress=False)
