"""Seeded train-time augmentation: colour jitter and a small random crop with ``K`` updated."""

from __future__ import annotations

import zlib

import numpy as np
import torch

from ..camera import crop_intrinsics, scale_intrinsics


def jitter_colour(images: torch.Tensor, brightness, contrast, saturation) -> torch.Tensor:
    """Saturation (blend with the grey image), contrast (about the image mean), then brightness.

    images (..., 3, H, W); the factors are scalars or broadcast against ``(..., 1, 1, 1)``.
    Returns the jittered images clamped to [0, 1].
    """
    grey = (0.299 * images[..., 0, :, :] + 0.587 * images[..., 1, :, :] + 0.114 * images[..., 2, :, :])[..., None, :, :]
    x = grey + saturation * (images - grey)
    mean = x.mean(dim=(-3, -2, -1), keepdim=True)
    x = (x - mean) * contrast + mean
    return (x * brightness).clamp(0, 1)


class Augment:
    """Seeded train-time augmentation of an item: colour jitter and a small random crop (K updated).

    ``Augment(brightness=0.2, contrast=0.2, saturation=0.2, crop=0.1, seed=0)``; the random
    numbers of item ``i`` depend only on ``(seed, epoch, i)`` (call ``set_epoch``). The crop
    keeps ``1 - crop`` .. 1 of each side and is resized back to the original size
    (``cv2.INTER_AREA``; depth nearest), so ``K`` is shifted then scaled.
    """

    def __init__(self, brightness=0.2, contrast=0.2, saturation=0.2, crop=0.1, seed: int = 0):
        self.brightness, self.contrast, self.saturation, self.crop = brightness, contrast, saturation, crop
        self.seed, self.epoch = seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __call__(self, item: dict, index: int = 0) -> dict:
        import cv2

        g = torch.Generator().manual_seed(zlib.crc32(f"aug/{self.seed}/{self.epoch}/{index}".encode()))
        u = torch.rand(6, generator=g)
        img = item["image"]
        out = dict(item)
        _, H, W = img.shape
        if self.crop > 0:
            keep = 1.0 - self.crop * u[3].item()
            h, w = max(1, round(H * keep)), max(1, round(W * keep))
            top, left = int(u[4].item() * (H - h + 1)) % (H - h + 1), int(u[5].item() * (W - w + 1)) % (W - w + 1)
            arr = img[:, top:top + h, left:left + w].permute(1, 2, 0).numpy()
            arr = cv2.resize(arr, (W, H), interpolation=cv2.INTER_AREA if keep < 1 else cv2.INTER_LINEAR)
            img = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)
            K = scale_intrinsics(crop_intrinsics(item["K"], top, left), (h, w), (H, W))
            out["K"] = K
            if "depth" in item:
                d = item["depth"][0, top:top + h, left:left + w].numpy()
                out["depth"] = torch.from_numpy(cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST))[None]
        b = 1 + self.brightness * (2 * u[0] - 1)
        c = 1 + self.contrast * (2 * u[1] - 1)
        s = 1 + self.saturation * (2 * u[2] - 1)
        out["image"] = jitter_colour(img, b, c, s).float()
        return out


# ----------------------------------------------------------------------------- samplers


class ColourJitter:
    """Seeded batch colour jitter for :func:`apr_small.train.fit`'s ``augment`` hook.

    ``ColourJitter(brightness=0.3, contrast=0.3, saturation=0.3)``: every image gets its
    own factors drawn uniformly from ``[1 - a, 1 + a]``, applied as saturation (blend with
    the grey image), contrast (about the image mean), then brightness, clamped to [0, 1].
    The CA-Net, MapNet and TransAPR papers train with colour jitter; the strengths here are
    our choice. Geometry is untouched, so poses and ``K`` stay valid.

    ``__call__(images (..., 3, H, W), generator) -> images``; leading dims (a batch, or a
    batch of sequences) each get their own factors.
    """

    def __init__(self, brightness: float = 0.3, contrast: float = 0.3, saturation: float = 0.3):
        for name, v in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
            if not 0.0 <= v < 1.0:
                raise ValueError(f"ColourJitter: {name} must be in [0, 1), got {v}")
        self.brightness, self.contrast, self.saturation = brightness, contrast, saturation
        self.params = {"brightness": brightness, "contrast": contrast, "saturation": saturation}

    def __call__(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        if images.dim() < 3 or images.shape[-3] != 3:
            raise ValueError(f"ColourJitter expects (..., 3, H, W) images, got {tuple(images.shape)}")
        lead = images.shape[:-3]
        u = torch.rand((3, *lead, 1, 1, 1), generator=generator).to(images)
        b = 1 + self.brightness * (2 * u[0] - 1)
        c = 1 + self.contrast * (2 * u[1] - 1)
        s = 1 + self.saturation * (2 * u[2] - 1)
        return jitter_colour(images, b, c, s)

    def __repr__(self) -> str:
        return f"ColourJitter({self.brightness}, {self.contrast}, {self.saturation})"
