"""Markdown tables: the one writer of the tables that commands print and studies write."""

from __future__ import annotations

from typing import Any, Mapping, Sequence


def ba_only_note(trajectories: Mapping[str, Any] | None) -> str | None:
    """The line that says why a loop-closing run has no BA-only row (eval.compare_ba off)."""
    t = trajectories or {}
    if "slam" in t and "ba" not in t:
        return "BA only (local BA without loop closures) not computed: run with --compare ba for it"
    return None


def markdown_table(headers: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub-markdown table: the header row, the `---` row and one line per row (no final
    newline). Cells are written with str(); `|` is escaped and a newline becomes a space, so a
    cell cannot break the table."""

    def line(cells: Sequence[Any]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|").replace("\n", " ") for c in cells) + " |"

    return "\n".join([line(headers), "| " + " | ".join("---" for _ in headers) + " |"] + [line(r) for r in rows])
