"""CA-Net (Song et al., "A method for absolute pose regression based on cascaded attention modules").

The network, stage by stage (Fig. 1 and Table 1 of the paper):

1. **Visual encoder**: a ResNet-50 whose bottlenecks are *CABo* blocks -- the 3x3
   convolution of every bottleneck is replaced by the cascade attention module, CAM,
   Eqs. (1)-(7) (:class:`apr_small.models.blocks.CascadeAttention`). The ResNet code is
   :class:`apr_small.models.backbones.ResNet`; this module only hands it a ``spatial``
   factory (:func:`cam_factory`).
2. **Dual-stream attention module**, DAM, Eqs. (8)-(12), on the last feature map
   (:class:`apr_small.models.blocks.DualAttention`: position attention + channel
   attention, summed, then a 1x1 convolution).
3. **MLP head**, Eq. (13): global average pooling, a 2048-d fully connected layer
   (ReLU, dropout 0.5), then ``t`` (3) and ``q`` (4, normalised). This is
   :class:`apr_small.models.posenet.PoseHead`, shared with PoseNet.
4. **Loss**, Eq. (14): :func:`canet_loss`, the learned-weight loss with the L1 norm on
   translation and ``1 - <q_hat, q>^2`` on rotation, ``beta_0 = 0``, ``gamma_0 = -3``.

Ablation variants (Table 6 of the paper), ``variant=``, the rows of :data:`VARIANTS`
(:class:`CANetVariant`, with the paper's 7-Scenes medians):

* ``"plain"``  -- "None": plain ResNet bottlenecks (3x3 convolution), no DAM;
* ``"cbam"``   -- "None + CBAM": the spatial slot is a 3x3 convolution followed by CBAM;
* ``"cam"``    -- "None + CABo": CAM in every bottleneck, no DAM;
* ``"cam_dam"`` (default) -- "None + CABo + DAM": the full CA-Net.

Table 6's "None + ACmix" column is omitted: ACmix (Pan et al., 2022) is not built here.
The sizes are :data:`PAPER` and :data:`TINY` (:class:`CANetConfig`).

Interpretation choices (the paper leaves these open; each is a keyword argument):

* CAM is Eqs. (1)-(7) read literally (branch ``i`` convolves only the ``i``-th quarter of
  the channels, groups ``G = 2^((S-1)/2)`` = 2, 4, 8, 16 for kernels 3, 5, 7, 9), not
  EPSANet's code (every branch sees all channels, groups 1, 4, 8, 16): ``cam="psa"``
  switches to :class:`~apr_small.models.blocks.PyramidSplitAttention`. Where a branch is
  narrower than its group count (the tiny model), the group count is
  ``gcd(G, C / 4)`` (:func:`adapted_groups`); at paper size this is ``G`` itself.
* The SE weights ``V_i`` of Eq. (4): one SE module shared by the four branches, reduction
  16 (EPSANet). The tiny model uses reduction 2 so that its SE (and CBAM) hidden widths
  equal the paper-size ones (SE: 1, 2, 4, 8 per stage).
* CBAM replaces CAM "under the same residual structure": CBAM only re-weights, it has no
  convolution of its own, so the ``"cbam"`` slot keeps the 3x3 convolution (with the
  stride) and applies CBAM to its output. This places CBAM *inside* the bottleneck, after
  its middle convolution, not at the end of the residual branch as the CBAM paper does
  (our reading of "the same residual structure").
* DAM: DANet's query/key reduction to C/8 (``dam_reduction=8``, our choice taken from
  DANet; CA-Net's text gives f1, f2, f3 C channels, which is ``dam_reduction=1``); the channel energy of CA-Net's Eq. (10) read
  literally, ``softmax_i(X_i . X_j)`` (``dam_max_minus=False``; ``True`` is DANet's code,
  ``softmax_i(max - E)``, i.e. ``softmax_i(-E)``, and is about twice as slow on CPU
  because of the ``amax`` backward); a 1x1 fusion convolution. The fusion convolution is
  initialised to ``0.5 I`` with zero bias (``dam_identity_init=True``; our choice, the
  paper says nothing about this initialisation): with both gammas at 0 the DAM is then exactly the
  identity at initialisation, so CA-Net starts as its own CABo ablation and learns how
  much attention to add (DANet's reason for gamma = 0). ``False`` keeps PyTorch's
  default random initialisation.
* Eq. (13) maps the *map* ``Y_res`` to the pose without saying how it becomes a vector;
  like every ResNet regressor we pool it globally first. This is our choice: Sec. 3.2
  criticises global average pooling (it "can adversely affect the network's ability to
  handle noise and maintain spatial information") and motivates the DAM with it, but
  does not replace it.
* The tiny model (CPU) uses bottleneck widths 8-16-32-64 (outputs 32-64-128-256), one
  CABo per stage -- about as many parameters as PoseNet tiny -- a 256-d head with dropout
  0.1 (PoseNet tiny's), and its last stage is not strided (output stride 16), so a 64-px
  image still leaves a 4x4 map for the position attention (the paper has 8x8 at 256 px; stride 32 would leave 2x2).

Parameter counts of ``size="paper"`` are printed by chapter 8 and asserted in
``tests/test_canet.py`` with their decomposition. The paper reports 26.8 M; ResNet-50
with its 1000-class classifier has 25.6 M.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn as nn

from ..losses import HomoscedasticLoss
from . import configure, register_model, variant_row
from .backbones import ResNet, conv3x3
from .blocks import CBAM, CascadeAttention, DualAttention, PyramidSplitAttention, canet_groups
from .posenet import PoseHead

__all__ = ["CANet", "CANetConfig", "CANetVariant", "VARIANTS", "PAPER", "TINY", "adapted_groups", "cam_factory",
           "cbam_factory", "canet_loss", "build_canet"]

KERNELS = (3, 5, 7, 9)


@dataclass(frozen=True)
class CANetConfig:
    """One size of CA-Net: the ResNet ``layers`` (bottlenecks per stage) and ``width`` (stage-1
    bottleneck width), the SE/CBAM ``reduction``, the head's ``feat_dim`` and ``dropout``, and the
    stride of the last stage (``last_stride`` 1: output stride 16)."""

    layers: tuple[int, int, int, int]
    width: int
    reduction: int
    feat_dim: int
    dropout: float
    last_stride: int


#: ResNet-50 layout (Table 1 of the paper), SE reduction 16 (EPSANet), 2048-d head, dropout 0.5
PAPER = CANetConfig(layers=(3, 4, 6, 3), width=64, reduction=16, feat_dim=2048, dropout=0.5, last_stride=2)
#: the CPU model of the book (our choice; see the module docstring)
TINY = CANetConfig(layers=(1, 1, 1, 1), width=8, reduction=2, feat_dim=256, dropout=0.1, last_stride=1)


@dataclass(frozen=True)
class CANetVariant:
    """A column of Table 6 of CA-Net: the bottleneck's spatial slot (``"conv"``: the plain 3x3
    convolution, ``"cbam"``: 3x3 convolution + CBAM, ``"cam"``: CAM, i.e. a CABo), whether the DAM
    follows the encoder, and the paper's median errors (m, deg) on 7-Scenes Office and averaged
    over the seven scenes."""

    row: str
    spatial: str
    dam: bool
    paper_office: tuple[float, float]
    paper_7scenes: tuple[float, float]


#: Table 6 of the paper (ResNet-50 encoder), in its order; "None + ACmix" is not built
VARIANTS = {
    "plain": CANetVariant("None (plain ResNet)", "conv", False, (0.31, 8.51), (0.27, 10.17)),
    "cbam": CANetVariant("None + CBAM", "cbam", False, (0.26, 7.84), (0.23, 8.85)),
    "cam": CANetVariant("None + CABo", "cam", False, (0.22, 8.39), (0.22, 8.63)),
    "cam_dam": CANetVariant("None + CABo + DAM", "cam", True, (0.21, 5.03), (0.19, 7.44)),
}


def adapted_groups(channels: int, kernels: Sequence[int] = KERNELS) -> tuple[int, ...]:
    """Group count per CAM branch: ``gcd(2^((S-1)/2), C / K)`` (the rule before Eq. (2) of CA-Net).

    ``channels`` is the width ``C`` of the CAM input, split into ``K = len(kernels)``
    branches of ``C' = C / K`` channels. At paper size ``C' >= 16`` and the gcd is the
    paper's ``G`` itself ((2, 4, 8, 16)); narrower tiny layers get fewer groups, so that
    every group still holds a whole number of channels. Example: ``adapted_groups(16) == (2, 4, 4, 4)``.
    """
    k = len(kernels)
    if channels % k:
        raise ValueError(f"CAM input width {channels} must be divisible by the number of branches K={k}")
    branch = channels // k
    return tuple(math.gcd(g, branch) for g in canet_groups(kernels))


def cam_factory(reduction: int = 16, kernels: Sequence[int] = KERNELS, kind: str = "literal"):
    """``spatial(in, out, stride)`` factory building CA-Net's CAM for a ResNet bottleneck (a CABo).

    ``kind="literal"``: :class:`CascadeAttention` (Eqs. 1-7 read literally, groups
    :func:`adapted_groups`); ``kind="psa"``: EPSANet's :class:`PyramidSplitAttention`
    (groups (1, 4, 8, 16) capped by the same gcd rule).
    """
    if kind not in ("literal", "psa"):
        raise ValueError(f"cam kind must be 'literal' or 'psa', got {kind!r}")

    def make(in_channels: int, out_channels: int, stride: int) -> nn.Module:
        if in_channels != out_channels:
            raise ValueError(f"CAM keeps the width (Eq. 7): in_channels={in_channels} must equal "
                             f"out_channels={out_channels}")
        groups = adapted_groups(in_channels, kernels)
        if kind == "psa":
            branch = in_channels // len(kernels)
            groups = tuple(math.gcd(g, branch) for g in (1, 4, 8, 16)[:len(kernels)])
            return PyramidSplitAttention(in_channels, kernels, groups, reduction, stride)
        return CascadeAttention(in_channels, kernels, groups, reduction, stride)

    return make


class _ConvCBAM(nn.Sequential):
    """The ``"cbam"`` ablation's spatial slot: 3x3 convolution (with the stride), then CBAM."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, reduction: int):
        super().__init__(conv3x3(in_channels, out_channels, stride), CBAM(out_channels, reduction))


def cbam_factory(reduction: int = 16):
    """``spatial(in, out, stride)`` factory for the "None + CBAM" ablation of Table 6."""
    return lambda cin, cout, stride: _ConvCBAM(cin, cout, stride, reduction)


class CANet(nn.Module):
    """CA-Net: CABo ResNet encoder -> DAM -> global pool -> MLP head (Eq. 13) -> ``{"t", "q"}``.

    ``backbone``: a :class:`ResNet` feature extractor (``num_classes=None``);
    ``dam``: a :class:`DualAttention` on its last map, or ``None`` (the ablations).
    forward: images ``(B, C_in, H, W)`` -> ``{"t": (B, 3), "q": (B, 4)}`` with unit ``q``.
    Attribute ``variant`` names the Table 6 row.
    """

    def __init__(self, backbone: ResNet, dam: nn.Module | None, feat_dim: int = 2048, dropout: float = 0.5,
                 variant: str = "cam_dam"):
        super().__init__()
        self.backbone = backbone
        self.dam = dam
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.head = PoseHead(backbone.out_channels, feat_dim, dropout)
        self.variant = variant

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The encoder's last map ``X`` (B, C, h, w), after the DAM when there is one (``Y_res``, Eq. 12)."""
        x = self.backbone.forward_features(x)[-1]
        return self.dam(x) if self.dam is not None else x

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Global descriptor (B, feat_dim) of images (B, C_in, H, W) (the head's hidden layer)."""
        return self.head.embed(torch.flatten(self.pool(self.features(x)), 1))

    def forward(self, x: torch.Tensor) -> dict:
        """Eq. (13): ``[t, q] = MLP(GAP(Y_res))``; ``q`` is normalised (w >= 0)."""
        return self.head(torch.flatten(self.pool(self.features(x)), 1))

    def attention_maps(self) -> dict:
        """The attention of the last forward pass, detached, for plotting.

        ``"position"``: DAM position attention ``(B, N, N)`` (row ``j`` = query pixel,
        ``N = h * w`` of the last map), ``"channel"``: DAM channel attention ``(B, C, C)``
        (both absent without DAM); ``"cam"``: one ``(B, K, C'/..., 1, 1)`` branch-weight
        tensor per CABo block, in network order (absent for ``plain``/``cbam``);
        ``"cbam_spatial"``: the CBAM spatial maps ``(B, 1, H, W)`` per block (``cbam`` only).
        """
        out: dict = {}
        if self.dam is not None and self.dam.last_attention is not None:
            out.update(self.dam.last_attention)
        cams = [m.last_attention for m in self.backbone.modules()
                if isinstance(m, (CascadeAttention, PyramidSplitAttention)) and m.last_attention is not None]
        if cams:
            out["cam"] = cams
        cbams = [m.last_attention["spatial"] for m in self.backbone.modules()
                 if isinstance(m, CBAM) and m.last_attention is not None]
        if cbams:
            out["cbam_spatial"] = cbams
        return out


def canet_loss(beta: float = 0.0, gamma: float = -3.0) -> HomoscedasticLoss:
    """Eq. (14) of CA-Net: ``||t - t_hat||_1 e^-beta + beta + (1 - <q, q_hat>^2) e^-gamma + gamma``.

    ``||.||_1`` is the per-image L1 *norm* (sum over x, y, z), averaged over the batch
    (``reduction="norm"``); beta and gamma are learned, initialised to ``beta`` and
    ``gamma`` (paper: 0 and -3; Table 4 varies them).
    """
    return HomoscedasticLoss(s_t=beta, s_q=gamma, rotation="dot", reduction="norm")


def _unstride_last_stage(backbone: ResNet) -> None:
    """Make the first block of ``layer4`` stride 1 (output stride 16), in place."""
    for m in backbone.layer4[0].modules():
        if isinstance(m, nn.Conv2d) and m.stride != (1, 1):
            m.stride = (1, 1)


@register_model("canet", VARIANTS)
def build_canet(size: str = "tiny", in_channels: int = 3, variant: str = "cam_dam", cam: str = "literal",
                dam_reduction: int = 8, dam_kernel: int = 1, dam_identity_init: bool = True,
                dam_max_minus: bool = False, **overrides) -> CANet:
    """CA-Net builder, registered as ``"canet"``: ``build_model("canet", size, variant=...)``.

    size ``"paper"`` (:data:`PAPER`): ResNet-50 layout (3, 4, 6, 3), width 64, 2048-d features
    (8x8 at 256 px), 2048-d head, dropout 0.5. size ``"tiny"`` (:data:`TINY`): see the module
    docstring. variant: a key of :data:`VARIANTS` (Table 6). ``overrides``: fields of
    :class:`CANetConfig` (``width``, ``feat_dim``, ``dropout``, ``last_stride``, ...); the other
    keywords are the interpretation choices of the module docstring.
    """
    row = variant_row(VARIANTS, variant, "canet")
    cfg, _ = configure(PAPER if size == "paper" else TINY, overrides, "canet")
    if cfg.last_stride not in (1, 2):
        raise ValueError(f"last_stride must be 1 or 2, got {cfg.last_stride}")
    spatial = None                                   # "conv": the ResNet's own 3x3 convolution
    if row.spatial == "cam":
        spatial = cam_factory(cfg.reduction, kind=cam)
    elif row.spatial == "cbam":
        spatial = cbam_factory(cfg.reduction)
    backbone = ResNet("bottleneck", cfg.layers, width=cfg.width, in_channels=in_channels, spatial=spatial)
    if cfg.last_stride == 1:
        _unstride_last_stage(backbone)
    dam = None
    if row.dam:
        c = backbone.out_channels
        dam = DualAttention(c, reduction=dam_reduction, kernel_size=dam_kernel, max_minus_energy=dam_max_minus)
        if dam_identity_init:
            with torch.no_grad():
                dam.fuse.weight.zero_()
                centre = dam_kernel // 2
                dam.fuse.weight[:, :, centre, centre].copy_(0.5 * torch.eye(c))
                dam.fuse.bias.zero_()
    return CANet(backbone, dam, cfg.feat_dim, cfg.dropout, variant)
