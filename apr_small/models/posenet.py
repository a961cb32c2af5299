"""PoseNet with a ResNet backbone (Kendall et al. 2015; the ResNet-34 variant of geomapnet / MapNet).

backbone -> global average pool -> FC (2048 in the paper size) -> ReLU -> dropout
-> two heads: translation (3) and quaternion (4, normalised to unit length, ``w >= 0``).

``size="paper"`` (:data:`PAPER`): ResNet-34, FC 2048, dropout 0.5 (geomapnet's PoseNet;
22,349,639 parameters with the 4-d quaternion head). ``size="tiny"`` (:data:`TINY`):
:func:`resnet_tiny` (one BasicBlock per stage, widths 16-32-64-128), FC 256, dropout 0.1.

PoseNet has no ablation: :data:`VARIANTS` holds its one row, ``"resnet34"`` (the default).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry import quat_normalize
from . import configure, register_model, variant_row
from .backbones import resnet34, resnet_tiny

__all__ = ["PoseNet", "PoseHead", "PoseNetConfig", "PoseNetVariant", "PAPER", "TINY", "VARIANTS", "build_posenet"]

_BACKBONES = {"resnet34": resnet34, "resnet_tiny": resnet_tiny}


@dataclass(frozen=True)
class PoseNetConfig:
    """One size of PoseNet: ``backbone`` (``"resnet34"`` or ``"resnet_tiny"``) of stage-1 ``width``,
    the head's hidden width ``feat_dim`` and its ``dropout``."""

    backbone: str
    width: int
    feat_dim: int
    dropout: float


#: geomapnet's PoseNet (Brahmbhatt et al. 2018): ResNet-34, FC 2048, dropout 0.5
PAPER = PoseNetConfig("resnet34", 64, 2048, 0.5)
#: the CPU model of the book (our choice)
TINY = PoseNetConfig("resnet_tiny", 16, 256, 0.1)


@dataclass(frozen=True)
class PoseNetVariant:
    """A row of :data:`VARIANTS`: ``row`` names the network it builds (PoseNet has no ablation table)."""

    row: str


#: PoseNet's one variant: Kendall et al. (2015) used GoogLeNet; the course's PoseNet is the
#: ResNet-34 one of geomapnet (the tiny size shrinks the ResNet, see :data:`TINY`)
VARIANTS = {"resnet34": PoseNetVariant("PoseNet with a ResNet-34 backbone (geomapnet)")}


class PoseHead(nn.Module):
    """FC -> ReLU -> dropout -> (t (B, 3), unit q (B, 4)). Input: a pooled feature (B, C).

    The quaternion head's bias starts at (1, 0, 0, 0) (the identity), so the first
    predictions have a well-defined normalisation.
    """

    def __init__(self, in_features: int, feat_dim: int = 2048, dropout: float = 0.5):
        super().__init__()
        self.fc = nn.Linear(in_features, feat_dim)
        self.dropout = dropout
        self.fc_t = nn.Linear(feat_dim, 3)
        self.fc_q = nn.Linear(feat_dim, 4)
        for m in (self.fc, self.fc_t, self.fc_q):
            nn.init.kaiming_normal_(m.weight)
            nn.init.zeros_(m.bias)
        with torch.no_grad():
            self.fc_q.weight.mul_(0.1)
            self.fc_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def embed(self, f: torch.Tensor) -> torch.Tensor:
        """(B, C) -> (B, feat_dim): the feature before the heads (no dropout)."""
        return F.relu(self.fc(f))

    def forward(self, f: torch.Tensor) -> dict:
        h = F.dropout(self.embed(f), p=self.dropout, training=self.training)
        return {"t": self.fc_t(h), "q": quat_normalize(self.fc_q(h))}


class PoseNet(nn.Module):
    """PoseNet: ``backbone`` (returns a pooled (B, C) feature, has ``out_channels``) + :class:`PoseHead`.

    ``model.backbone`` is the part trained with ``backbone_lr`` by :func:`apr_small.train.fit`.
    forward: images (B, C_in, H, W) -> ``{"t": (B, 3), "q": (B, 4)}``.
    """

    def __init__(self, backbone: nn.Module, feat_dim: int = 2048, dropout: float = 0.5):
        super().__init__()
        self.backbone = backbone
        self.head = PoseHead(backbone.out_channels, feat_dim, dropout)

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Global descriptor (B, feat_dim) of images (B, C_in, H, W), e.g. for image retrieval."""
        return self.head.embed(self.backbone(x))

    def forward(self, x: torch.Tensor) -> dict:
        return self.head(self.backbone(x))


@register_model("posenet", VARIANTS)
def build_posenet(size: str = "tiny", in_channels: int = 3, variant: str = "resnet34",
                  **overrides) -> PoseNet:
    """PoseNet builder: ``size`` ``"paper"`` (:data:`PAPER`) or ``"tiny"`` (:data:`TINY`).

    ``variant``: ``"resnet34"``, the one row of :data:`VARIANTS`. ``overrides``: fields of
    :class:`PoseNetConfig` (``width``, ``feat_dim``, ``dropout``, ``backbone``); ``None`` keeps the size's.
    """
    variant_row(VARIANTS, variant, "posenet")
    cfg, _ = configure(PAPER if size == "paper" else TINY, overrides, "posenet")
    if cfg.backbone not in _BACKBONES:
        raise ValueError(f"unknown PoseNet backbone {cfg.backbone!r}; use one of {sorted(_BACKBONES)}")
    return PoseNet(_BACKBONES[cfg.backbone](in_channels=in_channels, width=cfg.width), cfg.feat_dim, cfg.dropout)
