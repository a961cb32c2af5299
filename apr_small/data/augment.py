"""Seeded train-time augmentation: colour jitter, a small random crop with ``K`` updated, and
camera roll with the pose label updated."""

from __future__ import annotations

import math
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


def roll_item(item: dict, theta: float) -> dict:
    """The item as seen by its camera rolled by ``theta`` radians about its optical axis.

    The new camera is ``T_wc R_z(theta)`` (chapter 9's roll), so the label becomes
    ``q (x) (cos theta/2, 0, 0, sin theta/2)`` (canonical, w >= 0), ``T_wc @ R_z(theta)``;
    the position and ``K`` are unchanged. The image is resampled exactly where it can be: a
    pixel ``u'`` of the rolled view shows what the old view shows at
    ``c + A R_2(theta) A^-1 (u' - c)`` (``A = diag(fx, fy)``, ``c`` the principal point),
    bilinear (``cv2.warpAffine``; depth nearest). What the old view never saw (the corners)
    is filled by mirroring the image at its border (``cv2.BORDER_REFLECT_101``): our choice,
    where a real rolled camera would show new content.

    item: ``image`` (3, H, W), ``q`` (4,), ``K`` (3, 3), optional ``T_wc`` (4, 4) and
    ``depth`` (1, H, W); returns a new dict.
    """
    import cv2

    from ..geometry import quat_mul, quat_normalize

    img = item["image"]
    if img.dim() != 3:
        raise ValueError(f"roll_item expects one (C, H, W) image, got shape {tuple(img.shape)}")
    _, H, W = img.shape
    K = item["K"].double()
    fx, fy = float(K[0, 0]), float(K[1, 1])
    cx, cy = float(K[0, 2]) - 0.5, float(K[1, 2]) - 0.5   # continuous (u = j + 0.5) -> array index
    c, s = math.cos(theta), math.sin(theta)
    # B = A R_2(theta) A^-1: destination offset from c -> source offset from c
    B = np.array([[c, -s * fx / fy], [s * fy / fx, c]])
    M = np.concatenate([B, (np.array([cx, cy]) - B @ np.array([cx, cy]))[:, None]], axis=1)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    arr = img.permute(1, 2, 0).numpy().astype(np.float32)
    out_img = cv2.warpAffine(arr, M, (W, H), flags=flags, borderMode=cv2.BORDER_REFLECT_101)
    if out_img.ndim == 2:
        out_img = out_img[:, :, None]
    out = dict(item)
    out["image"] = torch.from_numpy(np.ascontiguousarray(out_img)).permute(2, 0, 1).to(img.dtype)
    q = item["q"]
    qz = torch.tensor([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)], dtype=q.dtype)
    out["q"] = quat_normalize(quat_mul(q, qz))
    if "T_wc" in item:
        Rz = torch.eye(4, dtype=item["T_wc"].dtype)
        Rz[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=Rz.dtype)
        out["T_wc"] = item["T_wc"] @ Rz
    if "depth" in item:
        d = item["depth"][0].numpy().astype(np.float32)
        d = cv2.warpAffine(d, M, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_REFLECT_101)
        out["depth"] = torch.from_numpy(np.ascontiguousarray(d))[None].to(item["depth"].dtype)
    return out


class RollAugment:
    """Seeded roll augmentation of an item: the camera rolled about its optical axis, label updated.

    ``RollAugment(max_deg=30.0, seed=0)``: item ``i`` of epoch ``e`` is rolled by an angle
    drawn uniformly from ``[-max_deg, max_deg]`` degrees that depends only on
    ``(seed, e, i)`` (:func:`roll_item` does the rolling). Pass it as a training split's
    ``augment`` (``experiments.standard_run(..., train_kw={"augment": RollAugment()})``);
    chapter 9 trains with it to test the paper's claim about rotation variance. The range
    is our choice: the roll experiment of chapter 9 tests up to 30 degrees.
    """

    def __init__(self, max_deg: float = 30.0, seed: int = 0):
        if not 0.0 < float(max_deg) <= 180.0:
            raise ValueError(f"RollAugment: max_deg must be in (0, 180], got {max_deg!r}")
        self.max_deg, self.seed, self.epoch = float(max_deg), int(seed), 0
        self.params = {"max_deg": self.max_deg, "seed": self.seed}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def angle(self, index: int) -> float:
        """The roll of item ``index`` in the current epoch, in radians."""
        g = torch.Generator().manual_seed(zlib.crc32(f"roll/{self.seed}/{self.epoch}/{index}".encode()))
        u = float(torch.rand(1, generator=g, dtype=torch.float64))
        return math.radians(self.max_deg * (2.0 * u - 1.0))

    def __call__(self, item: dict, index: int = 0) -> dict:
        return roll_item(item, self.angle(index))

    def __repr__(self) -> str:
        return f"RollAugment(max_deg={self.max_deg:g}, seed={self.seed})"
