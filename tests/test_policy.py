"""policy.py: the policy samples through model.py's one sampler (guided when it has a fusion module), round-trips
through a checkpoint folder, keeps frozen parts frozen, computes the teachers' targets with experts.py's functions,
evaluates with fixed noise, and is all eval.py / bench.py need (they never import the trainer).

References: model.py's XVLA.forward_vlm / sample_actions and fusion.py's guided_forward composed by hand, experts.py's
oracle functions called directly, the tensors saved before loading, and the source of eval.py / bench.py.
"""
import functools
import os
import numpy as np
import pytest
import torch

import experts
import policy as pol
from decoder import VisualThoughtDecoder, DecoderConfig
from fusion import GuidanceFusion, FusionConfig, guided_forward
from machinery.checkpoints import save_checkpoint
from model import XVLA, XVLAConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_policy(mode="concat", parts=("transformer", "decoder", "fusion")):
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    decs = torch.nn.ModuleDict({"cedirnet": VisualThoughtDecoder(DecoderConfig.preset("cedirnet-tiny"))})
    d = decs["cedirnet"].cfg
    fus = GuidanceFusion(FusionConfig(mode=mode, d_guide=d.d_t, hidden=cfg.hidden, n_guide=d.num_queries,
                                      layers=(1, 3))) if mode else None
    return pol.Policy(XVLA(cfg), decs, fus, "cedirnet", parts=parts)


def tiny_batch(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    S = cfg.image_size
    return {"images": torch.rand(B, 3, 3, S, S, generator=g), "image_mask": torch.tensor([[True, True, False]] * B),
            "input_ids": pol.make_tokenizer(cfg).encode_batch(["pick up the cloth"] * B, max_len=cfg.max_text_len),
            "domain_id": torch.full((B,), cfg.num_domains - 1), "proprio": torch.randn(B, 20, generator=g),
            "action": torch.randn(B, cfg.chunk, 20, generator=g), "episode_index": torch.arange(B),
            "frame_index": torch.arange(B) * 3}


def test_guided_sampling_is_models_one_sampler_through_the_fused_transformer(monkeypatch):
    p = tiny_policy().eval()
    x, batch = p.xvla, tiny_batch(p.xvla.cfg)
    eps = torch.randn(2, x.cfg.chunk, 20, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():                                                      # the reference, composed by hand
        vlm = x.forward_vlm(batch["input_ids"], batch["images"], batch["image_mask"])
        G = p.decoders["cedirnet"](vlm["vlm_features"])                       # Eq. 17 -> G (§5.3)
        ref = x.sample_actions(vlm, batch["domain_id"], batch["proprio"], eps=eps,
                               transformer=functools.partial(guided_forward, x.transformer, p.fusion, guidance=G))
        native = x.sample_actions(vlm, batch["domain_id"], batch["proprio"], eps=eps)
    calls = []
    real = XVLA.sample_actions
    monkeypatch.setattr(XVLA, "sample_actions", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    a = p.generate_actions(batch, eps=eps)
    assert calls == [1] and torch.equal(a, ref) and not torch.allclose(a, native)   # G changes the chunk
    assert a.shape == (2, x.cfg.chunk, 20) and ((a[..., 9] >= 0) & (a[..., 9] <= 1)).all()   # sigmoid gripper


def test_training_loss_is_flow_matching_through_models_denoiser():
    """Policy.forward's L_act terms = model.flow_matching_loss on XVLA.denoiser with the guided transformer."""
    from model import flow_matching_loss
    p = tiny_policy()
    x, batch = p.xvla, tiny_batch(p.xvla.cfg)
    t, eps = torch.full((2,), 0.3), torch.randn(2, x.cfg.chunk, 20)
    out = p(batch, t, eps)
    with torch.no_grad():
        p.eval()
        vlm = x.forward_vlm(batch["input_ids"], batch["images"], batch["image_mask"])
        G = p.decoders["cedirnet"](vlm["vlm_features"])
        ref = flow_matching_loss(x.denoiser(vlm, batch["domain_id"], batch["proprio"],
                                            functools.partial(guided_forward, x.transformer, p.fusion, guidance=G)),
                                 batch["action"], t=t, eps=eps)
    assert set(out) == set(pol.ACT_TERMS) and all(torch.allclose(out[k], ref[k]) for k in pol.ACT_TERMS)


def test_vision_dropout_hides_z_and_u_from_the_action_transformer_in_training_only():
    """vision_dropout (the study's explicit recipe): a dropped sample's action transformer gets zeros for Z and U,
    while the decoder's G still comes from the real Z; p close to 1 drops every sample, eval mode none."""
    from model import flow_matching_loss
    p = tiny_policy()
    x, batch = p.xvla, tiny_batch(p.xvla.cfg, B=3)
    t, eps = torch.full((3,), 0.6), torch.randn(3, x.cfg.chunk, 20, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        p.eval()
        vlm = x.forward_vlm(batch["input_ids"], batch["images"], batch["image_mask"])
        G = p.decoders["cedirnet"](vlm["vlm_features"])                       # from the real Z
        fwd = functools.partial(guided_forward, x.transformer, p.fusion, guidance=G)
        blind = {k: torch.zeros_like(v) for k, v in vlm.items()}
        ref_blind = flow_matching_loss(x.denoiser(blind, batch["domain_id"], batch["proprio"], fwd), batch["action"],
                                       t=t, eps=eps)
        ref_seen = flow_matching_loss(x.denoiser(vlm, batch["domain_id"], batch["proprio"], fwd), batch["action"],
                                      t=t, eps=eps)
        p.vision_dropout = 1 - 1e-9                                            # every u in [0, 1) below it
        batch["vision_u"] = torch.tensor([0.0, 0.5, 0.99])                     # train.py: machinery.runs.dropout_noise
        p.train()
        for m in (p.xvla.transformer, p.decoders, p.fusion):                   # no dropout noise in the comparison
            m.eval()
        dropped = p(batch, t, eps)
        p.eval()
        kept = p(batch, t, eps)                                                # evaluation never drops
    for k in pol.ACT_TERMS:
        assert torch.allclose(dropped[k], ref_blind[k]) and torch.allclose(kept[k], ref_seen[k])
    assert not torch.allclose(ref_blind["position_loss"], ref_seen["position_loss"])   # the test can tell them apart


def test_frozen_parts_run_in_eval_mode_and_get_no_gradient():
    p = pol.Policy(XVLA(XVLAConfig.preset("tiny")), parts={"transformer"}).train()
    assert p.training and p.xvla.transformer.training and not p.xvla.vlm.training
    assert not any(q.requires_grad for q in p.xvla.vlm.parameters())
    assert all(q.requires_grad for q in p.xvla.transformer.parameters())
    assert set(p.part_modules()) == {"vlm", "transformer"}                    # no decoder, no fusion


def test_cache_z_is_exact_and_only_for_a_frozen_vlm():
    p = tiny_policy(parts=("decoder",)).eval()
    cached = tiny_policy(parts=("decoder",)).eval()
    cached.z_cache = {}
    batch = tiny_batch(p.xvla.cfg)
    a, b = p.vlm(batch), cached.vlm(batch)
    assert len(cached.z_cache) == 2 and torch.allclose(a["vlm_features"], b["vlm_features"])
    batch2 = dict(batch, images=torch.zeros_like(batch["images"]))           # same frame keys: served from cache
    assert torch.equal(cached.vlm(batch2)["vlm_features"], b["vlm_features"])
    trained = pol.Policy(XVLA(XVLAConfig.preset("tiny")), parts={"vlm"}, cache_z=True)
    trained.vlm(batch)
    assert trained.z_cache == {}                                               # a training VLM is never cached


def test_checkpoint_round_trip_through_load_policy(tmp_path):
    p = tiny_policy("selected-gated").eval()
    tensors = p.checkpoint_tensors()
    assert {k.split(".")[0] for k in tensors} == {"model", "decoder", "fusion"}
    save_checkpoint(str(tmp_path), tensors, {"model": p.xvla.cfg.to_dict(), "fusion": p.fusion.cfg.to_dict(),
                                             "decoders": {"cedirnet": p.decoders["cedirnet"].cfg.to_dict()},
                                             "guide_source": "cedirnet"})
    q, _ = pol.load_policy(str(tmp_path))
    assert not q.training and q.fusion.cfg == p.fusion.cfg
    assert all(torch.equal(v, q.checkpoint_tensors()[k]) for k, v in tensors.items())
    batch, eps = tiny_batch(p.xvla.cfg), torch.randn(2, p.xvla.cfg.chunk, 20)
    assert torch.equal(p.generate_actions(batch, eps=eps), q.generate_actions(batch, eps=eps))


def test_teachers_are_experts_oracles_computed_once_per_frame():
    p = tiny_policy(None)
    p.decoders["dino"] = VisualThoughtDecoder(DecoderConfig.preset("dino-tiny"))
    rng = np.random.default_rng(0)
    batch = dict(tiny_batch(p.xvla.cfg), corners_px=torch.from_numpy(rng.uniform(2, 30, (2, 4, 2)).astype(np.float32)),
                 segmentation=torch.from_numpy(rng.integers(0, 7, (2, 32, 32))).long())
    teach = pol.Teachers(p.decoders, num_classes=9)
    out = teach(batch, "cpu")
    for i in range(2):
        Y, V = experts.oracle_direction_targets(batch["corners_px"][i].numpy(), 32, 32)
        assert np.array_equal(out["cedirnet"][0][i].numpy(), Y) and np.array_equal(out["cedirnet"][1][i].numpy(), V)
        E = experts.oracle_semantic_patch_features(batch["segmentation"][i].numpy(), (4, 4), 9, 32)
        assert np.array_equal(out["dino"][0][i].numpy(), E) and out["dino"][1] is None
    misses = teach.cache.misses
    teach(batch, "cpu")
    assert teach.cache.misses == misses and teach.cache.hits >= 4              # cached per (episode, frame)
    with pytest.raises(ValueError, match="corners_px annotations"):
        teach({k: v for k, v in batch.items() if k != "corners_px"}, "cpu")


def test_evaluate_uses_fixed_noise_and_batch_weighted_means():
    p = tiny_policy(None, parts=("transformer",))
    batches = [tiny_batch(p.xvla.cfg, B=2, seed=0), tiny_batch(p.xvla.cfg, B=1, seed=1)]
    res = pol.evaluate(p, batches, None, "cpu", 29, 10, seed=5)
    assert res == pol.evaluate(p, batches, None, "cpu", 29, 10, seed=5) and res["samples"] == 3
    ref = []
    with torch.no_grad():
        for i, b in enumerate(batches):
            t, eps = pol.flow_noise(5 + 7, 10 ** 6, i, torch.arange(len(b["action"])), len(b["action"]),
                                    p.xvla.cfg.chunk, 20, "cpu")
            ref.append({k: float(v) for k, v in p.eval()(pol.to_device(b, "cpu", 29), t, eps).items()})
    for k in pol.ACT_TERMS:
        assert res[k] == pytest.approx((2 * ref[0][k] + ref[1][k]) / 3, rel=1e-6)
    assert res["act"] == pytest.approx(sum(res[k] for k in pol.ACT_TERMS))
    assert pol.evaluate(p, batches, None, "cpu", 29, 1, seed=5)["samples"] == 2   # max_batches


def test_to_device_refuses_non_finite_inputs_naming_field_and_frame():
    batch = tiny_batch(XVLAConfig.preset("tiny"))
    batch["proprio"][1, 3] = float("inf")
    with pytest.raises(ValueError, match=r"^batch field 'proprio' holds NaN/inf at episode 1 frame 3;"):
        pol.to_device(batch, "cpu", 29)
    assert pol.to_device(tiny_batch(XVLAConfig.preset("tiny")), "cpu", 7)["domain_id"].tolist() == [7, 7]


def test_flow_noise_is_keyed_by_global_position():
    t, eps = pol.flow_noise(1, 5, 0, torch.arange(8), 8, 30, 20, "cpu")
    t1, e1 = pol.flow_noise(1, 5, 0, torch.tensor([1, 3, 5, 7]), 8, 30, 20, "cpu")   # rank 1 of 2
    assert torch.equal(t1, t[1::2]) and torch.equal(e1, eps[1::2])
    gaps = torch.sort(t).values.diff()
    assert torch.allclose(gaps, torch.full_like(gaps, 1 / 8), atol=1e-5)     # stratified: evenly spaced (facts X3)


def test_make_tokenizer_and_to_uint8():
    from machinery.tokenizers import WordTokenizer
    from machinery.images import IMAGENET_MEAN, IMAGENET_STD
    assert isinstance(pol.make_tokenizer(XVLAConfig.preset("tiny")), WordTokenizer)
    with pytest.raises(FileNotFoundError, match="BART tokenizer"):
        pol.make_tokenizer(XVLAConfig.preset("full"))
    img = torch.tensor([[0.0, 1.0, 0.5]]).T.view(1, 3, 1, 1)                  # raw RGB in [0, 1]
    norm = (img - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    assert pol.to_uint8(norm).flatten().tolist() == [0, 255, 128]             # (1, S, S, 3), rounded


def test_eval_and_bench_run_policies_without_the_trainer(tmp_path):
    """No module a policy runs through imports train.py (checked on the source, every import statement), and
    eval.py's CheckpointPolicy acts from a checkpoint folder through policy.py."""
    import ast
    import eval as ev
    for f in ("eval.py", "bench.py", "policy.py", "model.py", "decoder.py", "fusion.py", "data.py", "sim.py",
              "robot.py", "experts.py"):
        tree = ast.parse(open(os.path.join(ROOT, f)).read())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names} | \
                {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert "train" not in names and "distill" not in names, f
    p = tiny_policy(None, parts=())
    save_checkpoint(str(tmp_path), p.checkpoint_tensors(), {
        "model": p.xvla.cfg.to_dict(), "norm_stats": {"proprio_mean": [0.0] * 20, "proprio_std": [1.0] * 20},
        "decoders": {"cedirnet": p.decoders["cedirnet"].cfg.to_dict()}})
    cp, S = ev.CheckpointPolicy(str(tmp_path)), 64
    obs = dict(primary=np.zeros((S, S, 3), np.uint8), wrist=np.zeros((S, S, 3), np.uint8),
               state_ee6d=np.zeros(20, np.float32), instruction="pick up the cloth")
    assert isinstance(cp.policy, pol.Policy) and cp.act([None], [obs]).shape == (1, p.xvla.cfg.chunk, 20)
    # the live proprio is built as TrainView builds training proprio: the gripper (dim 9) binarised at 0.5 before
    # normalisation (a continuous 0.7 from the world's state becomes 1, as in every training sample)
    state = np.zeros(20, np.float32)
    state[:3], state[9] = (0.2, -0.1, 0.05), 0.7
    got = cp.batch([dict(obs, state_ee6d=state)])["proprio"][0].numpy()
    want = state.copy()
    want[9] = 1.0
    np.testing.assert_allclose(got, want, atol=1e-7)
