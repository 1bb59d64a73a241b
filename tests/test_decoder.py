"""decoder.py: shapes through f_psi and both heads, the losses of Eq. 25-27, invariants, and overfitting."""
import pytest
import torch
import torch.nn.functional as F

from decoder import (DecoderConfig, VisualThoughtDecoder, CeDiRNetHead, feature_alignment_loss,
                     dense_reconstruction_loss, guide_loss)
from experts import cedirnet_targets


def test_presets_follow_section_7_2():
    dino, ced = DecoderConfig.preset("dino"), DecoderConfig.preset("cedirnet")
    assert (dino.num_layers, dino.d_t, dino.ffn_ratio, dino.num_queries) == (4, 768, 8, 256)   # M = N_DINO @224
    assert (ced.num_layers, ced.grid, ced.num_queries) == (1, (32, 32), 1024)
    assert dino.d_z == ced.d_z == 1024                                        # X-VLA's BART d_model
    from model import XVLAConfig
    assert DecoderConfig.preset("cedirnet-tiny").d_z == XVLAConfig.preset("tiny").d_model
    assert DecoderConfig.preset("dino-tiny", d_z=48).d_z == 48
    assert DecoderConfig.from_dict(ced.to_dict()) == ced
    with pytest.raises(ValueError, match="unknown decoder preset"):
        DecoderConfig.preset("nope")


def test_shapes_both_heads_tiny_and_full_cedirnet():
    Z = torch.randn(3, 21, 64)                                                # (B, N_z, D_z)
    dino = VisualThoughtDecoder(DecoderConfig.preset("dino-tiny"))
    T = dino(Z)
    assert T.shape == (3, 16, 32)
    assert dino.predict(T) is T                                               # no head (Eq. 26)
    ced = VisualThoughtDecoder(DecoderConfig.preset("cedirnet-tiny"))
    T = ced(Z)
    assert T.shape == (3, 64, 32)
    assert ced.predict(T).shape == (3, 2, 8, 8)                               # grid resolution
    assert ced.predict(T, (40, 56)).shape == (3, 2, 40, 56)                   # upsampled to the teacher's
    full = VisualThoughtDecoder(DecoderConfig.preset("cedirnet"))             # the §7.2 CeDiRNet decoder
    with torch.no_grad():
        Tf = full(torch.randn(1, 307, 1024))                                  # 1 + 16*16 image + 50 text tokens
        assert Tf.shape == (1, 1024, 256)
        assert full.predict(Tf, (224, 224)).shape == (1, 2, 224, 224)
    with pytest.raises(AssertionError, match="Z must be"):
        dino(torch.randn(1, 5, 63))


def test_upsampling_is_bilinear_from_the_grid():
    head = CeDiRNetHead(DecoderConfig.preset("cedirnet-tiny"))
    T = torch.randn(2, 64, 32)
    low = head(T)                                                             # (2, 2, 8, 8)
    ref = F.interpolate(low, size=(32, 24), mode="bilinear", align_corners=False)
    assert torch.allclose(head(T, (32, 24)), ref)


def test_cross_attention_sees_only_unmasked_tokens_and_ignores_their_order():
    torch.manual_seed(1)
    dec = VisualThoughtDecoder(DecoderConfig.preset("dino-tiny")).eval()
    Z = torch.randn(2, 10, 64)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[:, 7:] = False                                                       # e.g. text padding
    T = dec(Z, mask)
    Z2 = Z.clone()
    Z2[:, 7:] = 100.0 * torch.randn(2, 3, 64)                                 # garbage in masked slots
    assert torch.allclose(dec(Z2, mask), T, atol=1e-5)
    perm = torch.randperm(10)
    # no positional encoding on Z~: the queries' cross-attention is a set operation over the VLM tokens
    assert torch.allclose(dec(Z[:, perm], mask[:, perm]), T, atol=1e-5)
    assert not torch.allclose(dec(Z2), T, atol=1e-3)                          # without the mask it does matter


def test_losses_match_equations_by_hand():
    E_hat, E = torch.zeros(1, 2, 3), torch.arange(6.0).view(1, 2, 3)
    assert feature_alignment_loss(E_hat, E).item() == pytest.approx(sum(i * i for i in range(6)) / 6)  # Eq. 26
    Y_hat = torch.zeros(1, 2, 2, 2)
    Y = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]], [[0.0, 0.0], [0.0, 2.0]]]])
    assert dense_reconstruction_loss(Y_hat, Y).item() == pytest.approx((1 + 4 + 9 + 16 + 4) / 8)     # Eq. 27
    valid = torch.tensor([[[True, False], [True, True]]])                     # pixel (0, 1) ignored
    assert dense_reconstruction_loss(Y_hat, Y, valid).item() == pytest.approx((1 + 9 + 16 + 4) / 6)
    assert dense_reconstruction_loss(Y_hat, Y, torch.ones(1, 2, 2, dtype=torch.bool)).item() == \
        pytest.approx((1 + 4 + 9 + 16 + 4) / 8)
    # the dispatch: token targets (B, M, D) -> Eq. 26; maps (B, C, H, W) -> Eq. 27 through the head, upsampled
    dino, ced = (VisualThoughtDecoder(DecoderConfig.preset(p)) for p in ("dino-tiny", "cedirnet-tiny"))
    T = torch.randn(1, 16, 32)
    assert dino.target_loss(T, torch.zeros(1, 16, 32))[0].item() == pytest.approx((T ** 2).mean().item())
    T = torch.randn(1, 64, 32)
    loss, Y_hat = ced.target_loss(T, Y)
    assert Y_hat.shape == (1, 2, 2, 2) and torch.allclose(Y_hat, ced.predict(T, (2, 2)))
    assert loss.item() == pytest.approx(((Y_hat - Y) ** 2).mean().item())
    l = guide_loss({"feat": torch.tensor(2.0), "ced": torch.tensor(3.0)}, {"ced": 0.5})            # Eq. 25
    assert l.item() == pytest.approx(2.0 + 1.5)
    with pytest.raises(ValueError, match="weights given"):
        guide_loss({"feat": torch.tensor(1.0)}, {"fet": 1.0})


def _overfit(dec, Z, target, valid=None, steps=150, lr=3e-3):
    opt = torch.optim.Adam(dec.parameters(), lr=lr)
    first = None
    for _ in range(steps):
        loss, _ = dec.target_loss(dec(Z), target, valid)                       # the one loss dispatch (Eq. 26 / 27)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, dec.target_loss(dec(Z), target, valid)[0].item()


def test_dino_decoder_overfits_fixed_pair():
    torch.manual_seed(0)
    dec = VisualThoughtDecoder(DecoderConfig.preset("dino-tiny"))
    Z = torch.randn(2, 12, 64)
    E = torch.randn(2, 16, 32)                                                # teacher patch tokens
    first, last = _overfit(dec, Z, E)
    assert last < first / 10, (first, last)


def test_cedirnet_decoder_overfits_direction_map():
    torch.manual_seed(0)
    dec = VisualThoughtDecoder(DecoderConfig.preset("cedirnet-tiny"))
    Z = torch.randn(1, 12, 64)
    t, v = cedirnet_targets([(5, 6), (25, 22)], 32, 32)
    Y, valid = torch.from_numpy(t)[None], torch.from_numpy(v)[None]           # (1, 2, 32, 32), (1, 32, 32)
    first, last = _overfit(dec, Z, Y, valid, steps=200)
    assert last < first / 10, (first, last)
