"""Attention and multi-scale building blocks used by the course's models.

Plain-PyTorch versions of the attention modules the source papers build on:

* :class:`SqueezeExcitation` -- SE block (Hu et al. 2018).
* :class:`CBAM` -- channel then spatial attention (Woo et al. 2018).
* :class:`PositionAttention`, :class:`ChannelAttention` -- DANet's PAM and CAM
  (Fu et al. 2019); CA-Net's dual-stream attention module (DAM), Eqs. (8)-(12),
  is :class:`DualAttention`.
* :class:`PyramidSplitAttention` -- EPSANet's PSA module (Zhang et al. 2022), as
  in EPSANet's reference implementation (every branch sees the whole input).
* :class:`CascadeAttention` -- CA-Net's cascade attention module (CAM), Eqs. (1)-(7)
  read literally (branch ``i`` sees only the ``i``-th channel split ``X_i``).
* :class:`VGGChannelAttention` -- the channel attention of the VGG-CA-SPM paper,
  Eqs. (1)-(2) (a 1x1 convolution, then a C x C channel self-attention).
* :class:`ScalePyramidModule` -- four parallel dilated 3x3 convolutions (rates 2, 4,
  8, 12) of the same paper.

Every module keeps its last attention map(s), detached, in ``last_attention``
(``None`` before the first forward, or when built with ``keep_attention=False``) and
returns ``(output, attention)`` from ``forward(x, return_attention=True)``, so a
chapter can plot what the network looked at.

All feature maps are batch-first ``(B, C, H, W)``; ``N = H * W``.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "attention_maps_off",
    "SqueezeExcitation",
    "CBAM",
    "PositionAttention",
    "ChannelAttention",
    "DualAttention",
    "PyramidSplitAttention",
    "CascadeAttention",
    "VGGChannelAttention",
    "ScalePyramidModule",
    "canet_groups",
]


# --------------------------------------------------------------------------- helpers


def _check_input(module: nn.Module, x: torch.Tensor, channels: int) -> None:
    """Raise ``ValueError`` unless ``x`` is ``(B, channels, H, W)``."""
    if x.dim() != 4 or x.shape[1] != channels:
        raise ValueError(
            f"{type(module).__name__} expects input of shape (B, {channels}, H, W), "
            f"got {tuple(x.shape)}"
        )


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _hidden(channels: int, reduction: int) -> int:
    """Width of a squeeze bottleneck: ``max(1, channels // reduction)``."""
    _check_positive("reduction", reduction)
    return max(1, channels // reduction)


def _detach(value):
    if isinstance(value, dict):
        return {k: v.detach() for k, v in value.items()}
    return value.detach()


class _AttentionModule(nn.Module):
    """Base class: stores the last attention map(s) and handles ``return_attention``."""

    def __init__(self, keep_attention: bool = True):
        super().__init__()
        self.keep_attention = keep_attention
        self.last_attention = None

    def _finish(self, out: torch.Tensor, attention, return_attention: bool):
        if self.keep_attention:
            self.last_attention = _detach(attention)
        return (out, attention) if return_attention else out

    def _map_wanted(self, return_attention: bool) -> bool:
        """Whether this forward must form the attention matrix (kept or returned); when not,
        the fused ``F.scaled_dot_product_attention`` computes the same output faster
        (:func:`attention_maps_off` turns the keeping off while a model trains)."""
        return return_attention or self.keep_attention


@contextmanager
def attention_maps_off(model: nn.Module) -> Iterator[nn.Module]:
    """Inside the ``with`` block no attention module of ``model`` keeps its map.

    Training needs only the outputs: with ``keep_attention`` off, DANet's channel attention (CA-Net's
    DAM) takes the fused ``F.scaled_dot_product_attention`` path, which computes the same output
    without forming the ``C x C`` matrix for autograd (a CA-Net tiny training step about 6 %
    faster, measured; the same path for VGG-CA-SPM's, TransAPR's and CoAtNet's attention gained
    nothing and was not kept); ``last_attention`` is left as it was.
    Each module's own setting comes back on exit (also after an exception).
    """
    saved = [(m, m.keep_attention) for m in model.modules() if isinstance(getattr(m, "keep_attention", None), bool)]
    try:
        for m, _ in saved:
            m.keep_attention = False
        yield model
    finally:
        for m, keep in saved:
            m.keep_attention = keep


class _SEWeight(nn.Module):
    """Excitation weights of an SE block: ``sigmoid(W2 relu(W1 avgpool(x)))``.

    Input ``(B, C, H, W)``, output ``(B, C, 1, 1)`` in (0, 1). Biases on both layers
    (as in Hu et al. 2018 and EPSANet's SE weight module).
    """

    def __init__(self, channels: int, reduction: int = 16):
        super().__init__()
        hidden = _hidden(channels, reduction)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = x.mean(dim=(2, 3))                                  # squeeze: (B, C)
        w = torch.sigmoid(self.fc2(F.relu(self.fc1(z))))        # excitation: (B, C)
        return w[:, :, None, None]


# --------------------------------------------------------------------------- SE, CBAM


class SqueezeExcitation(_AttentionModule):
    """Squeeze-and-excitation block (Hu et al. 2018, "Squeeze-and-Excitation Networks").

    ``s = sigmoid(W2 relu(W1 z))`` with ``z = GAP(x)`` (their Eqs. 2-3), output
    ``s * x`` (their Eq. 4). ``W1`` maps ``C -> max(1, C // reduction)``.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C, H, W)``.
    Exposes ``last_attention``: the channel weights ``s``, ``(B, C, 1, 1)``, in (0, 1).
    """

    def __init__(self, channels: int, reduction: int = 16, keep_attention: bool = True):
        super().__init__(keep_attention)
        _check_positive("channels", channels)
        self.channels = channels
        self.weight = _SEWeight(channels, reduction)

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        s = self.weight(x)
        return self._finish(x * s, s, return_attention)


class CBAM(_AttentionModule):
    """Convolutional block attention module (Woo et al. 2018).

    Channel attention (their Eq. 2), a shared MLP on the average- and max-pooled
    descriptors: ``Mc = sigmoid(MLP(avgpool(x)) + MLP(maxpool(x)))``, ``x' = Mc * x``;
    then spatial attention (their Eq. 3) on ``x'``:
    ``Ms = sigmoid(conv_k([mean_c(x'); max_c(x')]))``, output ``Ms * x'``
    (their Eq. 1, sequential channel-then-spatial order). The spatial convolution is
    a plain ``k x k`` convolution with bias (no batch norm), padding ``k // 2``.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C, H, W)``.
    Exposes ``last_attention = {"channel": (B, C, 1, 1), "spatial": (B, 1, H, W)}``,
    both in (0, 1).
    """

    def __init__(self, channels: int, reduction: int = 16, kernel_size: int = 7,
                 keep_attention: bool = True):
        super().__init__(keep_attention)
        _check_positive("channels", channels)
        _check_positive("kernel_size", kernel_size)
        if kernel_size % 2 == 0:
            raise ValueError(f"CBAM kernel_size must be odd to keep the resolution, got {kernel_size}")
        self.channels = channels
        hidden = _hidden(channels, reduction)
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels))
        self.spatial = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        mc = torch.sigmoid(self.mlp(x.mean(dim=(2, 3))) + self.mlp(x.amax(dim=(2, 3))))
        mc = mc[:, :, None, None]                                           # (B, C, 1, 1)
        x = x * mc
        pooled = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        ms = torch.sigmoid(self.spatial(pooled))                            # (B, 1, H, W)
        return self._finish(x * ms, {"channel": mc, "spatial": ms}, return_attention)


# --------------------------------------------------------------------------- DANet / CA-Net DAM


class PositionAttention(_AttentionModule):
    """Position attention module, PAM (Fu et al. 2019, DANet); Eqs. (8)-(9) of CA-Net.

    ``f_2 = W_q x`` (query), ``f_1 = W_k x`` (key), both 1x1 convolutions to
    ``max(1, C // reduction)`` channels, and ``f_3 = W_v x`` (value, C channels).
    With ``N = H * W``: ``m_ji = softmax_i(f_2^j . f_1^i)`` (Eq. 8, the softmax runs
    over the positions ``i`` attended to, so every row ``j`` of ``M`` sums to 1) and
    ``Y_p^j = gamma * sum_i m_ji f_3^i + X^j`` (Eq. 9). ``gamma`` is a learned scalar
    initialised to 0, so the module is exactly the identity at initialisation. No
    ``1 / sqrt(d)`` scaling, as in DANet.

    Difference from CA-Net: CA-Net's text gives ``f_1, f_2, f_3`` all C channels
    (no reduction); DANet reduces query/key to C/8. The default follows DANet
    (``reduction=8``); ``reduction=1`` is CA-Net's text read literally.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C, H, W)``.
    Exposes ``last_attention``: ``M`` as ``(B, N, N)``, ``M[b, j, i] = m_ji``
    (row ``j`` = query position, column ``i`` = attended position, row-major
    ``N = H * W``; ``M[b, j].view(H, W)`` is the attention map of pixel ``j``).
    """

    def __init__(self, channels: int, reduction: int = 8, keep_attention: bool = True):
        super().__init__(keep_attention)
        _check_positive("channels", channels)
        self.channels = channels
        inner = _hidden(channels, reduction)
        self.query = nn.Conv2d(channels, inner, 1)
        self.key = nn.Conv2d(channels, inner, 1)
        self.value = nn.Conv2d(channels, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        b, c, h, w = x.shape
        q = self.query(x).flatten(2)                                # (B, C', N)
        k = self.key(x).flatten(2)                                  # (B, C', N)
        v = self.value(x).flatten(2)                                # (B, C, N)
        attn = torch.softmax(q.transpose(1, 2) @ k, dim=-1)         # (B, N, N): [b, j, i]
        out = (v @ attn.transpose(1, 2)).view(b, c, h, w)           # out_j = sum_i v_i m_ji
        return self._finish(self.gamma * out + x, attn, return_attention)


class ChannelAttention(_AttentionModule):
    """Channel attention module, CAM (Fu et al. 2019, DANet); Eqs. (10)-(11) of CA-Net.

    With ``X`` reshaped to ``(C, N)`` and the energy ``E = X X^T`` (C x C, no learned
    projections), ``Z = softmax_i(.)`` row-wise and
    ``Y_c^j = eps * sum_i z_ji X^i + X^j`` (Eq. 11; ``eps`` is DANet's ``beta``, a
    learned scalar initialised to 0, stored as ``gamma``), so the module is exactly
    the identity at initialisation.

    Two energies (``max_minus_energy``):

    * ``True`` (default, DANet's public reference code): ``z_ji = softmax_i(max_k E_jk - E_ji)``.
      Subtracting from the row maximum does not just stabilise the softmax: it flips
      the sign, i.e. ``softmax_i(-E_ji)``, so the *least* similar channels get the
      largest weights.
    * ``False``: ``z_ji = softmax_i(E_ji) = exp(X_i . X_j) / sum_i exp(X_i . X_j)``,
      CA-Net's Eq. (10) (and DANet's paper equation) read literally.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C, H, W)``.
    Exposes ``last_attention``: ``Z`` as ``(B, C, C)``, ``Z[b, j, i] = z_ji``, rows sum to 1.
    """

    def __init__(self, channels: int, max_minus_energy: bool = True, keep_attention: bool = True):
        super().__init__(keep_attention)
        _check_positive("channels", channels)
        self.channels = channels
        self.max_minus_energy = max_minus_energy
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        b, c, h, w = x.shape
        flat = x.flatten(2)                                         # (B, C, N)
        if not self._map_wanted(return_attention):
            # the same softmax(+-X X^T) X, fused (one-head attention with scale 1, q = +-X)
            seq = flat.contiguous().unsqueeze(1)                    # (B, 1, C, N)
            query = -seq if self.max_minus_energy else seq
            out = F.scaled_dot_product_attention(query, seq, seq, scale=1.0).view(b, c, h, w)
            return self.gamma * out + x
        energy = flat @ flat.transpose(1, 2)                        # (B, C, C)
        if self.max_minus_energy:
            # DANet's code: softmax(max - E). Softmax ignores the constant shift, so this
            # is softmax(-E) exactly, without the slow backward of amax.
            energy = -energy
        attn = torch.softmax(energy, dim=-1)                        # (B, C, C): [b, j, i]
        out = (attn @ flat).view(b, c, h, w)
        return self._finish(self.gamma * out + x, attn, return_attention)


class DualAttention(_AttentionModule):
    """CA-Net's dual-stream attention module, DAM: Eq. (12) ``Y_res = Conv(Y_p + Y_c)``.

    ``Y_p`` = :class:`PositionAttention` (Eqs. 8-9) and ``Y_c`` = :class:`ChannelAttention`
    (Eqs. 10-11), both applied to the same input ``X``; their element-wise sum goes
    through one convolution (CA-Net does not give its size; default 1x1 with bias, as
    DANet's fusion layer). DANet additionally puts 3x3 conv-BN-ReLU layers before and
    after each branch; CA-Net's equations do not, so neither does this module.
    At initialisation (both gammas 0) the output is ``Conv(2 X)``.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, out_channels, H, W)``
    (``out_channels`` defaults to ``C``).
    Exposes ``last_attention = {"position": (B, N, N), "channel": (B, C, C)}``.
    """

    def __init__(self, channels: int, out_channels: int | None = None, reduction: int = 8,
                 kernel_size: int = 1, max_minus_energy: bool = True, keep_attention: bool = True):
        super().__init__(keep_attention)
        _check_positive("channels", channels)
        _check_positive("kernel_size", kernel_size)
        if kernel_size % 2 == 0:
            raise ValueError(f"DualAttention kernel_size must be odd, got {kernel_size}")
        self.channels = channels
        self.position = PositionAttention(channels, reduction, keep_attention=False)
        self.channel = ChannelAttention(channels, max_minus_energy, keep_attention=False)
        self.fuse = nn.Conv2d(channels, out_channels or channels, kernel_size, padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        if not self._map_wanted(return_attention):                  # the branches' fused paths
            return self.fuse(self.position(x) + self.channel(x))
        y_p, m = self.position(x, return_attention=True)
        y_c, z = self.channel(x, return_attention=True)
        return self._finish(self.fuse(y_p + y_c), {"position": m, "channel": z}, return_attention)


# --------------------------------------------------------------------------- PSA / CA-Net CAM


def canet_groups(kernels: Sequence[int]) -> tuple[int, ...]:
    """Group count per kernel size from CA-Net's rule ``G = 2 ** ((S - 1) / 2)`` (text before Eq. 2).

    ``canet_groups((3, 5, 7, 9)) == (2, 4, 8, 16)``; EPSANet's reference code uses
    ``(1, 4, 8, 16)`` instead (a plain convolution for the 3x3 branch).
    """
    out = []
    for s in kernels:
        if not isinstance(s, int) or s < 1 or s % 2 == 0:
            raise ValueError(f"kernel sizes must be odd positive integers, got {tuple(kernels)}")
        out.append(2 ** ((s - 1) // 2))
    return tuple(out)


class _MultiScaleSplitAttention(_AttentionModule):
    """Shared machinery of :class:`PyramidSplitAttention` and :class:`CascadeAttention`."""

    split_input: bool = False

    def __init__(self, channels, kernels, groups, reduction, stride, out_channels,
                 share_se, bias, keep_attention):
        super().__init__(keep_attention)
        name = type(self).__name__
        _check_positive("channels", channels)
        _check_positive("stride", stride)
        out_channels = channels if out_channels is None else out_channels
        _check_positive("out_channels", out_channels)
        kernels = tuple(kernels)
        groups = canet_groups(kernels) if groups is None else tuple(groups)
        k = len(kernels)
        if k < 1 or len(groups) != k:
            raise ValueError(f"{name}: kernels {kernels} and groups {groups} must be non-empty "
                             f"and of the same length")
        canet_groups(kernels)  # validates the kernel sizes
        if self.split_input and out_channels != channels:
            raise ValueError(f"{name}: splits the input channel-wise, so out_channels must equal "
                             f"channels ({channels}), got {out_channels}")
        if channels % k or out_channels % k:
            raise ValueError(f"{name}: channels={channels} and out_channels={out_channels} must both "
                             f"be divisible by the number of branches K={len(kernels)}")
        branch_out = out_channels // k
        branch_in = channels // k if self.split_input else channels
        for i, g in enumerate(groups):
            if not isinstance(g, int) or g < 1 or branch_in % g or branch_out % g:
                raise ValueError(
                    f"{name}: groups[{i}]={g!r} (kernel {kernels[i]}) must divide the branch's input "
                    f"channels ({branch_in}) and output channels ({branch_out}); for narrow layers "
                    f"pass smaller groups, e.g. groups={tuple(1 for _ in kernels)}"
                )
        self.channels, self.out_channels = channels, out_channels
        self.kernels, self.groups, self.stride = kernels, groups, stride
        self.branch_channels = branch_out
        self.convs = nn.ModuleList(
            nn.Conv2d(branch_in, branch_out, s, stride=stride, padding=s // 2, groups=g, bias=bias)
            for s, g in zip(kernels, groups)
        )
        n_se = 1 if share_se else k
        self.se = nn.ModuleList(_SEWeight(branch_out, reduction) for _ in range(n_se))
        self.share_se = share_se

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        k = len(self.convs)
        inputs = x.chunk(k, dim=1) if self.split_input else [x] * k
        feats = torch.stack([conv(xi) for conv, xi in zip(self.convs, inputs)], dim=1)   # (B, K, C', H', W')
        v = torch.stack([self.se[0 if self.share_se else i](feats[:, i]) for i in range(k)], dim=1)  # (B, K, C', 1, 1)
        att = torch.softmax(v, dim=1)                     # softmax across the K scales, per channel
        out = (feats * att).flatten(1, 2)                 # concatenate the re-weighted branches
        return self._finish(out, att, return_attention)


class PyramidSplitAttention(_MultiScaleSplitAttention):
    """Pyramid split attention, PSA (Zhang et al. 2022, EPSANet), as in EPSANet's code.

    ``K = len(kernels)`` branches; branch ``i`` is a ``k_i x k_i`` convolution with
    ``g_i`` groups from **all** ``C`` input channels to ``C_out / K`` channels
    (stride ``stride``, padding ``k_i // 2``, no bias: a batch norm follows in a
    bottleneck). Each branch gets an SE weight vector ``V_i = sigmoid(...)``
    ``(B, C_out/K, 1, 1)``; ``Att_i = softmax_i(V_i)`` across the K branches, per
    channel; the output concatenates ``Att_i * F_i``. With ``share_se=True``
    (default, EPSANet's reference code) one SE module serves all branches; ``False``
    gives each branch its own.

    Relation to CA-Net's CAM (Eqs. 1-7): same pipeline (Eq. 3 concat, Eq. 4 weight
    vectors, Eq. 5 softmax, Eq. 6 re-weighting, Eq. 7 concat), but CA-Net's Eq. (2)
    convolves only the ``i``-th channel split ``X_i`` and its rule ``G = 2^((S-1)/2)``
    gives groups ``(2, 4, 8, 16)``; that literal reading is :class:`CascadeAttention`.

    Because ``V_i`` is a sigmoid output in (0, 1), each weight lies strictly inside
    ``(1 / (1 + (K-1) e), e / (e + K - 1))`` -- about (0.109, 0.475) for K = 4.

    Parameters (``bias=False``): ``sum_i (C / g_i) k_i^2 (C_out / K)`` for the convs plus
    ``n_se * (2 C' h + h + C')`` for the SE modules, ``C' = C_out / K``,
    ``h = max(1, C' // reduction)``, ``n_se = 1`` if shared else K.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C_out, H', W')``, ``H' = ceil(H / stride)``.
    Exposes ``last_attention``: the branch weights ``(B, K, C_out / K, 1, 1)``, which
    sum to 1 over dim 1.
    """

    split_input = False

    def __init__(self, channels: int, kernels: Sequence[int] = (3, 5, 7, 9),
                 groups: Sequence[int] = (1, 4, 8, 16), reduction: int = 16, stride: int = 1,
                 out_channels: int | None = None, share_se: bool = True, bias: bool = False,
                 keep_attention: bool = True):
        super().__init__(channels, kernels, groups, reduction, stride, out_channels,
                         share_se, bias, keep_attention)


class CascadeAttention(_MultiScaleSplitAttention):
    """CA-Net's cascade attention module, CAM: Eqs. (1)-(7) of Song et al. read literally.

    Eq. (1): split ``X`` into K parts ``X_i`` of ``C' = C / K`` channels.
    Eq. (2): ``F_i = Conv_{s_i x s_i}(G_i, X_i)``, ``C' -> C'`` channels, groups from
    ``G = 2^((S-1)/2)`` by default (:func:`canet_groups`: (2, 4, 8, 16) for kernels
    3, 5, 7, 9). Eq. (3): ``F = Concat(F_i)``. Eq. (4): SE weight vectors
    ``V_i in R^{C' x 1 x 1}``. Eq. (5): ``Att_i = softmax(V_i)`` across the K scales.
    Eq. (6): ``Y_i = F_i * Att_i``. Eq. (7): ``Y = Concat(Y_i)``.

    Differences from :class:`PyramidSplitAttention` (EPSANet's code): each branch sees
    only its own quarter of the input channels (about K times fewer conv parameters)
    and the 3x3 branch has 2 groups instead of 1. CA-Net does not say how ``V_i`` is
    computed; like EPSANet, an SE module with a sigmoid (shared across branches by
    default) is used. Output width equals the input width, as in Eq. (7).

    Parameters (``bias=False``): ``sum_i (C' / g_i) s_i^2 C'`` for the convs plus the SE
    modules as in :class:`PyramidSplitAttention`.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C, H', W')``, ``H' = ceil(H / stride)``.
    Exposes ``last_attention``: ``Att`` as ``(B, K, C / K, 1, 1)``, summing to 1 over dim 1.
    """

    split_input = True

    def __init__(self, channels: int, kernels: Sequence[int] = (3, 5, 7, 9),
                 groups: Sequence[int] | None = None, reduction: int = 16, stride: int = 1,
                 share_se: bool = True, bias: bool = False, keep_attention: bool = True):
        super().__init__(channels, kernels, groups, reduction, stride, None,
                         share_se, bias, keep_attention)


# --------------------------------------------------------------------------- VGG-CA-SPM


class VGGChannelAttention(_AttentionModule):
    """Channel attention of the VGG-CA-SPM paper (indoor localization), Eqs. (1)-(2).

    Not the SE/CBAM channel gate: a DANet-style C x C channel self-attention (after
    SCAR, Gao et al. 2019), preceded by one 1x1 convolution. With ``G = conv_1x1(F)``
    reshaped to ``(C, N)``, the paper's ``C_1 = G``, ``C_2 = G^T`` and ``C_3 = G``
    (the text names one 1x1 convolution), Eq. (1):
    ``C_a^{ji} = softmax_i(c_1^i . c_2^j)`` (a plain softmax, no max-minus flip), and
    Eq. (2): ``C_final^j = alpha(sum_i C_a^{ji} C_3^i) + F^j``.

    The paper says ``alpha`` is "a learned parameter discovered by performing a 1x1
    convolution": with ``alpha="conv"`` (default) ``alpha`` is a 1x1 convolution
    ``C -> C`` (with bias) whose weights and bias start at zero; with
    ``alpha="scalar"`` it is a DANet-style scalar starting at zero. Either way the
    module is exactly the identity at initialisation.

    Differences from :class:`ChannelAttention` (DANet CAM): the learned 1x1 projection
    before the energy, the plain softmax of Eq. (1), and the optional 1x1-conv
    ``alpha``.

    Shapes: input ``(B, C, H, W)`` -> output ``(B, C, H, W)``.
    Exposes ``last_attention``: ``C_a`` as ``(B, C, C)``, ``[b, j, i] = C_a^{ji}``, rows sum to 1.
    """

    def __init__(self, channels: int, alpha: str = "conv", keep_attention: bool = True):
        super().__init__(keep_attention)
        _check_positive("channels", channels)
        if alpha not in ("conv", "scalar"):
            raise ValueError(f"alpha must be 'conv' or 'scalar', got {alpha!r}")
        self.channels = channels
        self.alpha_kind = alpha
        self.proj = nn.Conv2d(channels, channels, 1)
        if alpha == "conv":
            self.alpha = nn.Conv2d(channels, channels, 1)
            nn.init.zeros_(self.alpha.weight)
            nn.init.zeros_(self.alpha.bias)
        else:
            self.alpha = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor, return_attention: bool = False):
        _check_input(self, x, self.channels)
        b, c, h, w = x.shape
        g = self.proj(x).flatten(2)                                  # (B, C, N)
        attn = torch.softmax(g @ g.transpose(1, 2), dim=-1)          # (B, C, C): [b, j, i]
        out = (attn @ g).view(b, c, h, w)
        out = self.alpha(out) if self.alpha_kind == "conv" else self.alpha * out
        return self._finish(out + x, attn, return_attention)


class ScalePyramidModule(nn.Module):
    """Scale pyramid module, SPM, of the VGG-CA-SPM paper (Sec. 3.2; no equation number).

    Four parallel 3x3 convolutions with dilation rates ``rates`` (2, 4, 8, 12) and
    padding equal to the rate, so every branch keeps the resolution; each branch is
    followed by a ReLU (VGG-style; ``relu=False`` to drop it). Every branch has the
    same number of output channels (``branch_channels``, default ``channels``).

    Merging: the paper only says the four layers run in parallel with the same
    channels (after Chen et al. 2019's scale pyramid network) and that the back-end's
    1x1 convolutions then "reduce the feature depth" to 128. ``merge="concat"``
    (default) concatenates the branches, ``len(rates) * branch_channels`` output
    channels, the reading that matches a depth reduction; ``merge="sum"`` adds them
    (``branch_channels`` outputs).

    Shapes: input ``(B, C, H, W)`` -> output ``(B, 4 * branch_channels, H, W)`` for
    concat, ``(B, branch_channels, H, W)`` for sum. No attention to expose.
    """

    def __init__(self, channels: int, rates: Sequence[int] = (2, 4, 8, 12),
                 branch_channels: int | None = None, merge: str = "concat", relu: bool = True):
        super().__init__()
        _check_positive("channels", channels)
        rates = tuple(rates)
        if not rates or any(not isinstance(r, int) or r < 1 for r in rates):
            raise ValueError(f"rates must be a non-empty sequence of positive integers, got {rates}")
        if merge not in ("concat", "sum"):
            raise ValueError(f"merge must be 'concat' or 'sum', got {merge!r}")
        branch_channels = channels if branch_channels is None else branch_channels
        _check_positive("branch_channels", branch_channels)
        self.channels, self.rates, self.merge, self.relu = channels, rates, merge, relu
        self.branch_channels = branch_channels
        self.out_channels = branch_channels * (len(rates) if merge == "concat" else 1)
        self.branches = nn.ModuleList(
            nn.Conv2d(channels, branch_channels, 3, padding=r, dilation=r) for r in rates
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _check_input(self, x, self.channels)
        outs = [conv(x) for conv in self.branches]
        if self.relu:
            outs = [F.relu(o) for o in outs]
        return torch.cat(outs, dim=1) if self.merge == "concat" else torch.stack(outs).sum(0)
