"""Check Markdown tables as a renderer sees them (markdown-it-py, GFM tables).

A renderer gives every body row its header's number of cells: it drops the cells beyond and
pads the missing ones, so an unescaped ``|`` inside a cell silently cuts a note short or
shifts a row's label away. :func:`table_problems` finds those rows: it takes each table row
the parser found, splits its source line on unescaped pipes (the GFM rule, which holds even
inside code spans) and compares the count with the header's; it also checks that the
rendered cells still hold all of the row's text.
"""

from __future__ import annotations

import re

from markdown_it import MarkdownIt

_PIPE = re.compile(r"(?<!\\)\|")


def source_cells(line: str) -> list[str]:
    """The cells of a GFM table row's source line (outer pipes optional, ``\\|`` kept in its cell)."""
    text = line.strip()
    if text.startswith("|"):
        text = text[1:]
    if text.endswith("|") and not text.endswith("\\|"):
        text = text[:-1]
    return [c.strip() for c in _PIPE.split(text)]


def tables(text: str) -> list[dict]:
    """Each table: its header cells (rendered) and, per row, (line number, rendered cells)."""
    tokens = MarkdownIt("commonmark").enable("table").parse(text)
    found: list[dict] = []
    row: list[str] | None = None
    row_line = -1
    in_head = False
    for tok in tokens:
        if tok.type == "table_open":
            found.append({"line": tok.map[0] if tok.map else -1, "header": [], "rows": []})
        elif tok.type == "thead_open":
            in_head = True
        elif tok.type == "thead_close":
            in_head = False
        elif tok.type == "tr_open":
            row, row_line = [], tok.map[0] if tok.map else -1
        elif tok.type == "inline" and row is not None:
            row.append(tok.content)
        elif tok.type == "tr_close" and row is not None:
            if in_head:
                found[-1]["header"] = row
            else:
                found[-1]["rows"].append((row_line, row))
            row = None
    return found


def table_problems(text: str) -> list[str]:
    """One message per table row whose source has another number of cells than its header, or
    whose rendered cells lost some of its text; empty when every table renders as written."""
    lines = text.splitlines()
    problems = []
    for table in tables(text):
        n = len(table["header"])
        for line_no, cells in table["rows"]:
            src = lines[line_no]
            got = len(source_cells(src))
            if got != n:
                problems.append(f"line {line_no + 1}: {got} cells, header has {n}: {src}")
                continue
            rendered = re.sub(r"\s+", "", "".join(cells))
            written = re.sub(r"\s+", "", "".join(c.replace("\\|", "|") for c in source_cells(src)))
            if rendered != written:
                problems.append(f"line {line_no + 1}: rendered cells lost text: {src}")
    return problems
