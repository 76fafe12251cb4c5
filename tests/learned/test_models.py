"""Scene encoder, normaliser and the three decoders: shapes, masks, invariances, sampling."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest
import torch

from learned.encoder import (
    STATUS_EGO_FEATURES,
    SceneEncoder,
    SceneEncoderConfig,
    attend,
    attention_bias,
)
from learned.model import ModelConfig
from learned.normalizer import FeatureNormalizer, NormalizerConfig
from learned.pi_ctrl import ControlDecoder, ControlDecoderConfig
from learned.pi_dp import DiffusionPolicy, DiffusionPolicyConfig, decode_actions, encode_actions
from learned.pi_traj import (
    LEGACY_METRIC_HEADS,
    METRIC_HEADS,
    OUTPUT_KEYS,
    ScoreWeights,
    TrajectoryDecoder,
    TrajectoryDecoderConfig,
)
from sim.observation import AGENT_FEATURES, EGO_FEATURES, LANE_FEATURES

D = 16
K, M, P, R = 16, 10, 20, 10


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny models: intra-op threads only add synchronisation (20x slower on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_batch(b: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    agent_mask = torch.rand(b, K, generator=g) < 0.5
    agent_mask[:, 0] = True
    lane_mask = torch.rand(b, M, P, generator=g) < 0.7
    lane_mask[:, -2:] = False  # two lanes with no valid point at all
    return {
        "ego": torch.randn(b, len(EGO_FEATURES), generator=g),
        "agents": torch.randn(b, K, len(AGENT_FEATURES), generator=g) * 10,
        "agent_mask": agent_mask,
        "lanes": torch.randn(b, M, P, len(LANE_FEATURES), generator=g) * 10,
        "lane_mask": lane_mask,
        "route": torch.randn(b, R, 2, generator=g) * 10,
    }


def perturb_masked(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = dict(batch)
    out["agents"] = torch.where(batch["agent_mask"][..., None], batch["agents"], 1e4)
    out["lanes"] = torch.where(batch["lane_mask"][..., None], batch["lanes"], -7e3)
    return out


def tiny_encoder() -> SceneEncoder:
    torch.manual_seed(0)
    return SceneEncoder(SceneEncoderConfig(d_model=D, heads=2, layers=1, lane_hidden=8)).eval()


def tiny_traj(v: int = 32, seed: int = 1) -> TrajectoryDecoder:
    torch.manual_seed(seed)
    anchors = torch.randn(v, 6, 2) * 5
    cfg = TrajectoryDecoderConfig(d_model=D, heads=2, layers=1, vocab_size=v)
    return TrajectoryDecoder(cfg, anchors).eval()


def tiny_ctrl() -> ControlDecoder:
    torch.manual_seed(2)
    return ControlDecoder(ControlDecoderConfig(d_model=D, heads=2, layers=1)).eval()


def tiny_dp(**kw) -> DiffusionPolicy:
    torch.manual_seed(3)
    cfg = DiffusionPolicyConfig(d_model=D, heads=2, layers=1, **{"inference_steps": 5, **kw})
    return DiffusionPolicy(cfg).eval()


def random_scene(b: int = 2, t: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    pad = torch.rand(b, t, generator=g) < 0.4
    pad[:, 0] = False
    tokens = torch.randn(b, t, D, generator=g).masked_fill(pad[..., None], 0.0)
    return tokens, pad, torch.randn(b, D, generator=g)


# ------------------------------------------------------------------ normaliser
def test_normalizer_fit_ignores_masked_entries():
    batch = make_batch(40, seed=5)
    arrays = {k: v.numpy() for k, v in batch.items()}
    # garbage in masked entries must not move the statistics
    arrays["agents"] = np.where(arrays["agent_mask"][..., None], arrays["agents"], 1e6)
    arrays["lanes"] = np.where(arrays["lane_mask"][..., None], arrays["lanes"], -1e6)
    norm = FeatureNormalizer().fit(arrays)
    valid_agents = arrays["agents"][arrays["agent_mask"]]
    x = AGENT_FEATURES.index("x")
    np.testing.assert_allclose(norm.agents_mean[x].item(), valid_agents[:, x].mean(), rtol=1e-5)
    np.testing.assert_allclose(norm.agents_std[x].item(), valid_agents[:, x].std(), rtol=1e-5)
    valid_lanes = arrays["lanes"][arrays["lane_mask"]]
    ly = LANE_FEATURES.index("y")
    np.testing.assert_allclose(norm.lanes_mean[ly].item(), valid_lanes[:, ly].mean(), rtol=1e-5)
    # unscaled features keep the identity
    for group, name in (("agents", "cos_yaw"), ("ego", "nav_left"), ("agents", "is_static")):
        names = {"agents": AGENT_FEATURES, "ego": EGO_FEATURES}[group]
        i = names.index(name)
        assert getattr(norm, f"{group}_mean")[i].item() == 0.0
        assert getattr(norm, f"{group}_std")[i].item() == 1.0
    assert bool(norm.fitted)


def test_normalizer_std_floor_and_masked_outputs_zero():
    batch = make_batch(8)
    arrays = {k: v.numpy() for k, v in batch.items()}
    arrays["ego"][:, EGO_FEATURES.index("speed_limit")] = 20.0  # constant feature
    norm = FeatureNormalizer(NormalizerConfig(std_floor=1e-3)).fit(arrays)
    assert norm.ego_std[EGO_FEATURES.index("speed_limit")].item() == pytest.approx(1e-3)
    out = norm(batch)
    assert torch.all(out["agents"][~batch["agent_mask"]] == 0)
    assert torch.all(out["lanes"][~batch["lane_mask"]] == 0)
    assert out["agent_mask"] is batch["agent_mask"]  # other keys pass through


def test_normalizer_state_dict_round_trip():
    batch = make_batch(8)
    norm = FeatureNormalizer().fit({k: v.numpy() for k, v in batch.items()})
    state = norm.state_dict()
    for key in ("ego_mean", "ego_std", "agents_mean", "lanes_std", "route_mean", "fitted"):
        assert key in state
    fresh = FeatureNormalizer()
    fresh.load_state_dict(state)
    torch.testing.assert_close(fresh(batch)["agents"], norm(batch)["agents"])


def test_normalizer_config_validation():
    with pytest.raises(ValueError, match="std_floor"):
        NormalizerConfig(std_floor=0.0)
    with pytest.raises(ValueError, match="agents.bogus"):
        NormalizerConfig(unscaled=("agents.bogus",))
    with pytest.raises(ValueError, match="'ego'"):
        FeatureNormalizer().fit({"agents": np.zeros((1, K, 9))})


# ------------------------------------------------------------------ encoder
def test_encoder_shapes_and_padding():
    enc = tiny_encoder()
    batch = make_batch(3)
    with torch.no_grad():
        tokens, pad, ego = enc(batch)
    t = enc.cfg.num_tokens
    assert tokens.shape == (3, t, D) and pad.shape == (3, t) and ego.shape == (3, D)
    assert pad.dtype == torch.bool
    assert not pad[:, :2].any()  # ego and route always valid
    torch.testing.assert_close(pad[:, 2 : 2 + K], ~batch["agent_mask"])
    torch.testing.assert_close(pad[:, 2 + K :], ~batch["lane_mask"].any(-1))
    assert torch.all(tokens[pad] == 0)
    torch.testing.assert_close(ego, tokens[:, 0])


def test_encoder_ignores_masked_inputs():
    enc = tiny_encoder()
    batch = make_batch(3)
    with torch.no_grad():
        a = enc(batch)
        b = enc(perturb_masked(batch))
    torch.testing.assert_close(a.tokens, b.tokens, rtol=0, atol=1e-6)
    torch.testing.assert_close(a.ego, b.ego, rtol=0, atol=1e-6)


def test_encoder_all_masked_row_is_finite():
    enc = tiny_encoder()
    batch = make_batch(2)
    batch["agent_mask"][:] = False
    batch["lane_mask"][:] = False
    with torch.no_grad():
        tokens, pad, ego = enc(batch)
    assert torch.isfinite(tokens).all() and torch.isfinite(ego).all()
    assert pad[:, 2:].all()


def test_encoder_gradients_finite_with_empty_lanes():
    torch.manual_seed(0)
    enc = SceneEncoder(SceneEncoderConfig(d_model=D, heads=2, layers=1, lane_hidden=8))
    batch = make_batch(2)
    batch["lane_mask"][0] = False  # one sample without any lane point
    tokens, _, ego = enc(batch)
    (tokens.square().sum() + ego.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in enc.parameters() if p.grad is not None)


def test_attend_matches_sdpa():
    """The CPU attention path equals torch's scaled_dot_product_attention (used on GPU)."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(6, n, 8, generator=g) for n in (5, 7, 7))
    pad = torch.rand(3, 7, generator=g) < 0.5
    pad[1] = True  # an all-padding row: guarded, attends to everything
    bias = attention_bias(pad, heads=2)
    expected = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    torch.testing.assert_close(attend(q, k, v, bias), expected, atol=1e-5, rtol=1e-5)
    plain = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(attend(q, k, v, None), plain, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(attend(q, k, v, bias)).all()


def test_encoder_shape_errors_name_the_field():
    enc = tiny_encoder()
    batch = make_batch(2)
    bad = dict(batch, agents=batch["agents"][:, :5])
    with pytest.raises(ValueError, match="agents"):
        enc(bad)
    with pytest.raises(ValueError, match="lane_mask"):
        enc(dict(batch, lane_mask=batch["lane_mask"].float()))
    with pytest.raises(ValueError, match="route"):
        enc({k: v for k, v in batch.items() if k != "route"})
    with pytest.raises(ValueError, match="heads"):
        SceneEncoderConfig(d_model=10, heads=4)


# ------------------------------------------------------------------ decoders and padding
def test_decoders_ignore_padding_tokens():
    traj, ctrl, dp = tiny_traj(), tiny_ctrl(), tiny_dp()
    tokens, pad, ego = random_scene()
    noisy_tokens = tokens + 50.0 * pad[..., None] * torch.randn_like(tokens)
    noisy = torch.randn(2, 4, 10, 2)
    t = torch.tensor([3, 70])
    with torch.no_grad():
        for name in OUTPUT_KEYS:
            torch.testing.assert_close(
                traj(tokens, pad, ego)[name], traj(noisy_tokens, pad, ego)[name], atol=1e-6, rtol=0
            )
        for name, value in ctrl(tokens, pad, ego).items():
            torch.testing.assert_close(value, ctrl(noisy_tokens, pad, ego)[name], atol=1e-6, rtol=0)
        torch.testing.assert_close(
            dp(noisy, t, tokens, pad, ego), dp(noisy, t, noisy_tokens, pad, ego), atol=1e-6, rtol=0
        )


def test_full_pipeline_ignores_masked_inputs():
    enc, traj = tiny_encoder(), tiny_traj()
    batch = make_batch(2)
    with torch.no_grad():
        a = traj(*enc(batch))
        b = traj(*enc(perturb_masked(batch)))
    torch.testing.assert_close(a["imitation"], b["imitation"], atol=1e-5, rtol=0)


# ------------------------------------------------------------------ pi_traj
def test_traj_vocab_4096_forward_and_select():
    traj = tiny_traj(v=4096)
    tokens, pad, ego = random_scene()
    with torch.inference_mode():
        out = traj(tokens, pad, ego)
        index, chosen = traj.select(out)
    assert set(out) == set(OUTPUT_KEYS)
    assert all(v.shape == (2, 4096) for v in out.values())
    assert index.shape == (2,) and chosen.shape == (2, 6, 2)
    torch.testing.assert_close(chosen, traj.anchors[index])


def test_traj_anchors_scored_independently():
    traj = tiny_traj(v=64)
    tokens, pad, ego = random_scene()
    perm = torch.randperm(64, generator=torch.Generator().manual_seed(0))
    permuted = TrajectoryDecoder(traj.cfg, traj.anchors[perm])
    permuted.load_state_dict({**traj.state_dict(), "anchors": traj.anchors[perm]})
    with torch.no_grad():
        a = traj(tokens, pad, ego)
        b = permuted.eval()(tokens, pad, ego)
        # and a vocabulary of one anchor scores it as in the full vocabulary
        single_cfg = TrajectoryDecoderConfig(d_model=D, heads=2, layers=1, vocab_size=1)
        single = TrajectoryDecoder(single_cfg, traj.anchors[5:6])
        single.load_state_dict({**traj.state_dict(), "anchors": traj.anchors[5:6]})
        c = single.eval()(tokens, pad, ego)
    for name in OUTPUT_KEYS:
        torch.testing.assert_close(b[name], a[name][:, perm], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(c[name][:, 0], a[name][:, 5], atol=1e-5, rtol=1e-5)


def test_traj_score_formula_and_weights():
    traj = tiny_traj(v=8)
    g = torch.Generator().manual_seed(4)
    out = {name: torch.randn(2, 8, generator=g) for name in OUTPUT_KEYS}
    expected = 0.5 * torch.log_softmax(out["imitation"], -1)
    for name in METRIC_HEADS:
        expected = expected + 0.1 * torch.log(torch.sigmoid(out[name]))
    torch.testing.assert_close(traj.score(out), expected)
    only_imi = ScoreWeights(
        imitation=1.0,
        no_collision=0.0,
        lane_keeping=0.0,
        progress=0.0,
        speed_limit=0.0,
        right_of_way=0.0,
    )
    index, _ = traj.select(out, only_imi)
    torch.testing.assert_close(index, out["imitation"].argmax(-1))
    with pytest.raises(ValueError, match="progress"):
        ScoreWeights(progress=-1.0)


def test_traj_metric_heads_follow_the_config():
    legacy_cfg = TrajectoryDecoderConfig(
        d_model=D, heads=2, vocab_size=8, metrics=LEGACY_METRIC_HEADS
    )
    legacy = TrajectoryDecoder(legacy_cfg, torch.randn(8, 6, 2))
    tokens, pad, ego = random_scene()
    with torch.no_grad():
        out = legacy(tokens, pad, ego)
    assert set(out) == {"imitation", *LEGACY_METRIC_HEADS}
    assert legacy.head.out_features == 1 + len(LEGACY_METRIC_HEADS)
    # the score uses the heads the decoder has; a weight of a missing head is ignored
    expected = 0.5 * torch.log_softmax(out["imitation"], -1)
    for name in LEGACY_METRIC_HEADS:
        expected = expected + 0.1 * torch.log(torch.sigmoid(out[name]))
    torch.testing.assert_close(legacy.score(out, ScoreWeights(speed_limit=5.0)), expected)
    for bad in ((), ("progress", "no_collision"), ("no_collision", "speed"), ("progress",) * 2):
        with pytest.raises(ValueError, match="metrics"):
            TrajectoryDecoderConfig(metrics=bad)


def test_encoder_reads_only_its_ego_features():
    enc = tiny_encoder()
    assert enc.cfg.ego_features == STATUS_EGO_FEATURES
    assert "accel" not in STATUS_EGO_FEATURES and "speed" in STATUS_EGO_FEATURES
    batch = make_batch(2)
    changed = dict(batch, ego=batch["ego"].clone())
    for name in ("accel", "yaw_rate", "wheel_angle"):
        changed["ego"][:, EGO_FEATURES.index(name)] += 5.0
    with torch.no_grad():
        torch.testing.assert_close(enc(batch).tokens, enc(changed).tokens)
        full_cfg = SceneEncoderConfig(
            d_model=D, heads=2, layers=1, lane_hidden=8, ego_features=EGO_FEATURES
        )
        full = SceneEncoder(full_cfg).eval()
        assert not torch.allclose(full(batch).tokens, full(changed).tokens)
    for bad in ((), ("accel", "speed"), ("speed", "odometer")):
        with pytest.raises(ValueError, match="ego_features"):
            SceneEncoderConfig(ego_features=bad)


def test_model_config_without_metric_heads_is_a_legacy_checkpoint():
    new = ModelConfig.sized(16, 8)
    assert new.traj.metrics == METRIC_HEADS
    data = json.loads(json.dumps(new.to_json()))
    assert ModelConfig.from_json(data) == new
    data["traj"].pop("metrics")
    data["encoder"].pop("ego_features")
    old = ModelConfig.from_json(data)
    assert old.traj.metrics == LEGACY_METRIC_HEADS
    assert old.encoder.ego_features == EGO_FEATURES


def test_traj_rebuilt_from_config_and_state_dict():
    traj = tiny_traj(v=16)
    cfg = TrajectoryDecoderConfig(**json.loads(json.dumps(asdict(traj.cfg))))
    assert cfg == traj.cfg
    rebuilt = TrajectoryDecoder(cfg)  # zero anchors until the state dict arrives
    rebuilt.load_state_dict(traj.state_dict())
    tokens, pad, ego = random_scene()
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.eval()(tokens, pad, ego), traj(tokens, pad, ego))
    with pytest.raises(ValueError, match="anchors"):
        TrajectoryDecoder(cfg, torch.zeros(15, 6, 2))


def test_traj_input_shape_errors():
    traj = tiny_traj()
    tokens, pad, ego = random_scene()
    with pytest.raises(ValueError, match="ego_token"):
        traj(tokens, pad, ego[:1])
    with pytest.raises(ValueError, match="pad_mask"):
        traj(tokens, pad.float(), ego)
    with pytest.raises(ValueError, match="tokens"):
        traj(tokens[..., :8], pad, ego)


# ------------------------------------------------------------------ pi_ctrl
def test_ctrl_shapes_and_decode():
    ctrl = tiny_ctrl()
    cfg = ctrl.cfg
    tokens, pad, ego = random_scene()
    with torch.no_grad():
        out = ctrl(tokens, pad, ego)
    nt, ns = len(cfg.throttle_bins), len(cfg.steer_bins)
    assert out["brake"].shape == (2, 4)
    assert out["throttle"].shape == (2, 4, nt) and out["steer"].shape == (2, 4, ns)
    # hand-made logits: step 0 brakes (p = 0.73 > 0.6), step 1 does not (p = 0.5)
    logits = {
        "brake": torch.tensor([[1.0, 0.0, -3.0, 0.3]]),  # p(0.3) = 0.574 < 0.6
        "throttle": torch.zeros(1, 4, nt).index_fill(2, torch.tensor([3]), 5.0),
        "steer": torch.zeros(1, 4, ns).index_fill(
            2, torch.tensor([cfg.steer_bins.index(-0.5)]), 5.0
        ),
    }
    dec = ctrl.decode(logits)
    controls = dec["controls"]
    assert controls.shape == (1, 4, 3)
    torch.testing.assert_close(controls[0, :, 0], torch.tensor([1.0, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(controls[0, :, 1], torch.tensor([0.0, 0.7, 0.7, 0.7]))
    torch.testing.assert_close(controls[0, :, 2], torch.full((4,), -0.5))
    torch.testing.assert_close(dec["brake_prob"], torch.sigmoid(logits["brake"]))
    torch.testing.assert_close(dec["throttle_prob"].sum(-1), torch.ones(1, 4))
    assert dec["steer_prob"].shape == (1, 4, ns)


def test_ctrl_targets_nearest_bin():
    ctrl = tiny_ctrl()
    c = torch.tensor([[[1.0, 0.0, 0.05], [0.0, 0.62, -0.45], [0.0, 0.9, 0.69], [0.0, 0.1, -1.0]]])
    tgt = ctrl.targets(c)
    torch.testing.assert_close(tgt["brake"], torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    torch.testing.assert_close(tgt["throttle_idx"], torch.tensor([[0, 3, 4, 0]]))
    steer_bins = torch.tensor(ctrl.cfg.steer_bins)
    torch.testing.assert_close(
        steer_bins[tgt["steer_idx"][0]], torch.tensor([0.0, -0.5, 0.7, -1.0])
    )


def test_ctrl_bins_reach_full_lock():
    # the expert steers at full lock in tight turns; the decoder must be able to say so
    cfg = ControlDecoderConfig()
    assert min(cfg.steer_bins) == -1.0 and max(cfg.steer_bins) == 1.0


def test_ctrl_config_validation():
    cfg = ControlDecoderConfig()
    assert cfg.steer_bins == tuple(-s for s in reversed(cfg.steer_bins))  # symmetric
    with pytest.raises(ValueError, match="steer_bins"):
        ControlDecoderConfig(steer_bins=(0.1, 0.0))
    with pytest.raises(ValueError, match="throttle_bins"):
        ControlDecoderConfig(throttle_bins=(-0.2, 0.5))
    with pytest.raises(ValueError, match="brake_threshold"):
        ControlDecoderConfig(brake_threshold=1.5)


# ------------------------------------------------------------------ pi_dp
def test_dp_sampling_is_deterministic_per_seed():
    dp = tiny_dp()
    tokens, pad, ego = random_scene()
    with torch.inference_mode():
        a = dp.sample(tokens, pad, ego, 6, torch.Generator().manual_seed(7))
        b = dp.sample(tokens, pad, ego, 6, torch.Generator().manual_seed(7))
        c = dp.sample(tokens, pad, ego, 6, torch.Generator().manual_seed(8))
    assert a.shape == (2, 6, 10, 2)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    assert not torch.allclose(a[:, 0], a[:, 1])  # the proposals differ


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_dp_samplers_run_within_clip_range(sampler):
    dp = tiny_dp(sampler=sampler)
    tokens, pad, ego = random_scene()
    with torch.inference_mode():
        x = dp.sample(tokens, pad, ego, 4, torch.Generator().manual_seed(0))
        y = dp.sample(tokens, pad, ego, 4, torch.Generator().manual_seed(0))
    assert x.shape == (2, 4, 10, 2)
    assert torch.isfinite(x).all() and x.abs().max() <= 1.0
    torch.testing.assert_close(x, y, rtol=0, atol=0)  # DDPM step noise comes from the generator
    assert len(dp.sampler.timesteps) == 5


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("steps", [5, 10, 20])
def test_ddim_shortcut_is_bit_identical_to_diffusers_step(monkeypatch, clip, steps):
    """The precomputed eta = 0 DDIM coefficients give exactly diffusers' samples."""
    import learned.pi_dp as pi_dp

    dp = tiny_dp(sampler="ddim", inference_steps=steps, clip_sample=clip)
    tokens, pad, ego = random_scene()
    with torch.inference_mode():
        fast = dp.sample(tokens, pad, ego, 5, torch.Generator().manual_seed(3))
        assert pi_dp._deterministic_ddim(dp.sampler, 0.0) is not None
        monkeypatch.setattr(pi_dp, "_deterministic_ddim", lambda sched, eta: None)
        reference = dp.sample(tokens, pad, ego, 5, torch.Generator().manual_seed(3))
    assert torch.equal(fast, reference)


def test_ddim_shortcut_declines_where_it_does_not_hold():
    from learned.pi_dp import _deterministic_ddim

    dp = tiny_dp(sampler="ddim")
    assert _deterministic_ddim(dp.sampler, 0.5) is None  # eta > 0 draws noise


def test_dp_proposals_are_batched_consistently():
    """One batched call equals the per-sample calls (the scene broadcast is exact)."""
    dp = tiny_dp()
    tokens, pad, ego = random_scene()
    noisy = torch.randn(2, 3, 10, 2)
    with torch.no_grad():
        joint = dp(noisy, torch.tensor(40), tokens, pad, ego)
        for i in range(2):
            for j in range(3):
                alone = dp(noisy[i : i + 1, j], torch.tensor([40]), tokens[i : i + 1],
                           pad[i : i + 1], ego[i : i + 1])  # fmt: skip
                torch.testing.assert_close(joint[i, j], alone[0], atol=1e-5, rtol=1e-5)


def test_dp_forward_shapes_and_errors():
    dp = tiny_dp()
    tokens, pad, ego = random_scene()
    with torch.no_grad():
        assert dp(torch.randn(2, 10, 2), torch.tensor([1, 2]), tokens, pad, ego).shape == (2, 10, 2)
        out = dp(torch.randn(2, 5, 10, 2), torch.randint(0, 100, (2, 5)), tokens, pad, ego)
    assert out.shape == (2, 5, 10, 2)
    with pytest.raises(ValueError, match="noisy"):
        dp(torch.randn(2, 9, 2), torch.tensor([1, 2]), tokens, pad, ego)
    with pytest.raises(ValueError, match="timesteps"):
        dp(torch.randn(2, 10, 2), torch.tensor([1, 2, 3]), tokens, pad, ego)
    with pytest.raises(ValueError, match="sampler"):
        DiffusionPolicyConfig(sampler="euler")
    with pytest.raises(ValueError, match="inference_steps"):
        DiffusionPolicyConfig(inference_steps=200)


def test_encode_decode_actions_round_trip():
    ctrl = torch.tensor(
        [[[1.0, 0.0, 0.3], [0.0, 0.4, -0.2], [0.0, 1.0, 1.0], [1.0, 0.0, -1.0]]]
    ).expand(2, 4, 3)
    actions = encode_actions(ctrl)
    assert actions.shape == (2, 4, 2)
    torch.testing.assert_close(actions[0, :, 0], torch.tensor([-1.0, 0.4, 1.0, -1.0]))
    torch.testing.assert_close(decode_actions(actions), ctrl)
    # decoding clips and thresholds: -0.4 coasts (no brake, throttle 0), -0.6 brakes
    dec = decode_actions(torch.tensor([[-0.4, 1.5], [-0.6, -2.0], [1.3, 0.0]]))
    torch.testing.assert_close(
        dec, torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    )


def test_configs_are_json_serialisable():
    for cls in (
        NormalizerConfig,
        SceneEncoderConfig,
        TrajectoryDecoderConfig,
        ControlDecoderConfig,
        DiffusionPolicyConfig,
    ):
        cfg = cls()
        again = cls(**json.loads(json.dumps(asdict(cfg))))
        assert again == cfg, cls.__name__
