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

import hashlib
import io
import json
import random
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from ..io import atomic_write
from ..runspec import describe, spec_diff, spec_digest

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
    """
    buf = io.BytesIO()
    torch.save(state, buf)
    body = buf.getbuffer()
    header = f"{_MAGIC} {FORMAT} sha256={hashlib.sha256(body).hexdigest()} bytes={len(body)}\n".encode()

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


def probe_writable(folder: Path) -> None:
    """Create ``folder`` and a temporary file in it; the ``OSError`` of a read-only place propagates."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=folder):
        pass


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


def run_spec(model: nn.Module, **parts) -> dict:
    """The description of a run that decides whether a checkpoint may be resumed (:mod:`apr_small.runspec`):
    the model's type, repr and parameter shapes, and :func:`~apr_small.runspec.describe` of each of ``parts``."""
    shapes = [[k, list(v.shape)] for k, v in model.state_dict().items()]
    spec = {"model": {"type": type(model).__name__, "repr": repr(model), "shapes": shapes}}
    spec.update({k: describe(v) for k, v in parts.items()})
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
