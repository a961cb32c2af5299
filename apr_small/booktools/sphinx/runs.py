"""Sphinx extension: the ``{apr-runs-table}`` directive of the build report.

It lists, per chapter, the training runs that this build recorded (``$APR_RESULTS_DIR``,
the JSON of :func:`apr_small.course.experiments.train_and_evaluate`): how many were trained, how
many were served from the run cache, their optimisation steps and training seconds. The
table is filled in after every document has been read (``doctree-resolved``), that is
after every chapter has executed, so it describes this build, whatever the page order.
Only runs of this budget and this code version are counted.
"""

from __future__ import annotations

from docutils import nodes
from sphinx.util.docutils import SphinxDirective

__all__ = ["setup", "collect_runs", "execution_sentence"]


class runs_table_node(nodes.General, nodes.Element):  # noqa: N801 (docutils node naming)
    pass


class RunsTable(SphinxDirective):
    def run(self):
        return [runs_table_node()]


def collect_runs() -> dict:
    """``{chapter: {"trained": n, "cached": n, "steps": total, "seconds": total, "runs": [names]}}``."""
    from ...course import results
    from ...config import budget
    from ...runspec import code_version

    out: dict = {}

    def row(chapter):
        return out.setdefault(chapter or "(no chapter named)",
                              {"trained": 0, "cached": 0, "steps": 0, "seconds": 0.0, "runs": []})

    current, name_of_budget = code_version(), budget()
    for name in results.list_results():
        try:
            rec = results.load_result(name)
        except (OSError, ValueError):
            continue
        cfg = rec.get("config", {})
        if rec.get("budget") != name_of_budget or cfg.get("code") != current or "steps" not in cfg:
            continue
        first = row(cfg.get("chapter"))
        cached = bool(cfg.get("from_cache"))  # a run trained by an earlier build of the same code
        first["cached" if cached else "trained"] += 1
        if not cached:
            first["steps"] += int(cfg["steps"])
            first["seconds"] += float(cfg.get("train_s") or 0.0)
        first["runs"].append(name)
        for chapter in cfg.get("reused_by") or []:  # later chapters that reused the same run
            row(chapter)["cached"] += 1
            row(chapter)["runs"].append(name + " (reused)")
    return out


def _table(header: list[str], rows: list[list[str]]) -> nodes.table:
    table = nodes.table()
    group = nodes.tgroup(cols=len(header))
    table += group
    for _ in header:
        group += nodes.colspec(colwidth=1)
    head, body = nodes.thead(), nodes.tbody()
    for cells, parent in [(header, head)] + [(r, body) for r in rows]:
        row = nodes.row()
        for cell in cells:
            entry = nodes.entry()
            entry += nodes.paragraph(text=cell)
            row += entry
        parent += row
    group += head
    group += body
    return table


def _fill(app, doctree, docname):
    for node in list(doctree.findall(runs_table_node)):
        runs = collect_runs()
        if not runs:
            node.replace_self(nodes.paragraph(text="No training run of this budget and code version was recorded "
                                                   "in this build."))
            continue
        rows = [[ch, str(r["trained"]), str(r["cached"]), f"{r['steps']:,}", f"{r['seconds']:.0f}",
                 ", ".join(sorted(r["runs"]))] for ch, r in sorted(runs.items())]
        rows.append(["total", str(sum(r["trained"] for r in runs.values())),
                     str(sum(r["cached"] for r in runs.values())), f"{sum(r['steps'] for r in runs.values()):,}",
                     f"{sum(r['seconds'] for r in runs.values()):.0f}", ""])
        node.replace_self(_table(["chapter", "runs trained", "runs from the cache", "steps trained",
                                  "training seconds", "runs"], rows))


class execution_node(nodes.General, nodes.Element):  # noqa: N801
    pass


class ExecutionSummary(SphinxDirective):
    def run(self):
        return [execution_node()]


def execution_sentence(summary: dict | None) -> str:
    """One sentence on how the chapters of this build were executed (``run_chapter``'s summary)."""
    if not summary:
        return ("No record of a parallel execution was found (_build/executed/execution.json): the chapters "
                "were executed by the book build itself, one at a time.")
    chapters = summary.get("chapters", {})
    total = sum(chapters.values())
    alone = summary.get("alone") or []
    return (f"This build executed its {len(chapters)} chapters {summary.get('jobs')} at a time, one torch thread "
            f"each" + (f" ({', '.join(alone)} afterwards, alone)" if alone else "") +
            f", on a machine with {summary.get('cpus')} CPU cores: {total:,.0f} s of chapter execution in "
            f"{summary.get('wall_s', 0):,.0f} s ({summary.get('wall_s', 0) / 60:.1f} min) of wall-clock time, "
            f"finished {summary.get('finished')}, budget {summary.get('budget')}.")


def _fill_execution(app, doctree, docname):
    import json
    from pathlib import Path

    from ..run_chapter import EXECUTION_SUMMARY

    for node in list(doctree.findall(execution_node)):
        path = Path(app.srcdir) / "_build" / "executed" / EXECUTION_SUMMARY
        try:
            summary = json.loads(path.read_text())
        except (OSError, ValueError):
            summary = None
        node.replace_self(nodes.paragraph(text=execution_sentence(summary)))


def setup(app):
    app.add_node(runs_table_node)
    app.add_node(execution_node)
    app.add_directive("apr-runs-table", RunsTable)
    app.add_directive("apr-execution-summary", ExecutionSummary)
    app.connect("doctree-resolved", _fill_execution)
    app.connect("doctree-resolved", _fill)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
