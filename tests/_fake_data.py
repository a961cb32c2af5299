"""A tiny pose dataset for the engine tests: images whose colours vary smoothly with the pose.

Items follow the data-layer contract: ``image`` (3, H, W) in [0, 1], ``t`` (3,), ``q`` (4,)
(w >= 0), ``T_wc`` (4, 4), ``K`` (3, 3), ``depth`` (1, H, W), ``seq``, ``frame``.
"""

import math

import torch
from torch.utils.data import Dataset

from apr_small.geometry import pose_matrix, quat_from_axis_angle


class PoseColourDataset(Dataset):
    """``n`` cameras on a circle of radius 1 looking inward-ish; the image is a smooth pattern of the pose."""

    def __init__(self, n: int = 64, image_size: int = 16, seed: int = 0, offset: float = 0.0):
        g = torch.Generator().manual_seed(seed)
        s = image_size
        a = torch.rand(n, generator=g) * 2 * math.pi + offset
        self.t = torch.stack([torch.cos(a), torch.sin(a), 0.2 * torch.randn(n, generator=g)], -1)
        yaw = a + 0.3 * torch.randn(n, generator=g)
        self.q = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.0]).expand(n, 3), yaw)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, s), torch.linspace(-1, 1, s), indexing="ij")
        imgs = []
        for i in range(n):
            tx, ty, tz = self.t[i]
            c, sn = torch.cos(yaw[i]), torch.sin(yaw[i])
            r = 0.5 + 0.4 * torch.sin(3 * (xs * c + ys * sn) + 2 * tx)
            gch = 0.5 + 0.4 * torch.cos(2 * (ys - ty) + xs * tz)
            b = 0.5 + 0.4 * torch.sin(xs * ty + ys * tx + yaw[i])
            imgs.append(torch.stack([r, gch, b]))
        self.images = torch.stack(imgs).clamp(0, 1)
        self.K = torch.tensor([[s, 0.0, s / 2], [0.0, s, s / 2], [0.0, 0.0, 1.0]])
        self.depth = 1.0 + 0.5 * (xs[None] + 1)

    def __len__(self):
        return len(self.t)

    def __getitem__(self, i):
        return {"image": self.images[i], "t": self.t[i], "q": self.q[i],
                "T_wc": pose_matrix(self.t[i], self.q[i]), "K": self.K, "depth": self.depth,
                "seq": 0, "frame": i}


def train_on_batch(model, loss_fn, x, target, steps: int, lr: float) -> list[float]:
    """Adam on one fixed batch for ``steps`` steps (model and loss parameters); the losses, in order."""
    params = list(model.parameters()) + list(getattr(loss_fn, "parameters", lambda: [])())
    opt = torch.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        loss = loss_fn(model(x), target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def export_real_copies(root, image_size: int = 24, n_seq: int = 2, frames_per_seq: int = 4):
    """A small synthetic office written in the real layouts: ``(seven_root, cambridge_root)``,
    ``<root>/seven/office`` (7-Scenes: training sequences 1..n_seq, test sequence 1001) and
    ``<root>/cambridge/ShopFacade`` (Cambridge listings), ``frames_per_seq`` frames a sequence."""
    from pathlib import Path

    from apr_small.data import SyntheticScene, export_7scenes, export_cambridge

    kw = dict(image_size=image_size, n_seq=n_seq, frames_per_seq=frames_per_seq)
    scenes = [SyntheticScene("office", "train", **kw), SyntheticScene("office", "test", **dict(kw, n_seq=1))]
    root = Path(root)
    export_7scenes(scenes, root / "seven", scene="office")
    export_cambridge(scenes, root / "cambridge", scene="ShopFacade")
    return root / "seven", root / "cambridge"
