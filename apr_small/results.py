"""Recording and reading the JSON result of every training or evaluation run.

Each run in a chapter is saved as ``<results_dir>/<name>.json`` so that later
chapters (comparisons, benchmarks) read measured numbers rather than typed ones.
A non-finite number (NaN, +-inf) is saved as JSON ``null``: JSON has no NaN, Python's
``json`` would write the non-standard token ``NaN`` that other readers reject, and a
string ``"nan"`` would read back as text that compares and sorts silently wrong, whereas
``None`` fails loudly in arithmetic.

Every file (results, checkpoints, scene caches) is written by :func:`atomic_write`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

from .config import budget, results_dir

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
#: a temporary file of :func:`atomic_write` untouched for this long is stale, whoever wrote it
STALE_TMP_AGE_S = 3600.0
_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
_TMP_MIDDLE = re.compile(r"^(?P<host>[0-9a-f]{8})-(?P<pid>[0-9]+)\.[A-Za-z0-9_]+$")


def _jsonable(value: Any) -> Any:
    """Convert tensors / numpy values / paths to plain JSON types."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN (see the module docstring)
    return value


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

    Chapters executed in parallel (``python -m apr_small.run_chapter --jobs 2``) may ask for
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


def result_path(name: str) -> Path:
    if not _NAME.match(name):
        raise ValueError(f"run name {name!r} may only use letters, digits, '_', '-', '.'")
    return results_dir() / f"{name}.json"


def save_result(name: str, metrics: dict, config: dict | None = None) -> Path:
    """Save ``{"name", "budget", "metrics", "config"}`` as ``<results_dir>/<name>.json``.

    Tensors and arrays become lists; NaN and +-inf become ``null`` (module docstring)."""
    record = {"name": name, "budget": budget(), "metrics": metrics, "config": config or {}}
    path = result_path(name)
    atomic_write_text(path, json.dumps(_jsonable(record), indent=2, sort_keys=True, allow_nan=False))
    return path


def load_result(name: str) -> dict:
    """Load a saved run; a missing run raises ``FileNotFoundError`` naming the chapter to build."""
    path = result_path(name)
    if not path.exists():
        raise FileNotFoundError(
            f"no result {name!r} at {path}; execute the chapter that trains it first "
            f"(results are written under $APR_RESULTS_DIR={results_dir()})"
        )
    return json.loads(path.read_text())


def list_results(prefix: str = "") -> list[str]:
    """Names of the saved runs that start with ``prefix``, sorted."""
    return sorted(p.stem for p in results_dir().glob(f"{prefix}*.json"))
