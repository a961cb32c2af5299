"""Checkers for the code exercises of chapter 7 (attention blocks).

Each checker builds seeded inputs and compares the reader's function with an answer
computed without a copy of the solution: the SE checker with
:class:`apr_small.models.blocks.SqueezeExcitation` driven with the same weights, the
position-attention checker with PyTorch's ``scaled_dot_product_attention`` (scale 1), the
branch-softmax checker with :class:`apr_small.models.blocks.CascadeAttention` fed the
given branch features and weights, and the receptive-field checker with values worked
out by hand that it confirms by measurement (the support of the gradient of one output
pixel through a real stack of convolutions).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from ..models.blocks import CascadeAttention, SqueezeExcitation
from . import assert_close, checker, output_tensor as _output

__all__ = ["check_se_excitation", "check_position_attention", "check_dilated_receptive_field",
           "check_branch_softmax"]

CHAPTER = "07_attention"


# ----------------------------------------------------------------------------- helpers


def _sdpa(q, k, v):
    """PyTorch's attention (unscaled) in the exercise's layout: q, k (B, C', N), v (B, C, N) -> (B, C, N)."""
    out = torch.nn.functional.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), scale=1.0)
    return out.transpose(1, 2)


class _Given(nn.Module):
    """A stand-in branch (convolution or SE module) that returns a given tensor."""

    def __init__(self, value: torch.Tensor):
        super().__init__()
        self.value = value

    def forward(self, _x):
        return self.value


def _cascade_attention_output(feats, v):
    """:class:`apr_small.models.blocks.CascadeAttention` run with branch features ``feats``
    (B, K, C', H, W) and SE weights ``v`` (B, K, C') put in place of its convolutions and SE modules."""
    b, k, c, h, w = feats.shape
    cam = CascadeAttention(k * c, kernels=(3,) * k, groups=(1,) * k, share_se=False).double()
    cam.convs = nn.ModuleList(_Given(feats[:, i]) for i in range(k))
    cam.se = nn.ModuleList(_Given(v[:, i, :, None, None]) for i in range(k))
    with torch.no_grad():
        return cam(torch.zeros(b, k * c, h, w, dtype=feats.dtype))


# ----------------------------------------------------------------------------- SE excitation


@checker(chapter=CHAPTER, exercise="ex-07-se", number="7.1", function="se_excitation(x, W1, b1, W2, b2)")
def check_se_excitation(fn):
    """The excitation weights of a squeeze-and-excitation block."""
    g = torch.Generator().manual_seed(71)
    for b, c, r, h, w in ((2, 16, 4, 5, 7), (3, 8, 8, 4, 4)):
        x = torch.randn(b, c, h, w, generator=g, dtype=torch.float64) + 0.3
        se = SqueezeExcitation(c, reduction=r).double()
        with torch.no_grad():
            for p in se.parameters():
                p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float64))
            expected = se.weight(x)[:, :, 0, 0]
        fc1, fc2 = se.weight.fc1, se.weight.fc2
        args = (x, fc1.weight.detach(), fc1.bias.detach(), fc2.weight.detach(), fc2.bias.detach())
        got = _output(fn(*args), (b, c), f"se_excitation(x of shape {tuple(x.shape)}, ...)")
        if got.min() < 0 or got.max() > 1:
            raise AssertionError("SE weights must lie in (0, 1): did you forget the sigmoid?")
        assert_close(got, expected, f"se_excitation(x of shape {tuple(x.shape)}, ...)", atol=1e-8)


# ----------------------------------------------------------------------------- position attention


@checker(chapter=CHAPTER, exercise="ex-07-pam", number="7.2", function="position_attention(q, k, v)")
def check_position_attention(fn):
    """``softmax(Q^T K)`` applied to the values, on a tiny tensor."""
    g = torch.Generator().manual_seed(72)
    b, cq, c, n = 2, 3, 5, 6
    q = torch.randn(b, cq, n, generator=g, dtype=torch.float64)
    k = torch.randn(b, cq, n, generator=g, dtype=torch.float64)
    v = torch.randn(b, c, n, generator=g, dtype=torch.float64)
    expected = _sdpa(q, k, v)
    got = _output(fn(q, k, v), (b, c, n), "position_attention(q (2,3,6), k (2,3,6), v (2,5,6))")
    # a common slip: the softmax over the wrong axis (columns instead of rows)
    eye = torch.eye(n, dtype=torch.float64).expand(b, n, n)
    wrong_axis = v @ torch.nn.functional.scaled_dot_product_attention(   # [b, i, j] = softmax_j(k_i . q_j)
        k.transpose(1, 2), q.transpose(1, 2), eye, scale=1.0)
    if torch.allclose(got, wrong_axis, atol=1e-8) and not torch.allclose(got, expected, atol=1e-8):
        raise AssertionError("the softmax runs over the query axis j; it must run over the attended "
                             "positions i, so that each query's weights sum to 1")
    assert_close(got, expected, "position_attention(q, k, v)", atol=1e-8)
    # large energies: a naive exp() overflows, a stable softmax does not
    big = _output(fn(40 * q, 40 * k, v), (b, c, n), "position_attention(40 q, 40 k, v)")
    assert_close(big, _sdpa(40 * q, 40 * k, v), "position_attention(40 q, 40 k, v)", atol=1e-6)


# ----------------------------------------------------------------------------- receptive field


def _measured_receptive_field(kernels, dilations, strides=None) -> int:
    """Width of the input region that reaches the centre output pixel, measured with autograd."""
    strides = [1] * len(kernels) if strides is None else list(strides)
    size = 1 + 2 * sum(k * d for k, d in zip(kernels, dilations)) * math.prod(strides)  # wide enough
    x = torch.zeros(1, 1, size, size, dtype=torch.float64, requires_grad=True)
    y = x
    for k, d, s in zip(kernels, dilations, strides):
        conv = nn.Conv2d(1, 1, k, stride=s, dilation=d, padding=d * (k // 2), bias=False).double()
        nn.init.ones_(conv.weight)
        y = conv(y)
    c = y.shape[-1] // 2
    y[0, 0, c, c].backward()
    cols = (x.grad[0, 0].abs().sum(0) > 0).nonzero()
    return int(cols.max() - cols.min() + 1)


@checker(chapter=CHAPTER, exercise="ex-07-rf", number="7.3", function="receptive_field(kernels, dilations, strides=None)")
def check_dilated_receptive_field(fn):
    """The receptive field of a stack of (dilated, strided) convolutions."""
    cases = [
        (([3], [1]), None, 3),
        (([3], [2]), None, 5),
        (([3], [12]), None, 25),
        (([3, 3, 3], [1, 2, 4]), None, 15),     # Yu and Koltun's exponential growth
        (([3, 3], [2, 4]), None, 13),
        (([3, 3, 3], [1, 1, 2]), [2, 1, 1], 15),
        (([7, 3, 3], [1, 1, 1]), [2, 2, 1], 19),
    ]
    for (k, d), s, hand in cases:
        measured = _measured_receptive_field(k, d, s)
        if measured != hand:  # the oracle itself; never expected to trigger
            raise RuntimeError(f"checker bug: measured {measured} != {hand} for {k}, {d}, {s}")
        args = (k, d) if s is None else (k, d, s)
        what = f"receptive_field(kernels={k}, dilations={d}" + (f", strides={s})" if s else ")")
        got = _output(fn(*args), (), what)
        assert_close(got, torch.tensor(float(hand), dtype=torch.float64), what)


# ----------------------------------------------------------------------------- branch softmax


@checker(chapter=CHAPTER, exercise="ex-07-branch", number="7.4", function="branch_softmax(feats, v)")
def check_branch_softmax(fn):
    """The softmax across scales and the concatenation of pyramid split attention."""
    g = torch.Generator().manual_seed(74)
    b, k, c, h, w = 2, 4, 3, 5, 4
    feats = torch.randn(b, k, c, h, w, generator=g, dtype=torch.float64)
    v = torch.randn(b, k, c, generator=g, dtype=torch.float64)
    expected = _cascade_attention_output(feats, v)
    got = _output(fn(feats, v), (b, k * c, h, w), "branch_softmax(feats (2,4,3,5,4), v (2,4,3))")
    per_channel = (feats * torch.softmax(v, dim=2)[..., None, None]).flatten(1, 2)
    if torch.allclose(got, per_channel, atol=1e-8):
        raise AssertionError("the softmax ran across channels; it must run across the K branches "
                             "(dim 1), so that each channel's K weights sum to 1")
    channel_major = expected.reshape(b, k, c, h, w).transpose(1, 2).reshape(b, k * c, h, w)
    if torch.allclose(got, channel_major, atol=1e-8):
        raise AssertionError("the weights are right but the channels are interleaved: concatenate branch "
                             "by branch (all C' channels of branch 0 first)")
    assert_close(got, expected, "branch_softmax(feats, v)", atol=1e-8)
