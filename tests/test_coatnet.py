"""CoAtNet and CoHatNet (apr_small.models.coatnet / cohatnet): shapes for RGB and RGB-D, parameter
counts from closed formulas (per block and per network, against timm's and the authors' counts),
Eq. (2)/(4) of CoHatNet against an independent computation, the relative-position bias, the
paper-size forward pass, and a few training steps that reduce the loss."""

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from _fake_data import train_on_batch

from apr_small.losses import HomoscedasticLoss
from apr_small.models import build_model, count_parameters
from apr_small.models.coatnet import (
    PAPER,
    TINY,
    VARIANTS,
    MBConv,
    RelativeAttention,
    RelativePositionBias,
    TransformerBlock,
    resolve_config,
    scaled_dot_product,
)
from apr_small.models.cohatnet import HYBRID, HybridTransformerBlock

# ----------------------------------------------------------------------------- formulas
# Parameter counts written out by hand (never by instantiating modules).


def _norm(c):          # BatchNorm2d or LayerNorm: weight and bias
    return 2 * c


def _mbconv(cin, cout, stride=1, r=4, k=3):
    """Pre-norm BN, 1x1 expand to m = r C_out, BN, k x k depthwise, BN, SE(m -> C_out/4 -> m), 1x1 project, BN."""
    m, h = r * cout, max(1, cout // 4)
    n = _norm(cin) + cin * m + _norm(m) + k * k * m + _norm(m) + (2 * m * h + m + h) + m * cout + _norm(cout)
    return n + (cin * cout if cin != cout else 0)          # Proj of the (pooled) shortcut, when widening


def _table(grid, heads):
    return (2 * grid - 1) ** 2 * heads


def _transformer(cin, cout, stride, grid, dh=32):
    """Shortcut Proj, LN, Q/K/V with bias, relative bias, W_O, LN, FFN 4x."""
    n = (cin * cout if cin != cout else 0) + _norm(cin) + 3 * (cin * cout + cout)
    n += _table(grid, cout // dh) + cout * cout + cout
    return n + _norm(cout) + (cout * 4 * cout + 4 * cout) + (4 * cout * cout + cout)


def _hybrid_paper(cin, cout, stride, grid, dh=32, r=4, k=3):
    """MBConv (the V), W_Q and W_K without bias (D_out/32 heads of 32), the block's Proj, post-LN."""
    proj = cin * cout if cin != cout else 0
    return _mbconv(cin, cout, stride, r, k) + 2 * cin * cout + proj + _norm(cout)


def _hybrid_code(cin, cout, stride, grid, dh=32, heads=8):
    """MBConv, pre-LN, W_Q and W_K (8 heads of dh), Proj, bias table (8 heads), W_O, LN + FFN 4x."""
    proj = cin * cout if cin != cout else 0
    n = _mbconv(cin, cout, stride) + _norm(cin) + 2 * cin * heads * dh + proj + _table(grid, heads)
    return n + cout * cout + cout + _norm(cout) + (cout * 4 * cout + 4 * cout) + (4 * cout * cout + cout)


def _head(d, kind):
    if kind == "fc":
        return _norm(d) + 7 * d + 7
    return 2 * d * 1024 + 1024 + 1024 * 512 + 512 + 512 * 7 + 7


def _network(cfg, attention, head="fc", cin=3):
    L, D = cfg.depths, cfg.dims
    n = 9 * cin * D[0] + _norm(D[0]) + (L[0] - 1) * (9 * D[0] ** 2 + _norm(D[0]))
    grids = [g for g, _ in cfg.grids()]
    for s in range(1, 5):
        for i in range(L[s]):
            a, stride = (D[s - 1], cfg.strides[s]) if i == 0 else (D[s], 1)
            if s <= 2:
                n += _mbconv(a, D[s], stride, cfg.expansion, cfg.kernel_size)
            else:
                n += attention(a, D[s], stride, grids[s], cfg.dim_head)
    return n + _head(D[4], head)


# Reference implementations, counted by hand from their source (checked against their published totals).

def _timm_coatnet0(img=224):
    """timm ``coatnet_0_224``: stem without the second BN, MBConv with biased conv3/shortcut and no last BN,
    attention shortcuts with bias, head LN + pre-logits FC 768 + FC 1000."""
    def mb(i, o, s):
        m, h = 4 * o, o // 4
        return (i * o + o if s == 2 else 0) + 2 * i + i * m + 4 * m + 9 * m + (2 * m * h + m + h) + m * o + o

    def tr(i, o, s, g):
        return (i * o + o if s == 2 else 0) + _transformer(i, o, 1, g) - (i * o if i != o else 0)

    n, d, g = 3 * 64 * 9 + 128 + 64 * 64 * 9, (64, 96, 192, 384, 768), img // 2
    for s, depth in enumerate((2, 3, 5, 2)):
        g = (g + 1) // 2
        blk = mb if s < 2 else (lambda i, o, st: tr(i, o, st, g))
        n += blk(d[s], d[s + 1], 2) + (depth - 1) * blk(d[s + 1], d[s + 1], 1)
    backbone = n
    return backbone, backbone + 2 * 768 + 768 * 768 + 768 + 768 * 1000 + 1000


def _authors_cohatnet(L=(2, 2, 3, 5, 2), D=(64, 96, 192, 384, 768), img=256):
    """Husseinhhameed/CoHAtNet ``cohatnet_0`` (after chinhsuanwu/coatnet-pytorch): MBConv expands the
    *input* width and its SE (no biases) squeezes to C_in / 4; the FFN is 4 C_in wide; Q/K without bias."""
    def mb(i, o, ds):
        m = 4 * i
        return (i * o if ds else 0) + 2 * i + i * m + 4 * m + 9 * m + 2 * m * (i // 4) + m * o + 2 * o

    def ht(i, o, g, ds):
        n = 2 * i + mb(i, o, ds) + (i * o if ds else 0) + _table(g, 8) + i * 512 + o * o + o
        return n + o * 4 * i + 4 * i + 4 * i * o + o + 2 * o

    n = 3 * D[0] * 9 + 2 * D[0] + (L[0] - 1) * (9 * D[0] ** 2 + 2 * D[0])
    n += sum(mb(D[s - 1], D[s], True) + (L[s] - 1) * mb(D[s], D[s], False) for s in (1, 2))
    n += sum(ht(D[s - 1], D[s], g, True) + (L[s] - 1) * ht(D[s], D[s], g, False)
             for s, g in ((3, img // 16), (4, img // 32)))
    return n + _head(D[4], "code")


def test_reference_formulas_reproduce_published_counts():
    assert _timm_coatnet0()[1] == 25_036_820            # timm coatnet_0_224, 1000-class head
    assert _authors_cohatnet() == 34_337_023            # authors' ModelArticture.py, CoHatNet-0 at 256



def test_code_variant_differs_from_the_authors_count_by_three_named_terms():
    # ours (hybrid="code") - authors' 34,337,023 = 6,520,352, all in the MBConv/FFN widths:
    D, L = (64, 96, 192, 384, 768), (2, 2, 3, 5, 2)
    firsts = [(D[s - 1], D[s]) for s in range(1, 5)]
    mbconvs = [(D[s - 1], D[s]) if b == 0 else (D[s], D[s]) for s in range(1, 5) for b in range(L[s])]
    # 1. expansion of C_out instead of C_in in a stage's first MBConv (1x1s, two BNs, depthwise 3x3)
    expansion = sum((i + o + 13) * (4 * o - 4 * i) for i, o in firsts)
    # 2. SE: C_out/4 (not C_in/4) wide on 4 C_out (not 4 C_in) channels, with biases (the code has none)
    se = sum((2 * 4 * o * (o // 4) + 4 * o + o // 4) - 2 * 4 * i * (i // 4) for i, o in mbconvs)
    # 3. FFN 4 C_out (not 4 C_in) wide in the first hybrid block of S3 and S4
    ffn = sum((2 * o + 1) * (4 * o - 4 * i) for i, o in firsts[2:])
    assert (expansion, se, ffn) == (2_379_520, 1_189_408, 2_951_424)
    assert _network(resolve_config("paper"), _hybrid_code, "code") - _authors_cohatnet() == expansion + se + ffn

# ----------------------------------------------------------------------------- blocks


@pytest.mark.parametrize("cin,cout,stride", [(16, 16, 1), (16, 24, 2), (24, 32, 1)])
def test_mbconv_shapes_and_count(cin, cout, stride):
    for stride_at in ("1x1", "dw"):
        m = MBConv(cin, cout, stride, stride_at=stride_at)
        assert m(torch.rand(2, cin, 9, 9)).shape == (2, cout, 5 if stride == 2 else 9, 5 if stride == 2 else 9)
        assert count_parameters(m) == _mbconv(cin, cout, stride)
    assert count_parameters(MBConv(cin, cout, stride, expansion=2, kernel_size=7)) == _mbconv(cin, cout, stride, 2, 7)
    with pytest.raises(ValueError, match=r"expects \(B, 16, H, W\)"):
        MBConv(16, 16)(torch.rand(1, 3, 8, 8))


@pytest.mark.parametrize("cin,cout,stride", [(32, 32, 1), (32, 64, 2)])
def test_attention_block_counts(cin, cout, stride):
    g = 8
    assert count_parameters(TransformerBlock(cin, cout, stride, (g, g))) == _transformer(cin, cout, stride, g)
    assert count_parameters(HybridTransformerBlock(cin, cout, stride, (g, g), **_preset("paper"))) == \
        _hybrid_paper(cin, cout, stride, g)
    assert count_parameters(HybridTransformerBlock(cin, cout, stride, (g, g), **_preset("code"))) == \
        _hybrid_code(cin, cout, stride, g)
    x = torch.rand(2, cin, 2 * g if stride == 2 else g, 2 * g if stride == 2 else g)
    for blk in (TransformerBlock(cin, cout, stride, (g, g)), HybridTransformerBlock(cin, cout, stride, (g, g))):
        assert blk(x).shape == (2, cout, g, g)


def _preset(name):
    return HYBRID[name].block_options()


def _softmax_by_hand(s):
    e = torch.exp(s - s.amax(-1, keepdim=True))
    return e / e.sum(-1, keepdim=True)


def test_scaled_dot_product_is_eq2():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 3, 5, 4, generator=g), torch.randn(2, 3, 5, 4, generator=g)
    v, bias = torch.randn(2, 3, 5, 6, generator=g), torch.randn(3, 5, 5, generator=g)
    out, attn = scaled_dot_product(q, k, v, bias)
    scores = torch.einsum("bhid,bhjd->bhij", q, k) / 2.0 + bias            # sqrt(d_k) = 2
    expect = _softmax_by_hand(scores)
    assert torch.allclose(attn, expect, atol=1e-6)
    assert torch.allclose(out, torch.einsum("bhij,bhjc->bhic", expect, v), atol=1e-5)
    assert torch.allclose(attn.sum(-1), torch.ones(2, 3, 5), atol=1e-6)


def _heads(t, h):
    b, n, c = t.shape
    return t.view(b, n, h, c // h).transpose(1, 2)


def _eq2_by_hand(x_tokens, w_q, w_k, v_tokens, heads, bias=None):
    """softmax(X W_Q (X W_K)^T / sqrt(d) [+ B]) V per head, heads concatenated: (B, N, C_v)."""
    q, k, v = _heads(x_tokens @ w_q.T, heads), _heads(x_tokens @ w_k.T, heads), _heads(v_tokens, heads)
    s = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1]) + (0 if bias is None else bias)
    out = _softmax_by_hand(s) @ v
    return out.transpose(1, 2).reshape(x_tokens.shape[0], x_tokens.shape[1], -1)


def test_hybrid_block_is_eq2_and_eq4():
    torch.manual_seed(0)
    c, g = 64, 4
    blk = HybridTransformerBlock(c, c, 1, (g, g), dim_head=16, **_preset("paper")).eval()
    f = torch.randn(2, c, g, g)
    x = f.flatten(2).transpose(1, 2)                                           # X = reshape(F): (B, HW, C)
    with torch.no_grad():
        v = blk.mbconv(f).flatten(2).transpose(1, 2)                           # V = reshape(MBConv(F))
        attn = _eq2_by_hand(x, blk.attn.q.weight, blk.attn.k.weight, v, heads=4)
        expect = F.layer_norm(x + attn, (c,), blk.norm1.weight, blk.norm1.bias)   # Eq. (4)
        got = blk(f).flatten(2).transpose(1, 2)
    assert torch.allclose(got, expect, atol=1e-5)


def test_hybrid_with_identity_mbconv_equals_plain_attention_block():
    # Eq. (2) changes only V: with V's MBConv replaced by the identity, the hybrid block is the plain
    # (post-LN, Eq. 4) attention block whose value projection is W_V = I.
    torch.manual_seed(0)
    c, g = 64, 4
    hybrid = HybridTransformerBlock(c, c, 1, (g, g), **_preset("paper")).eval()
    hybrid.mbconv = nn.Identity()
    plain = RelativeAttention(c, c, (g, g), rel_bias=True, qkv_bias=False, value_proj=True, out_proj=False)
    with torch.no_grad():
        plain.q.weight.copy_(hybrid.attn.q.weight)
        plain.k.weight.copy_(hybrid.attn.k.weight)
        plain.v.weight.copy_(torch.eye(c))
    f = torch.randn(2, c, g, g)
    x = f.flatten(2).transpose(1, 2)
    with torch.no_grad():                                   # plain's relative bias is 0 at initialisation
        expect = hybrid.norm1(x + plain(x, (g, g)))
        got = hybrid(f).flatten(2).transpose(1, 2)
    assert torch.allclose(got, expect, atol=1e-5)
    # with the real MBConv the Value differs, and so does the output
    real = HybridTransformerBlock(c, c, 1, (g, g), **_preset("paper")).eval()
    real.load_state_dict(hybrid.state_dict(), strict=False)
    with torch.no_grad():
        assert not torch.allclose(real(f).flatten(2).transpose(1, 2), expect, atol=1e-3)


def test_code_hybrid_block_by_hand():
    # the public code: F + W_O Attention(LN(F) W_Q, LN(F) W_K, MBConv(F)) + relative bias, then + FFN(LN(.))
    torch.manual_seed(0)
    c, g = 64, 4
    blk = HybridTransformerBlock(c, c, 1, (g, g), dim_head=8, **_preset("code")).eval()
    with torch.no_grad():
        blk.attn.rel_bias.table.normal_()
    f = torch.randn(2, c, g, g)
    x = f.flatten(2).transpose(1, 2)
    with torch.no_grad():
        xn = blk.norm1(x)
        v = blk.mbconv(f).flatten(2).transpose(1, 2)
        a = _eq2_by_hand(xn, blk.attn.q.weight, blk.attn.k.weight, v, heads=8, bias=blk.attn.rel_bias(g, g))
        t = x + blk.attn.proj(a)
        expect = t + blk.ffn(blk.norm2(t))
        got = blk(f).flatten(2).transpose(1, 2)
    assert torch.allclose(got, expect, atol=1e-5)


def test_relative_bias_depends_only_on_the_offset():
    rb = RelativePositionBias((4, 4), heads=2)
    with torch.no_grad():
        rb.table.copy_(torch.arange(rb.table.numel(), dtype=torch.float32).view_as(rb.table))
    big, small = rb(4, 4), rb(2, 3)
    assert big.shape == (2, 16, 16) and small.shape == (2, 6, 6)
    pos = lambda i, w: divmod(i, w)                         # noqa: E731  row-major (y, x)
    for i in range(16):
        for j in range(16):
            (yi, xi), (yj, xj) = pos(i, 4), pos(j, 4)
            row = (yi - yj + 3) * 7 + (xi - xj + 3)
            assert torch.equal(big[:, i, j], rb.table[row])
    # the small grid reads the same offsets: token (0,0)->(1,2) has offset (-1, -2) in both
    assert torch.equal(small[:, 0, 5], big[:, 0, 6])
    assert torch.equal(small[:, 4, 1], big[:, 5, 1])
    with pytest.raises(ValueError, match="larger than the 4x4"):
        rb(5, 4)


# ----------------------------------------------------------------------------- networks


@pytest.mark.parametrize("name,kw", [("coatnet", {}), ("cohatnet", {}), ("cohatnet", {"hybrid": "code"})])
@pytest.mark.parametrize("in_channels", [3, 4])
def test_tiny_shapes_unit_q_grids_and_count(name, kw, in_channels):
    torch.manual_seed(0)
    m = build_model(name, "tiny", in_channels=in_channels, **kw).eval()
    x = torch.rand(3, in_channels, 64, 64)
    with torch.no_grad():
        out = m(x)
        feats = m.forward_features(x)
    assert out["t"].shape == (3, 3) and out["q"].shape == (3, 4)
    assert torch.allclose(out["q"].norm(dim=-1), torch.ones(3), atol=1e-5) and (out["q"][:, 0] >= 0).all()
    grids = [(32, 32), (16, 16), (8, 8), (4, 4), (4, 4)]                  # printed in the docstring and note
    assert TINY.grids() == grids
    assert [tuple(f.shape[1:]) for f in feats] == [(d,) + g for d, g in zip(TINY.dims, grids)]
    heads = (8, 8) if kw else (2, 4)
    maps = m.attention_maps()
    assert [tuple(a.shape) for a in maps] == [(3, heads[0], 16, 16), (3, heads[1], 16, 16)]
    assert all(torch.allclose(a.sum(-1), torch.ones_like(a.sum(-1)), atol=1e-5) for a in maps)
    block = {"coatnet": _transformer, "cohatnet": _hybrid_code if kw else _hybrid_paper}[name]
    assert count_parameters(m) == _network(TINY, block, "code" if kw else "fc", in_channels)


def test_paper_grids_at_64_px_leave_s4_two_by_two():
    assert PAPER.grids(64) == [(32, 32), (16, 16), (8, 8), (4, 4), (2, 2)]
    assert PAPER.grids() == [(128, 128), (64, 64), (32, 32), (16, 16), (8, 8)]     # 256 px


@pytest.fixture(scope="module")
def paper_models():
    torch.manual_seed(0)
    return {"coatnet": build_model("coatnet", "paper", image_size=224).eval(),
            "cohatnet": build_model("cohatnet", "paper").eval()}


def test_paper_counts(paper_models):
    cfg224, cfg256 = resolve_config("paper", image_size=224), resolve_config("paper")
    coat = paper_models["coatnet"]
    assert count_parameters(coat) == _network(cfg224, _transformer) == 23_682_067
    # like with like: our backbone + timm's 1000-class head is within 0.01 % of timm's 25,036,820
    timm_head = 2 * 768 + 768 * 768 + 768 + 768 * 1000 + 1000
    ours_backbone = count_parameters(coat) - count_parameters(coat.head)
    assert ours_backbone == _timm_coatnet0()[0] - 544      # +128 stem BN, +768 MBConv BN-vs-bias, -1440 shortcut biases
    assert abs(ours_backbone + timm_head - 25_036_820) / 25_036_820 < 0.05
    assert count_parameters(paper_models["cohatnet"]) == _network(cfg256, _hybrid_paper) == 23_063_143
    assert _network(cfg256, _hybrid_code, "code") == 40_857_375


def test_paper_code_variant_count_and_forward():
    torch.manual_seed(0)
    m = build_model("cohatnet", "paper", hybrid="code").eval()
    assert count_parameters(m) == _network(resolve_config("paper"), _hybrid_code, "code")
    with torch.no_grad():
        out = m(torch.rand(1, 3, 256, 256))
    assert out["t"].shape == (1, 3) and [tuple(a.shape) for a in m.attention_maps()][-1] == (1, 8, 64, 64)


@pytest.mark.parametrize("name", ["coatnet", "cohatnet"])
def test_paper_forward_224(paper_models, name):
    m = paper_models[name]
    with torch.no_grad():
        out = m(torch.rand(1, 3, 224, 224))
        feats = m.forward_features(torch.rand(1, 3, 224, 224))
    assert out["t"].shape == (1, 3) and out["q"].shape == (1, 4)
    assert torch.allclose(out["q"].norm(dim=-1), torch.ones(1), atol=1e-5)
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 112, 112), (96, 56, 56), (192, 28, 28),
                                                   (384, 14, 14), (768, 7, 7)]
    assert [tuple(a.shape) for a in m.attention_maps()][-1] == (1, 24, 49, 49)   # 768 / 32 heads, 7x7 tokens


def test_table1_variants_are_one_argument_away():
    assert resolve_config("paper", "4").depths == (2, 2, 12, 28, 2)
    assert resolve_config("paper", "4").dims == (192, 192, 384, 768, 1536)
    assert resolve_config("paper", "2").dims[-1] == 1024
    assert resolve_config("paper") == PAPER and resolve_config("tiny") == TINY    # row "0" is the default
    # variant 4's block counts with narrow widths (the real CoHatNet-4 is too large for a unit test)
    m = build_model("cohatnet", "paper", variant="4", dims=(8, 8, 16, 32, 64))
    assert [len(s) for s in m.backbone[1:]] == [2, 12, 28, 2] and len(m.backbone[0]) == 2 * 3
    # Table 8's knobs: MBConv expansion r and depthwise kernel k
    m = build_model("cohatnet", "tiny", expansion=2, kernel_size=5)
    assert count_parameters(m) == _network(resolve_config("tiny", expansion=2, kernel_size=5),
                                           lambda a, b, s, g, dh: _hybrid_paper(a, b, s, g, dh, 2, 5))


def test_tiny_rows_follow_the_scaling_rule():
    """The tiny columns of Table 1: TINY scaled as row k scales row 0 (the rule at coatnet.VARIANTS)."""
    row0 = VARIANTS["0"]
    assert row0.config("paper") == PAPER and row0.config("tiny") == TINY
    for k, row in VARIANTS.items():
        depths = tuple(max(1, round(L / L0)) * t for L, L0, t in zip(row.depths, row0.depths, TINY.depths))
        step = (8, 8, 8, TINY.dim_head, TINY.dim_head)
        dims = tuple(s * round(t * D / D0 / s) for D, D0, t, s in zip(row.dims, row0.dims, TINY.dims, step))
        assert (row.tiny_depths, row.tiny_dims) == (depths, dims), k
    m = build_model("cohatnet", "tiny", variant="4")
    assert [len(s) for s in m.backbone[1:]] == [1, 4, 6, 1] and m.cfg.dims == (24, 16, 32, 64, 128)
    with torch.no_grad():
        assert m.eval()(torch.rand(1, 3, 64, 64))["q"].shape == (1, 4)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown variant '7' of model 'cohatnet'; known variants: '0', '1'"):
        build_model("cohatnet", "paper", variant="7")
    with pytest.raises(ValueError, match="unknown variant 1 of model 'coatnet'"):    # names are strings
        build_model("coatnet", "tiny", variant=1)
    with pytest.raises(ValueError, match=r"unknown coatnet option\(s\) \['depth'\]"):
        build_model("coatnet", "tiny", depth=3)
    with pytest.raises(ValueError, match="unknown hybrid block"):
        build_model("cohatnet", "tiny", hybrid="both")
    with pytest.raises(ValueError, match="norm must be"):
        build_model("cohatnet", "tiny", norm="sandwich")
    with pytest.raises(ValueError, match="strides must be 1 or 2"):
        build_model("coatnet", "tiny", strides=(2, 2, 2, 3, 1))
    m = build_model("cohatnet", "tiny")
    with pytest.raises(ValueError, match=r"expected images \(B, 3, H, W\)"):
        m(torch.rand(1, 4, 64, 64))
    assert m(torch.rand(1, 3, 96, 96))["t"].shape == (1, 3)   # the paper's block has no position table
    coat = build_model("coatnet", "tiny")
    with pytest.raises(ValueError, match="larger than"):
        coat(torch.rand(1, 3, 96, 96))                       # its tables are sized for 64 px
    assert coat(torch.rand(1, 3, 32, 32))["t"].shape == (1, 3)  # smaller inputs read the central offsets


def test_switches_override_the_preset():
    m = build_model("cohatnet", "tiny", rel_bias=True, ffn=True)
    blk = m.backbone[3][0]
    assert blk.norm == "post" and blk.attn.rel_bias is not None and blk.ffn is not None
    assert build_model("cohatnet", "tiny", hybrid="code", head="fc").head.__class__.__name__ == "PoseFC"


def test_same_seed_same_numbers():
    x = torch.rand(2, 4, 64, 64, generator=torch.Generator().manual_seed(1))
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        with torch.no_grad():
            outs.append(build_model("cohatnet", "tiny", in_channels=4).eval()(x)["t"])
    assert torch.equal(outs[0], outs[1])


@pytest.mark.parametrize("name,kw", [("coatnet", {}), ("cohatnet", {}), ("cohatnet", {"hybrid": "code"})])
def test_a_few_training_steps_reduce_the_loss(name, kw):
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = build_model(name, "tiny", in_channels=4, **kw)
    x = torch.rand(8, 4, 64, 64, generator=g)
    target = {"t": torch.randn(8, 3, generator=g),
              "q": F.normalize(torch.randn(8, 4, generator=g), dim=-1)}
    losses = train_on_batch(model, HomoscedasticLoss(), x, target, steps=15, lr=3e-3)
    assert losses[-1] < 0.7 * losses[0]
