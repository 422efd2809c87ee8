"""The generated tables of the docs: a script's table lives between two marker comments of a Markdown file."""

from __future__ import annotations

from pathlib import Path


def replace_between(path: Path, begin: str, end: str, table: str) -> None:
    """Rewrite what stands between the markers ``begin`` and ``end`` of ``path`` with ``table``."""
    text = path.read_text()
    start, stop = text.index(begin) + len(begin), text.index(end)
    path.write_text(text[:start] + "\n\n" + table + "\n" + text[stop:])
