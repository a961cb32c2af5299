"""The student edition of the course: notebooks that read well in plain Jupyter, the
solution-free HTML book, and the chapters as nbgrader assignments.

    python -m apr_small.booktools.student [--out _build/student] [--no-html] [--execute] [--nbgrader DIR]
    python -m apr_small.booktools.student.grading COURSE ASSIGNMENT

Modules: :mod:`~apr_small.booktools.student.chapter` (a chapter's exercises, solutions and numbers;
removing the solutions), :mod:`~apr_small.booktools.student.plain` (MyST -> plain Jupyter Markdown),
:mod:`~apr_small.booktools.student.edition` (building the edition), :mod:`~apr_small.booktools.student.grading`
(nbgrader). See ``book/instructors.md``.
"""

from .chapter import PLACEHOLDER, Chapter, Exercise, is_stub, scan, strip_solutions
from .book import book_chapters
from .edition import (INSTRUCTOR_PAGES, main, student_notebook, write_student_config,
                      write_student_notebooks, write_student_sources)

__all__ = ["PLACEHOLDER", "Chapter", "Exercise", "INSTRUCTOR_PAGES", "book_chapters", "is_stub", "main", "scan",
           "strip_solutions", "student_notebook", "write_student_config", "write_student_notebooks",
           "write_student_sources"]
