"""Typed reads of one TOML table for the scenario parser (`formation_core.scenario`): each
value checked as it is read, each error a one-line :class:`ScenarioError` naming the file
and the dotted key; keys never read are errors (`Reader.done`), so typos never pass."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields
from typing import Any, overload

from formation_core.errors import ScenarioError


class Reader:
    """Pulls typed values out of one TOML table, remembering the dotted path."""

    def __init__(self, src: str, path: str, table: Any) -> None:
        self.src = src
        self.path = path
        if not isinstance(table, Mapping):
            self.fail("", f"must be a table (got {type(table).__name__})")
        self.table = table
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def fail(self, name: str, what: str) -> None:
        where = self.key(name) if name else self.path
        # keys may hold any character in TOML: escape them so the message stays one line
        where = where.encode("unicode_escape").decode("ascii")
        what = what.replace("\n", " ").replace("\r", " ")
        raise ScenarioError(f"{self.src}: {where}: {what}")

    def has(self, name: str) -> bool:
        return name in self.table

    def raw(self, name: str, default: Any = ...) -> Any:
        self.used.add(name)
        if name not in self.table:
            if default is ...:
                self.fail(name, "missing required key")
            return default
        return self.table[name]

    def number(
        self,
        name: str,
        default: Any = ...,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
    ) -> float:
        value = self.raw(name, default)
        if value is None or (value is default and default is not ...):
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(name, f"must be a number (got {type(value).__name__} {value!r})")
        value = float(value)
        if not math.isfinite(value):
            self.fail(name, f"must be finite (got {value})")
        if gt is not None and not value > gt:
            self.fail(name, f"must be > {gt:g} (got {value:g})")
        if ge is not None and not value >= ge:
            self.fail(name, f"must be >= {ge:g} (got {value:g})")
        if lt is not None and not value < lt:
            self.fail(name, f"must be < {lt:g} (got {value:g})")
        if le is not None and not value <= le:
            self.fail(name, f"must be <= {le:g} (got {value:g})")
        return value

    def integer(self, name: str, default: Any = ..., *, ge: int | None = None) -> int:
        value = self.raw(name, default)
        if value is None or (value is default and default is not ...):
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(name, f"must be an integer (got {type(value).__name__} {value!r})")
        if ge is not None and value < ge:
            self.fail(name, f"must be >= {ge} (got {value})")
        return int(value)

    def string(self, name: str, default: Any = ..., *, choices: tuple[str, ...] = ()) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            self.fail(name, f"must be a string (got {type(value).__name__} {value!r})")
        if choices and value not in choices:
            self.fail(name, f"must be one of {', '.join(choices)} (got {value!r})")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            self.fail(name, f"must be true or false (got {value!r})")
        return value

    def array(self, name: str, default: Any = ...) -> list[Any]:
        value = self.raw(name, default)
        if not isinstance(value, list):
            self.fail(name, f"must be an array (got {type(value).__name__})")
        return value

    @overload
    def span(self, name: str, default: tuple[float, float], lo: float, hi: float
             ) -> tuple[float, float]: ...

    @overload
    def span(self, name: str, default: None, lo: float, hi: float
             ) -> tuple[float, float] | None: ...

    def span(self, name: str, default: tuple[float, float] | None, lo: float, hi: float
             ) -> tuple[float, float] | None:
        """A [low, high] pair of numbers within [lo, hi]; `default` when absent."""
        if not self.has(name):
            return default
        value = self.array(name)
        if (len(value) != 2 or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                       for x in value)):
            self.fail(name, f"must be [low, high] (got {value!r})")
        a, b = float(value[0]), float(value[1])
        if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
            self.fail(name, f"must satisfy {lo:g} <= low <= high <= {hi:g} (got {value!r})")
        return a, b

    def sub(self, name: str, index: int | None = None, value: Any = None) -> Reader:
        path = self.key(name) + (f"[{index}]" if index is not None else "")
        return Reader(self.src, path, value)

    def done(self) -> None:
        extra = sorted(set(self.table) - self.used)
        if extra:
            self.fail(extra[0], "unknown key")


def table(root: Reader, name: str) -> Reader:
    """The required table `name` of `root`."""
    if not root.has(name):
        root.fail(name, "missing required table")
    return root.sub(name, value=root.raw(name))


def optional_table(root: Reader, name: str) -> Reader | None:
    """The table `name` of `root`, None when absent."""
    root.used.add(name)
    return table(root, name) if root.has(name) else None


def tables(root: Reader, name: str) -> list[Reader]:
    """The entries of the array of tables `name` of `root` (none when absent)."""
    items = root.array(name, [])
    out = []
    for i, item in enumerate(items):
        out.append(root.sub(name, i, item))
    return out


def dataclass_from(reader: Reader, cls: type, defaults: Any) -> Any:
    """Optional tables whose keys mirror a dataclass with defaults."""
    values: dict[str, Any] = {}
    for f in fields(cls):
        default = getattr(defaults, f.name)
        if isinstance(default, bool):
            values[f.name] = reader.boolean(f.name, default)
        elif isinstance(default, int):
            values[f.name] = reader.integer(f.name, default, ge=1)
        elif isinstance(default, float):
            values[f.name] = reader.number(f.name, default, ge=0.0)
        elif isinstance(default, str):
            values[f.name] = reader.string(f.name, default)
    reader.done()
    return cls(**values)
