"""Sphinx extension: the ``{apr-runs-table}`` directive of the build report.

It lists, per chapter, the training runs that this build recorded (``$APR_RESULTS_DIR``,
the JSON of :func:`apr_small.course.experiments.train_and_evaluate`): how many were trained, how
many were served from the run cache, their optimisation steps and training seconds. The
table is filled in after every document has been read (``doctree-resolved``), that is
after every chapter has executed, so it describes this build, whatever the page order.
Only runs of this budget and this code version are counted.

The ``{apr-execution-summary}`` directive states how the chapters were executed and, when
``make book`` measured the machine's speed index first (:mod:`apr_small.course.speed`, the
``speed_index`` result), gives every chapter's seconds also in *reference steps*
(seconds / the index): a cost that builds on different days can be compared by.
"""

from __future__ import annotations

from docutils import nodes
from sphinx.util.docutils import SphinxDirective

__all__ = ["setup", "collect_runs", "execution_sentence", "speed_index", "reference_steps", "speed_sentence",
           "bench_rows"]


class runs_table_node(nodes.General, nodes.Element):  # noqa: N801 (docutils node naming)
    pass


class RunsTable(SphinxDirective):
    def run(self):
        return [runs_table_node()]


def collect_runs() -> dict:
    """``{chapter: {"trained": n, "cached": n, "steps": total, "seconds": total, "runs": [names]}}``.

    A results file that cannot be read as a record raises ``ValueError`` naming it
    (:func:`apr_small.course.results.load_result`), so the build report fails instead of
    leaving that run out."""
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
            rec = results.load_result(name)  # a file that is no record raises, naming it: the build fails
        except FileNotFoundError:
            continue  # removed since it was listed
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


def speed_index() -> dict | None:
    """The ``speed_index`` result of this build (:func:`apr_small.course.speed.measure`), or None."""
    from ...course import results

    try:
        return results.load_result("speed_index")["metrics"]
    except FileNotFoundError:
        return None


def reference_steps(seconds: float, index: dict | None) -> str:
    """``seconds`` in thousands of reference steps (``"12.3k"``), or ``"–"`` without an index."""
    if not index or not index.get("reference_step_ms"):
        return "–"
    return f"{seconds / (index['reference_step_ms'] / 1000.0) / 1000:,.1f}k"


def speed_sentence(index: dict | None, chapter_seconds: float | None = None) -> str:
    """The speed index of this build, and the chapters' cost in reference steps."""
    if not index:
        return ("No speed index was measured for this build (make book measures it first: python -m "
                "apr_small.course.speed), so its seconds are not converted into reference steps.")
    text = (f"The speed index of this build, measured before the chapters ran, is "
            f"{index['reference_step_ms']:.1f} ms per reference step (one optimisation step of PoseNet tiny, "
            f"batch 32, 64 px, one thread; apr_small.course.speed), with a 3x3-convolution peak of "
            f"{index['conv_peak_gflops_1t']:.1f} GFLOP/s on one thread.")
    if chapter_seconds:
        text += (f" The chapters' {chapter_seconds:,.0f} s of execution are "
                 f"{reference_steps(chapter_seconds, index)} reference steps.")
    return text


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
        index = speed_index()
        rows = [[ch, str(r["trained"]), str(r["cached"]), f"{r['steps']:,}", f"{r['seconds']:.0f}",
                 reference_steps(r["seconds"], index), ", ".join(sorted(r["runs"]))] for ch, r in sorted(runs.items())]
        total_s = sum(r["seconds"] for r in runs.values())
        rows.append(["total", str(sum(r["trained"] for r in runs.values())),
                     str(sum(r["cached"] for r in runs.values())), f"{sum(r['steps'] for r in runs.values()):,}",
                     f"{total_s:.0f}", reference_steps(total_s, index), ""])
        node.replace_self(_table(["chapter", "runs trained", "runs from the cache", "steps trained",
                                  "training seconds", "training in reference steps", "runs"], rows))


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
        index = speed_index()
        chapters = (summary or {}).get("chapters", {})
        out = [nodes.paragraph(text=execution_sentence(summary)),
               nodes.paragraph(text=speed_sentence(index, sum(chapters.values()) or None))]
        if chapters:
            rows = [[Path(ch).stem, f"{secs:,.0f}", reference_steps(secs, index)] for ch, secs in chapters.items()]
            out.append(_table(["chapter", "seconds in this build", "reference steps"], rows))
        node.replace_self(out)


class bench_node(nodes.General, nodes.Element):  # noqa: N801
    pass


class BenchTable(SphinxDirective):
    def run(self):
        return [bench_node()]


def bench_rows(table: dict) -> list[list[str]]:
    """The rows of the training-step table (:func:`apr_small.course.bench.step_table`) as text."""
    def num(v, spec):
        return format(v, spec) if isinstance(v, (int, float)) else "–"

    def pct(v):
        return f"{100 * v:.0f} %" if isinstance(v, (int, float)) else "–"

    index = table.get("speed", {}).get("reference_step_ms")
    rows = []
    for r in table.get("rows", []):
        if "error" in r:
            rows.append([r["family"], r["error"]] + [""] * 7)
            continue
        ms1 = r.get("ms_per_step_1t")
        rows.append([r["family"], str(r["images_per_step"]), num(r["gflop_per_step"], ".2f"), num(ms1, ".1f"),
                     num(ms1 / index, ".2f") if index and ms1 else "–", num(r.get("ms_per_step_2t"), ".1f"),
                     num(r.get("gflops_1t"), ".1f"), pct(r.get("peak_fraction_1t")), pct(r.get("peak_fraction_2t"))])
    return rows


def _fill_bench(app, doctree, docname):
    from ...course import results

    for node in list(doctree.findall(bench_node)):
        try:
            table = results.load_result("bench_steps")["metrics"]
        except FileNotFoundError:
            node.replace_self(nodes.paragraph(text="No training-step table was measured in this build "
                                                   "(make book runs python -m apr_small.course.bench --steps)."))
            continue
        node.replace_self(_table(["family", "images per step", "GFLOP per step (fwd + bwd)", "ms per step, 1 thread",
                                  "reference steps per step", "ms per step, 2 threads", "GFLOP/s, 1 thread",
                                  "of the conv peak, 1 thread", "of the conv peak, 2 threads"], bench_rows(table)))


def setup(app):
    app.add_node(bench_node)
    app.add_directive("apr-bench-table", BenchTable)
    app.connect("doctree-resolved", _fill_bench)
    app.add_node(runs_table_node)
    app.add_node(execution_node)
    app.add_directive("apr-runs-table", RunsTable)
    app.add_directive("apr-execution-summary", ExecutionSummary)
    app.connect("doctree-resolved", _fill_execution)
    app.connect("doctree-resolved", _fill)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
