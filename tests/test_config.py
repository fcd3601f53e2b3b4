"""The declarative loader (teleop.shared.config): one spelling of each field gives the allowed keys,
the type and bounds checks and the messages."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import pytest
from teleop.remote_station.world import WorldParams
from teleop.shared.config import ConfigError, check, field_spec, load
from teleop.shared.core.coupling import CouplingParams
from teleop.shared.core.operator_input import OperatorInputParams
from teleop.shared.core.safety import SafetyParams
from teleop.shared.core.scenario import (
    SCENARIO_DIR,
    DisturbanceParams,
    OperatorParams,
    Scenario,
    SideParams,
    WallParams,
    parse_scenario,
)
from teleop.shared.protocol.delay import ConstantDelay, JitterDelay
from teleop.shared.protocol.loss import BernoulliLoss, GilbertElliottLoss
from teleop.shared.runtime.daemon_cli import StationSettings
from teleop.shared.runtime.transport.settings import TransportConfig
from teleop.tools.soak.thresholds import Thresholds


@dataclass(frozen=True, slots=True)
class Inner:
    gain: float = field_spec(2.0, unit="1/s", gt=0.0, help="a gain")


@dataclass(frozen=True, slots=True)
class Example:
    """Every kind of field the loader knows."""

    rate: float = field_spec(unit="Hz", ge=10.0, le=1e4, help="required, bounded")
    count: int = field_spec(3, ge=0, help="an integer")
    mode: Literal["a", "b"] = field_spec("a", help="choices from the annotation")
    name: str = field_spec("x", choices=("x", "y"), help="choices from the spec")
    on: bool = field_spec(False, help="a flag")
    limit: tuple[float, float] = field_spec((1.0, 1.0), unit="rad/s", gt=0.0, broadcast=True, help="per joint")
    extra: float | None = field_spec(None, help="may be None")
    inner: Inner = field_spec(Inner(), help="a sub-table")
    nested_key: float = field_spec(0.5, key="group.value", ge=0.0, help="lives in [group]")


def error(cls: type, table: Mapping[str, Any], path: str = "ex", **kw: Any) -> str:
    with pytest.raises(ConfigError) as info:
        load(cls, table, path, **kw)
    return str(info.value)


def test_load_fills_defaults_converts_and_nests() -> None:
    ex = load(Example, {"rate": 100, "limit": 3, "inner": {"gain": 4}, "group": {"value": 1}}, "ex")
    assert ex == Example(rate=100.0, limit=(3.0, 3.0), inner=Inner(4.0), nested_key=1.0)
    assert isinstance(ex.rate, float) and isinstance(ex.inner.gain, float)  # an integer given for a float
    over = load(Example, {"count": 7}, "ex", base=ex)  # absent keys keep the base's
    assert over.count == 7 and over.rate == 100.0 and over.inner == Inner(4.0)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({}, "ex.rate: missing field"),
        ({"rate": "fast"}, "ex.rate: expected a number, got str 'fast'"),
        ({"rate": True}, "ex.rate: expected a number, got bool True"),
        ({"rate": math.nan}, "ex.rate: must be finite, got nan"),
        ({"rate": 5}, "ex.rate: must be >= 10.0, got 5.0"),
        ({"rate": 1e5}, "ex.rate: must be <= 10000.0, got 100000.0"),
        ({"rate": 100, "count": 1.5}, "ex.count: expected an integer, got float 1.5"),
        ({"rate": 100, "count": -1}, "ex.count: must be >= 0, got -1"),
        ({"rate": 100, "mode": "c"}, "ex.mode: must be one of a, b; got 'c'"),
        ({"rate": 100, "name": "z"}, "ex.name: must be one of x, y; got 'z'"),
        ({"rate": 100, "on": "yes"}, "ex.on: expected true or false, got 'yes'"),
        ({"rate": 100, "limit": [1.0]}, "ex.limit: expected 2 numbers, got 1"),
        ({"rate": 100, "limit": [1.0, 0.0]}, "ex.limit[1]: must be > 0.0, got 0.0"),
        ({"rate": 100, "limit": "none"}, "ex.limit: expected a number or a list of 2 numbers, got str 'none'"),
        ({"rate": 100, "inner": 3}, "ex.inner: expected a table, got int"),
        ({"rate": 100, "inner": {"gain": 0}}, "ex.inner.gain: must be > 0.0, got 0.0"),
        ({"rate": 100, "inner": {"gian": 1}}, "ex.inner.gian: unknown field (allowed: gain)"),
        ({"rate": 100, "group": {"value": -1}}, "ex.group.value: must be >= 0.0, got -1.0"),
        (
            {"rate": 100, "rat": 1},
            "ex.rat: unknown field (allowed: count, extra, group, inner, limit, mode, name, on, rate)",
        ),
    ],
)
def test_every_refusal_names_the_field_and_the_reason(table: dict[str, Any], message: str) -> None:
    assert error(Example, table) == message


def test_the_messages_the_issue_asks_to_keep() -> None:
    doc = tomllib.loads((SCENARIO_DIR / "paper-law2.toml").read_text())
    doc["gains"]["law2"]["kt"] = 1.0
    assert error(Scenario, doc, "", given={"path": "x"}) == (
        "gains.law2.kt: unknown field (allowed: beta, gamma, k_d, k_s, k_t, lam, s0, theta_threshold)"
    )
    doc = tomllib.loads((SCENARIO_DIR / "paper-law2.toml").read_text())
    doc["operator"]["stiffness"] = "fifty"
    with pytest.raises(ConfigError) as info:
        parse_scenario(doc)
    assert str(info.value) == "operator.stiffness: expected a number, got str 'fifty'"


def test_extra_keys_and_given_fields() -> None:
    assert load(StationSettings, {"coupling": {}, "rate_hz": 500}, "station", extra=("coupling",)).rate_hz == 500.0
    jitter = load(JitterDelay, {"distribution": "normal", "spread": 0.01}, "j", given={"base": ConstantDelay(0.1)})
    assert jitter.base == ConstantDelay(0.1) and jitter.spread == 0.01
    # the chain's state is not a setting
    assert error(GilbertElliottLoss, {"p_good_to_bad": 0.1, "p_bad_to_good": 0.1, "bad": True}, "l").startswith(
        "l.bad: unknown field"
    )


def test_a_class_that_checks_itself_is_checked_once_by_load_and_by_hand() -> None:
    """``__post_init__`` calls check(): hand-built instances are refused as loaded ones are, the
    loader names the full path, and values come out canonical (an int given for a float is a float)."""
    with pytest.raises(ConfigError) as info:
        CouplingParams(link_timeout=5.0)
    assert str(info.value) == "link_timeout: must be <= 1.0, got 5.0"
    assert error(CouplingParams, {"link_timeout": 5.0}, "station.coupling") == (
        "station.coupling.link_timeout: must be <= 1.0, got 5.0"
    )
    assert ConstantDelay(0).seconds == 0.0 and isinstance(ConstantDelay(0).seconds, float)
    assert load(CouplingParams, {"velocity_limit": [3, 4]}, "c").velocity_limit == (3.0, 4.0)
    # a rule between fields, from __post_init__, is named from the table's path too
    assert error(OperatorInputParams, {"stale_after": 2.0}, "station.operator").startswith(
        "station.operator.release_after: must be > stale_after"
    )
    assert error(SafetyParams, {"q_min": 1.0, "q_max": 0.5}, "s").startswith("s.q_max: joint 1")
    with pytest.raises(ConfigError):
        BernoulliLoss(1.5)


def test_check_validates_a_hand_built_instance() -> None:
    check(TransportConfig(), "transport")
    with pytest.raises(ConfigError) as info:
        check(TransportConfig(mode="mesh"), "transport")  # type: ignore[arg-type]
    assert str(info.value) == "transport.mode: must be one of peer, client, router; got 'mesh'"
    with pytest.raises(ConfigError) as info:
        check(TransportConfig(tx_queue_real_time=17), "transport")
    assert info.value.field == "transport.tx_queue_real_time" and "<= 16" in info.value.reason
    check(TransportConfig(lease_ms=None, tx_queue_real_time=None))  # None where the annotation allows it
    assert WorldParams().joint_max_bias == math.inf  # allow_inf
    with pytest.raises(ConfigError, match="finite"):
        WorldParams(collision_error_rate=math.inf)


SETTINGS = [
    CouplingParams,
    SafetyParams,
    OperatorInputParams,
    StationSettings,
    Scenario,
    SideParams,
    OperatorParams,
    DisturbanceParams,
    WallParams,
    WorldParams,
    Thresholds,
    TransportConfig,
    ConstantDelay,
    BernoulliLoss,
    GilbertElliottLoss,
]


@pytest.mark.parametrize("cls", SETTINGS, ids=lambda c: c.__name__)
def test_every_settings_field_has_help(cls: type) -> None:
    """Every setting says what it does."""
    for f in dataclasses.fields(cls):
        if f.metadata.get("config", True) is False:
            continue
        assert "spec" in f.metadata and f.metadata["spec"].help, f"{cls.__name__}.{f.name} has no help"
