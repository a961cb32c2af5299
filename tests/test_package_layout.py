"""The package's architecture, checked: no import cycles, the science never imports the book's
tools, ``import apr_small`` loads no book tooling, and the code version covers exactly the files
that can change a number."""

from __future__ import annotations

import ast
import fnmatch
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import apr_small
from apr_small.runspec import NON_RESULT_MODULES, RESULT_MODULES, code_version, result_files

PKG = Path(apr_small.__file__).resolve().parent
BOOK_TOOLING = ("sphinx", "docutils", "nbgrader", "myst_nb", "jupyter_book", "jupytext", "nbclient", "nbformat",
                "jupyter_client", "jupyter_cache", "ipykernel", "IPython", "notebook", "jupyterlab")


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The package's modules that ``name`` imports, anywhere in its source (module level or in
    a function): ``from a import b`` counts as ``a.b`` when that is a module, else as ``a``."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names]
        else:
            continue
        out.update(t for t in targets if t in MODULES and t != name)
    return out


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (a list of modules, first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def _package_edges_removed(graph):
    """A package's ``__init__`` re-exporting its own submodules is not a cycle when a submodule
    imports a sibling: drop the edges from a submodule up to its own package."""
    return {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in graph.items()}


def test_the_package_has_no_import_cycle():
    cycle = _cycle(_package_edges_removed(GRAPH))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_python_m_apr_small_train_loads_the_engine_once():
    out = subprocess.run([sys.executable, "-c", "import runpy, sys; sys.argv = ['x', '--help'];\n"
                          "try:\n    runpy.run_module('apr_small.train', run_name='__main__')\n"
                          "except SystemExit:\n    pass\n"
                          "import apr_small.train.engine as e, apr_small.train.checkpoint as c, apr_small.train as t\n"
                          "assert t.CheckpointError is c.CheckpointError\n"
                          "print(sorted(m for m in sys.modules if m.startswith('apr_small.train')))"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "__main__" not in out.stdout.splitlines()[-1]


def test_nothing_outside_the_book_tools_imports_them():
    offenders = {m: sorted(t for t in ts if t.startswith("apr_small.booktools"))
                 for m, ts in GRAPH.items() if not m.startswith("apr_small.booktools")}
    assert not {m: ts for m, ts in offenders.items() if ts}


def test_the_science_does_not_import_the_course():
    science = [m for m in GRAPH if not m.startswith(("apr_small.course", "apr_small.booktools",
                                                      "apr_small.exercises"))
               and m != "apr_small.train.__main__"]  # python -m apr_small.train runs the course's CLI
    offenders = {m: sorted(t for t in GRAPH[m] if t.startswith("apr_small.course")) for m in science}
    assert not {m: ts for m, ts in offenders.items() if ts}


def test_import_apr_small_loads_no_book_tooling():
    """Every module outside ``booktools`` is imported in a fresh interpreter; none of the book's
    tools (Sphinx, nbgrader, Jupyter, MyST-NB) may be loaded."""
    names = [m for m in MODULES if not m.startswith("apr_small.booktools") and not m.endswith("__main__")]
    code = ("import importlib, sys\n"
            f"for m in {names!r}:\n    importlib.import_module(m)\n"
            f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {BOOK_TOOLING!r} or m.startswith('apr_small.booktools'))\n"
            "print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def _classified(rel: str, patterns) -> bool:
    return any(fnmatch.fnmatch(rel, p) and rel.count("/") == p.count("/") for p in patterns)


def test_every_source_file_is_classified_once():
    """A new module must be put in RESULT_MODULES or NON_RESULT_MODULES (runspec)."""
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).as_posix()
        hits = _classified(rel, RESULT_MODULES) + _classified(rel, NON_RESULT_MODULES)
        assert hits == 1, f"{rel} is in {hits} of RESULT_MODULES / NON_RESULT_MODULES (runspec.py)"
    assert {p.relative_to(PKG).as_posix() for p in result_files()} == \
        {p.relative_to(PKG).as_posix() for p in PKG.rglob("*.py") if _classified(p.relative_to(PKG).as_posix(),
                                                                                 RESULT_MODULES)}


@pytest.fixture
def package_copy(tmp_path):
    copy = tmp_path / "apr_small"
    shutil.copytree(PKG, copy, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


def test_code_version_ignores_book_tools_and_exercises(package_copy):
    before = code_version(package_copy)
    assert before == code_version()
    for rel in ("booktools/html_check.py", "booktools/student/edition.py", "exercises/ch05_losses.py",
                "course/report.py", "plotting.py"):
        with open(package_copy / rel, "a") as f:
            f.write("\n# an edit that cannot change a number\n")
    code_version.cache_clear()
    assert code_version(package_copy) == before


@pytest.mark.parametrize("rel", ["losses.py", "train/engine.py", "models/posenet.py", "course/experiments.py"])
def test_code_version_follows_the_code_that_can_change_a_result(package_copy, rel):
    before = code_version(package_copy)
    with open(package_copy / rel, "a") as f:
        f.write("\n# an edit\n")
    code_version.cache_clear()
    assert code_version(package_copy) != before
