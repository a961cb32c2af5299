"""Strict real-data input (issue 23, section 6): every image is checked when the dataset is built, depth is
read only by models that use it, Cambridge quaternions are unit, duplicated lines warn, paths stay inside."""

import shutil
import warnings

import cv2
import numpy as np
import pytest

from _real_copies import cambridge, master, seven  # noqa: F401 (fixtures)
from apr_small.course.cli import main, plan
from apr_small.data import CambridgeLandmarks, SevenScenes
from apr_small.data.files import scan_file


def _listing_lines(path):
    lines = path.read_text().splitlines()
    return lines[:3], lines[3:]


def test_a_colour_file_that_is_not_an_image_is_refused_when_built(seven, cambridge):
    root, folder = seven
    (folder / "seq-02" / "frame-000003.color.png").write_text("not an image\n")
    with pytest.raises(ValueError, match=r"colour image .*seq-02/frame-000003.color.png cannot be used: it is not a "
                                         r"PNG or JPEG image"):
        SevenScenes(root, "office", "train", image_size=24)
    root, folder = cambridge
    (folder / "seq1" / "frame00002.png").write_bytes(b"")
    with pytest.raises(ValueError, match=r"dataset_train.txt, line 5: image .*seq1/frame00002.png cannot be used: "
                                         r"it is not a PNG or JPEG image \(the file is empty\)"):
        CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)


def test_a_truncated_png_of_the_test_split_is_refused_when_built(seven):
    """Before: it passed the load-time check and crashed when evaluated, after all training."""
    root, folder = seven
    path = folder / "seq-1001" / "frame-000002.color.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 40])
    with pytest.raises(ValueError, match=r"seq-1001/frame-000002.color.png cannot be used: it is truncated"):
        SevenScenes(root, "office", "test", image_size=24)
    bad = bytearray(data)
    bad[60] ^= 0xFF  # a flipped byte inside a chunk: its CRC fails
    path.write_bytes(bytes(bad))
    with pytest.raises(ValueError, match=r"fails its CRC"):
        SevenScenes(root, "office", "test", image_size=24)


def test_jpeg_structure_is_read(tmp_path):
    img = np.zeros((10, 14, 3), np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    (tmp_path / "a.jpg").write_bytes(buf.tobytes())
    info = scan_file(tmp_path / "a.jpg")
    assert (info.kind, info.height, info.width, info.channels, info.problem) == ("jpeg", 10, 14, 3, None)
    (tmp_path / "b.jpg").write_bytes(buf.tobytes()[:-30])
    assert "truncated" in scan_file(tmp_path / "b.jpg").problem


@pytest.mark.parametrize("depth, what", [
    (np.full((24, 24), 100, np.uint8), "a 8-bit PNG with 1 channel"),
    (np.full((24, 24, 3), 1000, np.uint16), "a 16-bit PNG with 3 channel"),
])
def test_depth_of_the_wrong_type_is_refused_when_built_and_unread_without_depth(seven, depth, what):
    root, folder = seven
    cv2.imwrite(str(folder / "seq-01" / "frame-000001.depth.png"), depth)
    with pytest.raises(ValueError, match=rf"depth image .*seq-01/frame-000001.depth.png is {what}"):
        SevenScenes(root, "office", "train", image_size=24)
    ds = SevenScenes(root, "office", "train", image_size=24, depth=False)
    assert "depth" not in ds[1] and len(ds) == 8


def test_the_command_line_reads_depth_only_for_a_model_that_takes_it(seven, tmp_path, capsys):
    """PoseNet never reads depth, so a bad depth map does not stop it; CoHatNet RGB-D is refused at once."""
    root, folder = seven
    cv2.imwrite(str(folder / "seq-01" / "frame-000001.depth.png"), np.full((24, 24), 100, np.uint8))
    args = ["--seven-scenes", str(root), "--scene", "office", "--budget", "smoke", "--image-size", "16",
            "--out", str(tmp_path / "out")]
    p = plan(["--model", "posenet"] + args)
    assert p.train_set.has_depth is False and "depth" not in p.train_set[0]
    assert main(["--model", "cohatnet"] + args) == 2
    err = capsys.readouterr().err
    assert "frame-000001.depth.png is a 8-bit PNG" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.parametrize("norm, ok", [(1.0005, True), (1.01, False), (0.6, False)])
def test_cambridge_quaternion_norm_is_checked_to_1e3(cambridge, norm, ok):
    root, folder = cambridge
    listing = folder / "dataset_train.txt"
    head, frames = _listing_lines(listing)
    fields = frames[2].split()
    fields[4:] = [f"{float(v) * norm:.9f}" for v in fields[4:]]
    frames[2] = " ".join(fields)
    listing.write_text("\n".join(head + frames) + "\n")
    if ok:
        assert len(CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)) == len(frames)
    else:
        with pytest.raises(ValueError, match=r"dataset_train.txt, line 6: the quaternion W P Q R = .* has norm "
                                             r".*\(\|norm - 1\| <= 0.001\)"):
            CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)


def test_a_duplicated_cambridge_line_warns_and_is_loaded_once(cambridge):
    root, folder = cambridge
    listing = folder / "dataset_train.txt"
    head, frames = _listing_lines(listing)
    listing.write_text("\n".join(head + frames + [frames[1]]) + "\n")
    with pytest.warns(UserWarning, match=rf"dataset_train.txt, line {3 + len(frames) + 1}: image "
                                         r"seq1/frame00002.png is already listed on line 5; it is loaded once"):
        ds = CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)
    assert len(ds) == len(frames)


@pytest.mark.parametrize("name, what", [("ABS", "is absolute"), ("../outside/frame.png", r"leaves the scene folder")])
def test_cambridge_image_paths_stay_inside_the_scene_folder(cambridge, tmp_path, name, what):
    root, folder = cambridge
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(folder / "seq1" / "frame00001.png", outside / "frame.png")  # it exists: refused for its path
    (folder / ".." / "outside").mkdir(exist_ok=True)
    shutil.copy(folder / "seq1" / "frame00001.png", folder / ".." / "outside" / "frame.png")
    name = str(outside / "frame.png") if name == "ABS" else name
    listing = folder / "dataset_train.txt"
    head, frames = _listing_lines(listing)
    frames[0] = " ".join([name] + frames[0].split()[1:])
    listing.write_text("\n".join(head + frames) + "\n")
    with pytest.raises(ValueError, match=rf"dataset_train.txt, line 4: image path .* {what}"):
        CambridgeLandmarks(root, "ShopFacade", "train", image_size=24)


def test_a_clean_copy_builds_silently(seven, cambridge):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for split in ("train", "test"):
            assert len(SevenScenes(seven[0], "office", split, image_size=24)) in (8, 4)
            assert len(CambridgeLandmarks(cambridge[0], "ShopFacade", split, image_size=24)) in (8, 4)
