"""Soak profiles (``scenarios/soak-NAME.toml``), their loss models, and the pass/fail thresholds
(``scenarios/soak-thresholds.toml``, :class:`Thresholds`)."""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError, check_keys, get_float, get_table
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


@dataclass(frozen=True)
class Thresholds:
    """Pass/fail limits of a soak (see ``scenarios/soak-thresholds.toml`` for each field's meaning)."""

    lateness_p99_ratio: float = 1.5
    quiet_probe_p99_us: float = 200.0
    quiet_lateness_p99_us: float = 300.0
    missed_excess_fraction: float = 0.001
    loss_abs_error: float = 0.01
    transport_p99_us: float = 1000.0
    rss_growth_mb: float = 5.0
    rss_min_duration_s: float = 600.0
    rss_warmup_s: float = 60.0
    warmup_s: float = 5.0
    coordination_default_rad: float = 0.5
    coordination_max_rad: Mapping[str, float] = field(default_factory=dict)

    def coordination_bound(self, profile: str) -> float:
        return float(self.coordination_max_rad.get(profile, self.coordination_default_rad))


def thresholds_from_doc(doc: Mapping[str, Any], base: Thresholds | None = None) -> Thresholds:
    """Parse a thresholds document (the TOML as a dict) over ``base``; errors name the field."""
    b = base or Thresholds()
    check_keys(doc, {"lateness", "missed_ticks", "loss", "transport_latency", "memory", "coordination_error"}, "")

    def num(table: str, key: str, default: float, **kw: Any) -> float:
        return get_float(get_table(doc, table, ""), key, table, default=default, min_value=0.0, **kw)

    for table, keys in (
        ("lateness", {"p99_ratio_to_probe", "quiet_probe_p99_us", "quiet_p99_us"}),
        ("missed_ticks", {"max_excess_fraction"}),
        ("loss", {"max_abs_error"}),
        ("transport_latency", {"p99_us"}),
        ("memory", {"max_growth_mb", "min_duration_s", "warmup_s"}),
        ("coordination_error", {"warmup_s", "default_max_rad", "max_rad"}),
    ):
        check_keys(get_table(doc, table, ""), keys, table)
    coord = get_table(doc, "coordination_error", "")
    per_profile = dict(b.coordination_max_rad)
    bounds = get_table(coord, "max_rad", "coordination_error")
    for name in bounds:
        per_profile[name] = get_float(bounds, name, "coordination_error.max_rad", min_value=0.0, min_exclusive=True)
    return Thresholds(
        lateness_p99_ratio=num("lateness", "p99_ratio_to_probe", b.lateness_p99_ratio),
        quiet_probe_p99_us=num("lateness", "quiet_probe_p99_us", b.quiet_probe_p99_us),
        quiet_lateness_p99_us=num("lateness", "quiet_p99_us", b.quiet_lateness_p99_us),
        missed_excess_fraction=num("missed_ticks", "max_excess_fraction", b.missed_excess_fraction, max_value=1.0),
        loss_abs_error=num("loss", "max_abs_error", b.loss_abs_error, max_value=1.0),
        transport_p99_us=num("transport_latency", "p99_us", b.transport_p99_us),
        rss_growth_mb=num("memory", "max_growth_mb", b.rss_growth_mb),
        rss_min_duration_s=num("memory", "min_duration_s", b.rss_min_duration_s),
        rss_warmup_s=num("memory", "warmup_s", b.rss_warmup_s),
        warmup_s=num("coordination_error", "warmup_s", b.warmup_s),
        coordination_default_rad=num("coordination_error", "default_max_rad", b.coordination_default_rad),
        coordination_max_rad=per_profile,
    )


def load_thresholds(path: str | os.PathLike[str] | None = None) -> Thresholds:
    """The defaults file, then ``path`` over it (each key optional)."""
    th = Thresholds()
    for p in [DEFAULT_THRESHOLDS] + ([Path(path)] if path else []):
        try:
            doc = tomllib.loads(Path(p).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError("", f"{p}: {exc}") from exc
        th = thresholds_from_doc(doc, th)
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
