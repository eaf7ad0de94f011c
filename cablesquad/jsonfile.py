"""The one way the project turns data into JSON for a file (manifests, model cards, aliases,
summaries, reports): strict JSON, so a NaN or an infinity is a bug caught at write time, never
a file that other tools cannot parse."""

from __future__ import annotations

import json
import math


def to_json(value: object, *, indent: int | None = 2, sort_keys: bool = True) -> str:
    """`value` as JSON; raises ValueError (naming the value) when it holds a non-finite number."""
    try:
        return json.dumps(value, indent=indent, sort_keys=sort_keys, allow_nan=False)
    except ValueError as exc:
        raise ValueError(f"{exc} (at {_first_nonfinite(value) or 'the top'})") from None


def _first_nonfinite(value: object, where: str = "") -> str:
    """The key path of the first non-finite number in `value`, for the bug report."""
    if isinstance(value, float) and not math.isfinite(value):
        return where or "the top"
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for key, item in items:
        found = _first_nonfinite(item, f"{where}[{key!r}]")
        if found:
            return found
    return ""


def from_json(text: str) -> object:
    """Strict JSON, the counterpart of `to_json`: a duplicate key or a NaN / Infinity is refused
    with a ValueError naming it, so an edited file cannot say two things or smuggle in a non-number."""
    return json.loads(text, object_pairs_hook=_unique_keys, parse_constant=_no_constant)


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _no_constant(name: str) -> object:
    raise ValueError(f"{name} is not a number JSON allows")
