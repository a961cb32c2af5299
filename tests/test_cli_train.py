"""The training command ``python -m apr_small.train`` (apr_small.course.cli): runs, resumes, errors, torchrun."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import apr_small.train as train_module
from apr_small.course import experiments, protocols
from apr_small.course.cli import main, plan
from apr_small.data import SyntheticScene, export_7scenes, export_cambridge

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--model", "posenet", "--scene", "office", "--budget", "smoke", "--no-progress"]


def run(out, *extra, base=BASE):
    return main([*base, "--out", str(out), *extra])


def result(out, name="posenet_office_seed0"):
    return json.loads((Path(out) / f"{name}.json").read_text())


def test_run_writes_metrics_refuses_a_rerun_and_resume_does_not_train(tmp_path, capsys):
    assert run(tmp_path, "--epochs", "1") == 0
    r = result(tmp_path)
    n_test = len(experiments.scene_data("office")[1])
    assert r["metrics"]["n"] == n_test and len(r["metrics"]["t_err_m"]) == n_test
    assert r["metrics"]["median_t_m"] > 0 and "t_pred" not in r["metrics"]
    assert r["args"]["epochs"] == 1 and r["args"]["batch_size"] == protocols.STANDARD_FIT["batch_size"]
    assert r["config"]["epochs_trained_now"] == 1 and r["train_s"] > 0
    ckpt = tmp_path / "checkpoints" / "posenet_office_seed0" / "last.pt"
    blob, record = ckpt.read_bytes(), (tmp_path / "posenet_office_seed0.json").read_bytes()
    assert "epoch 1/1 | loss" in capsys.readouterr().out  # one line of metrics per epoch

    assert run(tmp_path, "--epochs", "1") == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--resume" in err and "another --out" in err
    assert (tmp_path / "posenet_office_seed0.json").read_bytes() == record

    assert run(tmp_path, "--epochs", "1", "--resume") == 0
    again = result(tmp_path)
    assert again["config"]["epochs_trained_now"] == 0 and again["config"]["measured"]["steps"] == 0
    assert ckpt.read_bytes() == blob  # not trained, not rewritten
    assert again["metrics"] == r["metrics"] and again["train_s"] == r["train_s"]
    assert "nothing trained now" in capsys.readouterr().out


def test_defaults_are_the_books_baseline_run(tmp_path, monkeypatch):
    """Without --epochs/--lr/--batch-size the command trains experiments.baseline's run: same numbers, same key."""
    # a private run cache: the session's may hold this baseline trained by a chapter's kernel at
    # another torch thread count (make test gives each worker one thread), whose sums round otherwise
    monkeypatch.setenv("APR_SMALL_HOME", str(tmp_path / "home"))
    assert run(tmp_path) == 0
    book = experiments.baseline("office")
    r = result(tmp_path)
    assert r["args"]["epochs"] == book.history.epochs
    assert r["metrics"]["t_err_m"] == book.metrics["t_err_m"]
    assert r["metrics"]["r_err_deg"] == book.metrics["r_err_deg"]
    recorded = experiments.protocol_plan("posenet", "office").key
    assert r["config"]["key"] == recorded == book.checkpoint_dir.name.rsplit("-", 1)[1]
    assert r["config"]["protocol"] == "posenet"


def test_overrides_make_another_run_key(tmp_path):
    base = ["--model", "transapr", "--scene", "office", "--budget", "smoke", "--out", str(tmp_path)]
    default = plan(base)
    assert default.fit_kwargs["lr"] == protocols.PROTOCOLS["transapr"].lr == 1e-3  # chapter 11's rate, not 2e-3
    assert not (tmp_path).exists() or not any(tmp_path.iterdir())  # plan() writes nothing
    for extra in (["--lr", "2e-3"], ["--batch-size", "8"], ["--epochs", "1"], ["--seed", "1"]):
        assert plan(base + extra).key != default.key, extra
    assert plan(base + ["--run", "other_name"]).key == default.key  # the key says what is trained, not its name


def test_variant_builds_another_member_of_the_family(tmp_path, capsys):
    base = ["--model", "canet", "--scene", "office", "--budget", "smoke", "--no-progress", "--out", str(tmp_path)]
    p = plan(base + ["--variant", "cam"])
    assert p.name == "canet_cam_office_seed0" and p.model.variant == "cam"
    assert p.config["n_params"] != plan(base).config["n_params"]
    assert main(base + ["--variant", "no_such_variant"]) == 2
    err = capsys.readouterr().err
    assert "--variant no_such_variant" in err and "cam_dam" in err  # the known variants are named
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


def test_rgbd_protocol_needs_depth(real_copies, tmp_path, capsys):
    root, _ = real_copies
    argv = ["--model", "cohatnet", "--cambridge", str(root / "cambridge"), "--scene", "ShopFacade", "--budget", "smoke",
            "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "RGB-D" in err and "no depth" in err and not (tmp_path / "out").exists()
    p = plan(["--model", "cohatnet", "--scene", "office", "--budget", "smoke", "--out", str(tmp_path)])
    assert p.name == "cohatnet_rgbd_office_seed0" and p.model.in_channels == 4


def test_an_interrupted_run_continues_with_resume(tmp_path, monkeypatch, capsys):
    real_fit = train_module.fit

    def fit_stopped_after_one_epoch(*args, callback=None, **kw):
        def stop(epoch, history):
            callback(epoch, history)
            raise KeyboardInterrupt

        return real_fit(*args, callback=stop, **kw)

    monkeypatch.setattr(train_module, "fit", fit_stopped_after_one_epoch)
    assert run(tmp_path, "--epochs", "2") == 130
    assert "--resume" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.json"))  # no result of an unfinished run
    monkeypatch.setattr(train_module, "fit", real_fit)
    assert run(tmp_path, "--epochs", "2") == 2
    assert "unfinished run" in capsys.readouterr().err
    assert run(tmp_path, "--epochs", "2", "--resume") == 0
    resumed = result(tmp_path)
    assert resumed["config"]["epochs_trained_now"] == 1 and resumed["config"]["measured"]["steps"] == 1
    assert run(tmp_path / "whole", "--epochs", "2") == 0
    assert resumed["metrics"]["t_err_m"] == result(tmp_path / "whole")["metrics"]["t_err_m"]  # bit-identical
    assert run(tmp_path, "--epochs", "3", "--resume") == 2  # another run's checkpoint: refused, named
    assert "different run" in capsys.readouterr().err


@pytest.fixture(scope="module")
def real_copies(tmp_path_factory):
    """Tiny 7-Scenes and Cambridge copies written by the exporters (as tests/test_data.py does)."""
    root = tmp_path_factory.mktemp("real")
    tr = SyntheticScene("office", "train", image_size=32, n_seq=2, frames_per_seq=6)
    te = SyntheticScene("office", "test", image_size=32, n_seq=1, frames_per_seq=6)
    export_7scenes([tr, te], root / "7scenes")
    export_cambridge([tr, te], root / "cambridge", scene="ShopFacade")
    return root, len(te)


@pytest.mark.parametrize("flag, scene", [("--seven-scenes", "office"), ("--cambridge", "ShopFacade")])
def test_real_dataset_flags(real_copies, tmp_path, flag, scene):
    root, n_test = real_copies
    folder = root / ("7scenes" if flag == "--seven-scenes" else "cambridge")
    base = ["--model", "posenet", flag, str(folder), "--scene", scene, "--budget", "smoke", "--no-progress"]
    assert main([*base, "--out", str(tmp_path), "--epochs", "1"]) == 0
    r = result(tmp_path, f"posenet_{scene}_seed0")
    assert r["metrics"]["n"] == n_test and r["config"]["n_train"] == 12
    assert r["args"][flag[2:].replace("-", "_")] == str(folder)


@pytest.mark.parametrize("model, sample", [("transapr", "centred windows"), ("mvgnn", "groups of 4 views")])
def test_sequence_and_multi_view_models_train_as_their_chapters(tmp_path, model, sample):
    base = ["--model", model, "--scene", "office", "--budget", "smoke", "--no-progress"]
    assert main([*base, "--out", str(tmp_path), "--epochs", "1"]) == 0
    r = result(tmp_path, f"{model}_office_seed0")
    assert r["metrics"]["n"] == len(experiments.scene_data("office")[1])  # every test frame scored once
    assert sample in r["config"]["samples"]
    frames = 3 if model == "transapr" else 4
    assert r["args"]["batch_size"] * frames <= protocols.STANDARD_FIT["batch_size"] + frames  # ~images per step
    assert r["args"]["batch_size"] == protocols.PROTOCOLS[model].batch_size
    assert r["args"]["lr"] == protocols.PROTOCOLS[model].lr


def _errors():
    return [
        (["--model", "posenett", "--scene", "office"], ["unknown model 'posenett'", "posenet, transapr"]),
        (["--model", "posenet", "--scene", "garden"], ["unknown scene 'garden'", "office, fire"]),
        (["--model", "posenet", "--seven-scenes", "{tmp}/no_such", "--scene", "office"],
         ["7-Scenes folder", "no_such does not exist"]),
        (["--model", "posenet", "--cambridge", "{tmp}", "--scene", "ShopFacade"],
         ["unknown Cambridge scene 'ShopFacade'", "KingsCollege"]),
        (["--model", "posenet", "--scene", "office", "--epochs", "0"], ["--epochs", ">= 1, got 0"]),
        (["--model", "posenet", "--scene", "office", "--batch-size", "0"], ["--batch-size", ">= 1"]),
        (["--model", "posenet", "--scene", "office", "--lr", "0"], ["--lr", "> 0"]),
        (["--model", "posenet", "--scene", "office", "--seed", "-1"], ["--seed", ">= 0"]),
        (["--model", "posenet", "--scene", "office", "--run", "a/b"], ["--run 'a/b'"]),
        (["--model", "posenet", "--scene", "office", "--size", "huge"], ["--size", "'huge'"]),
    ]


@pytest.mark.parametrize("argv, words", _errors())
def test_bad_input_is_one_clear_message_exit_2_and_nothing_written(tmp_path, capsys, argv, words):
    out = tmp_path / "out"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main([*argv, "--out", str(out), "--budget", "smoke", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("python -m apr_small.train: error:")
    for w in words:
        assert w in err
    assert not out.exists()


def test_unwritable_out_is_refused_before_training(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert run(blocker / "out") == 2  # a folder under a file: not writable, even as root
    err = capsys.readouterr().err
    assert "not a writable folder" in err and str(blocker / "out") in err


def test_help_states_the_protocol_defaults(capsys):
    assert main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"protocol: {protocols.STANDARD_FIT['batch_size']} images" in text
    assert f"protocol: {protocols.STANDARD_FIT['lr']:g}; transapr {protocols.PROTOCOLS['transapr'].lr:g}" in text
    assert "book 1000" in text and "--variant" in text


@pytest.mark.slow
def test_torchrun_two_processes_write_one_result_with_the_global_batch(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "apr_small.train", *BASE, "--epochs", "2", "--out", str(tmp_path / "ddp")]
    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-2000:]
    assert [p.name for p in (tmp_path / "ddp").glob("*.json")] == ["posenet_office_seed0.json"]
    assert done.stdout.count("epoch 2/2") == 1  # only rank 0 prints
    r = result(tmp_path / "ddp")
    assert run(tmp_path / "one", "--epochs", "2") == 0
    single = result(tmp_path / "one")
    batch = protocols.STANDARD_FIT["batch_size"]
    assert r["config"]["world_size"] == 2 and r["config"]["measured"]["batch_per_process"] == batch // 2
    assert single["config"]["measured"]["batch_per_process"] == batch
    assert r["config"]["measured"]["steps"] == single["config"]["measured"]["steps"]  # same global batch, same steps
    assert r["metrics"]["n"] == single["metrics"]["n"]
