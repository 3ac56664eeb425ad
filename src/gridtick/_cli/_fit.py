"""Tables that fit the terminal: whole columns are chosen or moved, no cell is ever cut.

``gridtick bench`` and ``gridtick audit`` describe each column once (:class:`Column`:
its header, its cells, how soon a reader needs it, whether it names the row) and
:func:`print_table` lays them out for the console's width:

- by default, the columns that name a row (``key``) and then, in ``rank`` order,
  every other column that still fits; a column with nothing in it (every cell
  ``—``) is left out; a line under the table names what was left out;
- ``wide``: every column, in as many tables as the width needs, each repeating
  the key columns, the first with the title, the others marked ``(continued)``.

A column's width is its widest header line or cell: headers break only where
they hold a newline, cells never. Only when the key columns alone are wider
than the console do cells fold onto a second line (rich's ``overflow="fold"``),
which still shows every character. The width is the terminal's, ``COLUMNS`` when
set (as ``shutil.get_terminal_size`` reads it), and 100 when the output is not a
terminal.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import IO, Any

__all__ = [
    "PIPE_WIDTH",
    "Column",
    "console",
    "drop_output",
    "layout",
    "print_table",
    "terminal_width",
]

PIPE_WIDTH = 100
"""Columns of output that is not a terminal (a CI log, a pipe), unless ``COLUMNS`` is set."""

_EMPTY = "—"


@dataclass(frozen=True, slots=True)
class Column:
    """One column of a table: a header (lines split at ``\\n``) and a cell per row."""

    header: str
    cells: Sequence[Any]
    """``str`` or ``rich.text.Text`` (log names must not be read as markup)."""
    justify: str = "right"
    rank: int = 0
    """How soon a reader needs it: the lowest ranks are shown first when space is short."""
    key: bool = False
    """Names the row: always shown, and repeated in every part of a wide table."""
    width: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        from rich.cells import cell_len

        texts = [*self.header.split("\n")]
        for cell in self.cells:
            texts.extend(_plain(cell).split("\n"))
        object.__setattr__(self, "width", max(map(cell_len, texts), default=0))

    @property
    def empty(self) -> bool:
        """Nothing to read: every cell is ``—`` (or there are no rows)."""
        return all(_plain(cell) == _EMPTY for cell in self.cells)

    @property
    def name(self) -> str:
        """The header on one line (for the note of what was left out)."""
        return " ".join(self.header.split())


def _plain(cell: Any) -> str:
    return cell if isinstance(cell, str) else str(cell.plain)


def terminal_width(stream: IO[str]) -> int:
    """``COLUMNS`` if set to a positive integer, else the terminal's width, else 100."""
    env = os.environ.get("COLUMNS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        if stream.isatty():
            return os.get_terminal_size(stream.fileno()).columns or PIPE_WIDTH
    except (AttributeError, OSError, ValueError):
        pass  # a stream without a descriptor (a test's capture): not a terminal
    return PIPE_WIDTH


def drop_output(stream: IO[str]) -> None:
    """Point ``stream``'s descriptor at ``/dev/null``: its reader has gone (``gridtick audit
    LOG | head``), and what is still buffered must not fail again at the exit's flush."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):
        return  # no descriptor (a test's capture): nothing is flushed at exit
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)


def console(stream: IO[str], width: int | None = None) -> Any:
    """A rich console on ``stream``, ``width`` columns wide (default: :func:`terminal_width`).

    When the stream's reader goes away, the rest of the output is dropped and the command
    goes on: its ``--json`` file and plot are still written and its exit status is its own
    (rich's default exits 1, which for the audit means a violated threshold)."""
    from rich.console import Console

    class _Console(Console):
        def on_broken_pipe(self) -> None:
            self.quiet = True
            drop_output(self.file)

    return _Console(
        file=stream,
        width=terminal_width(stream) if width is None else width,
        highlight=False,
        soft_wrap=False,
    )


def _table_width(columns: Sequence[Column]) -> int:
    # rich's default box and padding: one space each side of a cell, a rule between and
    # around the cells.
    return sum(c.width for c in columns) + 3 * len(columns) + 1


def layout(
    columns: Sequence[Column], width: int, *, wide: bool
) -> tuple[list[list[Column]], list[Column]]:
    """The tables to print (each a list of columns, in the given order) and the columns
    left out (default layout only; none with ``wide``)."""
    keys = [c for c in columns if c.key]
    rest = [c for c in columns if not c.key]
    room = width - _table_width(keys)
    if wide:
        parts: list[list[Column]] = []
        part: list[Column] = []
        left = room
        for c in rest:
            if part and c.width + 3 > left:
                parts.append(part)
                part, left = [], room
            part.append(c)
            left -= c.width + 3
        parts.append(part)
        return [[c for c in columns if c.key or c in p] for p in parts], []
    chosen: list[Column] = []
    left = room
    for c in sorted(rest, key=lambda c: c.rank):
        if not c.empty and c.width + 3 <= left:
            chosen.append(c)
            left -= c.width + 3
    shown = [c for c in columns if c.key or c in chosen]
    return [shown], [c for c in rest if c not in chosen]


def print_table(
    out: Any,
    columns: Sequence[Column],
    *,
    wide: bool,
    title: str | None = None,
    caption: str | None = None,
) -> list[Column]:
    """Print ``columns`` on the console ``out`` (see the module's docstring); the columns
    that were left out (then also named on a line under the table)."""
    from rich.table import Table
    from rich.text import Text

    parts, left_out = layout(columns, out.width, wide=wide)
    for i, part in enumerate(parts):
        # Title and caption as lines of their own: wrapped at the console's width, where
        # rich's table title would be padded with spaces to the table's.
        if title:
            out.print(Text(title if i == 0 else f"{title} (continued)"))
        table = Table()
        for c in part:
            # overflow "fold", never "ellipsis": if the key columns alone are wider than
            # the console, a cell goes on over a second line instead of being cut.
            table.add_column(c.header, justify=c.justify, overflow="fold")  # type: ignore[arg-type]
        rows = len(part[0].cells) if part else 0
        for r in range(rows):
            table.add_row(*(c.cells[r] for c in part))
        out.print(table)
    if caption:
        out.print(Text(caption))
    if left_out:
        names = ", ".join(c.name for c in left_out)
        out.print(
            Text(f"not shown: {names} (--wide shows every column)"),
            style="dim",
        )
    return left_out
