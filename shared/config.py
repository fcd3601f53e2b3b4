"""Configuration: one declarative loader for every settings table of the project.

A settings class is a frozen dataclass whose fields carry their own spec (:func:`field_spec`:
unit, bounds, choices, vector length, help). From it :func:`load` derives the allowed keys, the
type and bounds checks and the error messages; :func:`check` applies the same checks to an
instance built in code. Every refusal is a :class:`ConfigError` naming the dotted field, e.g.
``operator.stiffness: expected a number, got str 'fifty'``.

The annotation says what a field holds: ``float`` (finite; an integer is taken as a float),
``int``, ``bool``, ``str``, ``Literal[...]`` (the choices), ``tuple[float, float]`` /
``tuple[float, ...]``, ``tuple[str, ...]``, ``X | None``, or another settings dataclass (a
sub-table); anything else needs a ``parse`` hook. A class with a ``__post_init__`` calls
:func:`check` there, then its cross-field rules; :func:`load` checks the others itself.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import MISSING
from typing import Any, TypeVar


class ConfigError(ValueError):
    """A configuration value was missing, of the wrong type or out of range.

    Attributes:
        field: dotted path of the offending field (``""`` for the whole document).
        reason: human-readable explanation.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}" if field else reason)


def join(prefix: str, name: str | int) -> str:
    """Dotted path ``prefix.name`` (or ``prefix[i]`` for list indices)."""
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else name


# -- The spec of one field -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class Spec:
    """What one field accepts (carried in ``dataclasses.field(metadata={"spec": ...})``)."""

    unit: str = ""  # "s", "rad/s", "" for none
    help: str = ""  # one line on what the field does
    ge: float | None = None  # bounds: inclusive ge / le, exclusive gt / lt (for a vector, of every element)
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[str, ...] | None = None  # the allowed strings (a Literal annotation gives them too)
    length: int | None = None  # a vector's length (tuple[float, float] gives it too)
    broadcast: bool = False  # a vector may be given as one number, used for every element
    key: str | None = None  # the table's key when not the field's name; dotted for a sub-table's
    # parse(raw, path, current) -> value, for what no annotation describes (current: the base's or
    # the default value); the hook does its own checks
    parse: Callable[[Any, str, Any], Any] | None = None
    allow_inf: bool = False  # a number may be +-inf (NaN never is)


def field_spec(
    default: Any = MISSING,
    *,
    default_factory: Callable[[], Any] | Any = MISSING,
    unit: str = "",
    help: str = "",  # noqa: A002 (the natural name)
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
    broadcast: bool = False,
    key: str | None = None,
    parse: Callable[[Any, str, Any], Any] | None = None,
    allow_inf: bool = False,
    compare: bool = True,
) -> Any:
    """A dataclass field carrying its :class:`Spec`, for instance
    ``link_timeout: float = field_spec(0.05, unit="s", ge=0.001, le=1.0, help="...")``."""
    spec = Spec(unit, help, ge, gt, le, lt, choices, length, broadcast, key, parse, allow_inf)
    return dataclasses.field(default=default, default_factory=default_factory, compare=compare, metadata={"spec": spec})


# -- What a field's annotation says it holds -------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class _Field:
    name: str
    kind: str  # float | int | bool | str | vector | strings | table | any
    spec: Spec
    nullable: bool
    choices: tuple[str, ...] | None
    length: int | None
    table: type | None
    default: Any  # MISSING when required

    @property
    def key(self) -> str:
        return self.spec.key or self.name


T = TypeVar("T")
_SCALARS = {float: "float", int: "int", bool: "bool", str: "str"}
_CACHE: dict[type, tuple[_Field, ...]] = {}


def _kind(tp: Any, spec: Spec) -> tuple[str, bool, tuple[str, ...] | None, int | None, type | None]:
    """(kind, nullable, choices, length, table class) of an annotation."""
    nullable = False
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        nullable = len(members) < len(typing.get_args(tp))
        tp = members[0] if len(members) == 1 else Any
        origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return "str", nullable, tuple(typing.get_args(tp)), None, None
    if tp in _SCALARS:
        return _SCALARS[tp], nullable, spec.choices, None, None
    if origin is tuple:
        args = typing.get_args(tp)
        item = args[0] if args else Any
        if item is float:
            length = spec.length if args[-1] is Ellipsis else len(args)
            return "vector", nullable, None, length, None
        if item is str:
            return "strings", nullable, spec.choices, None, None
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return "table", nullable, None, None, tp
    return "any", nullable, None, None, None


def _fields(cls: type) -> tuple[_Field, ...]:
    """The fields of settings class ``cls`` with what each holds (cached)."""
    if cls not in _CACHE:
        hints = typing.get_type_hints(cls)
        out = []
        for f in dataclasses.fields(cls):
            if f.metadata.get("config", True) is False:  # state, or given by the caller: not a setting
                continue
            spec = f.metadata.get("spec", Spec())
            kind, nullable, choices, length, table = _kind(hints[f.name], spec)
            if f.default is not MISSING:
                default = f.default
            elif f.default_factory is not MISSING:
                default = f.default_factory()
            else:
                default = MISSING
            out.append(_Field(f.name, kind, spec, nullable, choices, length, table, default))
        _CACHE[cls] = tuple(out)
    return _CACHE[cls]


# -- Checking one value ----------------------------------------------------------------------------


def _number(value: Any, path: str, spec: Spec) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(path, f"expected a number, got {type(value).__name__} {value!r}")
    if math.isnan(value) or (math.isinf(value) and not spec.allow_inf):
        raise ConfigError(path, f"must be finite, got {value}")
    _bounds(float(value), path, spec)
    return float(value)


def _bounds(value: float, path: str, spec: Spec) -> None:
    for bound, fails, op in (
        (spec.ge, lambda b: value < b, ">="),
        (spec.gt, lambda b: value <= b, ">"),
        (spec.le, lambda b: value > b, "<="),
        (spec.lt, lambda b: value >= b, "<"),
    ):
        if bound is not None and fails(bound):
            raise ConfigError(path, f"must be {op} {bound}, got {value}")


def _value(f: _Field, value: Any, path: str) -> Any:
    """``value`` checked against ``f`` (raises naming ``path``); returned in its canonical form
    (an integer given for a float is a float, a list for a vector a tuple)."""
    if value is None and f.nullable:
        return None
    kind, spec = f.kind, f.spec
    if kind == "float":
        return _number(value, path, spec)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"expected an integer, got {type(value).__name__} {value!r}")
        _bounds(value, path, spec)
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(path, f"expected true or false, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(path, f"expected a string, got {type(value).__name__} {value!r}")
        if f.choices is not None and value not in f.choices:
            raise ConfigError(path, f"must be one of {', '.join(f.choices)}; got {value!r}")
        return value
    if kind == "vector":
        n = f.length
        if spec.broadcast and isinstance(value, int | float) and not isinstance(value, bool):
            value = [value] * (n or 1)
        if not isinstance(value, list | tuple):
            what = f"a number or a list of {n} numbers" if spec.broadcast else f"a list of {n or 'some'} numbers"
            raise ConfigError(path, f"expected {what}, got {type(value).__name__} {value!r}")
        if n is not None and len(value) != n:
            raise ConfigError(path, f"expected {n} numbers, got {len(value)}")
        return tuple(_number(v, join(path, i), spec) for i, v in enumerate(value))
    if kind == "strings":
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise ConfigError(path, f"expected a list of strings, got {value!r}")
        if f.choices is not None and any(v not in f.choices for v in value):
            raise ConfigError(path, f"expected a list drawn from {', '.join(f.choices)}; got {value!r}")
        return tuple(value)
    return value  # a table is checked by its own class, "any" by its parse hook


def convert(spec: Spec, kind: type, value: Any, path: str) -> Any:
    """One value of Python type ``kind`` (float, int, str, bool; ``tuple`` for a vector of
    ``spec.length`` numbers) checked against ``spec``, for values no settings class holds
    (a law's gains, per-profile bounds, a preset-or-vector)."""
    name = "vector" if kind is tuple else _SCALARS[kind]
    return _value(_Field("", name, spec, False, spec.choices, spec.length, None, MISSING), value, path)


def check(obj: Any, path: str = "") -> None:
    """Check every field of settings instance ``obj`` against its spec (raises :class:`ConfigError`
    naming ``path.field``) and store each value in its canonical form (``ConstantDelay(0)``
    holds ``0.0``). Called by the ``__post_init__`` of a class built in code as well as loaded."""
    for f in _fields(type(obj)):
        if f.kind == "table" or f.spec.parse is not None:
            continue
        value = getattr(obj, f.name)
        canonical = _value(f, value, join(path, f.key))
        if type(canonical) is not type(value) or canonical != value:
            object.__setattr__(obj, f.name, canonical)


# -- Loading a table -------------------------------------------------------------------------------


def check_keys(table: Mapping[str, Any], allowed: set[str] | Mapping[str, Any], where: str) -> None:
    """Refuse unknown keys in a TOML table, so typos do not pass silently."""
    for key in table:
        if key not in allowed:
            raise ConfigError(join(where, key), f"unknown field (allowed: {', '.join(sorted(allowed))})")


def get_table(table: Mapping[str, Any], name: str, where: str, *, required: bool = False) -> Mapping[str, Any]:
    """Sub-table ``name`` of ``table`` (an empty mapping when absent and not required)."""
    if name not in table:
        if required:
            raise ConfigError(join(where, name), "missing table")
        return {}
    return _table(table[name], join(where, name))


def _table(value: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(path, f"expected a table, got {type(value).__name__}")
    return value


def _layout(cls: type) -> dict[str, Any]:
    """The table's keys: each a field, or (dotted keys) a dict of the sub-table's keys."""
    layout: dict[str, Any] = {}
    for f in _fields(cls):
        *heads, last = f.key.split(".")
        level = layout
        for head in heads:
            level = level.setdefault(head, {})
        level[last] = f
    return layout


def _required(layout: dict[str, Any]) -> bool:
    """Whether a (dotted-key) sub-table holds a field without a default."""
    return any(_required(e) if isinstance(e, dict) else e.default is MISSING for e in layout.values())


def load(
    cls: type[T],
    table: Mapping[str, Any],
    path: str = "",
    *,
    base: Any = None,
    extra: tuple[str, ...] = (),
    given: Mapping[str, Any] | None = None,
) -> T:
    """An instance of settings class ``cls`` from a TOML table at dotted ``path``.

    Absent keys keep ``base``'s values (the defaults when ``base`` is None); a field without a
    default must be given. ``extra`` names keys allowed in the table that another loader reads;
    ``given`` holds the values of fields that are not settings (``metadata={"config": False}``).
    Raises :class:`ConfigError` naming the field: an unknown key, a wrong type, a value out of
    bounds, a missing field, or a rule of the class's ``__post_init__``.
    """
    values: dict[str, Any] = dict(given or {})
    checks_itself = hasattr(cls, "__post_init__")  # then its check() judges the raw values, once

    def walk(level: Mapping[str, Any], layout: dict[str, Any], where: str, extra: tuple[str, ...]) -> None:
        check_keys(level, set(layout) | set(extra), where)
        for key, entry in layout.items():
            here = join(where, key)
            if isinstance(entry, dict):
                if key not in level and base is None and _required(entry):
                    raise ConfigError(here, "missing table")
                walk(_table(level[key], here) if key in level else {}, entry, here, ())
                continue
            f: _Field = entry
            current = getattr(base, f.name) if base is not None else f.default
            if key not in level:
                if current is MISSING:
                    raise ConfigError(here, "missing table" if f.kind == "table" else "missing field")
                values[f.name] = current
            elif f.spec.parse is not None:
                values[f.name] = f.spec.parse(level[key], here, None if current is MISSING else current)
            elif f.kind == "table" and not (level[key] is None and f.nullable):
                assert f.table is not None
                nested_base = current if dataclasses.is_dataclass(current) else None
                values[f.name] = load(f.table, _table(level[key], here), here, base=nested_base)
            else:
                values[f.name] = level[key] if checks_itself else _value(f, level[key], here)

    walk(table, _layout(cls), path, extra)
    try:
        return cls(**values)
    except ConfigError as exc:  # from its __post_init__: name the field from here
        raise ConfigError(join(path, exc.field) if exc.field else path, exc.reason) from None


# -- Single values (for tables not described by a class: signals, realtime) ------------------------


def _one(table: Mapping[str, Any], name: str, where: str, kind: type, spec: Spec, default: Any = None) -> Any:
    path = join(where, name)
    if name not in table:
        if default is None:
            raise ConfigError(path, "missing field")
        return default
    return convert(spec, kind, table[name], path)


def get_float(table: Mapping[str, Any], name: str, where: str, *, default: float | None = None) -> float:
    """A finite number field; ``default`` is used when absent."""
    return float(_one(table, name, where, float, Spec(), default))


def get_int(
    table: Mapping[str, Any], name: str, where: str, *, min_value: int | None = None, max_value: int | None = None
) -> int:
    """A required integer field, optionally bounded."""
    return int(_one(table, name, where, int, Spec(ge=min_value, le=max_value)))


def get_vector(table: Mapping[str, Any], name: str, where: str, *, length: int) -> tuple[float, ...]:
    """A required list of ``length`` finite numbers (for example a joint vector, rad)."""
    return tuple(_one(table, name, where, tuple, Spec(length=length)))
