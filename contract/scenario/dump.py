"""Writing a scenario back as TOML: the dict a scenario file parses to (``Scenario.raw``, with its
overrides and ``--fault`` flags applied) as a file that ``load_scenario`` reads to the same
scenario, every float to the bit (``repr`` round-trips).

``tomllib`` only reads; this is the project's one TOML writer (a campaign job's
``scenario.toml``, ``formation new``'s files): top-level values, then one ``[table]`` per table
(nested tables inline), then one ``[[name]]`` per table of an array of tables (``[[followers]]``,
``[[faults]]``). With ``rows_per_line``, an array of arrays (``topology.edges``) is written over
several lines, that many rows a line.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any


def fmt_float(x: float) -> str:
    """A TOML float that reads back to the same float64 (repr round-trips)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"not a finite number: {x!r}")
    text = repr(x + 0.0)  # no -0.0
    if "e" not in text and "." not in text:
        text += ".0"
    return text


def fmt_value(v: Any) -> str:
    """One TOML value (a literal, an array or an inline table)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return fmt_float(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string: the same escapes
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{fmt_key(k)} = {fmt_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def fmt_key(key: str) -> str:
    """A bare key when it is one, else a quoted key."""
    bare = key and all(ch.isalnum() and ch.isascii() or ch in "-_" for ch in key)
    return key if bare else json.dumps(key)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def _is_array_of_arrays(v: Any) -> bool:
    return (
        isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, (list, tuple)) for x in v)
    )


def fmt_entry(key: str, value: Any, rows_per_line: int | None = None) -> list[str]:
    """The lines of ``key = value``: one line, or, for an array of arrays with ``rows_per_line``,
    ``key = [``, then that many rows a line (each line ending in a comma), then ``]``."""
    if rows_per_line is None or not _is_array_of_arrays(value):
        return [f"{fmt_key(key)} = {fmt_value(value)}"]
    rows = [
        "    " + ", ".join(fmt_value(row) for row in value[start : start + rows_per_line]) + ","
        for start in range(0, len(value), rows_per_line)
    ]
    return [f"{fmt_key(key)} = [", *rows, "]"]


def dump_scenario(
    raw: Mapping[str, Any], header: str = "", rows_per_line: int | None = None
) -> str:
    """The TOML text of a scenario dict; ``header`` becomes comment lines at the top;
    ``rows_per_line``: write each array of arrays over several lines (``fmt_entry``)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    for key, value in raw.items():
        if not isinstance(value, Mapping) and not _is_table_array(value):
            lines += fmt_entry(key, value, rows_per_line)
    for key, value in raw.items():
        if isinstance(value, Mapping):
            lines += ["", f"[{fmt_key(key)}]"]
            for k, v in value.items():
                lines += fmt_entry(k, v, rows_per_line)
    for key, value in raw.items():
        if _is_table_array(value):
            for item in value:
                lines += ["", f"[[{fmt_key(key)}]]"]
                for k, v in item.items():
                    lines += fmt_entry(k, v, rows_per_line)
    return "\n".join(lines) + "\n"
