"""Issue 23, section 5: nothing hangs silently.

A stopped DDP worker (the others give up after --ddp-timeout and name it), a killed torchrun
agent (its workers exit with it), and a hanging chapter cell (run_chapter --timeout names the
cell and does not retry the chapter); run_chapter checks every path first and works outside
the repository root."""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

import apr_small.train as train_module
from apr_small.booktools import run_chapter
from apr_small.course.cli import main
from apr_small.train.distributed import PeerTimeout

from _fake_data import PoseColourDataset
from _mini_book import HEADER

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1",
           PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
BASE = ["--model", "posenet", "--scene", "office", "--budget", "smoke", "--no-progress"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gone(pid: int) -> bool:
    """The process ``pid`` has exited (a zombie that nobody reaps counts as exited)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return True
    return state in ("Z", "X")


def _wait_gone(pids, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if all(_gone(p) for p in pids):
            return True
        time.sleep(0.2)
    return all(_gone(p) for p in pids)


def _kill(pids) -> None:
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ----------------------------------------------------------------------------- a stopped DDP worker


def _stopping_worker(rank: int, world: int, port: int, out: str, timeout: float) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from apr_small.models import build_model
    from apr_small.train import fit

    def stop_rank_1(epoch, history):
        if rank == 1 and epoch == 1:
            os.kill(os.getpid(), signal.SIGSTOP)  # as kill -STOP, a debugger or a swapped-out machine would

    start = time.monotonic()
    try:
        fit(build_model("posenet", "tiny"), PoseColourDataset(64, 16, seed=0), epochs=3, batch_size=32, lr=1e-3,
            seed=0, progress=False, callback=stop_rank_1, ddp_timeout=timeout)
        text = "finished"
    except PeerTimeout as err:
        text = f"{time.monotonic() - start:.1f}\n{err.silent}\n{err}"
    Path(out, f"rank{rank}.txt").write_text(text)
    os._exit(0)  # a group broken by a timeout is not freed


@pytest.mark.slow
def test_a_stopped_worker_is_named_by_the_other_after_the_ddp_timeout(tmp_path):
    ctx = mp.start_processes(_stopping_worker, args=(2, _free_port(), str(tmp_path), 3.0), nprocs=2, join=False,
                             start_method="spawn")
    rank0, rank1 = ctx.processes
    try:
        rank0.join(timeout=180)
        assert rank0.exitcode == 0, "rank 0 did not give up"
        seconds, silent, message = (tmp_path / "rank0.txt").read_text().split("\n", 2)
    finally:
        _kill([p.pid for p in ctx.processes])
        rank1.join(timeout=30)
    assert silent == "[1]"
    assert message.startswith("rank 0: rank 1 stopped answering; rank 0 waited 3 s in DDP's broadcast of rank 0's "
                              "buffers (BatchNorm statistics) before a forward at epoch 2")  # what it waited in
    assert "--ddp-timeout" in message  # (the cause torch gives varies: "Timed out ...", "Application timeout ...")
    assert float(seconds) < 120  # not torch's 30 minutes
    assert not (tmp_path / "rank1.txt").exists()


def test_the_cli_passes_ddp_timeout_and_a_stopped_rank_exits_3(tmp_path, monkeypatch, capsys):
    seen = {}

    def fit_that_times_out(*args, ddp_timeout=None, **kw):
        seen["ddp_timeout"] = ddp_timeout
        raise PeerTimeout("rank 0: rank 1 stopped answering; rank 0 waited 7.5 s in the all-reduce", [1])

    monkeypatch.setattr(train_module, "fit", fit_that_times_out)
    assert main([*BASE, "--epochs", "1", "--ddp-timeout", "7.5", "--out", str(tmp_path)]) == 3
    assert seen["ddp_timeout"] == 7.5
    assert "rank 1 stopped answering" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.json")) and not list(tmp_path.glob("*.lock"))


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "soon"])
def test_a_bad_ddp_timeout_is_refused(tmp_path, capsys, value):
    assert main([*BASE, "--ddp-timeout", value, "--out", str(tmp_path / "out")]) == 2
    assert "--ddp-timeout" in capsys.readouterr().err and not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- orphans


_PARENT = """
    import subprocess, sys, time
    child = subprocess.Popen([sys.executable, "-c",
        "import time; from apr_small.train.distributed import exit_with_parent; exit_with_parent(); "
        "print('armed', flush=True); time.sleep(120)"], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "armed"
    print(child.pid, flush=True)
    time.sleep(120)
"""


def test_a_worker_exits_when_its_parent_is_killed():
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(_PARENT)], env=ENV, stdout=subprocess.PIPE,
                              text=True)
    child = int(parent.stdout.readline())
    try:
        assert not _gone(child)
        parent.kill()
        parent.wait(timeout=30)
        assert _wait_gone([child], 10), "the child carried on as an orphan"
    finally:
        _kill([child, parent.pid])


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow
def test_torchrun_workers_exit_when_the_agent_is_killed(tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "apr_small.train", *BASE, "--epochs", "100000", "--out", str(tmp_path / "ddp")]
    agent = subprocess.Popen(cmd, env=ENV, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    workers = []
    try:
        for line in agent.stdout:  # rank 0 prints a line per epoch: both workers are training
            workers = workers or _children(agent.pid)
            if line.startswith("epoch 1/"):
                break
        workers = _children(agent.pid)
        assert len(workers) == 2
        agent.kill()
        agent.wait(timeout=30)
        assert _wait_gone(workers, 15), "torchrun's workers carried on as orphans"
    finally:
        _kill(workers + [agent.pid])


# ----------------------------------------------------------------------------- run_chapter


def _chapter(folder: Path, name: str, *cells: str) -> Path:
    path = folder / f"{name}.md"
    body = "".join(f"\n```{{code-cell}} ipython3\n{c}\n```\n" for c in cells)
    path.write_text(HEADER + f"\n# {name}\n" + body)
    return path


def test_a_hanging_cell_fails_its_chapter_naming_the_cell(tmp_path, capsys):
    ch = _chapter(tmp_path, "01_hang", "x = 1", "import time\n# the cell that hangs\ntime.sleep(600)")
    start = time.monotonic()
    assert run_chapter.main([str(ch), "--timeout", "3", "--out", str(tmp_path / "out")]) == 1
    assert time.monotonic() - start < 120
    err = capsys.readouterr().err
    assert f"{ch}: cell 2 (code cell 2" in err and "ran past the cell timeout of 3 s (--timeout)" in err
    assert "    import time\n    # the cell that hangs\n    time.sleep(600)" in err


def test_read_chapter_notebooks_name_the_line_of_a_hanging_cell(tmp_path):
    ch = _chapter(tmp_path, "01_hang", "import time\ntime.sleep(600)")
    with pytest.raises(run_chapter.ChapterTimeout, match=r"cell 1 \(code cell 1, line 1[0-9] of the file\)"):
        run_chapter.execute(ch, tmp_path / "out", timeout=2, nb=run_chapter.read_chapter(ch))


@pytest.mark.slow
def test_a_chapter_that_timed_out_is_not_retried_one_that_failed_is(tmp_path, capsys):
    tries = tmp_path / "tries.txt"
    log = f"open({str(tries)!r}, 'a').write({{!r}} + ' ')"
    hang = _chapter(tmp_path, "01_hang", log.format("hang"), "import time\ntime.sleep(600)")
    fail = _chapter(tmp_path, "02_fail", log.format("fail"), "raise RuntimeError('a failing cell')")
    with pytest.raises(RuntimeError, match="2 chapter"):
        run_chapter.run_parallel([hang, fail], tmp_path / "out", "smoke", 2, timeout=3)
    assert sorted(tries.read_text().split()) == ["fail", "fail", "hang"]  # the failed one twice, the hung one once
    out = capsys.readouterr().out
    assert "01_hang.md: timed out; not run again" in out and "02_fail.md: failed; it runs again" in out
    assert "time.sleep(600)" in out


def test_every_chapter_path_is_checked_before_any_runs(monkeypatch, capsys):
    ran = []
    monkeypatch.setattr(run_chapter, "execute", lambda path, out, **kw: ran.append(path) or 0.0)
    with pytest.raises(SystemExit) as done:
        run_chapter.main(["chapters/01_rotations.md", "chapters/no_such_chapter.md", "--budget", "smoke"])
    assert done.value.code == 2 and ran == []
    assert "no chapter at chapters/no_such_chapter.md" in capsys.readouterr().err


def test_jobs_work_outside_the_repository_root(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no _toc.yml here
    chapters = [ROOT / "chapters" / "01_rotations.md", ROOT / "chapters" / "50_benchmarks.md"]
    assert run_chapter.run_last(chapters) == {chapters[1]}  # looked up in the chapters' own _toc.yml
    seen = {}

    def run_parallel(chapters, out, budget, jobs, cache, last, timeout):
        seen.update(last=last, timeout=timeout)
        return {c: 1.0 for c in chapters}

    monkeypatch.setattr(run_chapter, "run_parallel", run_parallel)
    assert run_chapter.main([*map(str, chapters), "--jobs", "2", "--budget", "smoke", "--timeout", "60",
                             "--out", str(tmp_path / "out")]) == 0
    assert seen == {"last": {chapters[1]}, "timeout": 60.0}


@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf"])
def test_a_bad_timeout_is_refused(value, capsys):
    with pytest.raises(SystemExit) as done:
        run_chapter.main(["chapters/01_rotations.md", "--timeout", value])
    assert done.value.code == 2 and "--timeout" in capsys.readouterr().err
