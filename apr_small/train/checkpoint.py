"""The checkpoint of a training run: its file format, its random state, and whose run it is.

:func:`apr_small.train.fit` writes ``<checkpoint_dir>/last.pt`` (:data:`CHECKPOINT_NAME`)
after every epoch with :func:`save_checkpoint` and reads it back with
:func:`load_checkpoint`. The file is one header line followed by the bytes of
``torch.save(state)``::

    APR-SMALL-CHECKPOINT 2 sha256=<hex> bytes=<n>\\n<n bytes>

The sha256 and the length are checked on every read, because torch's zip reader does not
check CRCs and would load flipped bytes. ``state`` holds, for ``fit``: ``format``,
``fingerprint`` and ``spec`` (the description of the run, :mod:`apr_small.runspec`),
``config``, ``epoch`` (epochs done), ``model``, ``optimizer``, ``scheduler``, ``loss`` (the
state dicts), ``history`` (:meth:`History.as_dict`) and ``rng`` (:func:`rng_state`).
A checkpoint is resumed only by the same run: :func:`check_same_run` refuses any other,
naming what differs.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import random
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from ..io import atomic_write
from ..runspec import describe, describe_model, spec_diff, spec_digest

__all__ = ["CHECKPOINT_NAME", "FORMAT", "CheckpointError", "save_checkpoint", "load_checkpoint", "rng_state",
           "set_rng_state", "run_spec", "spec_fingerprint", "check_same_run", "probe_writable"]

#: the file name of a run's checkpoint inside its ``checkpoint_dir``
CHECKPOINT_NAME = "last.pt"
#: the version of the file format written (and the only one read)
FORMAT = 2
_MAGIC = "APR-SMALL-CHECKPOINT"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, corrupt, or of another run. The message
    names the file and what to do (delete it, or pass ``resume=False``)."""


# ----------------------------------------------------------------------------- the file


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Save the checkpoint ``state`` to ``path`` atomically (:func:`apr_small.io.atomic_write`).

    File format (ours): one header line ``APR-SMALL-CHECKPOINT 2 sha256=<hex> bytes=<n>``
    followed by the ``n`` bytes of ``torch.save(state)``; :func:`load_checkpoint` checks
    both, since torch's zip reader does not check CRCs and would load flipped bytes.

    The free space is checked first (``shutil.disk_usage``): the new file is written beside
    the old one, which stays until the new one is complete, so a save needs the new file's
    size free even when it replaces a checkpoint of the same size. Too little raises
    ``OSError(ENOSPC)`` naming the file, the bytes needed and the bytes free, before anything
    is written; a disk that fills up during the write raises the same errno, and the old
    checkpoint is left as it was.
    """
    buf = io.BytesIO()
    torch.save(state, buf)
    body = buf.getbuffer()
    header = f"{_MAGIC} {FORMAT} sha256={hashlib.sha256(body).hexdigest()} bytes={len(body)}\n".encode()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_space(path, len(header) + len(body))

    def write(f):
        f.write(header)
        f.write(body)

    return atomic_write(path, write)


def _checkpoint_body(data: bytes) -> tuple[memoryview | None, str | None]:
    """The torch bytes of a checkpoint file and ``None``, or ``None`` and what is wrong with it."""
    if not data:
        return None, "the file is empty (0 bytes)"
    if data[:2] == b"PK":
        return None, "it has no checksum (written by torch.save or by an older apr_small)"
    end = data.find(b"\n", 0, 256)
    fields = data[:end].decode("ascii", "replace").split() if end > 0 else []
    if len(fields) != 4 or fields[0] != _MAGIC or not fields[2].startswith("sha256=") \
            or not fields[3].startswith("bytes=") or not fields[3][6:].isdigit():
        return None, "it is not a checkpoint of apr_small.train (no valid header line)"
    if fields[1] != str(FORMAT):
        return None, f"it has checkpoint format {fields[1]}, this version reads format {FORMAT}"
    body = memoryview(data)[end + 1:]
    if len(body) != int(fields[3][6:]):
        return None, f"it is truncated or extended ({len(body)} bytes instead of {fields[3][6:]})"
    if hashlib.sha256(body).hexdigest() != fields[2][7:]:
        return None, "its sha256 does not match the one recorded when it was written (the bytes are corrupt)"
    return body, None


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint`, after checking its size and sha256.

    Only tensors and plain types are unpickled (``weights_only=True``). A missing file raises
    ``FileNotFoundError``; an empty, truncated, corrupt or foreign one raises
    :class:`CheckpointError` naming the file and what to do.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        body, problem = _checkpoint_body(path.read_bytes())
    except OSError as err:
        body, problem = None, f"it cannot be read ({err.strerror or err})"
    if body is not None:
        try:
            return torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
        except Exception as err:  # noqa: BLE001 (torch raises many types; its advice is not ours)
            problem = f"torch cannot unpickle it ({type(err).__name__})"
    raise CheckpointError(f"checkpoint {path} cannot be used: {problem}. Delete it, or pass resume=False "
                          "to start the run afresh.")


def _mb(n: int) -> str:
    return f"{n / 1e6:,.1f} MB"


def _check_space(path: Path, nbytes: int) -> None:
    """Raise ``OSError(ENOSPC)`` unless ``nbytes`` fit in the free space of ``path``'s folder."""
    free = shutil.disk_usage(path.parent).free
    if free >= nbytes:
        return
    old = path.stat().st_size if path.exists() else 0
    kept = f"; the checkpoint already there ({_mb(old)}) is kept until a new one is complete" if old else ""
    raise OSError(errno.ENOSPC, f"No space left on device: the checkpoint needs {_mb(nbytes)} free in {path.parent}, "
                  f"{_mb(free)} is free{kept}; free {_mb(nbytes - free)} or more", str(path))


def probe_writable(folder: Path, need_bytes: int = 0) -> None:
    """Create ``folder`` and a temporary file in it; the ``OSError`` of a read-only place propagates.

    With ``need_bytes``, also raise ``OSError(ENOSPC)`` naming the folder when less than that
    is free there (what a checkpoint will need, checked before training instead of after
    the first epoch)."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=folder):
        pass
    if need_bytes:
        _check_space(Path(folder) / CHECKPOINT_NAME, need_bytes)


# ----------------------------------------------------------------------------- random state


def rng_state() -> dict:
    """The global random state of torch, Python and NumPy, in types ``weights_only`` loading accepts."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                  int(np_state[3]), float(np_state[4])],
    }


def set_rng_state(state: dict) -> None:
    """Restore the global random state saved by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    v, s, g = state["python"]
    random.setstate((v, tuple(s), g))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


# ----------------------------------------------------------------------------- whose run


def run_spec(model: nn.Module, origin: dict | None = None, **parts) -> dict:
    """The description of a run that decides whether a checkpoint may be resumed (:mod:`apr_small.runspec`):
    :func:`~apr_small.runspec.describe_model` of the model (type, repr, shapes, frozen parameters and
    the plain attributes of every submodule, e.g. a head's dropout rate),
    :func:`~apr_small.runspec.describe` of each of ``parts``, and ``origin`` where given: what the
    caller knows of how the model was made that the model does not show (the run key's
    description of the build callable and the digest of the initial weights,
    ``origin`` of :class:`apr_small.course.experiments.RunPlan`)."""
    spec = {"model": describe_model(model)}
    spec.update({k: describe(v) for k, v in parts.items()})
    if origin is not None:
        spec["origin"] = origin
    return spec


def spec_fingerprint(spec: dict) -> tuple[str, str]:
    """``(spec_json, fingerprint)``: the description as stored in a checkpoint, and its digest."""
    return json.dumps(spec, sort_keys=True, default=str), spec_digest(spec)


def _short(value, n: int = 100) -> str:
    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) <= n else text[: n - 3] + "..."


def check_same_run(path: Path, state: dict, spec_json: str, fingerprint: str) -> None:
    """Raise :class:`CheckpointError` unless the checkpoint ``state`` read from ``path`` is of the run
    described by ``spec_json`` (:func:`spec_fingerprint`); the message names up to four differences."""
    if state.get("fingerprint") == fingerprint:
        return
    stored = json.loads(state.get("spec", "{}"))
    diffs = spec_diff(stored, json.loads(spec_json)) if stored else []
    what = "; ".join(f"{k} (checkpoint: {_short(a)}, now: {_short(b)})" for k, a, b in diffs[:4])
    more = f"; and {len(diffs) - 4} more" if len(diffs) > 4 else ""
    raise CheckpointError(f"checkpoint {path} belongs to a different run: "
                          f"{what or 'other arguments or model'}{more}. Delete it, or pass resume=False.")
