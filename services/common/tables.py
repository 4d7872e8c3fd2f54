"""Numbers and markdown tables for every report (the experiments' and the chaos harness's).

One formatting rule, so that a figure reads the same in every report: counts stay counts, other
numbers get fixed decimals, big round numbers get thousands separators (where a report wants
them), differences can carry their sign, and a missing value is a dash (or the report's word).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any


def fmt(value: Any, digits: int = 1, signed: bool = False, missing: str = "-", thousands: bool = True) -> str:
    """A number for a table. ``None``, NaN and infinities are ``missing``; non-numbers pass through
    ``str``; ints, and floats that are whole at ``digits`` 0 or from 1,000 up, print as integers."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return missing
    if isinstance(value, bool) or not isinstance(value, int | float):
        return str(value)
    sign, sep = ("+" if signed else ""), ("," if thousands else "")
    whole = isinstance(value, int) or (float(value).is_integer() and (digits == 0 or abs(value) >= 1000))
    if whole:
        return f"{int(round(value)):{sign}{sep}d}"
    return f"{value:{sign}{sep}.{digits}f}"


def _cell(value: Any) -> str:
    return (value if isinstance(value, str) else fmt(value)).replace("|", "\\|").replace("\n", " ")


def md_table(header: Iterable[str], rows: Iterable[Iterable[Any]], right: Iterable[int] | None = None) -> list[str]:
    """A GitHub markdown table, one line per row. Cells that are not strings go through ``fmt``;
    columns ``right`` (default: all but the first) are right-aligned, as numbers read best."""
    header = list(header)
    right = set(range(1, len(header)) if right is None else right)
    align = ["---:" if i in right else "---" for i in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines
