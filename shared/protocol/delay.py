"""Delay profiles of the emulated channel: the send time t (s) -> a one-way delay (s).

Profiles are frozen dataclasses and never return a negative delay (a negative value is
clamped to 0.0); :class:`JitterDelay` draws from a ``random.Random`` the caller owns.
:func:`delay_from_config` reads a ``[channel.<direction>.delay]`` table. All times in s,
angular frequencies in rad/s, phases in rad.
"""

from __future__ import annotations

import bisect
import math
import os
import random
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from teleop.shared.config import ConfigError, Spec, check, check_keys, convert, field_spec, join, load

_sin = math.sin


class DelayProfile(Protocol):
    """A one-way delay as a function of send time."""

    def delay(self, t: float, rng: random.Random) -> float:
        """Delay (s, >= 0, finite) for a message sent at ``t`` (s); random profiles draw from ``rng``."""
        ...

    def describe(self) -> dict[str, Any]:
        """Short JSON-serialisable description (for ``meta.json``)."""
        ...


@dataclass(frozen=True, slots=True)
class ConstantDelay:
    """A fixed one-way delay."""

    seconds: float = field_spec(unit="s", ge=0.0, help="the delay")

    def __post_init__(self) -> None:
        check(self)

    def delay(self, t: float, rng: random.Random) -> float:
        return self.seconds

    def describe(self) -> dict[str, Any]:
        return {"kind": "constant", "seconds": self.seconds}


@dataclass(frozen=True, slots=True)
class SinusoidDelay:
    """A delay ``offset + sum_k a_k * sin(w_k * t + p_k)`` [s], clamped at 0 (a message cannot
    arrive before it was sent; ``offset >= sum |a_k|`` avoids clamping)."""

    offset: float = field_spec(unit="s", ge=0.0, help="constant part")
    terms: tuple[tuple[float, float, float], ...] = field_spec((), help="[amplitude_s, omega_rad_s, phase_rad] each")

    def __post_init__(self) -> None:
        check(self)
        object.__setattr__(self, "terms", _terms(self.terms, "terms"))

    @classmethod
    def paper_T_l(cls) -> SinusoidDelay:  # noqa: N802 (the paper's symbol)
        """The paper's local-to-remote delay: ``0.5 + 0.02 sin 3t + 0.03 sin 4t`` (s)."""
        return cls(0.5, ((0.02, 3.0, 0.0), (0.03, 4.0, 0.0)))

    @classmethod
    def paper_T_r(cls) -> SinusoidDelay:  # noqa: N802 (the paper's symbol)
        """The paper's remote-to-local delay: ``0.51 + 0.1 sin 2t`` (s)."""
        return cls(0.51, ((0.1, 2.0, 0.0),))

    def delay(self, t: float, rng: random.Random) -> float:
        """``max(0, offset + sum a sin(w t + p))`` (s) at send time ``t`` (s)."""
        d = self.offset
        for a, w, p in self.terms:
            d += a * _sin(w * t + p)
        return d if d > 0.0 else 0.0

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "sinusoid",
            "offset": self.offset,
            "terms": [list(term) for term in self.terms],
        }


def _terms(value: Any, path: str) -> tuple[tuple[float, float, float], ...]:
    """``[[amplitude_s, omega_rad_s, phase_rad], ...]`` checked (each a finite number)."""
    if not isinstance(value, list | tuple):
        raise ConfigError(path, f"expected a list of [amplitude, omega, phase], got {value!r}")
    terms: list[tuple[float, float, float]] = []
    for i, term in enumerate(value):
        tpath = join(path, i)
        if not isinstance(term, list | tuple) or len(term) != 3:
            raise ConfigError(tpath, f"expected [amplitude_s, omega_rad_s, phase_rad], got {term!r}")
        a, w, p = (
            convert(_ANY, float, v, join(tpath, n)) for v, n in zip(term, ("amplitude", "omega", "phase"), strict=True)
        )
        terms.append((a, w, p))
    return tuple(terms)


_ANY = Spec()
JitterDistribution = Literal["uniform", "normal"]


@dataclass(frozen=True, slots=True)
class JitterDelay:
    """A base profile plus random jitter, clamped at 0 (which biases the mean upwards when the
    base delay is within a few ``spread`` of zero)."""

    base: DelayProfile = field(metadata={"config": False})
    distribution: JitterDistribution = field_spec(help="uniform: U(-spread, spread); normal: N(0, spread^2)")
    spread: float = field_spec(unit="s", ge=0.0, help="half-width (uniform) or standard deviation (normal)")

    def __post_init__(self) -> None:
        check(self)

    def delay(self, t: float, rng: random.Random) -> float:
        """Base delay at ``t`` plus one jitter draw from ``rng`` (s, >= 0)."""
        d = self.base.delay(t, rng)
        if self.distribution == "uniform":
            d += self.spread * (2.0 * rng.random() - 1.0)
        else:
            d += rng.gauss(0.0, self.spread)
        return d if d > 0.0 else 0.0

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "jitter",
            "base": self.base.describe(),
            "distribution": self.distribution,
            "spread": self.spread,
        }


_SPLIT = re.compile(r"[,;\s]+")


@dataclass(frozen=True, slots=True)
class TraceDelay:
    """A recorded delay trace, linearly interpolated in send time, held outside its range.

    Attributes:
        times: send times (s), non-decreasing; a repeated time makes a step.
        delays: delays (s) at those times, finite and >= 0, one per time.
        source: where the trace came from (file path or ``""``), for :meth:`describe`.
    """

    times: tuple[float, ...]
    delays: tuple[float, ...]
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        times = tuple(float(v) for v in self.times)
        delays = tuple(float(v) for v in self.delays)
        if len(times) != len(delays):
            raise ConfigError("delays", f"expected {len(times)} values (one per time), got {len(delays)}")
        if not times:
            raise ConfigError("times", "a trace needs at least one point")
        for i, (t, d) in enumerate(zip(times, delays, strict=True)):
            where = f"[{i}]"
            if not math.isfinite(t):
                raise ConfigError(where, f"time must be finite, got {t}")
            if not math.isfinite(d):
                raise ConfigError(where, f"delay must be finite, got {d}")
            if d < 0.0:
                raise ConfigError(where, f"delay must be >= 0, got {d}")
            if i and t < times[i - 1]:
                raise ConfigError(where, f"times must be non-decreasing, got {t} after {times[i - 1]}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "delays", delays)

    @classmethod
    def _checked(cls, times: list[float], delays: list[float], source: str, rows: list[str]) -> TraceDelay:
        """The trace, each point checked once (by the constructor); an error names ``rows[i]``."""
        try:
            return cls(tuple(times), tuple(delays), source=source)
        except ConfigError as exc:
            raise ConfigError(rows[int(exc.field[1:-1])], exc.reason) from None

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> TraceDelay:
        """Load a trace from a text file (CSV or whitespace-separated ``t_s, delay_s`` rows, ``#``
        comments, one optional header line of names) or an ``.npz`` file (1-D arrays ``t`` and
        ``delay``). A ConfigError names the entry: ``"<path>:<line>"`` or ``"<path>:[i]"``."""
        p = Path(path)
        if p.suffix.lower() == ".npz":
            return cls._from_npz(p)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(str(p), f"cannot read trace file: {exc}") from exc
        times: list[float] = []
        delays: list[float] = []
        rows: list[str] = []  # where each point came from ("<path>:<line>")
        header_allowed = True
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            where = f"{p}:{lineno}"
            cols = [c for c in _SPLIT.split(line) if c]
            if len(cols) != 2:
                raise ConfigError(where, f"expected 2 columns (t_s, delay_s), got {len(cols)}")
            try:
                t, d = float(cols[0]), float(cols[1])
            except ValueError:
                if header_allowed and all(_is_name(c) for c in cols):
                    header_allowed = False
                    continue
                raise ConfigError(where, f"not a number in {line!r}") from None
            header_allowed = False
            times.append(t)
            delays.append(d)
            rows.append(where)
        if not times:
            raise ConfigError(str(p), "trace file has no data rows")
        return cls._checked(times, delays, str(p), rows)

    @classmethod
    def _from_npz(cls, p: Path) -> TraceDelay:
        import numpy as np  # batch I/O only; not used in the hot path

        try:
            with np.load(p, allow_pickle=False) as data:
                missing = [k for k in ("t", "delay") if k not in data.files]
                if missing:
                    raise ConfigError(str(p), f"missing array(s) {', '.join(missing)} (have {data.files})")
                t_arr = np.asarray(data["t"], dtype=float)
                d_arr = np.asarray(data["delay"], dtype=float)
        except ConfigError:
            raise
        except (OSError, ValueError) as exc:
            raise ConfigError(str(p), f"cannot read trace file: {exc}") from exc
        if t_arr.ndim != 1 or d_arr.ndim != 1 or t_arr.shape != d_arr.shape:
            raise ConfigError(str(p), f"t and delay must be 1-D of equal length, got {t_arr.shape}, {d_arr.shape}")
        if t_arr.size == 0:
            raise ConfigError(str(p), "trace file has no data rows")
        rows = [f"{p}:[{i}]" for i in range(t_arr.size)]
        return cls._checked([float(v) for v in t_arr], [float(v) for v in d_arr], str(p), rows)

    def delay(self, t: float, rng: random.Random) -> float:
        """Linearly interpolated delay (s) at send time ``t`` (s); held outside the range."""
        times = self.times
        i = bisect.bisect_right(times, t)
        if i == 0:
            return self.delays[0]
        if i == len(times):
            return self.delays[-1]
        t0 = times[i - 1]
        d0 = self.delays[i - 1]
        return d0 + (self.delays[i] - d0) * (t - t0) / (times[i] - t0)

    def describe(self) -> dict[str, Any]:
        """Kind, source, number of points, time span and delay range."""
        return {
            "kind": "trace",
            "source": self.source,
            "points": len(self.times),
            "t_range": [self.times[0], self.times[-1]],
            "delay_range": [min(self.delays), max(self.delays)],
        }


def _is_name(token: str) -> bool:
    return bool(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-\[\]()./]*", token))


_DELAY_KINDS: dict[str, Any] = {
    "constant": ConstantDelay,
    "sinusoid": SinusoidDelay,
    "paper_T_l": SinusoidDelay.paper_T_l,
    "paper_T_r": SinusoidDelay.paper_T_r,
    "trace": TraceDelay,
}


def kind_of(table: Mapping[str, Any], where: str, kinds: Mapping[str, Any]) -> str:
    if "kind" not in table:
        raise ConfigError(join(where, "kind"), "missing field")
    return convert(Spec(choices=tuple(kinds)), str, table["kind"], join(where, "kind"))


def delay_from_config(
    table: Mapping[str, Any], where: str, *, base_dir: str | os.PathLike[str] | None = None
) -> DelayProfile:
    """Parse a delay table (``kind`` = constant | sinusoid | paper_T_l | paper_T_r | trace; a
    trace's relative ``path`` is resolved against ``base_dir``, else the working directory).
    A ConfigError names the dotted field (``where.kind``, ``where.terms[1]``, ...)."""
    kind = kind_of(table, where, _DELAY_KINDS)
    if kind in ("paper_T_l", "paper_T_r"):
        check_keys(table, {"kind"}, where)
        return _DELAY_KINDS[kind]()
    if kind != "trace":
        return load(_DELAY_KINDS[kind], table, where, extra=("kind",))
    check_keys(table, {"kind", "path"}, where)
    path_field = join(where, "path")
    raw = convert(_ANY, str, table["path"], path_field) if "path" in table else ""
    if not raw:
        raise ConfigError(path_field, "must not be empty")
    path = Path(raw)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    try:
        return TraceDelay.from_file(path)
    except ConfigError as exc:
        raise ConfigError(path_field, str(exc)) from exc
