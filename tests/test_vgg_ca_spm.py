"""VGG-CA-SPM (paper 003): shapes, parameter counts, the ablation variants, Eq. (3), training."""

import math

import pytest
import torch

from _fake_data import train_on_batch

from apr_small.models import build_model, count_parameters, list_models
from apr_small.models.vgg_ca_spm import (PAPER_INPUT_SIZE, VARIANTS, VGGCASPM, beta_from_spread,
                                         vgg_ca_spm_loss)

VARIANT_NAMES = ("baseline", "attention", "attention_spm")


def conv(c_in, c_out, k=1):
    """Parameters of a k x k convolution with bias."""
    return c_in * c_out * k * k + c_out


def vgg10(width, batch_norm=False):
    """conv1_1 ... conv4_3 of VGG-16 with all channels scaled by width / 64 (+ BN: 2 per channel)."""
    chans = [v * width // 64 for v in (64, 64, 128, 128, 256, 256, 256, 512, 512, 512)]
    total, c = 0, 3
    for out in chans:
        total += conv(c, out, 3) + (2 * out if batch_norm else 0)
        c = out
    return total


def expected_params(c, spm_c, reduce, width, variant, batch_norm=False):
    """Hand decomposition: VGG + attention (two 1x1 C->C) + SPM (four 3x3) + 1x1 chain + heads."""
    opts = VARIANTS[variant]
    total = vgg10(width, batch_norm)
    total += 2 * conv(c, c) if opts.attention else 0
    c_in = c
    if opts.spm:
        total += 4 * conv(c, spm_c, 3)
        c_in = 4 * spm_c
    for r in reduce:
        total += conv(c_in, r)
        c_in = r
    return total + (c_in * 3 + 3) + (c_in * 4 + 4)


def test_registered_and_vgg_front_end_matches_the_paper():
    assert "vgg_ca_spm" in list_models()
    assert vgg10(64) == 7_635_264  # the paper's "first ten convolutions of VGG-16"


@pytest.mark.parametrize("variant", VARIANT_NAMES)
def test_parameter_counts(variant):
    paper = build_model("vgg_ca_spm", "paper", variant=variant)
    tiny = build_model("vgg_ca_spm", "tiny", variant=variant)
    assert count_parameters(paper) == expected_params(512, 512, (512, 256, 128), 64, variant)
    assert count_parameters(tiny) == expected_params(32, 32, (64, 32, 32), 4, variant, batch_norm=True)
    if variant == "attention_spm":
        # 7,635,264 + 525,312 + 9,439,232 + 1,213,312 + 903
        assert count_parameters(paper) == 18_814_023
        # 30,084 + 336 (BN) + 2,112 + 36,992 + 11,392 + 231
        assert count_parameters(tiny) == 81_147


@pytest.mark.parametrize("variant", VARIANT_NAMES)
def test_tiny_shapes_and_unit_quaternion(variant):
    torch.manual_seed(0)
    model = build_model("vgg_ca_spm", "tiny", variant=variant).eval()
    x = torch.rand(3, 3, 64, 64)
    out = model(x)
    assert out["t"].shape == (3, 3) and out["q"].shape == (3, 4)
    assert torch.allclose(out["q"].norm(dim=-1), torch.ones(3), atol=1e-6)
    assert (out["q"][:, 0] >= 0).all()
    shapes = model.forward_shapes(x)
    assert shapes["vgg"] == (3, 32, 8, 8)  # output stride 8
    if VARIANTS[variant].spm:
        assert shapes["spm"] == (3, 128, 8, 8)  # dilated convs keep the resolution
    assert shapes["pooled"] == (3, 32)


@pytest.mark.parametrize("variant", VARIANT_NAMES)
def test_paper_forward_at_paper_input_size(variant):
    torch.manual_seed(0)
    model = build_model("vgg_ca_spm", "paper", variant=variant).eval()
    x = torch.rand(1, 3, PAPER_INPUT_SIZE, PAPER_INPUT_SIZE)
    with torch.no_grad():
        out = model.forward_shapes(x, keep=True)
        pred = model(x)
    assert out["vgg"].shape == (1, 512, 28, 28)
    if VARIANTS[variant].spm:
        assert out["spm"].shape == (1, 2048, 28, 28)
    assert out["reducer"].shape == (1, 128, 28, 28)
    assert pred["t"].shape == (1, 3) and pred["q"].shape == (1, 4)
    assert abs(float(pred["q"].norm()) - 1.0) < 1e-5


def test_in_channels_and_any_input_size():
    model = build_model("vgg_ca_spm", "tiny", in_channels=4).eval()
    assert model(torch.rand(2, 4, 48, 80))["t"].shape == (2, 3)
    with pytest.raises(ValueError, match="expects"):
        model(torch.rand(2, 3, 48, 80))


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="variant"):
        build_model("vgg_ca_spm", "tiny", variant="spm_only")
    with pytest.raises(ValueError, match="H, W >= 8"):
        build_model("vgg_ca_spm", "tiny")(torch.rand(1, 3, 4, 4))
    with pytest.raises(ValueError, match="beta"):
        vgg_ca_spm_loss(0.0)


def test_attention_is_the_identity_at_initialisation():
    """alpha of Eq. (2) starts at zero: +attention computes exactly what the baseline does."""
    torch.manual_seed(0)
    base = build_model("vgg_ca_spm", "tiny", variant="baseline").eval()
    att = build_model("vgg_ca_spm", "tiny", variant="attention").eval()
    missing, unexpected = att.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("attention.") for k in missing)
    x = torch.rand(2, 3, 64, 64)
    a, b = att(x), base(x)
    assert torch.allclose(a["t"], b["t"], atol=1e-6) and torch.allclose(a["q"], b["q"], atol=1e-6)
    rows = att.attention.last_attention.sum(-1)  # Eq. (1): a softmax over i
    assert att.attention.last_attention.shape == (2, 32, 32)
    assert torch.allclose(rows, torch.ones_like(rows), atol=1e-5)


def test_eq3_loss_by_hand():
    pred = {"t": torch.tensor([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]]),
            "q": torch.tensor([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 3.0]])}
    target = {"t": torch.zeros(2, 3), "q": torch.tensor([[0.6, 0.8, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])}
    # image 1: ||t|| = 3; q_hat/||q_hat|| = (1,0,0,0), ||(1,0,0,0) - (0.6,0.8,0,0)|| = sqrt(0.16+0.64)
    # image 2: ||t|| = 0; (0,0,0,1) - (1,0,0,0) has norm sqrt(2)
    beta = 7.0
    expected = ((3.0 + beta * math.sqrt(0.8)) + (0.0 + beta * math.sqrt(2.0))) / 2
    assert float(vgg_ca_spm_loss(beta)(pred, target)) == pytest.approx(expected, rel=1e-6)


def test_beta_from_spread_by_hand():
    t = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])     # mean (1,0,0): spread 1
    s = math.sin(math.radians(45) / 2)
    c = math.cos(math.radians(45) / 2)
    q = torch.tensor([[c, s, 0.0, 0.0], [c, -s, 0.0, 0.0]])  # mean direction (1,0,0,0): spread ||q - e||
    spread_q = math.sqrt((1 - c) ** 2 + s ** 2)
    assert beta_from_spread(t, q, digits=6) == pytest.approx(1.0 / spread_q, rel=1e-5)


def test_a_few_training_steps_reduce_the_loss():
    torch.manual_seed(0)
    model = build_model("vgg_ca_spm", "tiny")
    x = torch.rand(4, 3, 16, 16)
    target = {"t": torch.randn(4, 3), "q": torch.nn.functional.normalize(torch.randn(4, 4), dim=-1)}
    loss_fn = vgg_ca_spm_loss(3.0)
    losses = train_on_batch(model, loss_fn, x, target, steps=30, lr=3e-3)
    assert losses[-1] < 0.8 * losses[0]


def test_deterministic_build():
    torch.manual_seed(3)
    a = build_model("vgg_ca_spm", "tiny")
    torch.manual_seed(3)
    b = build_model("vgg_ca_spm", "tiny")
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert isinstance(a, VGGCASPM) and a.variant == "attention_spm"
