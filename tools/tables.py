"""Tables for the console and for Markdown: one formatter for teleop-demo, teleop-soak and teleop.tools.bench.

Columns are as wide as their widest cell; Markdown cells are escaped (``|`` -> ``\\|``, newlines ->
spaces), so ``max |e| 0.13 rad`` stays one cell.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any


def fmt_number(value: Any, digits: int = 1) -> str:
    """A table cell: ``-`` for None, floats with ``digits`` decimals, the rest as str."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _cells(
    header: Sequence[Any], rows: Iterable[Sequence[Any]], align: str, cell: Callable[[Any], str] = str
) -> tuple[list[str], list[list[str]], str]:
    """Header and rows as text (None as ``-``), and one ``l`` / ``r`` per column (default: first left, the rest right)."""
    head = [cell(h) for h in header]
    body = []
    for row in rows:
        cells = [cell("-" if c is None else c) for c in row]
        if len(cells) != len(head):
            raise ValueError(f"a row has {len(cells)} cells, the header {len(head)}: {cells!r}")
        body.append(cells)
    align = align or "l" + "r" * (len(head) - 1)
    if len(align) != len(head) or set(align) - {"l", "r"}:
        raise ValueError(f"align must be {len(head)} of 'l'/'r', got {align!r}")
    return head, body, align


def _pad(cell: str, width: int, how: str) -> str:
    return cell.ljust(width) if how == "l" else cell.rjust(width)


def text_table(
    header: Sequence[Any], rows: Iterable[Sequence[Any]], *, align: str = "", indent: str = "", gap: int = 2
) -> str:
    """Aligned plain-text columns, ``gap`` spaces apart, each line after ``indent``, trailing spaces stripped."""
    head, body, how = _cells(header, rows, align)
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    sep = " " * gap
    return "\n".join(
        (indent + sep.join(_pad(c, w, a) for c, w, a in zip(row, widths, how, strict=True))).rstrip()
        for row in [head, *body]
    )


def markdown_escape(cell: Any) -> str:
    """A Markdown table cell: every ``|`` escaped (GFM splits on each, even in code spans), newlines as spaces."""
    return str(cell).replace("\r", " ").replace("\n", " ").replace("|", "\\|")


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]], *, align: str = "") -> str:
    """A GFM table, cells escaped and padded to their column's width; ``align`` as in :func:`text_table`."""
    head, body, how = _cells(header, rows, align, markdown_escape)
    widths = [max(3, *(len(r[i]) for r in [head, *body])) for i in range(len(head))]
    delim = ["-" * w if a == "l" else "-" * (w - 1) + ":" for w, a in zip(widths, how, strict=True)]

    def line(cells: Sequence[str], pads: str) -> str:
        return "| " + " | ".join(_pad(c, w, a) for c, w, a in zip(cells, widths, pads, strict=True)) + " |"

    return "\n".join([line(head, "l" * len(head)), line(delim, "l" * len(head)), *(line(r, how) for r in body)])


def file_listing(directory: str | Path, names: Iterable[str]) -> str:
    """``DIR/: a, b, c``: those of ``names`` that exist in ``directory``, in order (for a "wrote" line)."""
    d = Path(directory)
    present = [n for n in dict.fromkeys(names) if (d / n).exists()]
    return f"{d}/: " + (", ".join(present) if present else "(nothing)")
