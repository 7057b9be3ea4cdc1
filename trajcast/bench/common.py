"""What the benchmarks share: best-of timing, and the one printer of their tables."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

MISSING = "-"  # what a cell whose value is None shows
ALIGNMENTS = ("<", ">")


def best_of(fn: Callable[[], Any], repeats: int) -> float:
    """The shortest wall-clock time of ``repeats`` calls of fn, in seconds."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _cell(value: object, spec: str) -> str:
    return MISSING if value is None else format(value, spec[1:])


def format_table(headers: Sequence[str], rows: Iterable[Sequence[object]], specs: Sequence[str], *, markdown: bool = False) -> list[str]:
    """The lines of a table: the headers, a rule, one line per row, each column as wide as its widest cell.

    ``specs[k]`` is column k's alignment, ``<`` (left) or ``>`` (right), then the format spec of its
    values without a width (``.4f``, ``,.0f``; nothing for text): ``">,.0f"``. A value None shows
    as ``-``. With ``markdown`` the lines are a Markdown table (``| a | b |``)."""
    if len(headers) != len(specs):
        raise ValueError(f"{len(headers)} headers but {len(specs)} format specs")
    bad = [s for s in specs if s[:1] not in ALIGNMENTS]
    if bad:
        raise ValueError(f"a format spec starts with < or >, got {bad[0]!r}")
    cells = [[_cell(v, s) for v, s in zip(row, specs, strict=True)] for row in rows]
    widths = [max([len(h), *(len(r[k]) for r in cells)]) for k, h in enumerate(headers)]

    def line(texts: Sequence[str], aligns: Sequence[str]) -> str:
        padded = [f"{t:{a}{w}}" for t, a, w in zip(texts, aligns, widths, strict=True)]
        return f"| {' | '.join(padded)} |" if markdown else " ".join(padded).rstrip()

    head = line(headers, [s[0] for s in specs])
    rule = f"|{'|'.join('-' * (w + 2) for w in widths)}|" if markdown else "-" * len(" ".join(" " * w for w in widths))
    return [head, rule, *(line(r, [s[0] for s in specs]) for r in cells)]


def print_table(headers: Sequence[str], rows: Iterable[Sequence[object]], specs: Sequence[str], *, markdown: bool = False) -> None:
    """Print :func:`format_table`'s lines (the benchmarks' CLI output)."""
    print("\n".join(format_table(headers, rows, specs, markdown=markdown)))
