"""Strict reading of YAML configs: every error names the file, the key and what was expected.

All configs of the project (robots, later recipes and recorder settings) are read through
`Section`, so unknown keys, missing fields, wrong shapes and non-finite numbers are refused the
same way everywhere.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A config that cannot be used, with the file and key that are wrong."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        self.detail = message
        super().__init__(f"{source}: {key or '<top level>'}: {message}")


def load_yaml(path: str | Path) -> "Section":
    """Read a YAML file whose top level is a mapping."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), "", f"not valid YAML: {exc}") from None
    return Section(data, str(path))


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

    def check_keys(self, required: set[str], optional: set[str] = frozenset()) -> None:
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

    def section(self, key: str) -> "Section":
        return Section(self.data[key], self.source, self._key(key))

    def string(self, key: str) -> str:
        value = self.data[key]
        if not isinstance(value, str) or not value.strip():
            raise self.error(key, f"expected a non-empty string, got {_describe(value)}")
        return value

    def choice(self, key: str, allowed: tuple[str, ...]) -> str:
        """A string that must be one of `allowed`."""
        value = self.string(key)
        if value not in allowed:
            raise self.error(key, f"expected one of {', '.join(allowed)}, got {value!r}")
        return value

    def count(self, key: str, *, minimum: int = 1, maximum: int | None = None) -> int:
        """A whole number of at least `minimum` and, where given, at most `maximum` (a bound
        that keeps a typo from asking for terabytes)."""
        value = self.number(key)
        if value != int(value) or value < minimum:
            raise self.error(key, f"expected a whole number >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"expected at most {maximum:,}, got {int(value):,}")
        return int(value)

    def number(self, key: str, *, positive: bool = False, nonzero: bool = False) -> float:
        value = self.data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {_describe(value)}")
        if positive and value <= 0:
            raise self.error(key, f"expected a positive number, got {value}")
        if nonzero and value == 0:
            raise self.error(key, "expected a non-zero number, got 0")
        return float(value)

    def array(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        """A nested list of finite numbers of exactly `shape`."""
        value = self.data[key]
        expected = f"{' x '.join(map(str, shape))} finite numbers"
        if not _is_numeric_nest(value):
            raise self.error(key, f"expected {expected}, got {_describe(value)}")
        out = np.asarray(value, dtype=float)
        if out.shape != shape:
            raise self.error(key, f"expected {expected} (shape {shape}), got shape {out.shape}")
        if not np.all(np.isfinite(out)):
            raise self.error(key, f"expected {expected}, got a non-finite value in {_describe(value)}")
        return out

    def interval(self, key: str, *, low: float = -math.inf, high: float = math.inf) -> tuple[float, float]:
        """A [min, max] pair with low <= min < max <= high."""
        lo, hi = self.array(key, (2,))
        if not lo < hi:
            raise self.error(key, f"expected [min, max] with min < max, got [{lo}, {hi}]")
        if lo < low or hi > high:
            raise self.error(key, f"expected [min, max] within [{low}, {high}], got [{lo}, {hi}]")
        return float(lo), float(hi)

    def int_list(self, key: str) -> list[int]:
        value = self.data[key]
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise self.error(key, f"expected a list of integers, got {_describe(value)}")
        return list(value)


def _is_numeric_nest(value: Any) -> bool:
    if isinstance(value, list):
        return all(_is_numeric_nest(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)
