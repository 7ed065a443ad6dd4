"""A small TOML writer for configuration models (``tomllib`` only reads).

Handles what ``BenchConfig.model_dump(mode="json")`` produces: nested tables,
strings, booleans, numbers, lists of scalars; ``None`` fields are written as
comments (TOML has no null; leaving them out keeps the default ``None``).
"""
from __future__ import annotations

import json
import math
from typing import Any


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps(data: dict[str, Any], descriptions: dict[str, str] | None = None) -> str:
    """TOML text of a nested dict; ``descriptions`` maps dotted keys to trailing comments."""
    notes = descriptions or {}
    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
        tables = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if prefix and scalars:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars:
            dotted = f"{prefix}.{k}" if prefix else k
            note = f"  # {notes[dotted]}" if dotted in notes else ""
            lines.append(f"# {k} = (unset){note}" if v is None else f"{k} = {_value(v)}{note}")
        for k, v in tables:
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines).lstrip("\n") + "\n"
