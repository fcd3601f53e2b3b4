"""Configuration helpers shared by scenarios, station configs and soak profiles.

Every loader in the project raises :class:`ConfigError`, which names the offending field
(dotted path, e.g. ``channel.local_to_remote.loss.p``) and says why it was refused.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


class ConfigError(ValueError):
    """A configuration value was missing, of the wrong type or out of range.

    Attributes:
        field: dotted path of the offending field (``""`` for the whole document).
        reason: human-readable explanation.
    """

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field or '<document>'}: {reason}" if field else reason)


def join(prefix: str, name: str | int) -> str:
    """Dotted path ``prefix.name`` (or ``prefix[i]`` for list indices)."""
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else name


def check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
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
    value = table[name]
    if not isinstance(value, Mapping):
        raise ConfigError(join(where, name), f"expected a table, got {type(value).__name__}")
    return value


def get_float(
    table: Mapping[str, Any],
    name: str,
    where: str,
    *,
    default: float | None = None,
    min_value: float | None = None,
    max_value: float | None = None,
    min_exclusive: bool = False,
) -> float:
    """A finite number field, optionally bounded; ``default`` is used when absent."""
    path = join(where, name)
    if name not in table:
        if default is None:
            raise ConfigError(path, "missing field")
        return float(default)
    value = table[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(path, f"expected a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(path, "must be finite")
    if min_value is not None and (value < min_value or (min_exclusive and value == min_value)):
        op = ">" if min_exclusive else ">="
        raise ConfigError(path, f"must be {op} {min_value}, got {value}")
    if max_value is not None and value > max_value:
        raise ConfigError(path, f"must be <= {max_value}, got {value}")
    return value


def get_int(
    table: Mapping[str, Any],
    name: str,
    where: str,
    *,
    default: int | None = None,
    min_value: int | None = None,
    max_value: int | None = None,
) -> int:
    """An integer field, optionally bounded; ``default`` is used when absent."""
    path = join(where, name)
    if name not in table:
        if default is None:
            raise ConfigError(path, "missing field")
        return default
    value = table[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(path, f"expected an integer, got {type(value).__name__} {value!r}")
    if min_value is not None and value < min_value:
        raise ConfigError(path, f"must be >= {min_value}, got {value}")
    if max_value is not None and value > max_value:
        raise ConfigError(path, f"must be <= {max_value}, got {value}")
    return value


def get_str(
    table: Mapping[str, Any],
    name: str,
    where: str,
    *,
    default: str | None = None,
    choices: tuple[str, ...] | None = None,
) -> str:
    """A string field, optionally restricted to ``choices``."""
    path = join(where, name)
    if name not in table:
        if default is None:
            raise ConfigError(path, "missing field")
        return default
    value = table[name]
    if not isinstance(value, str):
        raise ConfigError(path, f"expected a string, got {type(value).__name__} {value!r}")
    if choices is not None and value not in choices:
        raise ConfigError(path, f"must be one of {', '.join(choices)}; got {value!r}")
    return value


def get_bool(table: Mapping[str, Any], name: str, where: str, *, default: bool) -> bool:
    """A boolean field."""
    path = join(where, name)
    if name not in table:
        return default
    value = table[name]
    if not isinstance(value, bool):
        raise ConfigError(path, f"expected true or false, got {value!r}")
    return value


def get_vector(
    table: Mapping[str, Any],
    name: str,
    where: str,
    *,
    length: int,
    default: tuple[float, ...] | None = None,
    min_value: float | None = None,
) -> tuple[float, ...]:
    """A fixed-length list of finite numbers (for example a joint vector, rad)."""
    path = join(where, name)
    if name not in table:
        if default is None:
            raise ConfigError(path, "missing field")
        return default
    value = table[name]
    if not isinstance(value, list):
        raise ConfigError(path, f"expected a list of {length} numbers, got {type(value).__name__}")
    if len(value) != length:
        raise ConfigError(path, f"expected {length} numbers, got {len(value)}")
    return tuple(
        get_float(dict(enumerate(value)), i, path, min_value=min_value)  # type: ignore[arg-type]
        for i in range(length)
    )
