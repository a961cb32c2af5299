"""Issue 23, section 4: the training command and the file writers never lose a result or a checkpoint.

Two runs of one run, --resume after a deleted checkpoint, a full disk, run names that leave
--out, and a live writer's temporary file."""

import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import apr_small.io as io_mod
import apr_small.train.checkpoint as checkpoint_mod
from apr_small.course import cli
from apr_small.io import LockHeld, atomic_write, exclusive_lock
from apr_small.train import load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--model", "posenet", "--scene", "office", "--budget", "smoke", "--no-progress", "--epochs", "1"]
RUN = "posenet_office_seed0"
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


def run(out, *extra):
    return cli.main([*BASE, "--out", str(out), *extra])


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("python -m apr_small.train: error:"), err
    assert "Traceback" not in err
    return err


def _start(code: str, *args) -> subprocess.Popen:
    """A Python child running ``code``; it prints one line when it is ready."""
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *map(str, args)], env=ENV,
                            stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.fixture
def finished(tmp_path_factory):
    """A finished one-epoch run: its --out folder, result bytes and checkpoint bytes."""
    out = tmp_path_factory.mktemp("finished")
    assert run(out) == 0
    return out


# ----------------------------------------------------------------------------- two runs of one run


def test_a_second_run_of_a_run_in_progress_exits_2_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "out"
    holder = _start("""
        import sys
        from pathlib import Path
        from apr_small.io import exclusive_lock
        with exclusive_lock(Path(sys.argv[1])):
            print("ready", flush=True)
            sys.stdin.readline()
    """, out / f"{RUN}.lock")
    try:
        assert run(out) == 2
        err = one_error_line(capsys)
        assert f"pid {holder.pid} on host" in err and "started" in err and f"{RUN}.lock" in err
        assert "another process" in err
        assert not (out / f"{RUN}.json").exists() and not (out / "checkpoints" / RUN / "last.pt").exists()
    finally:
        holder.communicate("\n", timeout=30)
    assert run(out) == 0  # the holder is gone: the run trains
    assert (out / f"{RUN}.json").exists() and not (out / f"{RUN}.lock").exists()  # the lock goes with the run


def test_a_run_that_finished_while_this_one_loaded_its_data_is_not_overwritten(tmp_path, monkeypatch, capsys):
    """The existence check is made again under the lock: a run that another command finished
    after this one's first check (while it loaded its data) is refused, not trained over."""
    out = tmp_path / "out"
    real_prepare = cli._prepare

    def prepare_while_another_finishes(args, world):
        job = real_prepare(args, world)
        job.json_path.parent.mkdir(parents=True, exist_ok=True)
        job.json_path.write_text('{"the other run": 1}')
        return job

    monkeypatch.setattr(cli, "_prepare", prepare_while_another_finishes)
    assert run(out) == 2
    assert "already exists" in one_error_line(capsys)
    assert (out / f"{RUN}.json").read_text() == '{"the other run": 1}'
    assert not (out / "checkpoints" / RUN).exists()


def test_exclusive_lock_is_exclusive_and_removed_after(tmp_path):
    lock = tmp_path / "x.lock"
    with exclusive_lock(lock):
        assert "pid" in lock.read_text() and str(os.getpid()) in lock.read_text()
        with pytest.raises(LockHeld) as held:
            with exclusive_lock(lock):
                pass
        assert f"pid {os.getpid()}" in held.value.holder
    assert not lock.exists()
    with exclusive_lock(lock):  # free again
        pass


# ----------------------------------------------------------------------------- --resume without checkpoint


def test_resume_after_the_checkpoint_was_deleted_keeps_the_result(finished, capsys):
    record = (finished / f"{RUN}.json").read_bytes()
    (finished / "checkpoints" / RUN / "last.pt").unlink()
    assert run(finished) == 2  # without --resume: the message does not promise that --resume loads it
    err = one_error_line(capsys)
    assert "already exists" in err and "is gone" in err and "cannot load it" in err
    assert run(finished, "--resume") == 2  # with it: refused, not retrained over the result
    err = one_error_line(capsys)
    assert "does not" in err and "overwrite" in err and f"delete {finished / RUN}.json" in err
    assert (finished / f"{RUN}.json").read_bytes() == record
    assert not (finished / "checkpoints" / RUN / "last.pt").exists()


# ----------------------------------------------------------------------------- a full disk


def _usage(free: int):
    return lambda path: shutil._ntuple_diskusage(10**12, 10**12 - free, free)


def test_a_checkpoint_that_does_not_fit_is_refused_before_writing_and_the_old_one_is_kept(tmp_path, monkeypatch):
    target = tmp_path / "last.pt"
    save_checkpoint(target, {"epoch": 1, "x": list(range(1000))})
    old = target.read_bytes()
    monkeypatch.setattr(checkpoint_mod.shutil, "disk_usage", _usage(len(old) // 2))  # room for half a copy
    with pytest.raises(OSError) as err:
        save_checkpoint(target, {"epoch": 2, "x": list(range(1000))})
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert "needs" in err.value.strerror and "is free" in err.value.strerror and "is kept" in err.value.strerror
    assert target.read_bytes() == old and not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]


def test_a_disk_that_fills_during_a_write_keeps_the_old_file_and_names_the_path(tmp_path):
    target = tmp_path / "cache.bin"
    atomic_write(target, lambda f: f.write(b"old"))

    def full(f):
        f.write(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError) as err:
        atomic_write(target, full)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["cache.bin"]


def test_no_room_for_the_checkpoint_exits_2_naming_the_path_and_the_space(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(checkpoint_mod.shutil, "disk_usage", _usage(1000))
    assert run(tmp_path / "out") == 2
    err = one_error_line(capsys)
    assert "No space left on device" in err and str(tmp_path / "out" / "checkpoints" / RUN) in err
    assert "MB free" in err  # the space needed
    assert not (tmp_path / "out" / f"{RUN}.json").exists()


def test_no_space_for_the_result_exits_2_naming_it_and_keeps_the_checkpoint(tmp_path, monkeypatch, capsys):
    real = io_mod.atomic_write

    def full_for_results(path, write):
        def fail(f):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, fail if str(path).endswith(".json") else write)

    monkeypatch.setattr(io_mod, "atomic_write", full_for_results)
    out = tmp_path / "out"
    assert run(out) == 2
    err = one_error_line(capsys)
    assert "No space left on device" in err and str(out / f"{RUN}.json") in err
    assert (out / "checkpoints" / RUN / "last.pt").exists() and not (out / f"{RUN}.json").exists()
    assert not list(out.glob(".*.tmp"))
    monkeypatch.setattr(io_mod, "atomic_write", real)
    assert run(out, "--resume") == 0  # space again: the trained run is loaded and recorded
    assert json.loads((out / f"{RUN}.json").read_text())["config"]["epochs_trained_now"] == 0


def test_a_full_disk_during_training_exits_2_and_resume_continues(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    real_save = checkpoint_mod.save_checkpoint
    import apr_small.train.engine as engine

    def full_at_epoch_2(path, state):
        if state["epoch"] == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real_save(path, state)

    monkeypatch.setattr(engine, "save_checkpoint", full_at_epoch_2)
    assert cli.main([*BASE[:-1], "2", "--out", str(out)]) == 2
    err = one_error_line(capsys)
    assert "No space left on device" in err and "--resume" in err and "last.pt" in err
    assert load_checkpoint(out / "checkpoints" / RUN / "last.pt")["epoch"] == 1  # the good one is kept
    monkeypatch.setattr(engine, "save_checkpoint", real_save)
    assert cli.main([*BASE[:-1], "2", "--out", str(out), "--resume"]) == 0
    assert json.loads((out / f"{RUN}.json").read_text())["config"]["epochs_trained_now"] == 1


# ----------------------------------------------------------------------------- run names


@pytest.mark.parametrize("name", ["..", ".", ".hidden", "a/b", "../x", "x/..", ""])
def test_run_names_that_are_not_plain_file_names_are_refused(tmp_path, capsys, name):
    out = tmp_path / "deep" / "out"
    assert run(out, "--run", name) == 2
    assert "--run" in one_error_line(capsys)
    assert not (tmp_path / "deep").exists()  # nothing written, inside --out or above it


# ----------------------------------------------------------------------------- a live writer's temporary


_SLOW_WRITER = """
    import sys
    from pathlib import Path
    from apr_small.io import atomic_write

    def write(f):
        f.write(b"live writer")
        f.flush()
        print("ready", flush=True)
        sys.stdin.readline()  # written, not yet in place

    atomic_write(Path(sys.argv[1]), write)
"""


def test_a_live_writers_temporary_survives_a_clock_step_and_its_write_completes(tmp_path):
    target = tmp_path / "run.json"
    writer = _start(_SLOW_WRITER, target)
    try:
        (tmp, ) = [p for p in tmp_path.iterdir() if p.name.startswith(".run.json.")]
        os.utime(tmp, (time.time() - 7200, time.time() - 7200))  # the clock stepped: it looks two hours old
        atomic_write(target, lambda f: f.write(b"second writer"))  # cleans up the temporaries of run.json
        assert tmp.exists()
    finally:
        out, _ = writer.communicate("\n", timeout=60)
    assert writer.returncode == 0
    assert target.read_bytes() == b"live writer"  # the last one to finish


def test_a_locked_temporary_of_another_host_is_kept_and_an_unlocked_old_one_removed(tmp_path):
    target = tmp_path / "last.pt"
    held = tmp_path / ".last.pt.00000000-1.abcdefgh.tmp"  # another host's writer, still running
    gone = tmp_path / ".last.pt.00000000-2.hgfedcba.tmp"  # another host's writer, gone
    for p in (held, gone):
        p.write_bytes(b"x")
        os.utime(p, (0, 0))
    holder = _start("""
        import fcntl, sys
        f = open(sys.argv[1], "rb")
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        print("ready", flush=True)
        sys.stdin.readline()
    """, held)
    try:
        save_checkpoint(target, {"epoch": 1})
        assert held.exists() and not gone.exists()
    finally:
        holder.communicate("\n", timeout=30)
    save_checkpoint(target, {"epoch": 2})
    assert not held.exists()  # its writer is gone now
