"""fusion.py: the guided action transformer (thesis §5, Eq. 31-35) on model.py's real tiny SoftPromptedTransformer.

References used: the native transformer itself (guidance off must equal it bit for bit), the block inputs of a
native run recorded with hooks, the sequence layout of Eq. 32/35 written out by hand from embed()'s output, and
two invariances (no positions on G at init -> permuting G's tokens changes nothing; the zero-initialised gate
gives alpha = 0.5, so gated concat equals plain concat of G/2 when P_g has no bias), and the limits of the
selected-layer gate (alpha -> 0: the native block; alpha = 1: ungated `selected`).
"""
import pytest
import torch

from model import XVLA, XVLAConfig
from fusion import MODES, FusionConfig, GuidanceFusion, GuidedTransformer, guided_forward


B, N_Z, N_U = 2, 11, 7


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    tr = XVLA(cfg).transformer.eval()                         # tiny preset: dropout 0, eval anyway
    g = torch.Generator().manual_seed(1)
    inputs = (torch.tensor([29, 3]), torch.randn(B, N_Z, cfg.d_model, generator=g),
              torch.randn(B, N_U, cfg.d_model, generator=g), torch.randn(B, cfg.chunk, 20, generator=g),
              torch.randn(B, 20, generator=g), torch.tensor([0.3, 0.85]))
    fcfg = FusionConfig.preset("tiny", hidden=cfg.hidden)
    G = torch.randn(B, fcfg.n_guide, fcfg.d_guide, generator=g)
    T = cfg.chunk + N_Z + N_U + cfg.len_soft_prompts          # native sequence length (Eq. 14)
    return cfg, tr, inputs, G, T


def fusion(cfg, mode, seed=0, **kw):
    torch.manual_seed(seed)
    return GuidanceFusion(FusionConfig.preset("tiny", mode=mode, hidden=cfg.hidden, **kw))


def block_inputs(tr, fn):
    seen = []
    hooks = [b.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach().clone())) for b in tr.blocks]
    try:
        out = fn()
    finally:
        for h in hooks:
            h.remove()
    return out, seen


@pytest.mark.parametrize("mode", MODES)
def test_shapes_and_block_sequence_lengths(setup, mode):
    cfg, tr, inputs, G, T = setup
    fus = fusion(cfg, mode)
    out, seen = block_inputs(tr, lambda: GuidedTransformer(tr, fus)(*inputs, guidance=G))
    assert out.shape == (B, cfg.chunk, 20)
    M = G.shape[1]
    lengths = [x.shape[1] for x in seen]
    if mode.startswith("concat"):
        assert lengths == [T + M] * cfg.depth                  # Eq. 32: G~ in every block
    else:
        assert lengths == [T + M if l in fus.cfg.layers else T for l in range(cfg.depth)]   # Eq. 35
        assert 0 not in fus.cfg.layers and 2 not in fus.cfg.layers   # so both kinds of block are present


@pytest.mark.parametrize("mode", MODES)
def test_guidance_off_is_native_bitwise(setup, mode):
    cfg, tr, inputs, G, T = setup
    native = tr(*inputs)
    gt = GuidedTransformer(tr, fusion(cfg, mode))
    assert torch.equal(gt(*inputs), native)                    # guidance=None
    assert torch.equal(guided_forward(tr, None, *inputs, guidance=G), native)   # no fusion module
    assert not torch.allclose(gt(*inputs, guidance=G), native, atol=1e-4)   # and guidance does act


def test_concat_sequence_layout_keeps_native_positions(setup):
    """Block 0's input must be [C~; G~; Z~; U~; S_d] with C~, Z~, U~, S_d exactly as the native embed() made them
    (native positions E_pos unchanged) and G~ = P_g(G) + E_pos^g."""
    cfg, tr, inputs, G, T = setup
    for mode in ("concat", "concat-gated"):
        fus = fusion(cfg, mode)
        with torch.no_grad():
            fus.pos_g.normal_()                                # a non-trivial guidance position table
            x_nat, n_act = tr.embed(*inputs)
            _, seen = block_inputs(tr, lambda: GuidedTransformer(tr, fus)(*inputs, guidance=G))
            x0, M = seen[0], G.shape[1]
            g = G @ fus.P_g.weight.T + fus.P_g.bias + fus.pos_g     # Eq. 31 written out
            if mode == "concat-gated":
                vis = x_nat[:, n_act:n_act + N_Z + N_U]
                h = torch.cat([vis.mean(1), g.mean(1)], -1)
                alpha = torch.sigmoid(fus.gate.fc2(torch.nn.functional.gelu(fus.gate.fc1(h))))   # Eq. 33
                g = alpha[:, :, None] * g                       # Eq. 34
        assert n_act == cfg.chunk
        assert torch.equal(x0[:, :n_act], x_nat[:, :n_act])                  # C~ (+ its E_pos rows)
        torch.testing.assert_close(x0[:, n_act:n_act + M], g, rtol=1e-5, atol=1e-6)   # G~ right after C~
        assert torch.equal(x0[:, n_act + M:], x_nat[:, n_act:])              # Z~, U~ (+ E_pos), S_d unchanged


def test_selected_layers_match_native_stream_until_first_injection(setup):
    """Blocks before and at the first selected layer see exactly the native hidden states; the selected block sees
    them with G~ inserted after C~; the block after it gets the native-length stream back."""
    cfg, tr, inputs, G, T = setup
    fus = fusion(cfg, "selected")
    with torch.no_grad():
        _, native = block_inputs(tr, lambda: tr(*inputs))
        _, guided = block_inputs(tr, lambda: GuidedTransformer(tr, fus)(*inputs, guidance=G))
    first = min(fus.cfg.layers)                                 # 1 in the tiny preset
    n_act, M = cfg.chunk, G.shape[1]
    for l in range(first):
        assert torch.equal(guided[l], native[l])
    x = guided[first]
    assert torch.equal(torch.cat([x[:, :n_act], x[:, n_act + M:]], 1), native[first])   # native part untouched
    g = fus.project(G)
    assert torch.equal(x[:, n_act:n_act + M], g)                # Eq. 35: the inserted segment is G~
    assert guided[first + 1].shape[1] == T                      # guidance removed afterwards
    assert not torch.allclose(guided[first + 1], native[first + 1], atol=1e-5)   # but it left its mark


def test_gradients_reach_P_g_pos_and_gates(setup):
    cfg, tr, inputs, G, T = setup
    for mode, form in (("concat", "attention"), ("concat-gated", "scale"), ("selected", "attention"),
                       ("selected-gated", "attention"), ("selected-gated", "scale")):
        fus = fusion(cfg, mode, gate_form=form)
        GuidedTransformer(tr, fus)(*inputs, guidance=G).square().mean().backward()
        assert fus.P_g.weight.grad is not None and fus.P_g.weight.grad.abs().sum() > 0
        assert fus.pos_g.grad.abs().sum() > 0
        gates = [fus.gate] if mode == "concat-gated" else list(fus.gates or [])
        assert len(gates) == {"concat-gated": 1, "selected-gated": len(fus.cfg.layers)}.get(mode, 0)
        for gate in gates:                                      # fc2 is zero at init, so its own grad is the signal
            assert gate.fc2.weight.grad.abs().sum() > 0 and gate.fc2.bias.grad.abs().sum() > 0
        tr.zero_grad(set_to_none=True)


def _with_gate_bias(fus, bias):
    for gate in ([fus.gate] if fus.gate is not None else list(fus.gates)):
        torch.nn.init.constant_(gate.fc2.bias, bias)                 # fc2.weight is zero: alpha = sigmoid(bias)
    return fus


def test_selected_gate_limits_native_and_ungated(setup):
    """gate_form "attention": log alpha on the guidance keys' logits. alpha -> 0 (logit -1e4) is the native block
    (guidance keys get no attention), alpha = 1 (logit +1e4, log alpha = 0) is ungated `selected`, alpha = 0.5 lies
    strictly between."""
    cfg, tr, inputs, G, T = setup
    plain = fusion(cfg, "selected")
    with torch.no_grad():
        native, ungated = tr(*inputs), GuidedTransformer(tr, plain)(*inputs, guidance=G)
        out = {}
        for name, bias in (("off", -1e4), ("on", 1e4), ("half", 0.0)):
            gated = _with_gate_bias(fusion(cfg, "selected-gated"), bias)
            gated.P_g.load_state_dict(plain.P_g.state_dict())
            out[name] = GuidedTransformer(tr, gated)(*inputs, guidance=G)
    torch.testing.assert_close(out["off"], native, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["on"], ungated, rtol=1e-5, atol=1e-6)
    effect = (ungated - native).norm()
    assert (out["half"] - native).norm() > 0.05 * effect and (out["half"] - ungated).norm() > 0.05 * effect


def test_literal_eq34_gate_is_cancelled_in_selected_layers(setup):
    """The measured finding (fusion.py docstring): scaling one-block guidance tokens by alpha (Eq. 34 read literally)
    is undone by the pre-LN block, so alpha 1 -> 0.5 moves a selected-layer action by < 1e-3 of guidance's effect,
    while concat-gated (tokens kept in the residual stream) and the attention gate move it by > 5%."""
    cfg, tr, inputs, G, T = setup
    with torch.no_grad():
        native = tr(*inputs)
        for mode, form, lo, hi in (("selected-gated", "scale", 0, 1e-3), ("selected-gated", "attention", 0.05, 10),
                                   ("concat-gated", "scale", 0.05, 10)):
            fus = fusion(cfg, mode, gate_form=form)
            a1 = GuidedTransformer(tr, _with_gate_bias(fus, 30.0))(*inputs, guidance=G)     # alpha = 1
            a05 = GuidedTransformer(tr, _with_gate_bias(fus, 0.0))(*inputs, guidance=G)     # alpha = 0.5
            ratio = ((a1 - a05).norm() / (a1 - native).norm()).item()
            assert lo <= ratio < hi, (mode, form, ratio)


def test_gate_at_init_halves_guidance(setup):
    """alpha = sigmoid(0) = 0.5 at init (zero last layer): with P_g bias 0, gated concat of G == concat of G/2."""
    cfg, tr, inputs, G, T = setup
    gated, plain = fusion(cfg, "concat-gated"), fusion(cfg, "concat")
    with torch.no_grad():
        plain.P_g.weight.copy_(gated.P_g.weight)
        plain.P_g.bias.zero_(), gated.P_g.bias.zero_()
        a = GuidedTransformer(tr, gated)(*inputs, guidance=G)
        b = GuidedTransformer(tr, plain)(*inputs, guidance=0.5 * G)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_guidance_tokens_carry_no_position_at_init(setup):
    """E_pos^g starts at zero and self-attention is permutation-equivariant, so reordering G's tokens must not change
    the action; a non-zero E_pos^g makes the order matter."""
    cfg, tr, inputs, G, T = setup
    perm = torch.randperm(G.shape[1], generator=torch.Generator().manual_seed(3))
    for mode in ("concat", "selected"):
        fus = fusion(cfg, mode)
        gt = GuidedTransformer(tr, fus)
        with torch.no_grad():
            torch.testing.assert_close(gt(*inputs, guidance=G[:, perm]), gt(*inputs, guidance=G),
                                       rtol=1e-5, atol=1e-5)
            fus.pos_g.normal_()
            assert not torch.allclose(gt(*inputs, guidance=G[:, perm]), gt(*inputs, guidance=G), atol=1e-4)


def test_bad_inputs_fail_with_clear_messages(setup):
    cfg, tr, inputs, G, T = setup
    with pytest.raises(ValueError, match="unknown fusion mode"):
        GuidanceFusion(FusionConfig.preset("tiny", mode="film", hidden=cfg.hidden))
    with pytest.raises(ValueError, match="regime"):
        GuidanceFusion(FusionConfig.preset("tiny", mode="hidden", hidden=cfg.hidden))
    with pytest.raises(ValueError, match="gate_form"):
        GuidanceFusion(FusionConfig.preset("tiny", mode="selected-gated", hidden=cfg.hidden, gate_form="film"))
    with pytest.raises(AssertionError, match="guidance must be"):
        GuidedTransformer(tr, fusion(cfg, "concat"))(*inputs, guidance=G[:, :5])
    bad = GuidanceFusion(FusionConfig.preset("tiny", mode="selected", hidden=cfg.hidden, layers=(1, cfg.depth)))
    with pytest.raises(ValueError, match="out of range"):
        GuidedTransformer(tr, bad)(*inputs, guidance=G)


def test_full_preset_matches_thesis_numbers():
    fcfg = FusionConfig.preset("full", mode="selected")
    assert fcfg.layers == (6, 12, 18) and fcfg.n_guide == 32 * 32 and fcfg.hidden == 1024   # §7.2, §8.3.2
    assert FusionConfig.from_dict(fcfg.to_dict()) == fcfg
    old = {k: v for k, v in fcfg.to_dict().items() if k != "gate_form"}     # a config saved before gate_form
    assert FusionConfig.from_dict(old).gate_form == "scale" and fcfg.gate_form == "attention"


def test_plugs_into_xvla_forward_and_generate():
    """XVLA.forward / generate_actions take the guided transformer via `transformer=` (functools.partial)."""
    import functools
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    model = XVLA(cfg).eval()
    g = torch.Generator().manual_seed(2)
    S = cfg.image_size
    ids = torch.randint(3, cfg.vocab_size, (B, cfg.max_text_len), generator=g)
    imgs = torch.randn(B, 3, 3, S, S, generator=g)
    mask = torch.tensor([[True, True, False]] * B)
    dom, prop = torch.tensor([29, 29]), torch.randn(B, 20, generator=g)
    act = torch.randn(B, cfg.chunk, 20, generator=g)
    t, eps = torch.tensor([0.2, 0.7]), torch.randn(B, cfg.chunk, 20, generator=g)
    fus = GuidanceFusion(FusionConfig.preset("tiny", mode="selected-gated", hidden=cfg.hidden))
    gt = GuidedTransformer(model.transformer, fus)
    G = torch.randn(B, fus.cfg.n_guide, fus.cfg.d_guide, generator=g)
    with torch.no_grad():
        native = model(ids, imgs, mask, dom, prop, act, t=t, eps=eps)["total"]
        off = model(ids, imgs, mask, dom, prop, act, t=t, eps=eps, transformer=gt)["total"]
        on = model(ids, imgs, mask, dom, prop, act, t=t, eps=eps,
                   transformer=functools.partial(gt, guidance=G))["total"]
        a = model.generate_actions(ids, imgs, mask, dom, prop, eps=eps, transformer=functools.partial(gt, guidance=G))
    assert torch.equal(native, off) and not torch.equal(native, on)
    assert a.shape == (B, cfg.chunk, 20) and ((a[..., 9] >= 0) & (a[..., 9] <= 1)).all()   # sigmoid gripper
