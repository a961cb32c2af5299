"""The student install: the package's wheel in a fresh venv, outside the repository, runs released notebooks.

The fresh venv gets ``apr_small`` only from the built wheel (no editable install, no
repository on its path, the working folder outside the repository) and its third-party
packages from this environment's site-packages through a ``.pth`` line (the tests have no
network; a ``.pth`` line does not run the editable install's finder of that folder). MyST-NB
and Sphinx are blocked in it, so a notebook that needs the book's tooling fails. That the
``notebooks`` extra names every package the notebooks import is checked against the wheel's
own metadata.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from apr_small.booktools.student import write_student_notebooks

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ("01_rotations", "06_posenet_and_retrieval", "10_cohatnet")
BLOCKED = ("myst_nb", "sphinx", "jupyter_book", "nbgrader")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    src = tmp_path_factory.mktemp("src")   # a copy: setuptools writes build/ and *.egg-info into the source
    shutil.copytree(ROOT / "apr_small", src / "apr_small", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(out), str(src)], check=True, cwd=src)
    (path,) = out.glob("apr_small-*.whl")
    return path


def _requires(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as z:
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        return [line.split(":", 1)[1].strip() for line in z.read(meta).decode().splitlines()
                if line.startswith("Requires-Dist:")]


def _dist_name(req: str) -> str:
    return re.split(r"[<>=!~ ;\[]", req, 1)[0].lower().replace("_", "-")


def test_wheel_holds_the_package_only_and_the_notebooks_extra(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    assert any(n == "apr_small/booktools/glue.py" for n in names)
    assert not [n for n in names if n.startswith(("chapters/", "book/", "tests/"))]
    extra = {_dist_name(r) for r in _requires(wheel) if "extra == \"notebooks\"" in r}
    assert {"jupyterlab", "notebook", "ipykernel", "ipywidgets", "jupytext"} <= extra
    assert not extra & {"myst-nb", "jupyter-book", "sphinx"}


def test_every_package_the_chapters_import_is_installed_by_the_student_install(wheel):
    from importlib.metadata import packages_distributions

    from importlib.metadata import PackageNotFoundError, requires

    reqs = _requires(wheel)
    installed, todo = set(), [_dist_name(r) for r in reqs if "extra ==" not in r or "extra == \"notebooks\"" in r]
    while todo:   # what the student install brings: the requirements and theirs (as installed here)
        name = todo.pop()
        if name in installed:
            continue
        installed.add(name)
        try:
            todo += [_dist_name(r) for r in requires(name) or [] if "extra ==" not in r]
        except PackageNotFoundError:
            pass
    provides = packages_distributions()
    stdlib = set(sys.stdlib_module_names)
    missing = set()
    for md in sorted((ROOT / "chapters").glob("*.md")):
        code = "\n".join(re.findall(r"```\{code-cell\}[^\n]*\n(.*?)```", md.read_text(), re.S))
        code = "\n".join(line for line in code.splitlines() if not line.lstrip().startswith(("%", "!", ":")))
        for node in ast.walk(ast.parse(code)):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            for mod in mods:
                top = mod.split(".")[0]
                if top in stdlib or top == "apr_small":
                    continue
                dists = {d.lower().replace("_", "-") for d in provides.get(top, [top])}
                if not dists & installed:
                    missing.add(f"{md.name}: {top}")
    assert not missing, sorted(missing)


@pytest.fixture(scope="module")
def student_venv(wheel, tmp_path_factory) -> Path:
    venv = tmp_path_factory.mktemp("student") / "venv"
    subprocess.run([getattr(sys, "_base_executable", sys.executable), "-m", "venv", "--without-pip", str(venv)],
                   check=True)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # the book's tools are absent, as in a student's venv: a finder that says so for each of them
    (site / "_no_book_tools.py").write_text(
        "import sys\n"
        f"BLOCKED = {BLOCKED!r}\n"
        "class NoBookTools:\n"
        "    @staticmethod\n"
        "    def find_spec(name, path=None, target=None):\n"
        "        if name.split('.')[0] in BLOCKED:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, NoBookTools)\n")
    (site / "zz_course_deps.pth").write_text(f"{sysconfig.get_paths()['purelib']}\nimport _no_book_tools\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--quiet", "--no-deps",
                    "--no-index", str(wheel)], check=True)
    return py


def test_the_fresh_venv_imports_the_wheel_not_the_repository(student_venv, tmp_path):
    out = subprocess.run([str(student_venv), "-c", "import apr_small; print(apr_small.__file__)"],
                         check=True, capture_output=True, text=True, cwd=tmp_path)
    path = out.stdout.strip()
    assert not Path(path).resolve().is_relative_to(ROOT), path
    blocked = subprocess.run([str(student_venv), "-c", "import myst_nb"], capture_output=True, cwd=tmp_path)
    assert blocked.returncode != 0


def test_released_notebooks_run_to_the_end_from_the_student_install(student_venv, tmp_path):
    course = tmp_path / "course"
    notebooks = {p.stem: p for p in write_student_notebooks(ROOT, course / "notebooks")}
    runner = tmp_path / "run.py"
    runner.write_text(
        "import sys, nbformat\n"
        "from nbclient import NotebookClient\n"
        "nb = nbformat.read(sys.argv[1], as_version=4)\n"
        "NotebookClient(nb, timeout=900, kernel_name='python3',\n"
        "               resources={'metadata': {'path': sys.argv[2]}}).execute()\n"
        "nbformat.write(nb, sys.argv[3])\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "JUPYTER", "APR_"))}
    env.update(APR_BUDGET="smoke", APR_SMALL_HOME=str(tmp_path / "home"), APR_RESULTS_DIR=str(tmp_path / "results"),
               HOME=str(tmp_path), OMP_NUM_THREADS="1")
    for stem in NOTEBOOKS:
        done = tmp_path / f"{stem}.run.ipynb"
        proc = subprocess.run([str(student_venv), str(runner), str(notebooks[stem]), str(course), str(done)],
                              capture_output=True, text=True, cwd=course, env=env, timeout=1200)
        assert proc.returncode == 0, (stem, proc.stderr[-3000:])
        nb = json.loads(done.read_text())
        errors = [o for c in nb["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, (stem, errors[:1])
        text = "".join("".join(o.get("text", "")) for c in nb["cells"] for o in c.get("outputs", []))
        if stem != "01_rotations":   # chapters that glue numbers show them by name when run
            assert re.search(r"^\[\w+\] = ", text, re.M), stem
