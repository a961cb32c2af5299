"""Budgets, paths and seeding shared by every chapter and test.

``APR_BUDGET`` selects how much work a chapter does:

* ``smoke``: a few seconds per chapter (used by the tests),
* ``book``: the default, at most about four minutes per chapter on a 2-core CPU,
* ``full``: bigger images and longer training, for a GPU or a patient reader.

``APR_SMALL_HOME`` (default ``~/.cache/apr_small``) holds data and caches;
``APR_RESULTS_DIR`` (default ``<repo>/_build/results``) holds the JSON of every run.
A variable that is set but empty (or only white space) counts as unset, so
``APR_SMALL_HOME=""`` means the default folder, not the current directory; a leading
``~`` is expanded.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

BUDGETS = ("smoke", "book", "full")
T = TypeVar("T")


def _env(name: str) -> str | None:
    """The value of the environment variable ``name``, stripped; ``None`` when unset or empty."""
    value = os.environ.get(name, "").strip()
    return value or None


def budget() -> str:
    """The active budget name, read from ``APR_BUDGET`` (default ``"book"``, also when empty)."""
    name = (_env("APR_BUDGET") or "book").lower()
    if name not in BUDGETS:
        raise ValueError(f"APR_BUDGET={name!r} is not one of {BUDGETS}")
    return name


def by_budget(smoke: T, book: T, full: T | None = None) -> T:
    """Pick a value for the active budget; ``full`` defaults to ``book``."""
    name = budget()
    if name == "smoke":
        return smoke
    if name == "full" and full is not None:
        return full
    return book


def repo_root() -> Path | None:
    """The course repository containing this package, or None for an installed copy."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / "_config.yml").exists() else None


def home_dir() -> Path:
    """Data and cache folder: ``$APR_SMALL_HOME`` or ``~/.cache/apr_small`` (created)."""
    env = _env("APR_SMALL_HOME")
    path = Path(env).expanduser() if env else Path.home() / ".cache" / "apr_small"
    path.mkdir(parents=True, exist_ok=True)
    return path


def results_dir() -> Path:
    """Folder of run results: ``$APR_RESULTS_DIR`` or ``<repo>/_build/results`` (created)."""
    env = _env("APR_RESULTS_DIR")
    if env:
        path = Path(env).expanduser()
    else:
        root = repo_root()
        path = (root if root is not None else Path.cwd()) / "_build" / "results"
    path.mkdir(parents=True, exist_ok=True)
    return path


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python, NumPy and torch; return a torch ``Generator`` seeded with ``seed``.

    Also switches torch to deterministic algorithms where they exist, so the same seed
    gives the same numbers on every run of the same machine.
    """
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    return torch.Generator().manual_seed(seed)
