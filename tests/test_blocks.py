"""Tests of apr_small.models.blocks: shapes, identity at init, attention normalisation,
independent oracles for the paper equations, validation, gradients, parameter counts."""

import math

import pytest
import torch
import torch.nn.functional as F

from apr_small.models.blocks import (
    CBAM,
    CascadeAttention,
    ChannelAttention,
    DualAttention,
    PositionAttention,
    PyramidSplitAttention,
    ScalePyramidModule,
    SqueezeExcitation,
    VGGChannelAttention,
    canet_groups,
)


def _x(b=2, c=32, h=6, w=5, seed=0):
    return torch.randn(b, c, h, w, generator=torch.Generator().manual_seed(seed))


def _all_modules(c=32):
    return {
        "se": SqueezeExcitation(c),
        "cbam": CBAM(c),
        "pam": PositionAttention(c),
        "cam": ChannelAttention(c),
        "dam": DualAttention(c),
        "psa": PyramidSplitAttention(c, groups=(1, 2, 4, 8)),
        "cascade": CascadeAttention(c, groups=(1, 2, 4, 8)),
        "vggca": VGGChannelAttention(c),
        "vggca_scalar": VGGChannelAttention(c, alpha="scalar"),
    }


@pytest.mark.parametrize("name", list(_all_modules()))
def test_output_shape_equals_input_shape(name):
    torch.manual_seed(0)
    m = _all_modules()[name]
    x = _x()
    assert m(x).shape == x.shape


@pytest.mark.parametrize("cls", [PositionAttention, ChannelAttention, VGGChannelAttention])
def test_gamma_modules_are_identity_at_init(cls):
    torch.manual_seed(0)
    m = cls(32)
    x = _x()
    assert torch.equal(m(x), x)


def test_vgg_channel_attention_scalar_alpha_identity_at_init():
    x = _x()
    assert torch.equal(VGGChannelAttention(32, alpha="scalar")(x), x)


def test_wrong_input_shape_raises():
    with pytest.raises(ValueError, match=r"\(B, 32, H, W\).*\(2, 16, 6, 5\)"):
        SqueezeExcitation(32)(_x(c=16))
    with pytest.raises(ValueError, match="expects input"):
        PositionAttention(32)(torch.randn(32, 6, 5))


# ------------------------------------------------------------------ SE / CBAM


def test_se_matches_hand_computation_and_weights_in_unit_interval():
    torch.manual_seed(0)
    m = SqueezeExcitation(32, reduction=4)
    x = _x()
    y, s = m(x, return_attention=True)
    z = x.mean(dim=(2, 3))
    w1, b1 = m.weight.fc1.weight, m.weight.fc1.bias
    w2, b2 = m.weight.fc2.weight, m.weight.fc2.bias
    s_ref = 1 / (1 + torch.exp(-(torch.clamp(z @ w1.T + b1, min=0) @ w2.T + b2)))
    assert s.shape == (2, 32, 1, 1)
    torch.testing.assert_close(s[:, :, 0, 0], s_ref)
    torch.testing.assert_close(y, x * s_ref[:, :, None, None])
    assert ((m.last_attention > 0) & (m.last_attention < 1)).all()
    assert not m.last_attention.requires_grad


def test_cbam_attention_maps_shapes_ranges_and_oracle():
    torch.manual_seed(0)
    m = CBAM(32, reduction=8, kernel_size=7)
    x = _x()
    y, att = m(x, return_attention=True)
    mc, ms = att["channel"], att["spatial"]
    assert mc.shape == (2, 32, 1, 1) and ms.shape == (2, 1, 6, 5)
    for a in (mc, ms):
        assert ((a > 0) & (a < 1)).all()
    # oracle: spatial map from the channel-refined features, computed with F.conv2d
    xr = x * mc
    pooled = torch.stack([xr.mean(1), xr.max(1).values], dim=1)
    ms_ref = torch.sigmoid(F.conv2d(pooled, m.spatial.weight, m.spatial.bias, padding=3))
    torch.testing.assert_close(ms, ms_ref)
    torch.testing.assert_close(y, xr * ms_ref)
    assert set(m.last_attention) == {"channel", "spatial"}


def test_cbam_even_kernel_rejected():
    with pytest.raises(ValueError, match="odd"):
        CBAM(16, kernel_size=4)


# ------------------------------------------------------------------ PAM / CAM / DAM


def test_position_attention_matches_eqs_8_9_elementwise():
    """Eqs. (8)-(9) of CA-Net evaluated with explicit sums over positions."""
    torch.manual_seed(0)
    m = PositionAttention(16, reduction=8)
    with torch.no_grad():
        m.gamma.fill_(0.7)
    x = _x(b=1, c=16, h=3, w=4)
    y, att = m(x, return_attention=True)
    n = 12
    assert att.shape == (1, n, n)
    f2 = m.query(x)[0].reshape(-1, n)   # (C/8, N)
    f1 = m.key(x)[0].reshape(-1, n)
    f3 = m.value(x)[0].reshape(16, n)
    y_ref = torch.empty(16, n)
    for j in range(n):
        with torch.no_grad():
            logits = torch.tensor([float(f1[:, i] @ f2[:, j]) for i in range(n)])
        mj = torch.exp(logits) / torch.exp(logits).sum()          # m_ji over i, Eq. (8)
        torch.testing.assert_close(att[0, j], mj, rtol=1e-5, atol=1e-6)
        y_ref[:, j] = 0.7 * (f3 * mj).sum(1) + x[0].reshape(16, n)[:, j]   # Eq. (9)
    torch.testing.assert_close(y[0].reshape(16, n), y_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(att.sum(-1), torch.ones(1, n))


@pytest.mark.parametrize("max_minus", [True, False])
def test_channel_attention_matches_both_energy_conventions(max_minus):
    m = ChannelAttention(6, max_minus_energy=max_minus)
    with torch.no_grad():
        m.gamma.fill_(0.3)
    x = 0.3 * _x(b=2, c=6, h=4, w=4)
    y, z = m(x, return_attention=True)
    flat = x.flatten(2).double()
    e = torch.einsum("bjn,bin->bji", flat, flat)
    sign = -1.0 if max_minus else 1.0   # softmax(max - E) == softmax(-E)
    z_ref = torch.exp(sign * e) / torch.exp(sign * e).sum(-1, keepdim=True)   # Eq. (10)
    torch.testing.assert_close(z.double(), z_ref, rtol=1e-5, atol=1e-6)
    y_ref = 0.3 * torch.einsum("bji,bin->bjn", z_ref, flat) + flat          # Eq. (11)
    torch.testing.assert_close(y.flatten(2).double(), y_ref, rtol=1e-5, atol=1e-5)


def test_dual_attention_is_conv_of_twice_input_at_init_and_exposes_maps():
    torch.manual_seed(0)
    m = DualAttention(16, out_channels=8)
    x = _x(c=16)
    y, att = m(x, return_attention=True)
    torch.testing.assert_close(y, F.conv2d(2 * x, m.fuse.weight, m.fuse.bias))
    assert att["position"].shape == (2, 30, 30) and att["channel"].shape == (2, 16, 16)


# ------------------------------------------------------------------ PSA / CAM (cascade)


@pytest.mark.parametrize("cls", [PyramidSplitAttention, CascadeAttention])
def test_branch_weights_are_a_softmax_across_scales(cls):
    torch.manual_seed(0)
    m = cls(32, groups=(1, 2, 4, 8))
    _, att = m(_x(), return_attention=True)
    assert att.shape == (2, 4, 8, 1, 1)
    torch.testing.assert_close(att.sum(1), torch.ones(2, 8, 1, 1))
    # softmax of sigmoid outputs: strictly inside (1/(1+3e), e/(e+3))
    lo, hi = 1 / (1 + 3 * math.e), math.e / (math.e + 3)
    assert ((att > lo) & (att < hi)).all()
    assert torch.equal(m.last_attention, att.detach())


def test_psa_equal_se_weights_give_quarter_weighted_concat_of_convs():
    """With identical V_i (zeroed SE), Att_i = 1/4 and the output is the concat of the
    four grouped convolutions of the whole input, computed here with F.conv2d."""
    torch.manual_seed(0)
    m = PyramidSplitAttention(32, groups=(1, 2, 4, 8))
    with torch.no_grad():
        m.se[0].fc2.weight.zero_()
        m.se[0].fc2.bias.fill_(0.4)
    x = _x()
    y = m(x)
    ref = torch.cat([F.conv2d(x, c.weight, padding=k // 2, groups=g)
                     for c, k, g in zip(m.convs, (3, 5, 7, 9), (1, 2, 4, 8))], 1) / 4
    torch.testing.assert_close(y, ref)


def test_cascade_branch_i_only_sees_split_i():
    """CA-Net Eq. (2): F_i depends on X_i only; check with the gradient of branch outputs."""
    torch.manual_seed(0)
    m = CascadeAttention(16, groups=(1, 1, 2, 4))
    x = _x(c=16).requires_grad_(True)
    xs = x.chunk(4, dim=1)
    for i, conv in enumerate(m.convs):
        assert conv.in_channels == 4 and conv.out_channels == 4
        g = torch.autograd.grad(conv(xs[i]).sum(), x)[0]
        mask = torch.zeros(16, dtype=torch.bool)
        mask[4 * i:4 * i + 4] = True
        assert g[:, ~mask].abs().max() == 0 and g[:, mask].abs().max() > 0


def test_canet_group_rule():
    assert canet_groups((3, 5, 7, 9)) == (2, 4, 8, 16)
    assert CascadeAttention(64).groups == (2, 4, 8, 16)


def test_psa_group_validation_message():
    with pytest.raises(ValueError, match=r"groups\[1\]=4 .*kernel 5.*input channels \(12\).*output channels \(3\)"):
        PyramidSplitAttention(12)
    with pytest.raises(ValueError, match="divisible by the number of branches"):
        PyramidSplitAttention(10, groups=(1, 1, 1, 1))
    with pytest.raises(ValueError, match="same length"):
        PyramidSplitAttention(16, groups=(1, 2))
    with pytest.raises(ValueError, match="groups"):
        CascadeAttention(32)      # C' = 8 is not divisible by 16
    # narrow widths work with smaller groups
    assert PyramidSplitAttention(12, groups=(1, 1, 1, 3))(_x(c=12)).shape == (2, 12, 6, 5)


def test_psa_stride_and_out_channels():
    m = PyramidSplitAttention(32, groups=(1, 2, 4, 8), stride=2, out_channels=64)
    y, att = m(_x(h=7, w=8), return_attention=True)
    assert y.shape == (2, 64, 4, 4) and att.shape == (2, 4, 16, 1, 1)


def test_psa_parameter_count_at_256():
    """Hand-computed: branch i has (C/g_i) * k_i^2 * (C/4) weights (no bias); the shared SE
    on C' = 64 channels with h = 64 // 16 = 4 hidden units has (64*4 + 4) + (4*64 + 64)."""
    c, cp = 256, 64
    convs = (c // 1) * 9 * cp + (c // 4) * 25 * cp + (c // 8) * 49 * cp + (c // 16) * 81 * cp
    assert convs == 147456 + 102400 + 100352 + 82944 == 433152
    se = (cp * 4 + 4) + (4 * cp + cp)
    assert se == 580
    n = lambda m: sum(p.numel() for p in m.parameters())
    assert n(PyramidSplitAttention(256)) == convs + se == 433732
    assert n(PyramidSplitAttention(256, share_se=False)) == convs + 4 * se
    # CA-Net literal CAM: C' -> C' per branch, groups (2, 4, 8, 16)
    cascade = sum((cp // g) * k * k * cp for k, g in zip((3, 5, 7, 9), (2, 4, 8, 16)))
    assert n(CascadeAttention(256)) == cascade + se == 18432 + 25600 + 25088 + 20736 + 580


# ------------------------------------------------------------------ VGG channel attention, SPM


def test_vgg_channel_attention_matches_eqs_1_2():
    torch.manual_seed(0)
    m = VGGChannelAttention(8, alpha="scalar")
    with torch.no_grad():
        m.alpha.fill_(0.5)
        m.proj.weight.mul_(0.3)
    x = _x(b=1, c=8, h=3, w=3)
    y, ca = m(x, return_attention=True)
    g = F.conv2d(x, m.proj.weight, m.proj.bias)[0].reshape(8, 9).double()
    e = g @ g.T                                   # c_1^i . c_2^j
    ca_ref = torch.exp(e) / torch.exp(e).sum(1, keepdim=True)       # Eq. (1), softmax over i
    torch.testing.assert_close(ca[0].double(), ca_ref, rtol=1e-5, atol=1e-6)
    y_ref = 0.5 * ca_ref @ g + x[0].reshape(8, 9).double()          # Eq. (2)
    torch.testing.assert_close(y[0].reshape(8, 9).double(), y_ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("hw", [(1, 1), (5, 7), (8, 8), (13, 4), (28, 28)])
@pytest.mark.parametrize("merge", ["concat", "sum"])
def test_spm_keeps_resolution(hw, merge):
    torch.manual_seed(0)
    m = ScalePyramidModule(8, branch_channels=4, merge=merge)
    y = m(torch.randn(1, 8, *hw))
    assert y.shape == (1, 16 if merge == "concat" else 4, *hw) and m.out_channels == y.shape[1]


def test_spm_sum_matches_dilated_conv_oracle():
    torch.manual_seed(0)
    m = ScalePyramidModule(4, rates=(2, 4, 8, 12), merge="sum")
    x = _x(b=1, c=4, h=9, w=9)
    ref = sum(F.relu(F.conv2d(x, b.weight, b.bias, padding=r, dilation=r))
              for b, r in zip(m.branches, (2, 4, 8, 12)))
    torch.testing.assert_close(m(x), ref)
    assert [b.dilation for b in m.branches] == [(2, 2), (4, 4), (8, 8), (12, 12)]


def test_spm_validation():
    with pytest.raises(ValueError, match="merge"):
        ScalePyramidModule(4, merge="mean")
    with pytest.raises(ValueError, match="rates"):
        ScalePyramidModule(4, rates=(2, 0))


# ------------------------------------------------------------------ gradients, determinism


@pytest.mark.parametrize("name", list(_all_modules()) + ["spm"])
def test_gradients_reach_every_parameter(name):
    torch.manual_seed(0)
    m = _all_modules()[name] if name != "spm" else ScalePyramidModule(32, branch_channels=8)
    x = _x()
    out = m(x)
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    (out * w).sum().backward()
    for pname, p in m.named_parameters():
        assert p.grad is not None, f"{name}.{pname} got no gradient"
    grads = dict(m.named_parameters())
    for pname in ("gamma", "position.gamma", "channel.gamma"):
        if pname in grads:
            assert grads[pname].grad.abs().sum() > 0, f"{name}.{pname} has a zero gradient"
    if name == "vggca":
        assert m.alpha.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("cls", [PositionAttention, ChannelAttention, VGGChannelAttention])
def test_all_gradients_nonzero_once_gamma_is_nonzero(cls):
    """At init gamma = 0 blocks the gradient to the projections; with gamma != 0 it flows."""
    torch.manual_seed(0)
    m = cls(16)
    with torch.no_grad():
        if cls is VGGChannelAttention:
            m.alpha.weight.normal_(0, 0.1)
        else:
            m.gamma.fill_(0.5)
    x = _x(c=16)
    out = m(x)
    (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(1))).sum().backward()
    for pname, p in m.named_parameters():
        assert p.grad.abs().sum() > 0, f"{cls.__name__}.{pname} has a zero gradient"


def test_same_seed_same_numbers():
    def run():
        torch.manual_seed(123)
        mods = _all_modules()
        x = _x(seed=5)
        return [mods[k](x) for k in sorted(mods)]

    for a, b in zip(run(), run()):
        assert torch.equal(a, b)


def test_keep_attention_false_stores_nothing():
    m = PositionAttention(16, keep_attention=False)
    m(_x(c=16))
    assert m.last_attention is None


@pytest.mark.parametrize("max_minus", [True, False])
def test_fused_channel_attention_matches_explicit(max_minus):
    """attention_maps_off: DANet's channel attention and the DAM give the explicit outputs and
    gradients through the fused path, keep no new map, and get their setting back."""
    from apr_small.models.blocks import attention_maps_off

    torch.manual_seed(0)
    dam = DualAttention(16, max_minus_energy=max_minus)
    for p in (dam.position.gamma, dam.channel.gamma):
        p.data.fill_(0.5)
    x = torch.randn(3, 16, 4, 4).contiguous(memory_format=torch.channels_last).requires_grad_()
    explicit = dam(x)
    (gx_explicit,) = torch.autograd.grad(explicit.square().sum(), x)
    kept = dam.last_attention
    with attention_maps_off(dam):
        assert not dam.keep_attention
        fused = dam(x)
        (gx_fused,) = torch.autograd.grad(fused.square().sum(), x)
    assert dam.last_attention is kept                      # left as it was
    assert dam.keep_attention and not dam.channel.keep_attention  # each module's own setting back
    assert torch.allclose(fused, explicit, atol=1e-5)
    assert torch.allclose(gx_fused, gx_explicit, atol=1e-4)
    with pytest.raises(RuntimeError), attention_maps_off(dam):
        raise RuntimeError("boom")
    assert dam.keep_attention
