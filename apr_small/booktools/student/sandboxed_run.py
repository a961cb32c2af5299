"""The command the grading sandbox runs: execute a submission's notebooks, cell by cell.

    python -I .../sandboxed_run.py --record R --out DIR --cell-timeout S NOTEBOOK.ipynb ...

:mod:`apr_small.booktools.student.sandbox` starts it inside ``bwrap``, as an unprivileged user,
by its file path (so that it imports nbclient and nbformat only, not ``apr_small``; the
kernel imports what the notebook asks for). For each notebook, in a fresh kernel, it runs
every code cell in turn (an error does not stop it; a cell past ``--cell-timeout`` is
interrupted), appends ``{"cell": key}`` to the record before each code cell (the checkers
then append what the student's function returned: :mod:`apr_small.exercises.record`), and
saves the executed notebook to ``DIR/<name>.ipynb`` after each cell. At the end
(``--sweep``, inside the sandbox) it lists the processes still running there in the record,
and kills them.

Everything it writes is untrusted: the student's code runs beside it, as the same user. The
grader reads its outputs only to show them, and its events only to explain a grade.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path


def cell_key(stem: str, index: int, cell) -> str:
    """The record's name for a code cell: ``<notebook>:<grade_id>``, else ``<notebook>:cell-<index>``."""
    grade_id = cell.get("metadata", {}).get("nbgrader", {}).get("grade_id")
    return f"{stem}:{grade_id}" if grade_id else f"{stem}:cell-{index}"


def _append(path: Path, entry: dict) -> None:
    with open(path, "a", encoding="ascii") as f:
        f.write(json.dumps(entry, ensure_ascii=True) + "\n")


def _save(nb, path: Path) -> None:
    import nbformat

    tmp = path.with_name(path.name + ".part")
    nbformat.write(nb, tmp)
    os.replace(tmp, path)


def _other_processes() -> list[tuple[int, str]]:
    """``(pid, command line)`` of the processes in this sandbox's pid namespace but this one and its init."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) in (1, os.getpid()):
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace").strip()
        except OSError:
            continue
        out.append((int(entry), cmd[:300] or "?"))
    return out


def run(notebooks: list[Path], record: Path, out: Path, cell_timeout: int, startup_timeout: int,
        sweep: bool = False) -> int:
    """Execute ``notebooks`` (see the module's docstring); ``sweep``: then kill every other process
    this ``/proc`` shows (only inside the sandbox's own pid namespace)."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import DeadKernelError

    class Client(NotebookClient):
        current = ""

        async def _async_handle_timeout(self, timeout, cell=None):
            _append(record, {"event": "timeout", "cell": self.current, "seconds": timeout})
            return await super()._async_handle_timeout(timeout, cell)

    for path in notebooks:
        stem = path.stem
        nb = nbformat.read(path, as_version=4)
        client = Client(nb, timeout=cell_timeout, startup_timeout=startup_timeout, kernel_name="python3",
                        allow_errors=True, interrupt_on_timeout=True, record_timing=False, shutdown_kernel="immediate",
                        error_on_timeout={"ename": "TimeoutError",
                                          "evalue": f"the cell ran past its time limit of {cell_timeout} s and was "
                                                    "interrupted",
                                          "traceback": [f"TimeoutError: the cell ran past its time limit of "
                                                        f"{cell_timeout} s and was interrupted"]},
                        resources={"metadata": {"path": str(path.parent)}})
        try:
            with client.setup_kernel():
                for index, cell in enumerate(nb.cells):
                    if cell.cell_type != "code":
                        continue
                    client.current = cell_key(stem, index, cell)
                    _append(record, {"cell": client.current})
                    try:
                        client.execute_cell(cell, index)
                    except DeadKernelError:
                        _append(record, {"event": "kernel died", "cell": client.current})
                        break
                    finally:
                        _save(nb, out / path.name)
        except Exception as err:  # the kernel did not start, or stopped answering
            _append(record, {"event": "kernel failed", "cell": client.current or f"{stem}:start",
                             "message": f"{type(err).__name__}: {err}"[:500]})
        _save(nb, out / path.name)
    left = _other_processes() if sweep else []
    if left:
        _append(record, {"event": "left running", "processes": [cmd for _, cmd in left][:20], "count": len(left)})
        for pid, _ in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("notebooks", nargs="+", type=Path)
    parser.add_argument("--record", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cell-timeout", type=int, required=True)
    parser.add_argument("--startup-timeout", type=int, default=120)
    parser.add_argument("--sweep", action="store_true", help="at the end, kill the other processes in /proc "
                        "(inside the sandbox's pid namespace only)")
    args = parser.parse_args(argv)
    return run(args.notebooks, args.record, args.out, args.cell_timeout, args.startup_timeout, args.sweep)


if __name__ == "__main__":
    sys.exit(main())
