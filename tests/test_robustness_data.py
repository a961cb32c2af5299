"""Loaders never change the data silently: depth size, Cambridge headers, missing files, repeated
split lines, and a description of a dataset that tells two of them apart (issue 11)."""

import json
import shutil
import warnings

import cv2
import numpy as np
import pytest

from apr_small.data import Augment, CambridgeLandmarks, SevenScenes, SyntheticScene, export_cambridge, export_7scenes
from apr_small.runspec import describe

SMALL = dict(image_size=24, n_seq=2, frames_per_seq=4)


@pytest.fixture(scope="module")
def scenes():
    """Two train sequences and one test sequence of 4 frames of 24x24 (train then test)."""
    return SyntheticScene("office", "train", **SMALL), SyntheticScene("office", "test", **dict(SMALL, n_seq=1))


@pytest.fixture(scope="module")
def seven_master(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("seven")
    export_7scenes(list(scenes), root)
    return root


@pytest.fixture(scope="module")
def cambridge_master(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("cambridge")
    export_cambridge(list(scenes), root, scene="ShopFacade")
    return root


@pytest.fixture
def seven(seven_master, tmp_path):
    shutil.copytree(seven_master, tmp_path / "s")
    return tmp_path / "s", tmp_path / "s" / "office"


@pytest.fixture
def cambridge(cambridge_master, tmp_path):
    shutil.copytree(cambridge_master, tmp_path / "c")
    return tmp_path / "c", tmp_path / "c" / "ShopFacade"


def test_depth_png_of_another_size_is_refused_when_built(seven):
    root, folder = seven
    depth = folder / "seq-01" / "frame-000002.depth.png"
    cv2.imwrite(str(depth), np.full((12, 20), 1000, np.uint16))  # 20x12 beside a 24x24 colour image
    with pytest.raises(ValueError, match=r"frame-000002.depth.png is 20x12 but its colour image .* is 24x24"):
        SevenScenes(root, "office", "train", image_size=24)
    assert len(SevenScenes(root, "office", "train", image_size=24, depth=False)) == 8


def test_missing_pose_colour_or_depth_file_is_an_error_when_built(seven):
    root, folder = seven
    for suffix in (".pose.txt", ".color.png", ".depth.png"):
        path = folder / "seq-02" / f"frame-000001{suffix}"
        moved = path.with_name(path.name + ".away")
        path.rename(moved)
        with pytest.raises(FileNotFoundError, match=rf"frame 1 of sequence 2 has no frame-000001\{suffix}"):
            SevenScenes(root, "office", "train", image_size=24)
        moved.rename(path)
    path = folder / "seq-02" / "frame-000001.depth.png"
    path.unlink()  # without depth, a missing depth map is no error
    assert len(SevenScenes(root, "office", "train", image_size=24, depth=False)) == 8


def test_sequence_listed_twice_is_loaded_once_with_a_warning(seven):
    root, folder = seven
    (folder / "TrainSplit.txt").write_text("sequence1\nsequence2\n\nsequence1\n")
    with pytest.warns(UserWarning, match=r"TrainSplit.txt, line 4: sequence 1 is already listed on line 1"):
        ds = SevenScenes(root, "office", "train", image_size=24)
    assert len(ds) == 8 and ds.seq.tolist() == [1] * 4 + [2] * 4


@pytest.mark.parametrize("header, n", [("", 0), ("Visual Landmark Dataset V1\nImageFile, X Y Z W P Q R\n", 2),
                                       ("title\ncolumns\n\n\n", 4)])
def test_cambridge_header_of_any_length_loses_no_frame(cambridge, scenes, header, n):
    root, folder = cambridge
    listing = folder / "dataset_train.txt"
    frames = listing.read_text().splitlines()[3:]
    listing.write_text(header + "\n".join(frames) + "\n")
    with pytest.warns(UserWarning, match=rf"dataset_train.txt: {n} header line\(s\) before the first frame"):
        ds = CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)
    assert len(ds) == len(scenes[0]) == len(frames)
    np.testing.assert_allclose(ds.T_wc.numpy(), scenes[0].T_wc.numpy(), atol=1e-5)


def test_cambridge_standard_header_is_silent_and_bad_lines_name_the_line(cambridge, scenes):
    root, folder = cambridge
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)) == len(scenes[0])
    listing = folder / "dataset_train.txt"
    lines = listing.read_text().splitlines()
    lines[3] = lines[3].rsplit(" ", 1)[0]  # the first frame line loses a field: an error, not a header
    listing.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"dataset_train.txt, line 4: expected 'image X Y Z W P Q R'"):
        CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)


def test_cambridge_missing_image_is_an_error_when_built(cambridge):
    root, folder = cambridge
    (folder / "seq2" / "frame00003.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"dataset_train.txt, line 10: image .*seq2/frame00003.png"):
        CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)


def test_description_tells_datasets_apart(seven_master, scenes):
    tr, _ = scenes

    def key(obj):
        return json.dumps(describe(obj), sort_keys=True)

    a = SevenScenes(seven_master, "office", "train", image_size=24)
    assert key(a) == key(SevenScenes(seven_master, "office", "train", image_size=24))
    assert key(a) != key(SevenScenes(seven_master, "office", "train", image_size=16))
    assert key(a) != key(SevenScenes(seven_master, "office", "train", image_size=24, depth=False))
    # an augmentation is described by its settings, the same in every process (no memory address)
    assert key(Augment(crop=0.1)) == key(Augment(crop=0.1)) != key(Augment(crop=0.2))
    assert "0x" not in key(Augment())
    aug = SyntheticScene("office", "train", augment=Augment(seed=3), **SMALL)
    assert key(aug) != key(tr) and key(aug) != key(SyntheticScene("office", "train", augment=Augment(seed=4),
                                                                  **SMALL))
