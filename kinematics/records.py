"""Typed fields of JSON records (model cards, dataset manifests): a file written by someone else
is checked field by field before any tool trusts it."""

from __future__ import annotations

from cablesquad.errors import UserError


def typed_field(
    record: object,
    dotted: str,
    kind: type | tuple[type, ...],
    name: str | None = None,
    *,
    source: str = "",
    error: type[UserError] = UserError,
) -> object:
    """record["a"]["b"] for "a.b", refused unless present and of `kind` (a JSON true/false is
    never taken for a number). `name` is how the field is called in the message (default `dotted`);
    a refusal is `error`, its message led by `source` (the record's file) when given."""
    name = name or dotted
    lead = f"{source}: " if source else ""
    value = record
    for key in dotted.split("."):
        if not isinstance(value, dict) or key not in value:
            raise error(f"{lead}missing field {name!r}")
        value = value[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and bool not in _kinds(kind)):
        raise error(f"{lead}field {name!r} must be of type {' or '.join(k.__name__ for k in _kinds(kind))}, got {value!r}")
    return value


def _kinds(kind: type | tuple[type, ...]) -> tuple[type, ...]:
    return kind if isinstance(kind, tuple) else (kind,)
