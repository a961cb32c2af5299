"""Loaders of local copies of the real benchmarks: Microsoft 7-Scenes and Cambridge Landmarks.

Both loaders check the whole listing when the dataset is built (every pose parsed, every
file it names present), so a broken copy fails at once with the path and line, never in
the middle of an epoch; the rules they follow for irregular files are in their docstrings.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from ..camera import intrinsics, scale_intrinsics
from ..geometry import matrix_to_quat, quat_normalize
from .formats import (CAMBRIDGE_LAYOUT, SEVEN_SCENES_LAYOUT, _hw, _item_from_pose, cambridge_to_T_wc, check_rigid,
                      depth_png_to_metres, parse_cambridge_line, png_size, read_pose_txt, resize_item,
                      seven_scenes_intrinsics)


class _RealBase(torch.utils.data.Dataset):
    """Shared lazy loading: ``items`` hold paths and poses; ``images`` etc. load everything on first use."""

    has_depth = False

    def __len__(self) -> int:
        return len(self.records)

    @property
    def T_wc(self) -> torch.Tensor:
        return torch.stack([r["T_wc"] for r in self.records]).float()

    @property
    def t(self) -> torch.Tensor:
        return self.T_wc[:, :3, 3]

    @property
    def q(self) -> torch.Tensor:
        return quat_normalize(matrix_to_quat(self.T_wc[:, :3, :3]))

    @property
    def seq(self) -> torch.Tensor:
        return torch.tensor([r["seq"] for r in self.records])

    @property
    def frame(self) -> torch.Tensor:
        return torch.tensor([r["frame"] for r in self.records])

    @property
    def images(self) -> torch.Tensor:
        if getattr(self, "_images", None) is None:
            items = [self._load(i) for i in range(len(self))]
            self._images = torch.stack([it["image"] for it in items])
            if self.has_depth:
                self._depths = torch.stack([it["depth"] for it in items])
        return self._images

    @property
    def depths(self) -> torch.Tensor:
        if not self.has_depth:
            raise AttributeError(f"{type(self).__name__} has no depth")
        self.images  # noqa: B018 (loads)
        return self._depths

    def __getitem__(self, i: int) -> dict:
        if getattr(self, "_images", None) is not None:
            r = self.records[i]
            item = {"image": self._images[i], "T_wc": r["T_wc"].float(), "K": self.K, "seq": r["seq"], "frame": r["frame"]}
            if self.has_depth:
                item["depth"] = self._depths[i]
        else:
            item = self._load(i)
        item["t"], item["q"] = _item_from_pose(item["T_wc"])
        if self.augment is not None:
            item = self.augment(item, i)
        return item


def _read_color(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return np.ascontiguousarray(img[..., ::-1])


def _check_depth_size(depth_path: Path, hw_depth, color_path: Path, hw_color) -> None:
    if tuple(hw_depth) != tuple(hw_color):
        raise ValueError(f"depth image {depth_path} is {hw_depth[1]}x{hw_depth[0]} but its colour image "
                         f"{color_path.name} is {hw_color[1]}x{hw_color[0]} (W x H); a depth map is not "
                         "stretched to fit: fix the file or load with depth=False")


class SevenScenes(_RealBase):
    """Microsoft 7-Scenes from a local copy: ``SevenScenes(root, scene, split, image_size=64)``.

    Layout: ``root/scene/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}`` and
    ``root/scene/{Train,Test}Split.txt`` (lines ``sequenceN``). Poses are camera-to-world.
    Depth is uint16 mm (0 and 65535 invalid) and, in the real data, *not registered* to the
    colour camera (it comes from the Kinect's depth sensor); we resize it with nearest
    neighbour and do not re-project it. Intrinsics: f = 585, c = (320, 240) at 640x480,
    rescaled to ``image_size`` (an int gives square images: fx and fy scale separately).

    Rules (checked when the dataset is built):

    * split file: blank lines are skipped; any other line must read ``sequenceN``
      (``ValueError`` with file and line); a sequence listed twice is loaded once, with a
      warning naming both lines;
    * a frame is every ``frame-XXXXXX`` with a ``color.png`` or a ``pose.txt``; each needs
      both, and ``depth.png`` too when ``depth=True``: a missing file raises
      ``FileNotFoundError`` naming it (no frame is dropped silently);
    * a depth PNG must have the size of its colour image (``ValueError`` naming both):
      it is never stretched to fit.
    """

    has_depth = True

    def __init__(self, root, scene: str, split: str = "train", image_size=64, augment=None, depth: bool = True):
        self.root = Path(root)
        self.scene, self.split = scene, split
        self.hw = _hw(image_size)
        self.height, self.width = self.hw
        self.augment = augment
        self.has_depth = depth
        folder = self.root / scene
        if not folder.is_dir():
            raise FileNotFoundError(f"7-Scenes scene folder {folder} does not exist; expected layout: {SEVEN_SCENES_LAYOUT}")
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        split_file = folder / ("TrainSplit.txt" if split == "train" else "TestSplit.txt")
        if not split_file.exists():
            raise FileNotFoundError(f"missing split file {split_file}; expected layout: {SEVEN_SCENES_LAYOUT}")
        seqs = self._read_split(split_file)
        self.K = seven_scenes_intrinsics(*self.hw)
        self.records = []
        for s in seqs:
            sdir = folder / f"seq-{s:02d}"
            if not sdir.is_dir():
                raise FileNotFoundError(f"sequence folder {sdir} (listed in {split_file}) does not exist; "
                                        f"expected layout: {SEVEN_SCENES_LAYOUT}")
            for stem in self._frame_stems(sdir):
                r = {"seq": s, "frame": int(stem[6:]), "color": sdir / f"{stem}.color.png",
                     "depth": sdir / f"{stem}.depth.png", "pose": sdir / f"{stem}.pose.txt"}
                self._check_frame_files(r)
                r["T_wc"] = read_pose_txt(r.pop("pose"))
                self.records.append(r)
        if not self.records:
            raise FileNotFoundError(f"no frame-*.pose.txt under {folder} for sequences {seqs}; "
                                    f"expected layout: {SEVEN_SCENES_LAYOUT}")

    @staticmethod
    def _read_split(split_file: Path) -> list[int]:
        """Sequence numbers listed in a split file, in order; a repeated one is kept once (warning)."""
        seqs, first_line = [], {}
        for lineno, line in enumerate(split_file.read_text().splitlines(), start=1):
            line = line.strip()
            if not line:
                continue
            if not line.lower().startswith("sequence") or not line[8:].isdigit():
                raise ValueError(f"{split_file}, line {lineno}: expected 'sequenceN', got {line!r}")
            s = int(line[8:])
            if s in first_line:
                warnings.warn(f"{split_file}, line {lineno}: sequence {s} is already listed on line "
                              f"{first_line[s]}; it is loaded once", stacklevel=3)
                continue
            first_line[s] = lineno
            seqs.append(s)
        return seqs

    @staticmethod
    def _frame_stems(sdir: Path) -> list[str]:
        """``frame-XXXXXX`` of every colour image or pose file in a sequence folder, sorted."""
        stems = set()
        for suffix in (".color.png", ".pose.txt"):
            stems.update(p.name[: -len(suffix)] for p in sdir.glob(f"frame-*{suffix}"))
        bad = sorted(x for x in stems if not x[6:].isdigit())
        if bad:
            raise ValueError(f"{sdir}: {bad[0]} is not a frame name 'frame-XXXXXX' (XXXXXX: digits)")
        return sorted(stems)

    def _check_frame_files(self, r: dict) -> None:
        needed = [r["pose"], r["color"]] + ([r["depth"]] if self.has_depth else [])
        for path in needed:
            if not path.is_file():
                raise FileNotFoundError(f"frame {r['frame']} of sequence {r['seq']} has no {path.name}: {path} "
                                        "does not exist (every frame needs .color.png and .pose.txt, and "
                                        f".depth.png with depth=True); expected layout: {SEVEN_SCENES_LAYOUT}")
        if self.has_depth:
            hw_c, hw_d = png_size(r["color"]), png_size(r["depth"])
            if hw_c is not None and hw_d is not None:
                _check_depth_size(r["depth"], hw_d, r["color"], hw_c)

    def _load(self, i: int) -> dict:
        import cv2

        r = self.records[i]
        img = _read_color(r["color"])
        depth = None
        if self.has_depth:
            raw = cv2.imread(str(r["depth"]), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise FileNotFoundError(f"cannot read depth {r['depth']}")
            _check_depth_size(r["depth"], raw.shape[:2], r["color"], img.shape[:2])
            depth = depth_png_to_metres(raw).numpy()
        K0 = seven_scenes_intrinsics(*img.shape[:2])
        img, K, depth = resize_item(img, K0, self.hw, depth)
        item = {"image": torch.from_numpy(img).permute(2, 0, 1).float() / 255.0, "T_wc": r["T_wc"].float(),
                "K": K, "seq": r["seq"], "frame": r["frame"]}
        if depth is not None:
            item["depth"] = torch.from_numpy(np.ascontiguousarray(depth))[None]
        return item


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _names_image(line: str) -> bool:
    """Whether the first field of a Cambridge listing line is an image file name (a frame line)."""
    fields = line.split()
    return bool(fields) and fields[0].lower().endswith(_IMAGE_SUFFIXES)


class CambridgeLandmarks(_RealBase):
    """Cambridge Landmarks from a local copy: ``CambridgeLandmarks(root, scene, split, image_size=64, K=None)``.

    Reads ``root/scene/dataset_{train,test}.txt`` (three header lines, then
    ``seqN/frameNNNNN.png X Y Z W P Q R``: camera centre and **world-to-camera**
    quaternion), converted to camera-to-world. The dataset ships no intrinsics file; by
    default we assume a focal length of ``focal_ratio`` x image width (0.87, i.e. about
    1670 px at 1920 px, a typical value of the reconstruction's cameras) and a centred
    principal point. This is an approximation: pass ``K`` (3, 3) for the original image
    size if you know better.

    Rules (checked when the dataset is built):

    * header: every line before the first line whose first field names an image
      (``.png``, ``.jpg`` or ``.jpeg``, any case) is a header line and is skipped. The
      dataset's files have three (a title, the column names, a blank line); another
      number (a headerless file, a two-line header) is accepted with a warning that says
      how many were skipped, so no frame is lost to a fixed count;
    * after the header, every non-blank line must be ``image X Y Z W P Q R``
      (``ValueError`` with file and line) with a rigid pose;
    * every listed image must exist (``FileNotFoundError`` with file, line and path).
    """

    def __init__(self, root, scene: str, split: str = "train", image_size=64, K=None, focal_ratio: float = 0.87,
                 augment=None):
        self.root = Path(root)
        self.scene, self.split = scene, split
        self.hw = _hw(image_size)
        self.height, self.width = self.hw
        self.augment = augment
        self.K_orig = None if K is None else torch.as_tensor(K, dtype=torch.float32)
        self.focal_ratio = focal_ratio
        folder = self.root / scene
        if not folder.is_dir():
            raise FileNotFoundError(f"Cambridge scene folder {folder} does not exist; expected layout: {CAMBRIDGE_LAYOUT}")
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        listing = folder / f"dataset_{split}.txt"
        if not listing.exists():
            raise FileNotFoundError(f"missing {listing}; expected layout: {CAMBRIDGE_LAYOUT}")
        self.records = []
        lines = listing.read_text().splitlines()
        n_header = next((i for i, line in enumerate(lines) if _names_image(line)), len(lines))
        if not any(line.strip() for line in lines[n_header:]):
            raise ValueError(f"{listing}: no frame lines (a line 'seqN/frameNNNNN.png X Y Z W P Q R'); "
                             f"expected layout: {CAMBRIDGE_LAYOUT}")
        if n_header != 3:
            warnings.warn(f"{listing}: {n_header} header line(s) before the first frame on line {n_header + 1} "
                          "(the dataset's files have 3); they are skipped", stacklevel=2)
        for lineno, line in enumerate(lines[n_header:], start=n_header + 1):
            if not line.strip():
                continue
            where = f"{listing}, line {lineno}"
            name, centre, q_cw = parse_cambridge_line(line, where=where)
            T = check_rigid(cambridge_to_T_wc(centre, q_cw), where=where)
            if not (folder / name).is_file():
                raise FileNotFoundError(f"{where}: image {folder / name} does not exist; "
                                        f"expected layout: {CAMBRIDGE_LAYOUT}")
            seq_part = name.split("/")[0]
            digits = "".join(c for c in seq_part if c.isdigit())
            fdigits = "".join(c for c in Path(name).stem if c.isdigit())
            self.records.append({"seq": int(digits) if digits else 0, "frame": int(fdigits) if fdigits else lineno,
                                 "T_wc": T, "color": folder / name})
        h0, w0 = self._first_size()
        self.K = scale_intrinsics(self._K_for(h0, w0), (h0, w0), self.hw)

    def _first_size(self) -> tuple[int, int]:
        """(H, W) of the first image on disk (the dataset's original resolution)."""
        return _read_color(self.records[0]["color"]).shape[:2]

    def _K_for(self, h0, w0) -> torch.Tensor:
        if self.K_orig is not None:
            return self.K_orig
        f = self.focal_ratio * w0
        return intrinsics(f, f, w0 / 2, h0 / 2)

    def _load(self, i: int) -> dict:
        r = self.records[i]
        img = _read_color(r["color"])
        h0, w0 = img.shape[:2]
        img, K, _ = resize_item(img, self._K_for(h0, w0), self.hw)
        return {"image": torch.from_numpy(img).permute(2, 0, 1).float() / 255.0, "T_wc": r["T_wc"].float(),
                "K": K, "seq": r["seq"], "frame": r["frame"]}


# ----------------------------------------------------------------------------- exporters
