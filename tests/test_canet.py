"""CA-Net (apr_small.models.canet): shapes, parameter counts from closed formulas, DAM at
initialisation, Eq. (14) by hand, and a few training steps that reduce the loss."""

import math

import pytest
import torch

from _fake_data import train_on_batch

from apr_small.models import build_model, count_parameters
from apr_small.models.canet import PAPER, TINY, VARIANTS, adapted_groups, canet_loss

KERNELS = (3, 5, 7, 9)


# ----------------------------------------------------------------------------- formulas
# Parameter counts written out by hand (not by instantiating modules), per Table 1 of the
# paper: stem, four stages of bottlenecks, and what each variant changes.


def _bn(c):
    return 2 * c


def _se(c, reduction):
    h = max(1, c // reduction)
    return c * h + h + h * c + c


def _cam(planes, reduction):
    """CascadeAttention(planes): sum_i (C'/g_i) s_i^2 C' + one shared SE on C' = planes / 4."""
    cp = planes // 4
    groups = [math.gcd(2 ** ((s - 1) // 2), cp) for s in KERNELS]
    return sum((cp // g) * s * s * cp for s, g in zip(KERNELS, groups)) + _se(cp, reduction)


def _cbam(planes, reduction):
    h = max(1, planes // reduction)
    return (planes * h + h + h * planes + planes) + (2 * 7 * 7 + 1)


def _resnet_bottleneck(layers, width, in_ch=3, spatial=None):
    """ResNet with bottlenecks, no classifier; ``spatial(planes)`` = params of the 3x3 slot."""
    spatial = spatial or (lambda p: 9 * p * p)
    n = in_ch * 49 * width + _bn(width)
    inplanes = width
    for i, blocks in enumerate(layers):
        p = width * 2 ** i
        for b in range(blocks):
            n += inplanes * p + _bn(p) + spatial(p) + _bn(p) + p * 4 * p + _bn(4 * p)
            if b == 0:  # projection shortcut (channels change in every first block)
                n += inplanes * 4 * p + _bn(4 * p)
            inplanes = 4 * p
    return n


def _dam(c, reduction=8):
    inner = c // reduction
    return 2 * (c * inner + inner) + (c * c + c) + 2 + (c * c + c)   # q, k, v, two gammas, fuse 1x1


def _head(c, feat):
    return c * feat + feat + feat * 3 + 3 + feat * 4 + 4


def expected_params(size, variant):
    cfg, row = PAPER if size == "paper" else TINY, VARIANTS[variant]
    r, w, layers = cfg.reduction, cfg.width, cfg.layers
    spatial = {"conv": None, "cbam": lambda p: 9 * p * p + _cbam(p, r), "cam": lambda p: _cam(p, r)}[row.spatial]
    n = _resnet_bottleneck(layers, w, spatial=spatial)
    c = w * 8 * 4
    n += _head(c, cfg.feat_dim)
    if row.dam:
        n += _dam(c)
    return n


def test_variants_are_table6():
    assert list(VARIANTS) == ["plain", "cbam", "cam", "cam_dam"]          # the paper's column order
    assert [(v.spatial, v.dam) for v in VARIANTS.values()] == [("conv", False), ("cbam", False), ("cam", False),
                                                               ("cam", True)]
    assert VARIANTS["cam_dam"].paper_office == (0.21, 5.03) and VARIANTS["plain"].paper_7scenes == (0.27, 10.17)


def test_formula_reproduces_resnet50():
    # ResNet-50 = 25,557,032 with its 1000-class classifier (2048 * 1000 + 1000)
    assert _resnet_bottleneck((3, 4, 6, 3), 64) + 2048 * 1000 + 1000 == 25_557_032


# ----------------------------------------------------------------------------- models


@pytest.fixture(scope="module")
def paper_models():
    torch.manual_seed(0)
    return {v: build_model("canet", "paper", variant=v).eval() for v in VARIANTS}


@pytest.mark.parametrize("variant", VARIANTS)
def test_tiny_shapes_unit_q_and_count(variant):
    torch.manual_seed(0)
    m = build_model("canet", "tiny", variant=variant).eval()
    with torch.no_grad():
        out = m(torch.rand(3, 3, 64, 64))
        feat = m.features(torch.rand(1, 3, 64, 64))
    assert out["t"].shape == (3, 3) and out["q"].shape == (3, 4)
    assert torch.allclose(out["q"].norm(dim=-1), torch.ones(3), atol=1e-5)
    assert (out["q"][:, 0] >= 0).all()
    assert feat.shape == (1, 256, 4, 4)            # output stride 16 in the tiny model
    assert count_parameters(m) == expected_params("tiny", variant)


@pytest.mark.parametrize("variant", VARIANTS)
def test_paper_forward_256_and_count(paper_models, variant):
    m = paper_models[variant]
    with torch.no_grad():
        out = m(torch.rand(1, 3, 256, 256))
    assert out["t"].shape == (1, 3) and out["q"].shape == (1, 4)
    assert torch.allclose(out["q"].norm(dim=-1), torch.ones(1), atol=1e-5)
    assert count_parameters(m) == expected_params("paper", variant)
    if variant == "cam_dam":
        # the DAM saw the paper's 8 x 8 x 2048 map (Sec. 3.1): N = 64 positions
        assert m.attention_maps()["position"].shape == (1, 64, 64)
        assert m.attention_maps()["channel"].shape == (1, 2048, 2048)


def test_paper_counts_decomposition():
    # ResNet-50 features (23.51 M) -> CAM in every bottleneck, the DAM on 2048 channels and the
    # 2048-d MLP head; the values the chapter compares with the paper's 26.8 M
    assert expected_params("paper", "plain") == 23_508_032 + _head(2048, 2048) == 27_718_727
    assert expected_params("paper", "cam_dam") == 27_578_212
    assert _dam(2048) == 9_441_794


def test_groups_rule():
    assert adapted_groups(64) == (2, 4, 8, 16)      # paper: G = 2^((S-1)/2)
    assert adapted_groups(8) == (2, 2, 2, 2)        # tiny stage 1, C' = 2
    assert adapted_groups(32) == (2, 4, 8, 8)
    with pytest.raises(ValueError, match="divisible"):
        adapted_groups(10)


def test_bad_variant_and_kwargs_pass_through():
    with pytest.raises(ValueError, match="unknown variant 'acmix' of model 'canet'; known variants: 'plain'"):
        build_model("canet", "tiny", variant="acmix")
    with pytest.raises(ValueError, match="last_stride must be 1 or 2"):
        build_model("canet", "tiny", last_stride=3)
    with pytest.raises(ValueError, match=r"unknown canet option\(s\) \['depth'\]"):
        build_model("canet", "tiny", depth=3)
    m = build_model("canet", "tiny", variant="cam", last_stride=2, feat_dim=64)
    assert m.dam is None and m.head.fc.out_features == 64
    assert m.features(torch.rand(1, 3, 64, 64)).shape[-1] == 2


def test_dam_is_identity_at_init_so_canet_starts_as_cabo():
    torch.manual_seed(0)
    full = build_model("canet", "tiny", variant="cam_dam").eval()
    x = torch.rand(2, 256, 4, 4)
    with torch.no_grad():
        assert torch.allclose(full.dam(x), x, atol=1e-6)
    cabo = build_model("canet", "tiny", variant="cam").eval()
    missing = cabo.load_state_dict({k: v for k, v in full.state_dict().items() if not k.startswith("dam.")})
    assert not missing.missing_keys
    img = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        a, b = full(img), cabo(img)
    assert torch.allclose(a["t"], b["t"], atol=1e-5) and torch.allclose(a["q"], b["q"], atol=1e-5)
    # with the default random fusion conv it is not the identity
    rnd = build_model("canet", "tiny", dam_identity_init=False)
    with torch.no_grad():
        assert not torch.allclose(rnd.dam(x), x, atol=1e-3)


def test_attention_maps_are_distributions():
    torch.manual_seed(0)
    m = build_model("canet", "tiny").eval()
    with torch.no_grad():
        m(torch.rand(2, 3, 64, 64))
    att = m.attention_maps()
    assert att["position"].shape == (2, 16, 16)
    assert torch.allclose(att["position"].sum(-1), torch.ones(2, 16), atol=1e-5)
    assert att["channel"].shape == (2, 256, 256)
    assert len(att["cam"]) == 4                     # one CABo per stage
    for w, planes in zip(att["cam"], (8, 16, 32, 64)):
        assert w.shape == (2, 4, planes // 4, 1, 1)
        assert torch.allclose(w.sum(1), torch.ones_like(w.sum(1)), atol=1e-5)
    cb = build_model("canet", "tiny", variant="cbam").eval()
    with torch.no_grad():
        cb(torch.rand(1, 3, 64, 64))
    assert "cbam_spatial" in cb.attention_maps() and "position" not in cb.attention_maps()


# ----------------------------------------------------------------------------- loss, training


def test_canet_loss_eq14_by_hand():
    # t error (0.1, -0.2, 0.3): L1 norm 0.6; q_hat = 60 degrees about z vs identity: <q_hat, q>^2 = cos^2(30) = 0.75
    t = torch.tensor([[1.0, 2.0, 3.0]])
    t_hat = t + torch.tensor([[0.1, -0.2, 0.3]])
    q = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    q_hat = torch.tensor([[math.cos(math.pi / 6), 0.0, 0.0, math.sin(math.pi / 6)]])
    loss = canet_loss()({"t": t_hat, "q": q_hat}, {"t": t, "q": q})
    assert loss.item() == pytest.approx(0.6 * 1 + 0 + 0.25 * math.exp(3) - 3, rel=1e-5)
    loss = canet_loss(1.0, -2.0)({"t": t_hat, "q": -q_hat}, {"t": t, "q": q})   # sign of q does not matter
    assert loss.item() == pytest.approx(0.6 * math.exp(-1) + 1 + 0.25 * math.exp(2) - 2, rel=1e-5)
    # a batch averages the per-image terms; beta and gamma are learned
    two = canet_loss()({"t": torch.cat([t_hat, t]), "q": torch.cat([q_hat, q])},
                       {"t": torch.cat([t, t]), "q": torch.cat([q, q])})
    assert two.item() == pytest.approx(0.3 + 0.125 * math.exp(3) - 3, rel=1e-5)
    assert {n for n, p in canet_loss().named_parameters() if p.requires_grad} == {"s_t", "s_q"}


def test_a_few_training_steps_reduce_the_loss():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = build_model("canet", "tiny")
    loss_fn = canet_loss()
    x = torch.rand(8, 3, 32, 32, generator=g)
    target = {"t": torch.randn(8, 3, generator=g),
              "q": torch.nn.functional.normalize(torch.randn(8, 4, generator=g), dim=-1)}
    losses = train_on_batch(model, loss_fn, x, target, steps=15, lr=3e-3)
    assert losses[-1] < 0.7 * losses[0]
    assert model.dam.position.gamma.abs().item() > 0    # the DAM's gammas moved away from 0
