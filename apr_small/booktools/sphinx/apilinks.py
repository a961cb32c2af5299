"""Sphinx extension: code mentions in the chapters link to the API reference (``book/api.md``).

An inline code literal of a chapter (``nodes.literal``: Markdown backticks, never a code
cell, a cell's output or maths) whose text names one documented ``apr_small`` object becomes
a link to that object's anchor, e.g. ``apr_small.data.samplers.evaluate_centres``,
``protocols.standard_fit()``, ``fit`` or ``data.samplers.ViewGroupDataset``. The rules
(:func:`mention_target`, our choice):

* a trailing call ``(...)`` is stripped; what is left must be a dotted Python name;
* a name that the page's code cells import from ``apr_small`` means what they import
  (``G.quat_mul`` after ``from apr_small import geometry as G``);
* it names an object when it equals a documented fully qualified name or is a suffix of one
  that starts after a dot (``standard_fit`` matches ``apr_small.course.protocols.standard_fit``);
  a name a package re-exports (``apr_small.data.SyntheticScene``) is an alias of the object;
* all matches must be the same object, otherwise (``render``: a module and a method) the
  mention stays plain text, as does a name that matches nothing;
* a module is linked only from a dotted mention (``data.samplers``, ``apr_small.geometry``),
  never from a bare word: ``train``, ``config`` and ``results`` are also ordinary words.

The documented objects are those of the Python domain, known only after every page (the API
stubs included) has been read; the literals are therefore replaced when each doctree is
resolved for writing (``doctree-resolved``), not when it is read. The number of links per
page is logged at the end of the build.

Docstrings may name an object where their module imports it or their package re-exports it
(``:class:`SyntheticScene``` in ``apr_small.data.chapter``, ``apr_small.data.Augment``): a
``missing-reference`` handler links such a name to the module that documents the object.

The extension also keeps the API stubs that autosummary generates under
``apilinks_stub_dir`` (``book/api``) in the build: ``only_build_toc_files: true`` makes
``sphinx_external_toc`` exclude every source file that is not in ``_toc.yml``, so from the
second build on (when the stubs exist before the build starts) it would exclude them.
"""

from __future__ import annotations

import ast
import fnmatch
import importlib
import re
from collections.abc import Iterable, Mapping

from docutils import nodes
from sphinx.util.nodes import make_refnode

__all__ = ["setup", "mention_name", "mention_target", "documented_names", "imported_names"]

# a dotted Python name, then an optional call: ``a.b.c``, ``f()``, ``f(x, y=2)``
_MENTION = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*)\s*(?:\(.*\))?\s*$", re.S)


def mention_name(text: str) -> str | None:
    """The dotted name a code literal mentions (``"fit(model, data)"`` -> ``"fit"``), else None."""
    match = _MENTION.match(text)
    return match.group(1) if match else None


def mention_target(text: str, names: Mapping[str, str], modules: Iterable[str] = (),
                   imported: Mapping[str, str] | None = None) -> str | None:
    """The one object that the code literal ``text`` names, or None (unknown or ambiguous).

    ``names`` maps every documented fully qualified name, aliases included, to the object's
    own (canonical) name; ``modules`` are the names among them that are modules, which a bare
    (undotted) mention never links to (but they make it ambiguous). ``imported`` maps the
    names that the page's code cells bind to what they import (:func:`imported_names`): with
    ``G`` for ``apr_small.geometry``, ``G.quat_mul`` names ``apr_small.geometry.quat_mul``,
    an imported ``VARIANTS`` is the page's one, however many modules define one, and a bare
    name the page defines itself (``""``) names nothing of the package.
    """
    name = mention_name(text)
    if name is None:
        return None
    head, _, rest = name.partition(".")
    bound = (imported or {}).get(head)
    if bound:
        target = names.get(bound + ("." + rest if rest else ""))
    elif bound == "" and not rest:  # a bare name the page defines (a dotted one still may be ours)
        target = None
    elif name in names:
        target = names[name]
    else:
        targets = {target for full, target in names.items() if full.endswith("." + name)}
        target = targets.pop() if len(targets) == 1 else None
    return target if target and ("." in name or target not in set(modules)) else None


def imported_names(source: str) -> dict[str, str]:
    """``{local name: fully qualified name}`` that the Python ``source`` imports from ``apr_small``.

    ``import apr_small.geometry as G`` gives ``{"G": "apr_small.geometry"}``;
    ``from apr_small.config import budget`` gives ``{"budget": "apr_small.config.budget"}``.
    A name that ``source`` defines at top level (``def aggregate``, ``class Net``, ``x = ...``)
    or imports from elsewhere maps to ``""``: it is the page's own, not the package's (an exercise's ``aggregate`` is not
    :func:`apr_small.course.report.aggregate`). Lines that are not Python (IPython ``%`` magics,
    ``!`` shell) are ignored.
    """
    try:
        tree = ast.parse(source)
    except SyntaxError:
        lines = [line for line in source.splitlines() if not line.lstrip().startswith(("%", "!"))]
        try:
            tree = ast.parse("\n".join(lines))
        except SyntaxError:
            return {}
    out: dict[str, str] = {}
    for statement in tree.body:  # in order: the last binding of a name wins
        if isinstance(statement, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out[statement.name] = ""
            continue
        if isinstance(statement, (ast.Assign, ast.AnnAssign)):
            targets = statement.targets if isinstance(statement, ast.Assign) else [statement.target]
            out.update((n.id, "") for t in targets for n in ast.walk(t) if isinstance(n, ast.Name))
            continue
        for node in ast.walk(statement):
            ours = isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "apr_small"
            if isinstance(node, ast.Import):
                for alias in node.names:
                    local = alias.asname or alias.name.split(".")[0]
                    ours = alias.name.split(".")[0] == "apr_small"
                    out[local] = (alias.name if alias.asname else "apr_small") if ours else ""
            elif isinstance(node, ast.ImportFrom):
                for alias in node.names:
                    if alias.name != "*":
                        out[alias.asname or alias.name] = f"{node.module}.{alias.name}" if ours else ""
    return out


def documented_names(objects: Mapping[str, str], modules: Iterable[str]) -> dict[str, str]:
    """``{qualified name: canonical name}`` for the documented ``objects`` and their aliases.

    ``objects`` maps each documented name to its kind (``"function"``, ``"class"``,
    ``"method"``, ``"module"``, ...). An alias is a name in a documented module's ``__all__``
    (``apr_small.data.SyntheticScene``) whose object is documented where it is defined.
    """
    names = {full: full for full in objects}
    for modname in modules:
        try:
            module = importlib.import_module(modname)
        except ImportError:
            continue
        for attr in getattr(module, "__all__", ()):
            obj = getattr(module, attr, None)
            home = f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', attr)}"
            alias = f"{modname}.{attr}"
            if home in objects and alias not in names:
                names[alias] = home
    return names


def _in_skipped_context(node: nodes.Node) -> bool:
    """Inside a link, a title, a code cell or its output, or an API description itself."""
    parent = node.parent
    while parent is not None:
        if isinstance(parent, (nodes.reference, nodes.title, nodes.literal_block, nodes.math,
                               nodes.math_block, nodes.raw)):
            return True
        if type(parent).__name__ in {"pending_xref", "desc", "desc_signature"}:
            return True
        if isinstance(parent, nodes.container) and (
                "cell" in parent.get("classes", []) or str(parent.get("nb_element", "")).startswith("cell")):
            return True
        parent = parent.parent
    return False


def _index(app):
    """``(names, modules, anchors)`` of the Python domain, built once per build, after reading."""
    cached = getattr(app, "_apilinks_index", None)
    if cached is not None:
        return cached
    domain = app.env.get_domain("py")
    objects = {name: obj.objtype for name, obj in domain.objects.items()
               if name.split(".")[0] == "apr_small" and not obj.aliased}
    modules = {name for name, kind in objects.items() if kind == "module"}
    anchors = {name: (obj.docname, obj.node_id) for name, obj in domain.objects.items() if name in objects}
    cached = (documented_names(objects, sorted(modules)), modules, anchors)
    app._apilinks_index = cached
    return cached


def _link_literals(app, doctree, docname: str) -> None:
    if not any(fnmatch.fnmatch(docname, pattern) for pattern in app.config.apilinks_docs):
        return
    names, modules, anchors = _index(app)
    imported: dict[str, str] = {}
    for cell in doctree.findall(nodes.container):  # in page order
        if cell.get("nb_element") == "cell_code_source":
            imported.update(imported_names(cell.astext()))
    # a name imported from where it is re-exported means the object where it is documented
    imported = {local: full and (_canonical(full) or full) for local, full in imported.items()}
    count = 0
    for literal in list(doctree.findall(nodes.literal)):
        if _in_skipped_context(literal):
            continue
        target = mention_target(literal.astext(), names, modules, imported)
        if target is None or target not in anchors:
            continue
        todoc, anchor = anchors[target]
        literal["classes"] = literal.get("classes", []) + ["xref", "py", "py-obj"]
        ref = make_refnode(app.builder, docname, todoc, anchor, literal.deepcopy(), target)
        literal.replace_self(ref)
        count += 1
    app._apilinks_counts = getattr(app, "_apilinks_counts", {})
    app._apilinks_counts[docname] = count


def _forget_index(app, *args) -> None:
    app._apilinks_index = None


def _report(app, exception) -> None:
    counts = getattr(app, "_apilinks_counts", None)
    if exception is None and counts:
        from sphinx.util import logging

        logger = logging.getLogger(__name__)
        total = sum(counts.values())
        logger.info("[apilinks] %d code mentions linked to the API: %s", total,
                    ", ".join(f"{doc} {n}" for doc, n in sorted(counts.items())))


def _canonical(dotted: str) -> str | None:
    """``module.qualname`` of the object that the dotted ``apr_small`` name imports, else None."""
    parts = dotted.split(".")
    if parts[0] != "apr_small":
        return None
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr, None)
        if obj is None:
            return None
        if hasattr(obj, "__qualname__") and hasattr(obj, "__module__"):
            return f"{obj.__module__}.{obj.__qualname__}"
        return getattr(obj, "__name__", None) if cut == len(parts) else None
    return None


def _resolve_imported(app, env, node, contnode):
    """``missing-reference``: a docstring's ``:class:`SyntheticScene``` or ``apr_small.data.Augment``
    names an object that its module imports or its package re-exports; link to where it is
    documented (the module that defines it)."""
    if node.get("refdomain") != "py":
        return None
    target, module = node["reftarget"].lstrip("~."), node.get("py:module")
    domain = env.get_domain("py")
    for dotted in [target] + ([f"{module}.{target}"] if module else []):
        home = _canonical(dotted)
        if home and home != dotted and home in domain.objects:
            entry = domain.objects[home]
            return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, home)
    return None


def _keep_api_stubs(app, config) -> None:
    """Keep the generated module pages in the build, except those of the undocumented packages.

    ``apilinks_undocumented`` (packages) is the one rule of what the API reference leaves out:
    their stubs, which autosummary's recursion writes anyway, are excluded from the build, and
    the page template (``autosummary_context["undocumented"]``) leaves them out of the lists."""
    stub_dir = config.apilinks_stub_dir.rstrip("/") + "/"
    undocumented = list(config.apilinks_undocumented)
    config.exclude_patterns = [p for p in config.exclude_patterns if not p.startswith(stub_dir)]
    config.exclude_patterns += [f"{stub_dir}{m}{tail}.rst" for m in undocumented for tail in ("", ".*")]
    config.autosummary_context = dict(config.autosummary_context or {}, undocumented=undocumented)


def setup(app):
    app.add_config_value("apilinks_docs", ["chapters/*"], "env")
    app.add_config_value("apilinks_stub_dir", "book/api", "env")
    app.add_config_value("apilinks_undocumented", ["apr_small.booktools", "apr_small.exercises"], "env")
    # after sphinx_external_toc's own config-inited handler (priority 900) adds the exclusions
    app.connect("config-inited", _keep_api_stubs, priority=950)
    app.connect("env-updated", _forget_index)
    app.connect("missing-reference", _resolve_imported)
    app.connect("doctree-resolved", _link_literals)
    app.connect("build-finished", _report)
    return {"version": "0.1", "parallel_read_safe": True, "parallel_write_safe": False}
