"""Files that are never half-written, and locks that a crash cannot leave behind.

:func:`atomic_write` writes results, checkpoints and scene caches alike: a reader sees the
old file or the new one, never a mixture. :func:`file_lock` lets chapters executed in
parallel wait for each other's scene or training run instead of doing it twice.
"""

from __future__ import annotations

import hashlib
import os
import re
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

__all__ = ["atomic_write", "atomic_write_text", "file_lock", "remove_stale_temporaries", "STALE_TMP_AGE_S"]

#: a temporary file of :func:`atomic_write` untouched for this long is stale, whoever wrote it
STALE_TMP_AGE_S = 3600.0
_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
_TMP_MIDDLE = re.compile(r"^(?P<host>[0-9a-f]{8})-(?P<pid>[0-9]+)\.[A-Za-z0-9_]+$")


def _umask() -> int:
    """The process's umask (read from /proc where possible: setting it to read it is not thread-safe)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove the temporary files ``.<name>.<host>-<pid>.<random>.tmp`` that :func:`atomic_write`
    left beside ``path`` when its writer was killed; return the removed paths.

    A temporary is stale when its writer ran on this host and is no longer alive, or when
    it has not been modified for :data:`STALE_TMP_AGE_S` seconds (a writer on another host
    sharing the folder, or a file of an older apr_small without the pid in its name).
    Temporaries of other targets and of writers still running are left alone.
    """
    path = Path(path)
    prefix, removed = f".{path.name}.", []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        name = p.name
        if not (name.startswith(prefix) and name.endswith(".tmp")):
            continue
        middle = name[len(prefix):-len(".tmp")]
        m = _TMP_MIDDLE.match(middle)
        old_style = re.fullmatch(r"[A-Za-z0-9_]{8}", middle) is not None  # tempfile's own random name
        if m is None and not old_style:
            continue  # the temporary of another target, e.g. ".a.json.x.<...>.tmp" of "a.json.x"
        try:
            age = time.time() - p.stat().st_mtime
        except OSError:
            continue
        dead = m is not None and m["host"] == _HOST and not _pid_alive(int(m["pid"]))
        if dead or age > STALE_TMP_AGE_S:
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def atomic_write(path: Path, write: Callable[[BinaryIO], Any]) -> Path:
    """Write ``path`` atomically: ``write(f)`` fills a temporary binary file beside it, which then
    replaces ``path`` in one ``os.replace``; on any error the temporary file is removed and
    ``path`` is left as it was. Used for results, checkpoints and scene caches alike.

    The file gets the mode of a newly created file, ``0o666 & ~umask`` (0644 under umask
    022), not ``mkstemp``'s 0600, so a shared cache or results folder stays readable. The
    temporary is named ``.<name>.<host>-<pid>.<random>.tmp``; stale ones of the same target,
    left by a killed writer, are removed first (:func:`remove_stale_temporaries`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{_HOST}-{os.getpid()}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


@contextmanager
def file_lock(path: Path) -> Iterator[Path]:
    """Hold an exclusive lock on ``path`` (created if missing) while the block runs.

    Chapters executed in parallel (``python -m apr_small.booktools.run_chapter --jobs 2``) may ask for
    the same scene or the same training run at once; the lock makes the second one wait and
    then find the first one's result in the cache instead of rendering or training it again.
    The lock is ``fcntl.flock``: the operating system releases it when the holder exits,
    even if it is killed, so a crash never leaves a stale lock. Where ``fcntl`` does not
    exist (Windows) the block runs unlocked; run chapters one at a time there.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield path
        return
    with open(path, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield path
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_write`)."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))
