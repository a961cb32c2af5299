"""Execute chapters as notebooks outside the book build and report how long each took.

    python -m apr_small.booktools.run_chapter chapters/01_rotations.md [more.md ...] [--budget smoke|book|full]
    python -m apr_small.booktools.run_chapter --all --jobs 2 --jupyter-cache _build/.jupyter_cache

Each chapter is read, executed with nbclient in its own folder, and the executed notebook
is written to ``_build/executed/<name>.ipynb``.

``--jobs 2`` executes two chapters at a time, each kernel with one thread
(``OMP_NUM_THREADS=1``). Our tiny models gain little from a second thread (PoseNet tiny:
a batch-32 step takes 30 ms on two threads and 35 ms on one, measured on the 2-core build
machine), so two chapters side by side get through about 1.3-1.7 times as much work in the
same time. Chapters that share a scene or a training run wait for each other through the
caches' file locks (:func:`apr_small.io.file_lock`). The chapters of the
``Benchmarks`` part read every other chapter's runs and time the models, so they run last,
alone, with the default number of threads. The others start in reverse book order: the
later chapters train the most, so starting them first leaves the short early chapters to
fill the gaps at the end.

``--jupyter-cache DIR`` stores each executed notebook in the jupyter-cache that the book
build reads (``execute_notebooks: cache`` in ``_config.yml``), keyed as MyST-NB keys it, so
``jupyter-book build`` renders these outputs instead of executing the chapters again.
``make book`` empties that cache first: every build executes every chapter.

``--timeout SECONDS`` is the cell timeout (default :data:`CELL_TIMEOUT_S`): a cell that runs
longer fails its chapter with :class:`ChapterTimeout`, which names the cell (its index, its
line in the ``.md`` and its first lines). A chapter that failed otherwise is executed once
more, alone, after the others; one that timed out is not (a hang does not go away when run
again). Every chapter path is checked before any chapter runs. Exit status: 0 every chapter
ran, 1 a chapter failed or timed out, 2 bad arguments (a missing chapter, a bad budget).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from ..config import BUDGETS, budget, child_env
from .toc import toc_chapters, toc_parts


#: toc parts whose chapters read the other chapters' runs: with ``--jobs`` they run last, alone
RUN_LAST_PARTS = ("Benchmarks",)


def read_chapter(path: Path):
    """The chapter as MyST-NB reads it for the book (so that the jupyter-cache key matches)."""
    import yaml
    from myst_nb.core.read import read_myst_markdown_notebook
    from myst_parser.config.main import MdParserConfig

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no chapter at {path}")
    extensions = set()
    config_file = _book_root(path) / "_config.yml"
    if config_file.exists():
        config = yaml.safe_load(config_file.read_text()) or {}
        extensions = set((config.get("parse") or {}).get("myst_enable_extensions") or [])
    return read_myst_markdown_notebook(path.read_text(), config=MdParserConfig(enable_extensions=extensions),
                                       add_source_map=True, path=path)


def _book_root(path: Path) -> Path:
    for folder in Path(path).resolve().parents:
        if (folder / "_toc.yml").exists():
            return folder
    return Path(path).resolve().parent


#: seconds one cell may run before the chapter fails (a hang, not a slow day): on 2026-12-18 chapter 8's
#: headline cell (three CA-Net seeds and their baselines, one thread) ran past 900 s in a cold build
CELL_TIMEOUT_S = 1800


class ChapterTimeout(TimeoutError):
    """A cell of a chapter ran past the cell timeout. The message names the chapter, the cell (its
    index in the notebook, its line in the ``.md`` where known) and its first lines."""


def _timeout_message(path: Path, nb, index: int | None, timeout: float) -> str:
    if index is None:
        return f"{path}: a cell ran past the cell timeout of {timeout:g} s (--timeout)"
    cell = nb.cells[index]
    lines = cell.source.strip().splitlines()
    head = "\n".join(f"    {line}" for line in lines[:4]) + ("\n    ..." if len(lines) > 4 else "")
    source_map = nb.metadata.get("source_map")
    where = f", line {source_map[index] + 1} of the file" if source_map and index < len(source_map) else ""
    n_code = sum(c.cell_type == "code" for c in nb.cells[: index + 1])
    return (f"{path}: cell {index} (code cell {n_code}{where}) ran past the cell timeout of {timeout:g} s "
            f"(--timeout); it was still running, and it starts:\n{head}")


def execute(path: Path, out_dir: Path, timeout: float = CELL_TIMEOUT_S, nb=None, env: dict | None = None) -> float:
    """Execute one MyST notebook; return the wall time in seconds (raises on any cell error).

    ``nb``: the notebook already read (:func:`read_chapter`); executed in place. ``env``: the
    kernel's environment (default :func:`chapter_env` at the active budget). A cell that runs
    longer than ``timeout`` seconds raises :class:`ChapterTimeout` naming it.
    """
    import jupytext
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellTimeoutError

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no chapter at {path}")
    if nb is None:
        nb = jupytext.read(path)
    running: dict = {}
    cells: list[dict] = []

    def started(cell, cell_index):
        running.update(index=cell_index, t0=time.perf_counter())

    def executed(cell, cell_index, execute_reply=None):
        first = next((line for line in cell.source.splitlines() if line.strip() and not line.startswith("#")), "")
        cells.append({"cell": cell_index, "seconds": round(time.perf_counter() - running["t0"], 2),
                      "first_line": first[:100]})

    start = time.perf_counter()
    # record_timing=False: no timing metadata in the cells, which the jupyter-cache key includes;
    # the cells' seconds go to <chapter>.cells.json beside the executed notebook instead
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                            resources={"metadata": {"path": str(path.parent.resolve())}},
                            on_cell_start=started, on_cell_executed=executed)
    try:
        client.execute(env=env if env is not None else chapter_env(path, budget()))
    except CellTimeoutError:
        raise ChapterTimeout(_timeout_message(path, nb, running.get("index"), timeout)) from None
    seconds = time.perf_counter() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, out_dir / f"{path.stem}.ipynb")
    write_cell_times(out_dir / f"{path.stem}{CELL_TIMES_SUFFIX}", cells)
    return seconds


#: beside each executed notebook: the seconds of each of its code cells (the build report's slowest cells)
CELL_TIMES_SUFFIX = ".cells.json"


def write_cell_times(path: Path, cells: list[dict]) -> None:
    """Write the code cells' seconds ``[{"cell", "seconds", "first_line"}]`` of one execution (atomically)."""
    import json

    from ..io import atomic_write_text

    atomic_write_text(Path(path), json.dumps(cells, indent=0))


def chapter_env(path: Path, budget_name: str, threads: int | None = None) -> dict:
    """The environment of a chapter's kernel: this one's, with ``APR_BUDGET``, ``APR_CHAPTER``
    (the file's stem, recorded in each run the chapter trains: :func:`apr_small.config.chapter`)
    and, for ``threads``, ``OMP_NUM_THREADS`` (unset when ``None``)."""
    return child_env(APR_BUDGET=budget_name, APR_CHAPTER=Path(path).stem, OMP_NUM_THREADS=threads)


def _execute_job(path: str, out_dir: str, budget_name: str, threads: int | None, for_cache: bool,
                 timeout: float = CELL_TIMEOUT_S):
    """Worker of ``--jobs``: execute one chapter; return (path, seconds, notebook JSON or None, error,
    whether it timed out)."""
    import traceback

    import nbformat

    try:
        nb = read_chapter(Path(path)) if for_cache else None   # None: execute reads it with jupytext
        seconds = execute(Path(path), Path(out_dir), timeout=timeout, nb=nb,
                          env=chapter_env(Path(path), budget_name, threads))
        return path, seconds, nbformat.writes(nb) if for_cache else None, None, False
    except ChapterTimeout as err:  # the cell that hung says more than a traceback
        return path, 0.0, None, str(err), True
    except Exception:  # reported by the parent, which fails the whole run
        return path, 0.0, None, traceback.format_exc(), False


def chapter_threads(chapters: list[Path], jobs: int, last: set[Path] | None = None) -> dict[Path, int | None]:
    """The torch threads of each chapter's kernel (``OMP_NUM_THREADS``; ``None``: torch's default):
    one each while ``jobs > 1`` chapters run at once, the default for those in ``last`` (alone) and
    for ``jobs == 1``. A chapter that is retried keeps its number, so its runs are the same numbers."""
    last = set(last or ())
    return {Path(c): (None if Path(c) in last or jobs == 1 else 1) for c in chapters}


def run_parallel(chapters: list[Path], out_dir: Path, budget_name: str, jobs: int,
                 cache_dir: Path | None = None, last: set[Path] | None = None,
                 timeout: float = CELL_TIMEOUT_S) -> dict[Path, float]:
    """Execute ``chapters`` ``jobs`` at a time (one thread each); those in ``last`` afterwards, alone.

    With ``cache_dir``, each executed notebook is stored in that jupyter-cache, keyed as MyST-NB
    keys it. ``timeout``: the cell timeout. A chapter that fails is executed once more, alone,
    after the others, unless it timed out. Raises ``RuntimeError`` naming every chapter that
    failed, after all have run.
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed

    last = set(last or ())
    first = [c for c in chapters if c not in last]
    if jobs > 1:  # the later chapters train the most: start them first, fill in with the short ones
        first = first[::-1]
    final = [c for c in chapters if c in last]
    # A retried chapter keeps its torch threads: CPU kernels reduce in another order with another
    # number of threads, so a chapter retried alone at two threads trained other numbers than the
    # same chapter at one thread (seen in a cold build: the runs a retry trained differed, the
    # ones it loaded from the run cache did not).
    threads_of = chapter_threads(chapters, jobs, last)
    cache = None
    if cache_dir is not None:
        from jupyter_cache import get_cache
        cache = get_cache(str(cache_dir))
    seconds: dict[Path, float] = {}
    failed: list[str] = []

    def collect(path, secs, nb_json, error, timed_out=False):
        if error is not None:
            failed.append(f"{path}:\n{error}")
            print(f"{path}: FAILED", flush=True)
            return
        seconds[Path(path)] = secs
        if cache is not None:
            import nbformat
            from jupyter_cache.base import CacheBundleIn
            cache.cache_notebook_bundle(CacheBundleIn(nbformat.reads(nb_json, as_version=4), str(Path(path).resolve()),
                                                      data={"execution_seconds": secs}),
                                        check_validity=False, overwrite=True)
        print(f"{path}: {secs:.1f} s (APR_BUDGET={budget_name}{', 1 thread' if threads_of.get(Path(path)) == 1 else ''})",
              flush=True)

    import multiprocessing

    # Every chapter in a fresh process (spawned, one task per process): in one cold build a
    # worker that had already executed three chapters lost a kernel reply in its fourth and
    # waited until the cell timeout. A chapter that fails is executed once more, alone.
    spawn = multiprocessing.get_context("spawn")
    retry: list[Path] = []
    for group, workers in ((first, jobs), (final, 1)):
        if not group:
            continue
        with ProcessPoolExecutor(max_workers=min(workers, len(group)), mp_context=spawn,
                                 max_tasks_per_child=1) as pool:
            futures = [pool.submit(_execute_job, str(c), str(out_dir), budget_name, threads_of[c], cache is not None,
                                   timeout) for c in group]
            for future in as_completed(futures):
                path, secs, nb_json, error, timed_out = future.result()
                if timed_out:
                    print(f"{error}\n{path}: timed out; not run again (a hang does not go away)", flush=True)
                elif error is not None and Path(path) not in retry:
                    print(f"{path}: failed; it runs again, alone, after the others:\n{error}", flush=True)
                    retry.append(Path(path))
                    continue
                collect(path, secs, nb_json, error, timed_out)
    for path in retry:
        with ProcessPoolExecutor(max_workers=1, mp_context=spawn, max_tasks_per_child=1) as pool:
            collect(*pool.submit(_execute_job, str(path), str(out_dir), budget_name, threads_of[path],
                                 cache is not None, timeout).result())
    if failed:
        raise RuntimeError(f"{len(failed)} chapter(s) failed:\n\n" + "\n\n".join(failed))
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("chapters", nargs="*", type=Path)
    parser.add_argument("--all", action="store_true", help="every chapter of _toc.yml, in book order")
    parser.add_argument("--jobs", type=int, default=1, help="chapters executed at once (default 1)")
    parser.add_argument("--jupyter-cache", type=Path, default=None,
                        help="store the executed notebooks in this jupyter-cache (the book build reads it)")
    parser.add_argument("--budget", choices=BUDGETS, default=None,
                        help="default: $APR_BUDGET, or book when it is unset or empty")
    parser.add_argument("--out", type=Path, default=Path("_build/executed"))
    parser.add_argument("--timeout", type=float, default=CELL_TIMEOUT_S, metavar="SECONDS",
                        help="seconds one cell may run before its chapter fails, naming the cell; a chapter that "
                             "timed out is not run again (default %(default)g)")
    args = parser.parse_args(argv)
    if not args.timeout > 0 or args.timeout == float("inf"):  # NaN too
        parser.error(f"--timeout must be a finite number of seconds > 0, got {args.timeout}")
    if args.budget is None:  # argparse checks choices only for given values, not for defaults
        try:
            args.budget = budget()
        except ValueError as err:
            parser.error(str(err))
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    chapters = list(args.chapters)
    if args.all:
        chapters += [c for c in toc_chapters(Path(".")) if c not in chapters]
    if not chapters:
        parser.error("name the chapters to execute, or --all")
    missing = [str(c) for c in chapters if not Path(c).is_file()]
    if missing:  # before any chapter runs
        parser.error(f"no chapter at {', '.join(missing)}")
    if args.jobs == 1 and args.jupyter_cache is None:
        total = 0.0
        for chapter in chapters:
            try:
                seconds = execute(chapter, args.out, env=chapter_env(chapter, args.budget), timeout=args.timeout)
            except ChapterTimeout as err:
                print(err, file=sys.stderr, flush=True)
                return 1
            total += seconds
            print(f"{chapter}: {seconds:.1f} s (APR_BUDGET={args.budget})", flush=True)
        print(f"total: {total:.1f} s")
        return 0
    last = run_last(chapters)
    start = time.perf_counter()
    try:
        seconds = run_parallel(chapters, args.out, args.budget, args.jobs, args.jupyter_cache, last, args.timeout)
    except RuntimeError as err:
        print(err, file=sys.stderr)
        return 1
    wall = time.perf_counter() - start
    print(f"total: {sum(seconds.values()):.1f} s of execution in {wall:.1f} s ({args.jobs} at a time)")
    write_summary(args.out / EXECUTION_SUMMARY, seconds, wall, args.jobs, args.budget, last)
    return 0


def run_last(chapters: list[Path]) -> set[Path]:
    """The chapters of a part in :data:`RUN_LAST_PARTS`, each looked up in the ``_toc.yml`` of its own
    book (the nearest folder above it that has one), so that this works from any folder; a
    chapter of no book runs with the others."""
    tocs: dict[Path, dict] = {}
    last = set()
    for chapter in chapters:
        root = _book_root(chapter)
        if not (root / "_toc.yml").exists():
            continue
        if root not in tocs:
            tocs[root] = toc_parts(root)
        key = Path(chapter).resolve().relative_to(root).with_suffix("").as_posix()
        if tocs[root].get(key) in RUN_LAST_PARTS:
            last.add(chapter)
    return last


#: written by ``--jobs``/``--jupyter-cache`` runs next to the executed notebooks; the build report reads it
EXECUTION_SUMMARY = "execution.json"


def write_summary(path: Path, seconds: dict, wall: float, jobs: int, budget_name: str, last: set) -> None:
    """Record a parallel execution (chapter seconds, wall time, jobs) for the build report."""
    import json
    from datetime import datetime, timezone

    from ..io import atomic_write_text

    atomic_write_text(Path(path), json.dumps({
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "budget": budget_name,
        "jobs": jobs, "cpus": os.cpu_count(), "wall_s": round(wall, 1),
        "chapters": {p.as_posix(): round(s, 1) for p, s in seconds.items()},
        "alone": sorted(p.as_posix() for p in last)}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
