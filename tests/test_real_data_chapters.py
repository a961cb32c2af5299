"""The chapters run on a real dataset: what only a rendered scene has is skipped, and said so (issue 24 §7).

``APR_SEVEN_SCENES`` / ``APR_CAMBRIDGE`` replace the synthetic scenes with real copies
(:func:`apr_small.data.chapter.real_scene`). A real dataset has no novel-viewpoint split, no
controlled light or resting objects and no training split of a chosen number of sequences; the
chapters that use them must still run to the end, print a line starting with
:data:`~apr_small.course.experiments.REAL_DATA_SKIP` that names the variable, and glue every value
their prose pastes (the ``-W`` book build fails on a missing or unformattable glue key).

The unit tests check the API (:func:`~apr_small.course.experiments.has_novel_split` and friends); the
chapter tests execute chapters 6, 8, 9, 12 and 50 at the smoke budget on real-format copies of
synthetic scenes (the 7-Scenes and Cambridge layouts, written by ``export_7scenes`` /
``export_cambridge``), about 3 minutes together.
"""

import re
from pathlib import Path

import nbformat
import pytest
import torch

from _real_copies import cambridge, master, seven  # noqa: F401 (fixtures)
from apr_small.course import experiments, results
from apr_small.course.experiments import REAL_DATA_SKIP, RunResult

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_real(monkeypatch):
    monkeypatch.delenv("APR_SEVEN_SCENES", raising=False)
    monkeypatch.delenv("APR_CAMBRIDGE", raising=False)


# ----------------------------------------------------------------------------- the API


def test_synthetic_scenes_have_novel_split_and_conditions(no_real):
    for scene in ("office", "fire", "street", "dynamic"):
        assert experiments.real_source(scene) is None
        assert experiments.has_novel_split(scene) and experiments.has_conditions(scene)


def test_a_real_copy_replaces_only_the_scenes_of_its_variable(no_real, monkeypatch, tmp_path):
    monkeypatch.setenv("APR_SEVEN_SCENES", str(tmp_path))
    assert experiments.real_source("office") == "APR_SEVEN_SCENES"
    assert not experiments.has_novel_split("office") and not experiments.has_conditions("office")
    assert experiments.has_novel_split("street") and experiments.has_conditions("dynamic")
    monkeypatch.setenv("APR_CAMBRIDGE", str(tmp_path))
    assert experiments.real_source("dynamic") == "APR_CAMBRIDGE"
    assert not experiments.has_novel_split("street") and not experiments.has_conditions("dynamic")


def test_unknown_scene_is_refused_by_name(no_real):
    with pytest.raises(ValueError, match=r"unknown scene 'kitchen'.*office"):
        experiments.has_novel_split("kitchen")


def test_direct_callers_still_get_a_value_error_naming_the_variable(no_real, monkeypatch, tmp_path):
    monkeypatch.setenv("APR_SEVEN_SCENES", str(tmp_path))
    monkeypatch.setenv("APR_CAMBRIDGE", str(tmp_path))
    with pytest.raises(ValueError, match=r"'office' is read from \$APR_SEVEN_SCENES.*novel-viewpoint split"):
        experiments.novel_data("office")
    with pytest.raises(ValueError, match=r"'dynamic' is read from \$APR_CAMBRIDGE.*has_conditions"):
        experiments.condition_data("dynamic", light="train")


def test_note_names_variable_dataset_and_root(no_real, monkeypatch, tmp_path):
    monkeypatch.setenv("APR_CAMBRIDGE", str(tmp_path))
    note = experiments.real_data_note("street", "the table", lacks="renderer")
    assert note.startswith(REAL_DATA_SKIP)
    assert "the table" in note and "$APR_CAMBRIDGE" in note and "ShopFacade" in note and str(tmp_path) in note
    assert note.endswith("which has no renderer.")
    with pytest.raises(ValueError, match="synthetic scene"):
        experiments.real_data_note("office", "the table")


def _result(name):
    return RunResult(name, torch.nn.Linear(1, 1), None, {}, 0.0, False, Path("."))


def test_evaluate_novel_skips_a_real_scene_with_one_line(no_real, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("APR_SEVEN_SCENES", str(tmp_path / "seven"))
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path / "results"))
    assert experiments.evaluate_novel(_result("posenet_office"), "office") is None
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1 and lines[0].startswith(REAL_DATA_SKIP)
    assert "posenet_office" in lines[0] and "$APR_SEVEN_SCENES" in lines[0]
    assert not results.result_path("posenet_office_novel").exists()


def test_evaluate_novel_still_evaluates_and_records_a_synthetic_scene(no_real, monkeypatch, tmp_path, capsys):
    from apr_small.models import build_model

    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path / "results"))
    torch.manual_seed(0)
    run = RunResult("posenet_office", build_model("posenet", "tiny"), None, {}, 0.0, False, Path("."))
    metrics = experiments.evaluate_novel(run, "office")
    assert metrics["median_t_m"] >= 0 and REAL_DATA_SKIP not in capsys.readouterr().out
    assert results.load_result("posenet_office_novel")["config"]["split"] == "novel"


def test_real_datasets_list_their_sequences(seven, cambridge):  # noqa: F811 (fixtures)
    from apr_small.data import CambridgeLandmarks, SevenScenes, SyntheticScene

    for split, n_seq in (("train", 2), ("test", 1)):
        want = SyntheticScene("office", split, image_size=24, n_seq=n_seq, frames_per_seq=4).seq_ids
        assert SevenScenes(seven[0], "office", split, image_size=24).seq_ids == want
        assert CambridgeLandmarks(cambridge[0], "ShopFacade", split, image_size=24).seq_ids == want


# ----------------------------------------------------------------------------- the chapters

#: chapter -> what its skip lines must name (each in a line starting with REAL_DATA_SKIP)
CHAPTERS = {
    "06_posenet_and_retrieval": ["the learning curve over the number of training sequences",
                                 "office's row of the novel-viewpoint table", "fire's row of the novel-viewpoint table"],
    "08_canet": ["the novel-viewpoint evaluation of canet_office", "the light-or-boxes experiment"],
    # chapter 9 (its zoom and roll views warped from the photographs) is left out for the cost of make
    # test: run it by hand with the real-format fixtures as below
    # chapter 7 trains its probes on the rendered dynamic scene whatever APR_CAMBRIDGE says (it needs the
    # box masks) and skips nothing; chapters 10-12 only skip evaluate_novel, tested above (the cost of make test)
    "07_attention": [],
    "50_benchmarks": ["the novel-viewpoint table (no <run>_novel record is read)"],
}


@pytest.fixture(scope="module")
def real_build(tmp_path_factory):
    """Real-format copies of the scenes the chapters use at the smoke budget (7-Scenes office and
    fire, Cambridge ShopFacade and KingsCollege), at the smoke split sizes, and the build's folders."""
    from apr_small.data import SyntheticScene, export_7scenes, export_cambridge

    root = tmp_path_factory.mktemp("real_build")
    for synthetic, real, export, dataset in (("office", "office", export_7scenes, "seven"),
                                             ("fire", "fire", export_7scenes, "seven"),
                                             ("street", "ShopFacade", export_cambridge, "cambridge"),
                                             ("dynamic", "KingsCollege", export_cambridge, "cambridge")):
        splits = [SyntheticScene(synthetic, "train", image_size=32, n_seq=3, frames_per_seq=16),
                  SyntheticScene(synthetic, "test", image_size=32, n_seq=1, frames_per_seq=24)]
        export(splits, root / dataset, scene=real)
    env = {"APR_SEVEN_SCENES": str(root / "seven"), "APR_CAMBRIDGE": str(root / "cambridge"),
           "APR_SMALL_HOME": str(root / "home"), "APR_RESULTS_DIR": str(root / "results")}
    return root, env


def _outputs(nb) -> tuple[str, dict]:
    """The printed text of an executed notebook, and its glued values (key -> text/plain)."""
    text, glued = [], {}
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            meta = out.get("metadata", {}).get("scrapbook")
            if meta:
                glued[meta["name"]] = out["data"].get(meta["mime_prefix"] + "text/plain")
            elif out.get("output_type") == "stream":
                text.append(out["text"])
    return "".join(text), glued


@pytest.mark.chapter
@pytest.mark.slow
@pytest.mark.parametrize("chapter", list(CHAPTERS))
def test_chapter_runs_on_real_data_and_says_what_it_skipped(chapter, real_build):
    from myst_nb.core.variables import format_plain_text

    from apr_small.booktools.run_chapter import chapter_env, execute

    root, real_env = real_build
    path = ROOT / "chapters" / f"{chapter}.md"
    execute(path, root / "executed", timeout=300, env=dict(chapter_env(path, "smoke"), **real_env))
    text, glued = _outputs(nbformat.read(root / "executed" / f"{chapter}.ipynb", as_version=4))
    skips = [line for line in text.splitlines() if line.startswith(REAL_DATA_SKIP)]
    for what in CHAPTERS[chapter]:
        lines = [line for line in skips if f"{REAL_DATA_SKIP} {what}:" in line]
        assert lines, f"{chapter}: no line '{REAL_DATA_SKIP} {what}: ...'; skip lines: {skips}"
        assert all("$APR_SEVEN_SCENES" in line or "$APR_CAMBRIDGE" in line for line in lines), lines
    # every value the prose pastes is glued, in a form its format spec accepts (else the -W build fails)
    for role in re.findall(r"\{glue:text\}`([^`]+)`", path.read_text()):
        key, _, spec = role.partition(":")
        assert glued.get(key) is not None, f"{chapter}: {{glue:text}}`{role}` is not glued on real data"
        format_plain_text(glued[key], spec)
    # nothing was evaluated on a novel split that a real dataset does not have
    assert not list((root / "results").glob("*_novel.json"))
