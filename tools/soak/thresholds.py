"""Soak profiles (``scenarios/soak-NAME.toml``), their loss models, and the pass/fail thresholds
(``scenarios/soak-thresholds.toml``, :class:`Thresholds`)."""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError, Spec, convert, field_spec, join, load
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario

DEFAULT_THRESHOLDS = SCENARIO_DIR / "soak-thresholds.toml"
DIRECTIONS = {"local_to_remote": ("local", "remote"), "remote_to_local": ("remote", "local")}


def profile_path(name: str) -> Path:
    """``scenarios/soak-NAME.toml`` (a path to a .toml file is taken as is)."""
    if name.endswith(".toml"):
        return Path(name)
    return SCENARIO_DIR / f"soak-{name}.toml"


def known_profiles() -> list[str]:
    return sorted(p.stem[len("soak-") :] for p in SCENARIO_DIR.glob("soak-*.toml") if p.stem != "soak-thresholds")


def _per_profile(raw: Any, path: str, current: Mapping[str, float]) -> Mapping[str, float]:
    """``[coordination_error.max_rad]``: a bound (rad, > 0) per profile, over ``current``'s."""
    if not isinstance(raw, Mapping):
        raise ConfigError(path, f"expected a table, got {type(raw).__name__}")
    return {**current, **{name: convert(_POSITIVE, float, v, join(path, name)) for name, v in raw.items()}}


_POSITIVE = Spec(gt=0.0)


@dataclass(frozen=True)
class Thresholds:
    """Pass/fail limits of a soak (``scenarios/soak-thresholds.toml``; each field's key there below)."""

    lateness_p99_ratio: float = field_spec(1.5, key="lateness.p99_ratio_to_probe", ge=0.0, help="tick lateness "
        "p99 (worse station) <= this x the probe's p99")  # fmt: skip
    quiet_probe_p99_us: float = field_spec(200.0, key="lateness.quiet_probe_p99_us", unit="us", ge=0.0,
        help="a probe p99 at or below this means the machine was quiet")  # fmt: skip
    quiet_lateness_p99_us: float = field_spec(300.0, key="lateness.quiet_p99_us", unit="us", ge=0.0,
        help="on a quiet machine the daemons' p99 may reach this in any case")  # fmt: skip
    missed_excess_fraction: float = field_spec(0.001, key="missed_ticks.max_excess_fraction", ge=0.0, le=1.0,
        help="missed / (ticks + missed), worse station, <= probe's fraction + this")  # fmt: skip
    loss_abs_error: float = field_spec(0.01, key="loss.max_abs_error", ge=0.0, le=1.0, help="|receiver-measured "
        "loss - configured expected loss| per direction")  # fmt: skip
    transport_p99_us: float = field_spec(1000.0, key="transport_latency.p99_us", unit="us", ge=0.0, help="p99 of "
        "arrival - release (worse direction); judged only on a quiet machine")  # fmt: skip
    rss_growth_mb: float = field_spec(5.0, key="memory.max_growth_mb", unit="MiB", ge=0.0, help="RSS growth of "
        "each daemon from warmup_s to the end, net of the tick-statistics rings")  # fmt: skip
    rss_min_duration_s: float = field_spec(600.0, key="memory.min_duration_s", unit="s", ge=0.0, help="shorter "
        "soaks report the growth but do not judge it")  # fmt: skip
    rss_warmup_s: float = field_spec(60.0, key="memory.warmup_s", unit="s", ge=0.0, help="start-up allocations "
        "come before this")  # fmt: skip
    warmup_s: float = field_spec(5.0, key="coordination_error.warmup_s", unit="s", ge=0.0, help="scenario time "
        "left out at the start (coupling, ramp-in)")  # fmt: skip
    coordination_default_rad: float = field_spec(0.5, key="coordination_error.default_max_rad", unit="rad", ge=0.0,
        help="max |e_l|, |e_r| for a profile without its own bound")  # fmt: skip
    coordination_max_rad: Mapping[str, float] = field_spec(default_factory=dict, key="coordination_error.max_rad",
        unit="rad", parse=_per_profile, help="per profile: max |e| while both stations are coupled")  # fmt: skip

    def coordination_bound(self, profile: str) -> float:
        return float(self.coordination_max_rad.get(profile, self.coordination_default_rad))


def load_thresholds(path: str | os.PathLike[str] | None = None) -> Thresholds:
    """The defaults file, then ``path`` over it (each key optional)."""
    th = Thresholds()
    for p in [DEFAULT_THRESHOLDS] + ([Path(path)] if path else []):
        try:
            doc = tomllib.loads(Path(p).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError("", f"{p}: {exc}") from exc
        th = load(Thresholds, doc, "", base=th)
    return th


def loss_models(scenario_path: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """Each direction's loss model as described by the channel (``kind``, parameters, ...)."""
    from teleop.shared.protocol.channel import channel_from_config

    scenario = load_scenario(str(scenario_path))
    out: dict[str, dict[str, Any]] = {}
    for name in DIRECTIONS:
        table = scenario.channel.get(name)
        if table is None:
            out[name] = {"kind": "none", "expected_loss": 0.0}
            continue
        line = channel_from_config(table, f"channel.{name}", seed=0, base_dir=str(Path(scenario.path).parent))
        out[name] = dict(line.loss.describe()) | {"expected_loss": float(line.loss.expected_loss)}
    return out


def configured_loss(scenario_path: str | os.PathLike[str]) -> dict[str, float]:
    """Expected loss fraction of each direction's loss model (0 when a direction has none)."""
    return {name: float(m["expected_loss"]) for name, m in loss_models(scenario_path).items()}


def loss_estimate_sd(model: Mapping[str, Any], n: int | None) -> float | None:
    """Standard deviation of a loss fraction measured over ``n`` messages of ``model``.

    Bernoulli: sqrt(p (1 - p) / n). Gilbert-Elliott: the same inflated by (1 + r) / (1 - r),
    r = 1 - p_good_to_bad - p_bad_to_good the lag-one correlation of its state chain (exact for
    loss_good = 0, loss_bad = 1): bursts make a short run's estimate much noisier.
    """
    if not n or n <= 0:
        return None
    kind = model.get("kind")
    p = float(model.get("expected_loss", 0.0))
    if kind == "none" or p <= 0.0:
        return 0.0
    factor = 1.0
    if kind == "gilbert_elliott":
        r = 1.0 - float(model["p_good_to_bad"]) - float(model["p_bad_to_good"])
        factor = (1.0 + r) / (1.0 - r) if r < 1.0 else math.inf
    return math.sqrt(p * (1.0 - p) / n * factor)
