"""Issue 23, section 7: small things users of the training command meet, and the README's exit codes.

An invalid APR_BUDGET or an overflowing seed, a batch larger than the training set, a
non-finite learning rate, Ctrl-C while evaluating, an unreadable results file; and every exit
status the README documents is the one the command gives."""

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import apr_small.train as train_module
from apr_small import config
from apr_small.course import cli, results
from apr_small.course.cli import EXIT_CODES, main
from apr_small.train.distributed import PeerTimeout

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--model", "posenet", "--scene", "office", "--budget", "smoke", "--no-progress", "--epochs", "1"]
RUN = "posenet_office_seed0"


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("python -m apr_small.train: error:"), err
    return err


# ----------------------------------------------------------------------------- budget and seed


def test_an_invalid_apr_budget_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("APR_BUDGET", "huge")
    with pytest.raises(ValueError, match=r"APR_BUDGET='huge' is not a budget; use one of smoke, book, full"):
        config.budget()
    argv = [a for a in BASE if a not in ("--budget", "smoke")]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = one_error_line(capsys)
    assert "APR_BUDGET='huge'" in err and "smoke, book, full" in err and not (tmp_path / "out").exists()
    assert main([*BASE, "--out", str(tmp_path / "out"), "--help"]) == 0  # --budget smoke would hold: no error


@pytest.mark.parametrize("seed", [str(2**32), str(2**64), "1" + "0" * 30])
def test_a_seed_that_overflows_is_one_line_and_exit_2(tmp_path, capsys, seed):
    assert main([*BASE, "--seed", seed, "--out", str(tmp_path / "out")]) == 2
    err = one_error_line(capsys)
    assert "--seed" in err and f"<= {config.MAX_SEED}" in err and not (tmp_path / "out").exists()


def test_seed_everything_refuses_seeds_outside_its_range():
    for bad in (-1, 2**32, 2**64, 1.5, True):
        with pytest.raises(ValueError, match=r"is not a seed; use an integer from 0 to 4294967295"):
            config.seed_everything(bad)
    config.seed_everything(config.MAX_SEED)  # the largest is fine


def test_the_largest_seed_plans_a_run(tmp_path):
    assert cli.plan([*BASE, "--seed", str(config.MAX_SEED), "--out", str(tmp_path)]).seed == config.MAX_SEED


# ----------------------------------------------------------------------------- batch and learning rate


def test_a_batch_larger_than_the_training_set_records_the_batch_that_ran(tmp_path, capsys):
    assert main([*BASE, "--batch-size", "1000", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / f"{RUN}.json").read_text())
    n = r["config"]["n_train"]
    assert n < 1000
    assert r["args"]["batch_size"] == n and r["args"]["batch_size_asked"] == 1000
    assert r["config"]["fit"]["batch_size"] == n == r["config"]["measured"]["batch_per_process"]
    assert f"batch {n} (--batch-size 1000 is more than the {n} training samples" in capsys.readouterr().out


def test_a_batch_that_fits_records_no_asked_batch(tmp_path):
    assert main([*BASE, "--batch-size", "16", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / f"{RUN}.json").read_text())
    assert r["args"]["batch_size"] == 16 and "batch_size_asked" not in r["args"]


@pytest.mark.parametrize("lr", ["inf", "-inf", "nan", "Infinity"])
def test_a_non_finite_learning_rate_is_refused(tmp_path, capsys, lr):
    assert main([*BASE, f"--lr={lr}", "--out", str(tmp_path / "out")]) == 2
    err = one_error_line(capsys)
    assert "--lr" in err and "finite" in err and not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- Ctrl-C while evaluating


_INTERRUPTED_WHILE_EVALUATING = """
    import os, signal, sys, time
    import apr_small.course.experiments as experiments
    from apr_small.course.cli import main

    def interrupted(self, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C
        time.sleep(60)

    experiments.RunPlan.metrics = interrupted
    sys.exit(main(sys.argv[1:]))
"""


def test_ctrl_c_while_evaluating_exits_130_and_keeps_the_checkpoint(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(_INTERRUPTED_WHILE_EVALUATING), *BASE,
                           "--out", str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 130, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert "interrupted before the result was written" in done.stderr and "--resume" in done.stderr
    ckpt = out / "checkpoints" / RUN / "last.pt"
    assert ckpt.exists() and str(ckpt) in done.stderr and not (out / f"{RUN}.json").exists()
    assert not (out / f"{RUN}.lock").exists()
    assert main([*BASE, "--out", str(out), "--resume"]) == 0  # evaluated without training again
    assert json.loads((out / f"{RUN}.json").read_text())["config"]["epochs_trained_now"] == 0


# ----------------------------------------------------------------------------- results files


def test_an_unreadable_results_file_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path))
    (tmp_path / "broken.json").write_text('{"name": "broken", ')
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "broken.json")) + r" is not valid JSON .*line 1"):
        results.load_result("broken")
    (tmp_path / "a_list.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"a_list.json holds a JSON list, not a record"):
        results.load_result("a_list")


def test_the_build_report_fails_on_an_unreadable_results_file(tmp_path, monkeypatch):
    from apr_small.booktools.sphinx.runs import collect_runs

    monkeypatch.setenv("APR_RESULTS_DIR", str(tmp_path))
    results.save_result("fine", {"median_t_m": 1.0}, {"steps": 1})
    assert collect_runs() == {}  # not of this code version: left out, as before
    (tmp_path / "broken.json").write_bytes(b"\x00\x01 not json")
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "broken.json"))):
        collect_runs()


# ----------------------------------------------------------------------------- the README's exit codes


def _readme_exit_codes() -> dict[int, str]:
    text = (ROOT / "README.md").read_text()
    table = text[text.index("| status | meaning |"):].split("\n\n", 1)[0]
    return {int(m[1]): m[2] for m in re.finditer(r"^\| (\d+) \| (.*) \|$", table, re.M)}


def _produce(code: int, out: Path, monkeypatch) -> int:
    """Make the command exit with ``code`` the way a user would meet it."""
    if code == 0:
        return main([*BASE, "--out", str(out)])
    if code == 1:  # a learning rate so large that the model's predictions are not finite
        return main([*BASE, "--lr", "1e30", "--out", str(out)])
    if code == 2:
        return main([*BASE, "--model", "posenett", "--out", str(out)])
    if code == 3:
        def stopped(*args, **kw):
            raise PeerTimeout("rank 0: rank 1 stopped answering", [1])
        monkeypatch.setattr(train_module, "fit", stopped)
        return main([*BASE, "--out", str(out)])
    if code == 130:
        def interrupted(*args, **kw):
            raise KeyboardInterrupt
        monkeypatch.setattr(train_module, "fit", interrupted)
        return main([*BASE, "--out", str(out)])
    raise AssertionError(f"the README documents exit status {code}, which this test cannot produce")


def test_the_readme_documents_every_exit_status_and_each_is_produced(tmp_path, monkeypatch, capsys):
    documented = _readme_exit_codes()
    assert sorted(documented) == sorted(EXIT_CODES) == [0, 1, 2, 3, 130]
    for code in documented:
        with monkeypatch.context() as m:
            assert _produce(code, tmp_path / str(code), m) == code, code
    err = capsys.readouterr().err
    assert "training diverged: its median test errors are not finite" in err
    assert not (tmp_path / "1" / f"{RUN}.json").exists()  # a diverged run records no result


def test_help_lists_the_exit_statuses(capsys):
    assert main(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for code in EXIT_CODES:
        assert f"{code} " in text
    assert "3 a process of a data-parallel run stopped answering" in text


def test_the_largest_seed_does_not_repeat_a_smaller_one():
    """NumPy takes 32-bit seeds: every accepted seed gives NumPy numbers of its own."""
    import numpy as np

    config.seed_everything(config.MAX_SEED)
    a = np.random.rand(3)
    config.seed_everything(config.MAX_SEED % 2**31)
    assert not np.array_equal(a, np.random.rand(3))
