"""The book's table of contents (``_toc.yml``): its files, chapters and parts, in book order."""

from __future__ import annotations

from pathlib import Path

__all__ = ["toc_files", "toc_chapters", "toc_parts"]


def toc_files(root: Path) -> list[str]:
    """Every file listed in ``root/_toc.yml`` (without suffix), in book order, the root page first."""
    import yaml

    found: list[str] = []

    def walk(node):
        if isinstance(node, dict):
            if "file" in node:
                found.append(node["file"])
            for key in ("parts", "chapters", "sections"):
                for child in node.get(key, []):
                    walk(child)

    toc = yaml.safe_load((Path(root) / "_toc.yml").read_text())
    found.append(toc["root"])
    walk(toc)
    return found


def toc_chapters(root: Path) -> list[Path]:
    """The chapter notebooks (``chapters/*.md``) listed in ``root/_toc.yml``, in book order."""
    return [Path(root) / f"{f}.md" for f in toc_files(root) if f.startswith("chapters/")]


def toc_parts(root: Path) -> dict[str, str]:
    """``{file: caption of its part}`` for every file of ``root/_toc.yml`` listed under a part."""
    import yaml

    toc = yaml.safe_load((Path(root) / "_toc.yml").read_text())
    return {c["file"]: part.get("caption", "") for part in toc.get("parts", [])
            for c in part.get("chapters", []) if "file" in c}
