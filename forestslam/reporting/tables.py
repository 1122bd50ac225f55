"""Markdown tables: the one writer of the tables that commands print and studies write."""

from __future__ import annotations

from typing import Any, Sequence


def markdown_table(headers: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-markdown table: the header row, the `---` row and one line per row (no final
    newline). Cells are written with str(); `|` is escaped and a newline becomes a space, so a
    cell cannot break the table."""

    def line(cells: Sequence[Any]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|").replace("\n", " ") for c in cells) + " |"

    return "\n".join([line(headers), "| " + " | ".join("---" for _ in headers) + " |"] + [line(r) for r in rows])
