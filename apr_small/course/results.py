"""Recording and reading the JSON result of every training or evaluation run.

Each run in a chapter is saved as ``<results_dir>/<name>.json`` so that later
chapters (comparisons, benchmarks) read measured numbers rather than typed ones.
A non-finite number (NaN, +-inf) is saved as JSON ``null``: JSON has no NaN, Python's
``json`` would write the non-standard token ``NaN`` that other readers reject, and a
string ``"nan"`` would read back as text that compares and sorts silently wrong, whereas
``None`` fails loudly in arithmetic.

Every file (results, checkpoints, scene caches) is written by :func:`apr_small.io.atomic_write`.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import budget, results_dir
from ..io import atomic_write_text

__all__ = ["save_result", "load_result", "read_record", "list_results", "result_path", "record_run", "check_run_name"]

#: a run name: a plain file name of letters, digits, ``_``, ``-`` and ``.``, not starting with ``.`` (so
#: never ``.`` or ``..``, nor a hidden file or the name of a temporary)
_NAME = re.compile(r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$")


def check_run_name(name: str, what: str = "run name") -> str:
    """``name`` if it is a plain file name: letters, digits, ``_``, ``-`` and ``.``, not starting with
    ``.``; ``ValueError`` naming ``what`` (e.g. ``"--run"``) otherwise."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} is not a plain file name: it may only use letters, digits, '_', '-' "
                         "and '.', and may not start with '.' (so not '.' or '..', and no '/')")
    return name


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


def result_path(name: str) -> Path:
    """``<results_dir>/<name>.json``; a name that is not a plain file name raises ``ValueError``
    (:func:`check_run_name`)."""
    return results_dir() / f"{check_run_name(name)}.json"


def save_result(name: str, metrics: dict, config: dict | None = None) -> Path:
    """Save ``{"name", "budget", "metrics", "config"}`` as ``<results_dir>/<name>.json``.

    Tensors and arrays become lists; NaN and +-inf become ``null`` (module docstring)."""
    record = {"name": name, "budget": budget(), "metrics": metrics, "config": config or {}}
    path = result_path(name)
    atomic_write_text(path, json.dumps(_jsonable(record), indent=2, sort_keys=True, allow_nan=False))
    return path


def load_result(name: str) -> dict:
    """Load a saved run; a missing run raises ``FileNotFoundError`` naming the chapter to build, and
    a file that is not a results record (not JSON, or not a JSON object) ``ValueError`` naming the file."""
    path = result_path(name)
    if not path.exists():
        raise FileNotFoundError(
            f"no result {name!r} at {path}; execute the chapter that trains it first "
            f"(results are written under $APR_RESULTS_DIR={results_dir()})"
        )
    return read_record(path)


def read_record(path: Path) -> dict:
    """The JSON object in the results file ``path``; ``ValueError`` naming the file (and the line and
    column of a JSON error) when it is not one: delete it, or execute the chapter that writes it again."""
    path = Path(path)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise ValueError(f"results file {path} is not UTF-8 text ({err.reason} at byte {err.start}); delete it "
                         "and execute the chapter that writes it again") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"results file {path} is not valid JSON ({err.msg} at line {err.lineno}, column "
                         f"{err.colno}); delete it and execute the chapter that writes it again") from None
    if not isinstance(record, dict):
        raise ValueError(f"results file {path} holds a JSON {type(record).__name__}, not a record (an object); "
                         "delete it and execute the chapter that writes it again")
    return record


def list_results(prefix: str = "") -> list[str]:
    """Names of the saved runs that start with ``prefix``, sorted."""
    return sorted(p.stem for p in results_dir().glob(f"{prefix}*.json"))


def _round(value, digits: int):
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, dict):
        return {k: _round(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_round(v, digits) for v in value]
    if torch.is_tensor(value) or isinstance(value, np.ndarray):
        return _round(value.tolist(), digits)
    return value


def record_run(name: str, metrics: dict, config: dict | None = None, history=None,
               keep_predictions: bool = False, digits: int = 6):
    """Save a run's metrics as compact JSON, ``<results_dir>/<name>.json`` (:func:`apr_small.course.results.save_result`).

    Per-frame errors are kept; the predictions ``t_pred``/``q_pred`` only with
    ``keep_predictions=True``; floats are rounded to ``digits`` significant digits.
    ``history`` (a :class:`apr_small.train.History` or a dict) is stored as ``metrics["history"]``.
    A NaN or infinite metric is saved as JSON ``null`` (and reads back as ``None``): JSON has
    no NaN, and the string ``"nan"`` that was written before read back as text, which
    compares and sorts silently wrong. Returns the path written.
    """
    m = dict(metrics)
    if not keep_predictions:
        m.pop("t_pred", None)
        m.pop("q_pred", None)
    if history is not None:
        m["history"] = history.as_dict() if hasattr(history, "as_dict") else dict(history)
    return save_result(name, _round(m, digits), _round(dict(config or {}), digits))
