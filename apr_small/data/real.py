"""Loaders of local copies of the real benchmarks: Microsoft 7-Scenes and Cambridge Landmarks.

Both loaders check the whole listing when the dataset is built (every pose parsed, every
file it names present, every image's header and structure read, :mod:`apr_small.data.files`),
so a broken copy fails at once with the path and line, never in the middle of an epoch; the
rules they follow for irregular files are in their docstrings. They also refuse a split that
shares sequences or images with the other split, and the test split warns when its images
or poses repeat training ones (:func:`apr_small.data.splits.warn_repeats`). ``files_sha256``
is the digest of the files a dataset reads: part of a run's description, so a run on edited
files is another run.
"""

from __future__ import annotations

import warnings
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
import torch

from ..camera import intrinsics, scale_intrinsics
from ..geometry import matrix_to_quat, quat_normalize
from .files import FileInfo, files_digest, scan_files
from .formats import (CAMBRIDGE_LAYOUT, SEVEN_SCENES_LAYOUT, _hw, _item_from_pose, cambridge_to_T_wc, check_rigid,
                      depth_png_to_metres, parse_cambridge_line, read_pose_txt, resize_item, seven_scenes_intrinsics)
from .splits import pose_key, warn_repeats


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
    def seq_ids(self) -> list[int]:
        """The sequence numbers of the split, in the order their frames are loaded (as a
        :class:`~apr_small.data.SyntheticScene`'s ``seq_ids``)."""
        return list(dict.fromkeys(r["seq"] for r in self.records))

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


def _check_image(path: Path, info: FileInfo, where: str = "") -> None:
    """Refuse a colour image that is not a whole PNG or JPEG (``ValueError`` naming it)."""
    if info.problem is not None:
        raise ValueError(f"{where}image {path} cannot be used: {info.problem}")


def _check_depth(path: Path, info: FileInfo, color_path: Path, color: FileInfo) -> None:
    """Refuse a depth map that is not a whole 16-bit one-channel PNG of its colour image's size."""
    if info.problem is not None:
        raise ValueError(f"depth image {path} cannot be used: {info.problem}")
    if info.kind != "png" or info.bits != 16 or info.channels != 1:
        got = f"a {info.bits}-bit {info.kind.upper()} with {info.channels} channel(s)" if info.kind else "no image"
        raise ValueError(f"depth image {path} is {got}; 7-Scenes depth is a 16-bit one-channel PNG (millimetres): "
                         "fix the file, or load with depth=False (a model that takes RGB only)")
    _check_depth_size(path, (info.height, info.width), color_path, (color.height, color.width))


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
    * a sequence listed in both ``TrainSplit.txt`` and ``TestSplit.txt`` raises
      ``ValueError`` naming the sequences and both files (its frames would be tested on);
    * a frame is every ``frame-XXXXXX`` with a ``color.png`` or a ``pose.txt``; each needs
      both, and ``depth.png`` too when ``depth=True``: a missing file raises
      ``FileNotFoundError`` naming it (no frame is dropped silently);
    * every colour image must be a whole PNG or JPEG (:mod:`apr_small.data.files`: header and
      structure read, no pixel decoded), and with ``depth=True`` every depth map a whole
      16-bit one-channel PNG of its colour image's size (``ValueError`` naming the file): a
      depth map is never stretched to fit. With ``depth=False`` (a model that takes RGB only)
      depth files are neither checked nor read;
    * the test split warns (:class:`~apr_small.data.splits.SplitLeakageWarning`) when a test
      image is a byte copy of a training image or a test pose a training pose.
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
        other_file = folder / ("TestSplit.txt" if split == "train" else "TrainSplit.txt")
        other = self._read_split(other_file, warn=False) if other_file.exists() else []
        both = sorted(set(seqs) & set(other))
        if both:
            files = (split_file, other_file) if split == "train" else (other_file, split_file)
            raise ValueError(f"sequence(s) {', '.join(map(str, both))} are listed in both {files[0]} and {files[1]}: "
                             "their frames would be tested on after training on them; list each sequence in one "
                             "split only")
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
        self.files_sha256 = self._check_files(folder)
        if split == "test" and other:
            self._warn_leakage(folder, other, split_file, other_file)

    def _check_files(self, folder: Path) -> str:
        """Check every colour image (and depth map) the dataset will read; return their digest."""
        colour = [r["color"] for r in self.records]
        infos = scan_files(folder, colour)
        for path, info in zip(colour, infos):
            _check_image(path, info, "colour ")
        self._colour_sha = [info.sha256 for info in infos]
        if not self.has_depth:
            return files_digest(folder, colour, infos)
        depth = [r["depth"] for r in self.records]
        depth_infos = scan_files(folder, depth)
        for d, d_info, c, c_info in zip(depth, depth_infos, colour, infos):
            _check_depth(d, d_info, c, c_info)
        return files_digest(folder, colour + depth, infos + depth_infos)

    def _warn_leakage(self, folder: Path, train_seqs: list[int], test_file: Path, train_file: Path) -> None:
        """Warn when a test image is a byte copy of a training image, or a test pose a training pose."""
        train = []
        for s in train_seqs:
            sdir = folder / f"seq-{s:02d}"
            if not sdir.is_dir():
                continue
            for stem in sorted(p.name[: -len(".color.png")] for p in sdir.glob("frame-*.color.png")):
                try:
                    pose = pose_key(read_pose_txt(sdir / f"{stem}.pose.txt"))
                except (OSError, ValueError):
                    pose = None  # the training split's own build reports it
                train.append((sdir / f"{stem}.color.png", pose))
        shas = [info.sha256 for info in scan_files(folder, [path for path, _ in train])]
        rel = lambda path: path.relative_to(folder).as_posix()  # noqa: E731
        warn_repeats([(rel(r["color"]), sha, pose_key(r["T_wc"])) for r, sha in zip(self.records, self._colour_sha)],
                     [(rel(path), sha, pose) for (path, pose), sha in zip(train, shas)],
                     f"{test_file} against {train_file}")

    @staticmethod
    def _read_split(split_file: Path, warn: bool = True) -> list[int]:
        """Sequence numbers listed in a split file, in order; a repeated one is kept once (warning,
        unless ``warn=False``: the other split's file, read for the leakage check)."""
        seqs, first_line = [], {}
        for lineno, line in enumerate(split_file.read_text().splitlines(), start=1):
            line = line.strip()
            if not line:
                continue
            if not line.lower().startswith("sequence") or not line[8:].isdigit():
                raise ValueError(f"{split_file}, line {lineno}: expected 'sequenceN', got {line!r}")
            s = int(line[8:])
            if s in first_line:
                if not warn:
                    continue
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


def _check_relative(name: str, where: str, folder: Path) -> None:
    """Refuse an image path of a listing that is absolute or leaves the scene folder (``..``)."""
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).is_absolute() or PureWindowsPath(name).drive:
        raise ValueError(f"{where}: image path {name!r} is absolute; the images of a listing are named relative to "
                         f"its scene folder {folder}")
    if ".." in PurePosixPath(name.replace("\\", "/")).parts:
        raise ValueError(f"{where}: image path {name!r} leaves the scene folder {folder} ('..'); the images of a "
                         "listing are named relative to it, inside it")


def _inside(name: str) -> bool:
    """Whether a listing's image path is relative and stays inside the scene folder."""
    try:
        _check_relative(name, "", Path("."))
    except ValueError:
        return False
    return True


def _refuse_shared(own: dict, other: dict, listing: Path, other_listing: Path, split: str) -> None:
    """Refuse images listed in both Cambridge listings: ``own`` maps this split's images to their lines,
    ``other`` the other split's to ``(line, pose)``; the message names both files and lines."""
    both = sorted(set(own) & set(other))
    if not both:
        return
    pairs = {n: (own[n], other[n][0]) if split == "train" else (other[n][0], own[n]) for n in both}
    train_file, test_file = (listing, other_listing) if split == "train" else (other_listing, listing)
    shown = ", ".join(f"{n} (lines {pairs[n][0]} and {pairs[n][1]})" for n in both[:3])
    more = f" and {len(both) - 3} more" if len(both) > 3 else ""
    raise ValueError(f"{len(both)} image(s) are listed in both {train_file} and {test_file}: {shown}{more}; their "
                     "frames would be tested on after training on them; list each image in one split only")


def _listed_images(listing: Path) -> dict[str, tuple[int, tuple | None]]:
    """``image -> (line, pose key or None)`` of every frame line of a Cambridge listing (the other
    split's, read for the leakage checks: a line that does not parse has no pose; its own split's
    build reports it)."""
    out = {}
    for lineno, line in enumerate(listing.read_text().splitlines(), start=1):
        if not _names_image(line):
            continue
        try:
            name, centre, q_cw = parse_cambridge_line(line)
            pose = pose_key(cambridge_to_T_wc(centre, q_cw))
        except ValueError:
            name, pose = line.split()[0], None
        out.setdefault(name, (lineno, pose))
    return out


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
      (``ValueError`` with file and line) with a unit quaternion (``|norm - 1| <= 1e-3``,
      :data:`~apr_small.data.formats.QUAT_NORM_TOL`: it is never renormalised silently);
    * ``image`` is a path relative to the scene folder: an absolute path, or one that leaves
      the folder (``..``), raises ``ValueError`` with file and line;
    * an image listed twice is loaded once, with a warning naming both lines;
    * an image listed in both ``dataset_train.txt`` and ``dataset_test.txt`` raises
      ``ValueError`` naming it, its lines and both files;
    * every listed image must exist (``FileNotFoundError`` with file, line and path) and be a
      whole PNG or JPEG (``ValueError``: header and structure read, :mod:`apr_small.data.files`);
    * the test split warns (:class:`~apr_small.data.splits.SplitLeakageWarning`) when a test
      image is a byte copy of a training image or a test pose a training pose.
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
        other_listing = folder / f"dataset_{'test' if split == 'train' else 'train'}.txt"
        other = _listed_images(other_listing) if other_listing.exists() else {}
        first_line, wheres = {}, []
        for lineno, line in enumerate(lines[n_header:], start=n_header + 1):
            if not line.strip():
                continue
            where = f"{listing}, line {lineno}"
            name, centre, q_cw = parse_cambridge_line(line, where=where)
            _check_relative(name, where, folder)
            if name in first_line:
                warnings.warn(f"{where}: image {name} is already listed on line {first_line[name]}; it is loaded once",
                              stacklevel=2)
                continue
            first_line[name] = lineno
            T = check_rigid(cambridge_to_T_wc(centre, q_cw), where=where)
            if not (folder / name).is_file():
                raise FileNotFoundError(f"{where}: image {folder / name} does not exist; "
                                        f"expected layout: {CAMBRIDGE_LAYOUT}")
            seq_part = name.split("/")[0]
            digits = "".join(c for c in seq_part if c.isdigit())
            fdigits = "".join(c for c in Path(name).stem if c.isdigit())
            self.records.append({"seq": int(digits) if digits else 0, "frame": int(fdigits) if fdigits else lineno,
                                 "T_wc": T, "color": folder / name})
            wheres.append(f"{where}: ")
        _refuse_shared(first_line, other, listing, other_listing, split)
        colour = [r["color"] for r in self.records]
        infos = scan_files(folder, colour)
        for path, info, where in zip(colour, infos, wheres):
            _check_image(path, info, where)
        self.files_sha256 = files_digest(folder, colour, infos)
        if split == "test" and other:
            train = [(name, pose) for name, (_, pose) in other.items() if _inside(name) and (folder / name).is_file()]
            shas = [info.sha256 for info in scan_files(folder, [folder / name for name, _ in train])]
            warn_repeats([(Path(r["color"]).relative_to(folder).as_posix(), info.sha256, pose_key(r["T_wc"]))
                          for r, info in zip(self.records, infos)],
                         [(name, sha, pose) for (name, pose), sha in zip(train, shas)],
                         f"{listing} against {other_listing}")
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
