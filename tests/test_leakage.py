"""Leakage between splits (issue 23, section 3): a split file that names training frames is refused, and a
test split whose images (by content) or poses repeat training ones warns, naming the files."""

import shutil
import warnings

import pytest

from _real_copies import cambridge, master, seven  # noqa: F401 (fixtures)
from apr_small.course.cli import main
from apr_small.data import CambridgeLandmarks, SevenScenes
from apr_small.data.splits import SplitLeakageWarning


@pytest.mark.parametrize("split", ["train", "test"])
def test_a_sequence_in_both_7scenes_splits_is_refused(seven, split):
    root, folder = seven
    (folder / "TestSplit.txt").write_text("sequence1001\nsequence2\nsequence1\n")
    with pytest.raises(ValueError, match=r"sequence\(s\) 1, 2 are listed in both .*TrainSplit.txt and "
                                         r".*TestSplit.txt"):
        SevenScenes(root, "office", split, image_size=24)


def test_the_command_line_refuses_a_test_split_naming_training_sequences(seven, tmp_path, capsys):
    root, folder = seven
    (folder / "TestSplit.txt").write_text("sequence1\nsequence2\n")
    out = tmp_path / "out"
    assert main(["--model", "posenet", "--seven-scenes", str(root), "--scene", "office", "--budget", "smoke",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "listed in both" in err and "TestSplit.txt" in err and "Traceback" not in err
    assert not out.exists() or not list(out.rglob("*.json"))


def test_a_test_sequence_that_is_a_byte_copy_of_a_training_one_warns(seven):
    root, folder = seven
    for path in (folder / "seq-1001").iterdir():
        path.unlink()
    for path in (folder / "seq-02").iterdir():  # the test sequence's files are those of training sequence 2
        shutil.copy(path, folder / "seq-1001" / path.name)
    with pytest.warns(SplitLeakageWarning, match=r"TestSplit.txt against .*TrainSplit.txt: 4 of 4 test images are "
                                                 r"byte copies of training images \(test = training: "
                                                 r"seq-1001/frame-000000.color.png = seq-02/frame-000000.color.png"):
        ds = SevenScenes(root, "office", "test", image_size=24)
    assert len(ds) == 4


def test_test_poses_that_repeat_training_poses_warn(seven):
    root, folder = seven
    for i in range(2):  # other images, the poses of training frames
        name = f"frame-{i:06d}.pose.txt"
        shutil.copy(folder / "seq-01" / name, folder / "seq-1001" / name)
    with pytest.warns(SplitLeakageWarning, match=r"2 of 4 test frames have exactly the pose of a training frame "
                                                 r"\(test = training: seq-1001/frame-000000.color.png = "
                                                 r"seq-01/frame-000000.color.png"):
        SevenScenes(root, "office", "test", image_size=24)


@pytest.mark.parametrize("split", ["train", "test"])
def test_cambridge_training_lines_appended_to_the_test_listing_are_refused(cambridge, split):
    root, folder = cambridge
    train_lines = (folder / "dataset_train.txt").read_text().splitlines()[3:]
    with open(folder / "dataset_test.txt", "a") as f:
        f.write("\n".join(train_lines[:5]) + "\n")
    with pytest.raises(ValueError, match=r"5 image\(s\) are listed in both .*dataset_train.txt and "
                                         r".*dataset_test.txt: seq1/frame00001.png \(lines 4 and 8\), "
                                         r".* and 2 more"):
        CambridgeLandmarks(root, "ShopFacade", split, image_size=24)


def test_cambridge_test_images_copied_from_training_warn(cambridge):
    root, folder = cambridge
    test_lines = (folder / "dataset_test.txt").read_text().splitlines()
    name = test_lines[3].split()[0]
    shutil.copy(folder / "seq2" / "frame00001.png", folder / name)  # same bytes, another name and pose
    with pytest.warns(SplitLeakageWarning, match=rf"1 of 4 test images are byte copies of training images "
                                                 rf"\(test = training: {name} = seq2/frame00001.png\)"):
        CambridgeLandmarks(root, "ShopFacade", "test", image_size=24)


def test_separate_splits_build_without_a_warning(seven, cambridge):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SevenScenes(seven[0], "office", "test", image_size=24)
        CambridgeLandmarks(cambridge[0], "ShopFacade", "test", image_size=24)
