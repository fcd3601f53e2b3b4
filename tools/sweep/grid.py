"""The grid of a sweep: axes over dotted paths of a scenario document (``gains.law2.lam``,
``local.q0[1]``, ``operator.setpoints[0].t``), and each point's document.

The document is first normalised so every numeric field a sweep may want exists (delay presets
in numeric form, every law's gains table filled with its defaults); a point's document is
re-parsed by the scenario loader, so a bad value fails naming the field. Pure: no files, no clocks.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from teleop.shared.core.scenario import DIRECTIONS, LAW_CLASSES, law_gains
from teleop.shared.protocol.delay import SinusoidDelay, delay_from_config
from teleop.shared.runtime.cli import UsageError

MAX_AXES = 3
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_-]*)((?:\[\d+\])*)")
_INDEX = re.compile(r"\[(\d+)\]")


@dataclass(frozen=True, slots=True)
class Axis:
    """One axis: the paths it moves together and its values (``--vary 'P[,P...]=START:STOP:N'``)."""

    paths: tuple[str, ...]
    values: tuple[float, ...]
    log: bool = False

    @property
    def label(self) -> str:
        """The axis's column in results.csv."""
        return "+".join(self.paths)

    def spec(self) -> dict[str, Any]:
        return {"paths": list(self.paths), "values": list(self.values), "log": self.log}


def parse_path(path: str) -> list[str | int]:
    """``a.b[1].c`` -> ``["a", "b", 1, "c"]``; :class:`UsageError` when malformed."""
    steps: list[str | int] = []
    for part in path.split("."):
        m = _STEP.fullmatch(part)
        if not m:
            raise UsageError(f"--vary: {path!r} is not a dotted path (like gains.law2.lam or local.q0[1])")
        steps.append(m.group(1))
        steps.extend(int(i) for i in _INDEX.findall(m.group(2)))
    return steps


def _walk(doc: Any, path: str) -> tuple[Any, str | int]:
    """(container, last key) of ``path`` in ``doc``; UsageError naming what is missing."""
    steps = parse_path(path)
    node = doc
    for depth, step in enumerate(steps):
        where = _show(steps[:depth]) or "the scenario"
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                size = f"has {len(node)} elements" if isinstance(node, list) else "is not an array"
                raise UsageError(f"--vary {path}: {where} {size}")
        elif not isinstance(node, Mapping) or step not in node:
            known = ", ".join(sorted(node)) if isinstance(node, Mapping) else "not a table"
            raise UsageError(f"--vary {path}: no field {step!r} in {where} (it has: {known})")
        if depth == len(steps) - 1:
            return node, step
        node = node[step]
    raise UsageError(f"--vary: empty path {path!r}")


def _show(steps: Sequence[str | int]) -> str:
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out


def get_value(doc: Mapping[str, Any], path: str) -> Any:
    """The value at ``path`` (UsageError if there is none)."""
    node, key = _walk(doc, path)
    return node[key]


def get_number(doc: Mapping[str, Any], path: str, *, shown: str | None = None) -> float:
    """The number at ``path`` (UsageError naming ``shown`` or ``path`` when it is not one)."""
    value = get_value(doc, path)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise UsageError(f"--vary {shown or path}: the scenario's value there is not a number ({value!r})")
    return float(value)


def set_value(doc: Any, path: str, value: float) -> None:
    """Write ``value`` at ``path`` in place; the path must name an existing number."""
    get_number(doc, path)
    node, key = _walk(doc, path)
    node[key] = float(value)


def normalise(doc: Mapping[str, Any], *, base_dir: str | None = None) -> dict[str, Any]:
    """A copy of ``doc`` with delay presets in numeric form (the preset's own ``describe()``: the
    same parsed scenario) and every law's gains table filled with the law's defaults."""
    out = copy.deepcopy(dict(doc))
    channel = out.get("channel")
    if isinstance(channel, dict):
        for name in DIRECTIONS:
            table = channel.get(name)
            delay = table.get("delay") if isinstance(table, dict) else None
            if isinstance(table, dict) and isinstance(delay, dict) and str(delay.get("kind", "")).startswith("paper_"):
                profile = delay_from_config(delay, f"channel.{name}.delay", base_dir=base_dir)
                assert isinstance(profile, SinusoidDelay)
                table["delay"] = profile.describe()
    gains = out.setdefault("gains", {})
    if isinstance(gains, dict):
        for law, cls in LAW_CLASSES.items():
            table = gains.setdefault(law, {})
            if isinstance(table, dict):
                for f in fields(cls):
                    if f.name in law_gains(law) and f.name not in table:
                        table[f.name] = f.default
    return out


def law_path(path: str, law: str) -> str | None:
    """``path`` for ``law``: ``gains.<any>.X`` becomes ``gains.<law>.X`` (None if ``law`` has no gain X)."""
    steps = path.split(".")
    if len(steps) < 3 or steps[0] != "gains" or steps[1] not in LAW_CLASSES:
        return path
    gain = steps[2].split("[")[0]
    names = {f.name for f in fields(LAW_CLASSES[law])}
    return ".".join(["gains", law, *steps[2:]]) if gain in names else None


def parse_vary(text: str, *, log: bool) -> Axis:
    """``'P[,P...]=START:STOP:N'`` -> :class:`Axis` (linear, or geometric with ``log``)."""
    if "=" not in text:
        raise UsageError(f"--vary {text!r}: expected PATH[,PATH...]=START:STOP:N")
    lhs, rhs = text.rsplit("=", 1)
    paths = tuple(p.strip() for p in lhs.split(","))
    if not all(paths):
        raise UsageError(f"--vary {text!r}: an empty path")
    for p in paths:
        parse_path(p)
    parts = rhs.split(":")
    if len(parts) != 3:
        raise UsageError(f"--vary {text!r}: expected START:STOP:N after '='")
    try:
        start, stop = float(parts[0]), float(parts[1])
        n = int(parts[2])
    except ValueError:
        raise UsageError(f"--vary {text!r}: START and STOP must be numbers and N an integer") from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise UsageError(f"--vary {text!r}: START and STOP must be finite")
    if n < 1:
        raise UsageError(f"--vary {text!r}: N must be >= 1, got {n}")
    if n > 1 and start == stop:
        raise UsageError(f"--vary {text!r}: START equals STOP with N = {n} (use N = 1 for one value)")
    if log:
        if start <= 0 or stop <= 0:
            raise UsageError(f"--vary {text!r}: --log needs START and STOP > 0")
        if stop < start:
            raise UsageError(f"--vary {text!r}: --log needs STOP >= START (got {stop:g} < {start:g})")
        values = [start * (stop / start) ** (k / (n - 1)) for k in range(n)] if n > 1 else [start]
    else:
        values = [start + (stop - start) * k / (n - 1) for k in range(n)] if n > 1 else [start]
    return Axis(paths, tuple(float(v) for v in values), log)


def point_doc(base: Mapping[str, Any], axes: Sequence[Axis], values: Sequence[float], *, law: str,
              seed: int) -> dict[str, Any]:  # fmt: skip
    """The normalised document ``base`` with law ``law``, seed ``seed`` and each axis at its value."""
    doc = copy.deepcopy(dict(base))
    doc.setdefault("scenario", {})["law"] = law
    doc["scenario"]["seed"] = seed
    for axis, value in zip(axes, values, strict=True):
        for path in axis.paths:
            p = law_path(path, law)
            if p is not None:
                set_value(doc, p, value)
    return doc
