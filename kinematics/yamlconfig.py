"""Strict reading of YAML configs: every error names the file, the key and what was expected.

A config's schema is its dataclass: each field is declared once with the kind of value it holds
(`count`, `number`, `choice`, `array`, `section`, ...) and its bounds, and `read` builds the
dataclass from a `Section`, so unknown keys, missing fields, wrong shapes, non-finite numbers and
values out of bounds are refused the same way in every config of the project.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence, Set
from dataclasses import MISSING, Field, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from cablesquad.errors import UserError
from cablesquad.paths import packaged_config

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


class ConfigError(UserError):
    """A config that cannot be used, with the file and key that are wrong."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        self.detail = message
        super().__init__(f"{source}: {key or '<top level>'}: {message}")


# Bounds on what a config file may hold, checked while it is parsed, before any value is built:
# the largest shipped config is 1.5 kB, and reading 64 KiB of the worst kind (ten thousand list
# items) takes 0.5 s with libyaml's parser, 3 s with PyYAML's own.
MAX_FILE_BYTES = 64 * 1024
MAX_DEPTH = 16  # nested mappings and lists; the deepest config key nests 4
MAX_SCALAR_CHARS = 4096  # PATH_MAX: the longest value (a path) a config has reason to hold
MAX_NAME_CHARS = 200  # a `name`: a label in reports and plots


def load_yaml(path: str | Path) -> Section:
    """Read a YAML file whose top level is a mapping, within the bounds above: no aliases, no
    duplicate keys, no deep nesting, no huge values."""
    import yaml

    path = Path(path)
    text = _read_text(path)
    try:
        loader = _strict_loader()(text, str(path))
        try:
            data = loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), "", _yaml_problem(exc)) from None
    return Section(data, str(path))


def _yaml_problem(exc: Exception) -> str:
    """PyYAML's error on one line: where, then what (its own text spans several lines)."""
    mark = getattr(exc, "problem_mark", None)
    words = [getattr(exc, "context", None), getattr(exc, "problem", None)]
    what = ", ".join(w for w in words if w) or " ".join(str(exc).split())
    return f"{f'line {mark.line + 1}, column {mark.column + 1}: ' if mark else ''}not valid YAML: {what}"


def _read_text(path: Path) -> str:
    """The file as UTF-8 text, refused past MAX_FILE_BYTES without reading further."""
    try:
        with path.open("rb") as stream:
            raw = stream.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file ({exc.strerror})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(str(path), "", f"file larger than {MAX_FILE_BYTES:,} bytes; a config is a few kB")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "", f"not UTF-8 text (byte {exc.start:,} is {raw[exc.start]:#04x})") from None


@functools.cache
def _strict_loader() -> type:
    """A SafeLoader that refuses, while composing, what would make building the values explode
    or lose data: aliases (an alias bomb composes cheaply but walks exponentially), merge keys,
    nesting past MAX_DEPTH, scalars past MAX_SCALAR_CHARS and duplicate keys (last would win)."""
    import yaml
    from yaml.composer import Composer

    base = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser where installed: 6 times faster

    class StrictLoader(Composer, base):  # type: ignore[misc,valid-type]
        """Composes in Python (the checks below) from the events of `base`'s parser."""

        def __init__(self, text: str, source: str) -> None:
            base.__init__(self, text)
            Composer.__init__(self)
            self.source = source
            self.where: list[str] = []

        def refuse(self, mark: Any, message: str, below: str = "") -> ConfigError:
            """An error at the node being composed (or its key `below`), with the line."""
            key = "".join([*self.where, below]).lstrip(".")
            return ConfigError(self.source, key, f"line {mark.line + 1}: {message}")

        def compose_node(self, parent: Any, index: Any) -> Any:
            self.where.append(_step(index))
            try:
                event = self.peek_event()
                if isinstance(event, yaml.AliasEvent):
                    raise self.refuse(event.start_mark, f"alias *{event.anchor} refused; write the value out")
                if len(self.where) > MAX_DEPTH:
                    raise self.refuse(event.start_mark, f"nested deeper than {MAX_DEPTH} levels")
                if isinstance(event, yaml.ScalarEvent) and len(event.value) > MAX_SCALAR_CHARS:
                    raise self.refuse(
                        event.start_mark, f"a value of {len(event.value):,} characters, at most {MAX_SCALAR_CHARS:,}"
                    )
                node = super().compose_node(parent, index)
                if isinstance(node, yaml.MappingNode):
                    self.check_keys(node)
                return node
            finally:
                self.where.pop()

        def check_keys(self, node: Any) -> None:
            """Refuse merge keys, keys that are not plain values, and a key given twice."""
            first: dict[tuple[str, str], int] = {}
            for key, _ in node.value:
                if key.tag == "tag:yaml.org,2002:merge":
                    raise self.refuse(key.start_mark, "merge key << refused; write the values out")
                if not isinstance(key, yaml.ScalarNode):
                    raise self.refuse(key.start_mark, "a key must be a plain value, not a list or mapping")
                if (key.tag, key.value) in first:
                    line = first[key.tag, key.value]
                    raise self.refuse(key.start_mark, f"duplicate key (first given on line {line})", _step(key))
                first[key.tag, key.value] = key.start_mark.line + 1

    return StrictLoader


def _step(index: Any) -> str:
    """The part of the dotted key that a node adds below its parent, from the composer's `index`:
    `.key` for a mapping's value (its key node), `[i]` for a list's item, nothing for the root or a key."""
    if isinstance(index, int):
        return f"[{index}]"
    key = getattr(index, "value", None)
    return f".{key}" if isinstance(key, str) else ""


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class Section:
    """A mapping from a config file, remembering where it came from."""

    def __init__(self, data: Any, source: str, path: str = "") -> None:
        if not isinstance(data, dict):
            raise ConfigError(source, path, f"expected a mapping, got {_describe(data)}")
        self.data = data
        self.source = source
        self.path = path

    def _key(self, key: str) -> str:
        if not key:
            return self.path
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, message: str) -> ConfigError:
        """An error about `key` of this section."""
        return ConfigError(self.source, self._key(key), message)

    def check_keys(self, required: Set[str], optional: Set[str] = frozenset()) -> None:
        """Refuse unknown and missing keys."""
        keys = set(map(str, self.data))
        unknown = sorted(keys - required - optional)
        if unknown:
            allowed = ", ".join(sorted(required | optional))
            raise self.error(unknown[0], f"unknown key (allowed here: {allowed})")
        missing = sorted(required - keys)
        if missing:
            raise self.error(missing[0], "missing required key")

    def has(self, key: str) -> bool:
        return key in self.data

    def _value(self, key: str) -> Any:
        if key not in self.data:
            raise self.error(key, "missing required key")
        return self.data[key]

    def section(self, key: str) -> Section:
        return Section(self._value(key), self.source, self._key(key))

    def string(self, key: str, *, longest: int | None = None) -> str:
        """A non-empty string, of at most `longest` characters where given."""
        value = self._value(key)
        if not isinstance(value, str) or not value.strip():
            raise self.error(key, f"expected a non-empty string, got {_describe(value)}")
        if longest is not None and len(value) > longest:
            raise self.error(key, f"expected at most {longest} characters, got {len(value):,}")
        return value

    def choice(self, key: str, allowed: tuple[str, ...]) -> str:
        """A string that must be one of `allowed`."""
        value = self.string(key)
        if value not in allowed:
            raise self.error(key, f"expected one of {', '.join(allowed)}, got {value!r}")
        return value

    def count(self, key: str, *, minimum: int = 1, maximum: int | None = None, expected: str | None = None) -> int:
        """A whole number of at least `minimum` and, where given, at most `maximum` (a bound
        that keeps a typo from asking for terabytes); `expected` words the first bound."""
        value = self.number(key)
        if value != int(value) or value < minimum:
            raise self.error(key, f"expected {expected or f'a whole number >= {minimum}'}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"expected at most {maximum:,}, got {int(value):,}")
        return int(value)

    def number(self, key: str, *, positive: bool = False, nonzero: bool = False) -> float:
        value = self._value(key)
        if not _is_number(value) or not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {_describe(value)}")
        if positive and value <= 0:
            raise self.error(key, f"expected a positive number, got {value}")
        if nonzero and value == 0:
            raise self.error(key, "expected a non-zero number, got 0")
        return float(value)

    def array(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        """A nested list of finite numbers of exactly `shape`."""
        value = self._value(key)
        expected = f"{' x '.join(map(str, shape))} finite numbers"
        if not _is_numeric_nest(value):
            raise self.error(key, f"expected {expected}, got {_describe(value)}")
        found = _regular_shape(value)
        if found is None:
            raise self.error(key, f"expected {expected} (shape {shape}), got a ragged list {_describe(value)}")
        if found != shape:
            raise self.error(key, f"expected {expected} (shape {shape}), got shape {found}")
        out = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(out)):
            raise self.error(key, f"expected {expected}, got a non-finite value in {_describe(value)}")
        return out

    def interval(self, key: str, *, low: float = -math.inf, high: float = math.inf, strict: bool = True) -> tuple[float, float]:
        """A [min, max] pair with low <= min < max <= high (min <= max where not `strict`)."""
        lo, hi = self.array(key, (2,))
        if not (lo < hi if strict else lo <= hi):
            raise self.error(key, f"expected [min, max] with min {'<' if strict else '<='} max, got [{lo}, {hi}]")
        if lo < low or hi > high:
            raise self.error(key, f"expected [min, max] within [{low}, {high}], got [{lo}, {hi}]")
        return float(lo), float(hi)

    def int_list(self, key: str) -> list[int]:
        value = self._value(key)
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise self.error(key, f"expected a list of integers, got {_describe(value)}")
        return list(value)


def _is_number(value: Any) -> bool:
    """An int or float that a float can hold (an integer of 400 digits cannot)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        float(value)
    except OverflowError:
        return False
    return True


def _is_numeric_nest(value: Any) -> bool:
    if isinstance(value, list):
        return all(_is_numeric_nest(v) for v in value)
    return _is_number(value)


def _regular_shape(value: Any) -> tuple[int, ...] | None:
    """The shape of a numeric nest whose lists at each depth have one length; None for a ragged one."""
    if not isinstance(value, list):
        return ()
    shapes = {_regular_shape(v) for v in value} or {()}
    inner = shapes.pop() if len(shapes) == 1 else None
    return None if inner is None else (len(value), *inner)


T = TypeVar("T", bound="DataclassInstance")
Check = Callable[[Any], str | None]


def read(cls: type[T], section: Section, *, given: Mapping[str, Any] | None = None) -> T:
    """The dataclass `cls` from `section`, each field read as its spec says; fields in `given`
    come from the caller and their keys are refused in the file."""
    given = dict(given or {})
    specs = [f for f in fields(cls) if f.name not in given]
    _check_keys(section, {_dotted(f): f.default is MISSING for f in specs})
    values = {}
    for spec in specs:
        *parents, key = _dotted(spec).split(".")
        where = _subsection(section, parents)
        if where is not None and where.has(key):
            values[spec.name] = _value(spec, where, key)
    return cls(**values, **given)


def _dotted(spec: Field) -> str:
    return spec.metadata["key"] or spec.name


def _subsection(section: Section, parents: list[str]) -> Section | None:
    """The section at the keys `parents`, None where one is absent (an optional group)."""
    for parent in parents:
        if not section.has(parent):
            return None
        section = section.section(parent)
    return section


def _check_keys(section: Section, keys: dict[str, bool]) -> None:
    """Refuse unknown and missing keys; `keys` maps each dotted key to whether it is required."""
    here: dict[str, bool] = {}
    below: dict[str, dict[str, bool]] = {}
    for key, required in keys.items():
        head, _, rest = key.partition(".")
        here[head] = here.get(head, False) or required
        if rest:
            below.setdefault(head, {})[rest] = required
    section.check_keys({k for k, required in here.items() if required}, {k for k, required in here.items() if not required})
    for head, inner in below.items():
        if section.has(head):
            _check_keys(section.section(head), inner)


def _value(spec: Field, section: Section, key: str) -> Any:
    value = spec.metadata["read"](section, key)
    check = spec.metadata["check"]
    problem = check(value) if check else None
    if problem:
        raise section.error(key, problem)
    return value


def _spec(get: Callable[[Section, str], Any], key: str | None, default: Any, check: Check | None) -> Any:
    return field(default=default, metadata={"read": get, "key": key, "check": check})


# The kinds of value a field holds. Each takes `key` (the file's dotted key where it is not the
# field's name), `default` (the key is optional and this is its value when absent) and `check`
# (a function of the value that returns what was expected when the value is refused, else None).


def string(*, longest: int = MAX_NAME_CHARS, key: str | None = None, default: Any = MISSING, check: Check | None = None) -> Any:
    """A non-empty string of at most `longest` characters (a name or label; paths use `path`)."""
    return _spec(lambda section, k: section.string(k, longest=longest), key, default, check)


def choice(*allowed: str, key: str | None = None, default: Any = MISSING, check: Check | None = None) -> Any:
    """One of the strings `allowed`."""
    return _spec(lambda section, k: section.choice(k, allowed), key, default, check)


def count(
    *,
    minimum: int = 1,
    maximum: int | None = None,
    expected: str | None = None,
    key: str | None = None,
    default: Any = MISSING,
    check: Check | None = None,
) -> Any:
    """A whole number in [minimum, maximum]; `expected` words the lower bound in a refusal."""
    return _spec(lambda section, k: section.count(k, minimum=minimum, maximum=maximum, expected=expected), key, default, check)


def number(
    *,
    positive: bool = False,
    nonzero: bool = False,
    minimum: float | None = None,
    below: float | None = None,
    expected: str | None = None,
    key: str | None = None,
    default: Any = MISSING,
    check: Check | None = None,
) -> Any:
    """A finite number, at least `minimum` and (with a minimum) less than `below` where given;
    `expected` words those bounds in a refusal."""

    def get(section: Section, k: str) -> float:
        value = section.number(k, positive=positive, nonzero=nonzero)
        if (minimum is not None and value < minimum) or (below is not None and value >= below):
            raise section.error(k, f"expected {expected or _bounds(minimum, below)}, got {value}")
        return value

    return _spec(get, key, default, check)


def _bounds(minimum: float | None, below: float | None) -> str:
    if below is not None:
        return f"a value in [{minimum:g}, {below:g})"
    return "a non-negative number" if minimum == 0 else f"at least {minimum:g}"


def array(shape: tuple[int, ...], *, key: str | None = None, default: Any = MISSING, check: Check | None = None) -> Any:
    """Finite numbers of exactly `shape`, as nested tuples."""
    return _spec(lambda section, k: _tuples(section.array(k, shape).tolist()), key, default, check)


def _tuples(value: Any) -> Any:
    return tuple(map(_tuples, value)) if isinstance(value, list) else value


def interval(
    *,
    low: float = -math.inf,
    high: float = math.inf,
    strict: bool = True,
    key: str | None = None,
    default: Any = MISSING,
    check: Check | None = None,
) -> Any:
    """A [min, max] pair within [low, high], min < max (min <= max where not `strict`)."""
    return _spec(lambda section, k: section.interval(k, low=low, high=high, strict=strict), key, default, check)


def int_list(*, key: str | None = None, default: Any = MISSING, check: Check | None = None) -> Any:
    """A list of integers, as a tuple."""
    return _spec(lambda section, k: tuple(section.int_list(k)), key, default, check)


def path(*, key: str | None = None, default: Any = MISSING, check: Check | None = None) -> Any:
    """A file or folder, written relative to the config file, as an absolute path."""
    return _spec(lambda section, k: (Path(section.source).parent / section.string(k)).resolve(), key, default, check)


def config_file(kind: str, *, key: str | None = None, default: Any = MISSING, check: Check | None = None) -> Any:
    """A config file written relative to this one, or the bare name of a packaged one of `kind`
    (`robot: paper-table3`), so a user's own file can refer to what an installed wheel ships."""

    def get(section: Section, k: str) -> Path:
        value = section.string(k)
        written = Path(section.source).parent / value
        packaged = packaged_config(kind, value)
        if not written.exists() and "/" not in value and not Path(value).suffix and packaged.is_file():
            return packaged
        return written.resolve()

    return _spec(get, key, default, check)


def section(
    cls: type,
    *,
    reader: Callable[[Section], Any] | None = None,
    key: str | None = None,
    default: Any = MISSING,
    check: Check | None = None,
) -> Any:
    """A nested mapping read as the dataclass `cls` (by `reader` where its keys depend on a value in it)."""
    build = reader or (lambda inner: read(cls, inner))
    return _spec(lambda outer, k: build(outer.section(k)), key, default, check)


def sections(
    cls: type, names: Sequence[str], *, key: str | None = None, default: Any = MISSING, check: Check | None = None
) -> Any:
    """A mapping with exactly the keys `names`, each a nested mapping read as the dataclass `cls`."""

    def get(outer: Section, k: str) -> dict[str, Any]:
        group = outer.section(k)
        group.check_keys(set(names))
        return {name: read(cls, group.section(name)) for name in names}

    return _spec(get, key, default, check)
