"""Checkers for the code exercises of every chapter.

Each checker is a function ``check_<name>(fn)`` that builds seeded inputs, calls the
reader's ``fn`` and compares its output with an answer it does **not** hold a copy of:
the package's own implementation (``apr_small.geometry``, ``losses``, ``camera``,
``data``, ``models.blocks``), SciPy / NumPy / PyTorch, or values computed once and
stored as numbers. It prints ✓ or what is wrong and returns ``True`` / ``False``;
``strict=True`` raises ``AssertionError`` instead (the book build and the autograder use
that). Messages name the exercise by its number in the book (``Exercise 8.4``) and cite
the papers' equations as ``(paper Eq. 14)``.

The reference solutions live only in the chapters' solution blocks (the instructor
edition); the tests run every checker on them. A student can read every checker, and
calling the library function that an exercise re-derives passes its checker: graders
should read the code (``book/instructors.md``).

Checkers are registered with :func:`checker`, which records the exercise they belong to:
its label in the book, its number, and the function the student writes (name and
signature). :func:`for_exercise` looks them up; the student edition uses that to write a
stub and the checker call into each exercise's code cell.

In the grading sandbox (``$APR_GRADE_RECORD`` set) a checker call also records every call of
the student's function, and the grader runs the checker again outside the sandbox on that
record (:meth:`Checker.run` on a :class:`~apr_small.exercises.record.Replay`): its verdict is
the grade (:mod:`apr_small.exercises.record`).

The chapter modules (``ch01_rotations``, ...) are imported here so that
``from apr_small.exercises import check_quat_mul`` works.
"""

from __future__ import annotations

import importlib
import pkgutil
import re
import traceback
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ..config import grade_record

_SIGNATURE = re.compile(r"^(?P<name>[A-Za-z_]\w*)\((?P<args>.*)\)$")


@dataclass
class Checker:
    """One registered checker and the exercise it grades.

    ``exercise`` is the exercise's label in the book (``ex-01-hamilton``), ``number`` its
    per-chapter number (``"1.1"``), ``function`` the signature the student writes
    (``"quat_mul_mine(p, q)"``).
    """

    name: str
    chapter: str
    exercise: str
    number: str
    function: str
    check: Callable[[Callable], None] = field(repr=False)  # raises AssertionError with a message

    def __post_init__(self):
        if not _SIGNATURE.match(self.function):
            raise ValueError(f"checker {self.name}: function must look like 'name(a, b)', got {self.function!r}")
        if not re.fullmatch(r"\d+\.\d+", self.number):
            raise ValueError(f"checker {self.name}: number must look like '8.4', got {self.number!r}")

    @property
    def function_name(self) -> str:
        """The name of the function the student writes, e.g. ``quat_mul_mine``."""
        return _SIGNATURE.match(self.function)["name"]

    @property
    def title(self) -> str:
        return f"Exercise {self.number} ({self.name})"

    def stub(self) -> str:
        """The placeholder the student edition puts where the solution was."""
        return f"def {self.function}:\n    # YOUR CODE HERE\n    raise NotImplementedError()\n"

    def call(self) -> str:
        """The checker call, as the student runs it: ``check_quat_mul(quat_mul_mine)``."""
        return f"{self.name}({self.function_name})"

    def __call__(self, fn: Callable, strict: bool = False, verbose: bool = True) -> bool:
        """Run the checks on ``fn``; print ✓ or why not (unless ``verbose=False``).

        In the grading sandbox (:func:`apr_small.config.grade_record` set) every call of ``fn``
        is also recorded, for the grader to judge outside (:mod:`apr_small.exercises.record`).
        """
        path = grade_record()
        if path is None:
            return self.run(fn, strict, verbose)
        from .record import Recorder

        recorder = Recorder(fn, self.name, path)
        try:
            return self.run(recorder if callable(fn) else fn, strict, verbose)
        finally:
            recorder.finish()

    def run(self, fn: Callable, strict: bool = False, verbose: bool = True) -> bool:
        """The checks on ``fn`` (never recorded): ✓ and ``True``, or the message and ``False``
        (``strict``: ``AssertionError`` with the message)."""

        def fail(msg: str, cause: BaseException | None = None) -> bool:
            if strict:
                raise AssertionError(msg) from cause
            if verbose:
                print(msg)
            return False

        if not callable(fn):
            return fail(f"✗ {self.title}: expected your function, got {type(fn).__name__} {fn!r}")
        try:
            self.check(fn)
        except AssertionError as err:
            return fail(f"✗ {self.title}: not yet. {err}")
        except NotImplementedError:
            return fail(f"✗ {self.title}: {self.function_name} still raises NotImplementedError: "
                        "write its body, then run this cell again.")
        except Exception as err:  # the reader's code crashed: show where
            if not strict and verbose:
                traceback.print_exc(limit=3)
            return fail(f"✗ {self.title}: your function raised {type(err).__name__}: {err}", err)
        if verbose:
            print(f"✓ {self.title}: all checks passed.")
        return True


REGISTRY: dict[str, Checker] = {}


def checker(chapter: str, exercise: str, number: str, function: str):
    """Decorator: register ``check_fn(fn)`` (raising ``AssertionError``) for one exercise.

    ``chapter`` is the chapter's file stem (``"08_canet"``), ``exercise`` the exercise's
    label in it, ``number`` the book's per-chapter number, ``function`` the signature the
    student writes. ``tests/test_exercises.py`` checks all four against the chapters.
    """

    def wrap(check_fn: Callable[[Callable], None]) -> Checker:
        name = check_fn.__name__
        if name in REGISTRY:
            raise ValueError(f"checker {name!r} registered twice")
        c = Checker(name=name, chapter=chapter, exercise=exercise, number=number, function=function,
                    check=check_fn)
        c.__doc__ = check_fn.__doc__
        REGISTRY[name] = c
        return c

    return wrap


def for_exercise(label: str) -> list[Checker]:
    """The checkers of the exercise labelled ``label``, in the order they were registered."""
    return [c for c in REGISTRY.values() if c.exercise == label]


def as_tensor(x, what: str) -> torch.Tensor:
    """``x`` as a tensor without losing precision (Python floats become float64, not float32)."""
    if isinstance(x, torch.Tensor):
        return x
    try:
        return torch.as_tensor(np.asarray(x))
    except Exception:
        try:
            return torch.as_tensor(x)
        except Exception as err:  # None, a list of tensors, ...
            raise AssertionError(f"{what}: expected a number or a tensor, got {type(x).__name__} ({err})")


def output_tensor(x, shape: tuple[int, ...], what: str,
                  nan_hint: str = "a division by zero, or acos of a number just above 1?") -> torch.Tensor:
    """The reader's answer as a float64 tensor of ``shape``, or an ``AssertionError`` that says why not.

    The checkers' inputs are float64: an answer in lower precision is refused with that
    reason (precision lost by ``.float()`` or a float32 tensor built inside the function).
    """
    t = as_tensor(x, what)
    if tuple(t.shape) != tuple(shape):
        raise AssertionError(f"{what}: expected shape {tuple(shape)}, got {tuple(t.shape)}")
    if t.is_floating_point() and t.dtype != torch.float64:
        raise AssertionError(f"{what}: the inputs are float64 but your answer is "
                             f"{str(t.dtype).replace('torch.', '')}: keep the inputs' dtype "
                             "(no .float(), no float32 tensors inside the function)")
    t = t.detach().to(torch.float64)
    if not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).reshape(t.shape[0], -1).any(dim=-1).sum()) if t.dim() else 1
        raise AssertionError(f"{what}: {bad} entries are NaN or infinite ({nan_hint})")
    return t


def assert_close(actual, expected, what: str, atol: float = 1e-5, rtol: float = 1e-5) -> None:
    """Assert two tensors agree, with a message that names ``what`` and the largest difference.

    A float32 answer to a float64 question that misses the tolerance is told so: that is
    precision lost by ``.float()`` or ``torch.tensor(..., dtype=torch.float32)``.
    """
    actual = as_tensor(actual, what)
    expected = as_tensor(expected, what)
    if actual.shape != expected.shape:
        raise AssertionError(f"{what}: expected shape {tuple(expected.shape)}, got {tuple(actual.shape)}")
    given = actual.dtype
    low_precision = actual.is_floating_point() and expected.dtype == torch.float64 and given != torch.float64
    actual = actual.detach().to(expected.dtype)
    if not bool(torch.isfinite(actual).all()) and bool(torch.isfinite(expected).all()):
        raise AssertionError(f"{what}: the answer contains NaN or infinite values")
    if not torch.allclose(actual, expected, atol=atol, rtol=rtol):
        diff = (actual - expected).abs().max().item()
        hint = ""
        if low_precision:
            hint = (f" Your answer is {str(given).replace('torch.', '')} for float64 inputs: precision is lost "
                    "somewhere (.float(), or a float32 tensor); keep the inputs' dtype.")
        raise AssertionError(f"{what}: largest difference from the expected value is {diff:.3g}.{hint}")


def name_the_slip(actual, slips: dict[str, torch.Tensor], what: str, atol: float = 1e-6) -> None:
    """Raise ``AssertionError`` naming the slip when ``actual`` equals one of ``slips`` (the answers a
    classic mistake gives: the product in the other order, a conjugate, radians for degrees, ...),
    so that a student reads which mistake, not only the largest difference. ``slips`` maps a
    sentence saying what was done to the tensor that mistake produces."""
    actual = as_tensor(actual, what).detach()
    for said, wrong in slips.items():
        wrong = wrong.to(actual.dtype) if actual.is_floating_point() else wrong
        if actual.shape == wrong.shape and torch.allclose(actual, wrong, atol=atol, rtol=0.0):
            raise AssertionError(f"{what}: {said}")


def _load_chapter_modules() -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("ch"):
            module = importlib.import_module(f"{__name__}.{info.name}")
            for name, obj in vars(module).items():
                if isinstance(obj, Checker):
                    globals()[name] = obj


_load_chapter_modules()
