"""Tables for the console and for Markdown: one formatter for teleop-demo, teleop-soak and teleop.tools.bench.

:func:`fmt_number` formats one cell; :func:`text_table` lines columns up for a terminal (each
column as wide as its widest cell, so long cells never run into the next column);
:func:`markdown_table` writes a GitHub-flavoured table with the same padding (it reads aligned
in a terminal too) and every cell escaped (``|`` -> ``\\|``, newlines -> spaces), so a cell
such as ``max |e| 0.13 rad`` renders as one cell.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any


def fmt_number(value: Any, digits: int = 1) -> str:
    """A table cell: ``-`` for None, floats with ``digits`` decimals, the rest as str."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _cells(header: Sequence[Any], rows: Iterable[Sequence[Any]]) -> tuple[list[str], list[list[str]]]:
    head = [str(h) for h in header]
    body = []
    for row in rows:
        cells = ["-" if c is None else str(c) for c in row]
        if len(cells) != len(head):
            raise ValueError(f"a row has {len(cells)} cells, the header {len(head)}: {cells!r}")
        body.append(cells)
    return head, body


def _aligns(align: str, n: int) -> str:
    """One of ``l`` / ``r`` per column; the default is the first column left, the others right."""
    align = align or "l" + "r" * (n - 1)
    if len(align) != n or set(align) - {"l", "r"}:
        raise ValueError(f"align must be {n} of 'l'/'r', got {align!r}")
    return align


def _pad(cell: str, width: int, how: str) -> str:
    return cell.ljust(width) if how == "l" else cell.rjust(width)


def text_table(
    header: Sequence[Any], rows: Iterable[Sequence[Any]], *, align: str = "", indent: str = "", gap: int = 2
) -> str:
    """Aligned plain-text columns, ``gap`` spaces apart, each line starting with ``indent``.

    ``align``: one ``l`` or ``r`` per column (default: first left, the rest right). Trailing
    spaces are stripped.
    """
    head, body = _cells(header, rows)
    how = _aligns(align, len(head))
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    sep = " " * gap
    return "\n".join(
        (indent + sep.join(_pad(c, w, a) for c, w, a in zip(row, widths, how, strict=True))).rstrip()
        for row in [head, *body]
    )


def markdown_escape(cell: Any) -> str:
    """A Markdown table cell: every ``|`` escaped (GFM splits cells on each unescaped pipe, even
    inside code spans), newlines as spaces."""
    return str(cell).replace("\r", " ").replace("\n", " ").replace("|", "\\|")


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]], *, align: str = "") -> str:
    """A GFM table, cells escaped (:func:`markdown_escape`) and padded to their column's width.

    ``align`` as in :func:`text_table`, written into the delimiter row (``---`` / ``--:``).
    """
    head, body = _cells(header, rows)
    head = [markdown_escape(c) for c in head]
    body = [[markdown_escape(c) for c in r] for r in body]
    how = _aligns(align, len(head))
    widths = [max(3, *(len(r[i]) for r in [head, *body])) for i in range(len(head))]
    delim = ["-" * w if a == "l" else "-" * (w - 1) + ":" for w, a in zip(widths, how, strict=True)]

    def line(cells: Sequence[str], pads: str) -> str:
        return "| " + " | ".join(_pad(c, w, a) for c, w, a in zip(cells, widths, pads, strict=True)) + " |"

    return "\n".join([line(head, "l" * len(head)), line(delim, "l" * len(head)), *(line(r, how) for r in body)])


def file_listing(directory: str | Path, names: Iterable[str]) -> str:
    """``DIR/: a, b, c``: the files (or directories) of ``names`` that exist in ``directory``, in
    that order, for the line a command prints about what it wrote."""
    d = Path(directory)
    present = [n for n in dict.fromkeys(names) if (d / n).exists()]
    return f"{d}/: " + (", ".join(present) if present else "(nothing)")
