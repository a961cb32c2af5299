"""Exporters: write synthetic scenes in the 7-Scenes and Cambridge Landmarks on-disk layouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .formats import T_wc_to_cambridge, metres_to_depth_png, write_pose_txt
from .synthetic import SyntheticScene


def _datasets(dataset_or_scene, **kw) -> list:
    if isinstance(dataset_or_scene, str):
        return [SyntheticScene(dataset_or_scene, "train", **kw), SyntheticScene(dataset_or_scene, "test", **kw)]
    if isinstance(dataset_or_scene, SyntheticScene):
        return [dataset_or_scene]
    return list(dataset_or_scene)


def export_7scenes(dataset_or_scene, root, scene: str | None = None, **kw) -> Path:
    """Write synthetic data in the 7-Scenes layout under ``root/scene``; return that folder.

    ``dataset_or_scene``: a scene name (train and test are rendered with ``**kw``), a
    :class:`SyntheticScene` or a list of them. Colour PNG (``cv2.imwrite``), uint16
    millimetre depth PNG (0 = invalid), ``pose.txt`` (camera-to-world) and the split files.
    """
    import cv2

    dsets = _datasets(dataset_or_scene, **kw)
    folder = Path(root) / (scene or dsets[0].name)
    folder.mkdir(parents=True, exist_ok=True)
    splits = {"train": set(), "test": set()}
    for ds in dsets:
        imgs = (ds.images * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        for i in range(len(ds)):
            s, f = int(ds.seq[i]), int(ds.frame[i])
            splits[ds.split].add(s)
            sdir = folder / f"seq-{s:02d}"
            sdir.mkdir(exist_ok=True)
            stem = sdir / f"frame-{f:06d}"
            cv2.imwrite(f"{stem}.color.png", np.ascontiguousarray(imgs[i][..., ::-1]))
            cv2.imwrite(f"{stem}.depth.png", metres_to_depth_png(ds.depths[i, 0]))
            write_pose_txt(f"{stem}.pose.txt", ds.T_wc[i])
    for split, name in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        (folder / name).write_text("".join(f"sequence{s}\n" for s in sorted(splits[split])))
    return folder


def export_cambridge(dataset_or_scene, root, scene: str | None = None, **kw) -> Path:
    """Write synthetic data in the Cambridge Landmarks layout under ``root/scene``; return that folder.

    Images ``seqN/frameNNNNN.png`` and ``dataset_{train,test}.txt`` with the camera centre and
    the world-to-camera quaternion (w >= 0) of every frame.
    """
    import cv2

    dsets = _datasets(dataset_or_scene, **kw)
    folder = Path(root) / (scene or dsets[0].name)
    folder.mkdir(parents=True, exist_ok=True)
    lines = {"train": [], "test": []}
    for ds in dsets:
        imgs = (ds.images * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        for i in range(len(ds)):
            s, f = int(ds.seq[i]), int(ds.frame[i])
            name = f"seq{s}/frame{f + 1:05d}.png"
            (folder / f"seq{s}").mkdir(exist_ok=True)
            cv2.imwrite(str(folder / name), np.ascontiguousarray(imgs[i][..., ::-1]))
            c, q = T_wc_to_cambridge(ds.T_wc[i])
            lines[ds.split].append(name + " " + " ".join(f"{v:.9f}" for v in [*c.tolist(), *q.tolist()]))
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    for split in ("train", "test"):
        (folder / f"dataset_{split}.txt").write_text(header + "".join(line + "\n" for line in lines[split]))
    return folder


# ----------------------------------------------------------------------------- augmentation
