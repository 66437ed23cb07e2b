"""Model-file schemas: every field is declared once, on a frozen dataclass, with its unit, bounds and a
line of documentation; loading (validation) and dumping (TOML with comments) both derive from it.

    @dataclass(frozen=True)
    class Amplifier:
        voltage_limit: float = param("PA12 output swing", "V", 0.0, 1000.0, lo_open=True)

Supported field types: float, int, str, bool; tuple[float, ...] and tuple[str, ...] (vectors, optional
fixed `length`); a nested schema dataclass (a TOML table); tuple[Schema, ...] (an array of tables);
dict[str, Schema] or dict[str, tuple[float, ...]] (a table of named entries); `Schema | None` (an
optional table). A base class with a `KINDS` registry is polymorphic: the entry's `KIND_KEY` value
("kind" by default) picks the concrete class (e.g. sensor types). A field declared with
`kind_from="layout"` takes its class from the already-loaded sibling field (`type(layout).Geometry`).
Fields with `derived=True` are not in the file (resolved references, the file path); cross-field
rules live in a `check(self, file, key)` method that raises ModelError naming the dotted key.

Bad input raises ModelError(file, dotted key, value, allowed range): unknown keys, missing keys,
wrong types, NaN/inf, values outside the declared range, a wrong vector length.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any

from .errors import ModelError

__all__ = ["param", "load_table", "dump", "read_toml", "Spec"]


@dataclass(frozen=True)
class Spec:
    """Declaration of one model-file field."""

    doc: str
    unit: str = ""
    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    choices: tuple | None = None
    length: int | None = None
    derived: bool = False
    kind_from: str | None = None


def param(doc: str, unit: str = "", lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
          choices=None, length: int | None = None, default=MISSING, derived: bool = False,
          kind_from: str | None = None):
    """A dataclass field carrying its Spec (unit, closed range [lo, hi] or (lo, hi] with lo_open)."""
    spec = Spec(doc, unit, lo, hi, lo_open, tuple(choices) if choices is not None else None, length, derived,
                kind_from)
    return dataclasses.field(default=default, metadata={"spec": spec})


def register_kind(base, name: str):
    """Class decorator: register `cls` as the kind `name` of the polymorphic schema base `base` (its
    KINDS registry; the discriminator attribute `base.KIND_KEY` of the class is set to `name`)."""
    def register(cls):
        base.KINDS[name] = cls
        setattr(cls, base.KIND_KEY, name)
        return cls
    return register


def spec_of(f: dataclasses.Field) -> Spec:
    return f.metadata.get("spec") or Spec("")


# ----------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------
def read_toml(path) -> dict:
    """Parse a TOML file; any failure (missing, unreadable, not UTF-8, not TOML) is a ModelError."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(path, "<file>", str(path), "file not found" if not path.exists() else "not a regular file")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(path, "<file>", str(path), f"not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ModelError(path, "<file>", str(path), f"not UTF-8 text: {exc.reason}") from None
    except OSError as exc:
        raise ModelError(path, "<file>", str(path), f"cannot be read: {exc.strerror}") from None


def _join(path: str, key) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


def _range_text(s: Spec) -> str:
    unit = f" [{s.unit}]" if s.unit else ""
    left = "(" if s.lo_open else "["
    return f"allowed range {left}{s.lo:g}, {s.hi:g}]{unit}"


def _number(value, s: Spec, file, key, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        kind = "an integer" if integer else "a number"
        raise ModelError(file, key, value, f"expected {kind}; {_range_text(s)}")
    if not math.isfinite(value):
        raise ModelError(file, key, value, f"expected a finite number; {_range_text(s)}")
    below = value <= s.lo if s.lo_open else value < s.lo
    if below or value > s.hi:
        raise ModelError(file, key, value, _range_text(s))
    return int(value) if integer else float(value)


def _scalar(tp, value, s: Spec, file, key):
    if tp is float:
        return _number(value, s, file, key)
    if tp is int:
        return _number(value, s, file, key, integer=True)
    if tp is bool:
        if not isinstance(value, bool):
            raise ModelError(file, key, value, "expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str) or (s.choices is not None and value not in s.choices):
            raise ModelError(file, key, value, f"one of {list(s.choices)}" if s.choices else "expected a string")
        return value
    raise TypeError(f"unsupported schema type {tp!r} at {key}")


def _is_schema(tp) -> bool:
    return isinstance(tp, type) and (dataclasses.is_dataclass(tp) or bool(getattr(tp, "KINDS", None)))


def _convert(tp, value, s: Spec, file, key):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)][0]
        return None if value is None else _convert(inner, value, s, file, key)
    if origin is tuple:
        item = args[0]
        if not isinstance(value, list):
            raise ModelError(file, key, value, "expected a list" + (f" of {s.length}" if s.length else ""))
        if s.length is not None and len(value) != s.length:
            raise ModelError(file, key, value, f"expected a list of {s.length} values")
        return tuple(_convert(item, v, s, file, _join(key, i)) for i, v in enumerate(value))
    if origin is dict:
        item = args[1]
        if not isinstance(value, dict):
            raise ModelError(file, key, value, "expected a table of named entries")
        if not value:
            raise ModelError(file, key, value, "expected at least one named entry")
        return {name: _convert(item, v, s, file, _join(key, name)) for name, v in value.items()}
    if _is_schema(tp):
        return load_table(tp, value, file, key)
    return _scalar(tp, value, s, file, key)


def load_table(cls, data, file, key: str = "") -> object:
    """Validate `data` (a parsed TOML table) against the schema dataclass `cls`; returns an instance."""
    if not isinstance(data, dict):
        raise ModelError(file, key or "<root>", data, "expected a table")
    kinds = getattr(cls, "KINDS", None)
    kind_key = None
    if kinds:
        kind_key = getattr(cls, "KIND_KEY", "kind")
        kind = data.get(kind_key, MISSING)
        if kind is MISSING:
            raise ModelError(file, _join(key, kind_key), None, f"missing; one of {sorted(kinds)}")
        if not isinstance(kind, str) or kind not in kinds:
            raise ModelError(file, _join(key, kind_key), kind, f"one of {sorted(kinds)}")
        cls = kinds[kind]
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    allowed = [kind_key] if kinds else []
    for f in dataclasses.fields(cls):
        s = spec_of(f)
        if s.derived or not f.init:
            continue
        allowed.append(f.name)
        k = _join(key, f.name)
        tp = type(values[s.kind_from]).Geometry if s.kind_from else hints[f.name]
        if f.name not in data:
            if f.default is not MISSING:
                values[f.name] = f.default
                continue
            if f.default_factory is not MISSING:
                values[f.name] = f.default_factory()
                continue
            raise ModelError(file, k, None, "missing; this key is required" + (f" ({s.doc})" if s.doc else ""))
        values[f.name] = _convert(tp, data[f.name], s, file, k)
    unknown = sorted(set(data) - set(allowed))
    values.pop(kind_key if kinds else None, None)
    if unknown:
        raise ModelError(file, _join(key, unknown[0]), data[unknown[0]], f"unknown key; allowed keys here: {allowed}")
    obj = cls(**values)
    check = getattr(obj, "check", None)
    if check is not None:
        check(file, key)
    return obj


# ----------------------------------------------------------------------------------------------
# dumping
# ----------------------------------------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"cannot write a non-finite number {v!r} to a model file")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r}")


def _key(name: str) -> str:
    return name if name.replace("_", "").replace("-", "").isalnum() else _toml_value(name)


def _comment(s: Spec) -> str:
    text = s.doc + (f" [{s.unit}]" if s.unit else "")
    return f"  # {text}" if text else ""


def _dump_into(obj, header: str, out: list, array: bool = False):
    scalars, tables = [], []
    fields = [f for f in dataclasses.fields(obj) if not spec_of(f).derived and f.init]
    kind_key = getattr(type(obj), "KIND_KEY", None) if getattr(type(obj), "KINDS", None) else None
    for f in fields:
        v = getattr(obj, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v) or (isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0])) or (
                isinstance(v, dict) and v and dataclasses.is_dataclass(next(iter(v.values())))):
            tables.append((f, v))
        elif isinstance(v, dict):
            tables.append((f, v))
        else:
            scalars.append((f, v))
    if header:
        out.append(f"\n[[{header}]]" if array else f"\n[{header}]")
    if kind_key and kind_key not in [f.name for f, _ in scalars]:
        scalars.insert(0, (None, getattr(obj, kind_key)))
    for f, v in scalars:
        name = kind_key if f is None else f.name
        out.append(f"{_key(name)} = {_toml_value(v)}" + ("" if f is None else _comment(spec_of(f))))
    for f, v in tables:
        sub = f"{header}.{_key(f.name)}" if header else _key(f.name)
        if dataclasses.is_dataclass(v):
            _dump_into(v, sub, out)
        elif isinstance(v, tuple):
            for item in v:
                _dump_into(item, sub, out, array=True)
        else:  # dict of entries
            if all(dataclasses.is_dataclass(x) for x in v.values()):
                for name, item in v.items():
                    _dump_into(item, f"{sub}.{_key(name)}", out)
            else:
                out.append(f"\n[{sub}]" + _comment(spec_of(f)))
                out.extend(f"{_key(name)} = {_toml_value(item)}" for name, item in v.items())


def dump(obj, header_comment: str = "") -> str:
    """TOML text of a schema dataclass (comments from the declarations); load_table(dump(x)) == x."""
    out = [f"# {line}" if line else "#" for line in header_comment.splitlines()]
    _dump_into(obj, "", out)
    return "\n".join(out).lstrip("\n") + "\n"


def dump_named(entries: dict, header_comment: str = "") -> str:
    """TOML text of a file whose top level is a table of named entries (materials.toml)."""
    out = [f"# {line}" for line in header_comment.splitlines()]
    for name, obj in entries.items():
        _dump_into(obj, _key(name), out)
    return "\n".join(out).lstrip("\n") + "\n"
