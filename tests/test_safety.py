"""The safety layer: each limit, the latch, the back-off, the torque-rate limit, dangerous
settings refused (unit tests; the stations and daemons use it as tested here)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from teleop.remote_station.station import RemoteStation
from teleop.shared.config import ConfigError, load
from teleop.shared.core.coupling import CouplingMode, CouplingParams
from teleop.shared.core.safety import (
    ReflexLatch,
    SafetyParams,
    check_torque_limit,
    max_gravity_torque,
    position_violation,
)
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario, parse_scenario
from teleop.shared.model import kernel
from teleop.shared.model.arm import ARM_PRESETS, THETA_NOMINAL_PRESETS
from teleop.shared.model.laws import HoldLaw
from teleop.shared.protocol.wire import LOCAL, StateMsg
from teleop.shared.runtime.daemon_cli import with_station_config

DT = 0.001


def test_defaults_are_finite_and_documented() -> None:
    p = load(SafetyParams, {}, "station.safety")
    assert p == SafetyParams()
    assert p.q_min == (-math.pi,) and p.q_max == (math.pi,)  # one number: every joint
    sized = p.for_joints(3)
    assert sized.q_min == (-math.pi,) * 3 and sized.q_max == (math.pi,) * 3
    assert all(math.isfinite(x) for x in (p.soft_margin, p.torque_rate, p.coordination_error, p.backoff_s))
    assert p.recovery == "latch"


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"q_min": [0.0, 0.0], "q_max": [0.0, 1.0]}, "station.safety.q_max"),
        ({"soft_margin": 4.0}, "station.safety.soft_margin"),
        ({"recovery": "sometimes"}, "station.safety.recovery"),
        ({"torque_rate": 0.0}, "station.safety.torque_rate"),
        ({"coordination_error": "big"}, "station.safety.coordination_error"),
        ({"coordination_err": 1.0}, "station.safety.coordination_err"),
        ({"backoff_factor": 0.5}, "station.safety.backoff_factor"),
        ({"q_min": [0.0, 0.0, 0.0], "q_max": [1.0, 1.0]}, "station.safety.q_max"),
    ],
)
def test_nonsense_safety_values_are_refused_naming_the_field(table: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        load(SafetyParams, table, "station.safety")
    assert info.value.field == field


def test_limits_of_the_wrong_length_for_the_arm_are_refused_naming_the_field() -> None:
    p = load(SafetyParams, {"q_min": [-1.0, -1.0, -1.0], "q_max": [1.0, 1.0, 1.0]}, "station.safety")
    assert p.for_joints(3) is p
    with pytest.raises(ConfigError, match="q_min: expected 2 numbers"):
        p.for_joints(2)


def test_torque_limit_must_carry_gravity() -> None:
    arm = ARM_PRESETS["paper_remote"]
    g = max_gravity_torque(arm)
    assert 20.0 < g[0] < 40.0 and 2.0 < g[1] < g[0]  # (m1 lc1 + m2 l1) g and m2 lc2 g, roughly
    check_torque_limit((200.0, 200.0), arm, "remote")
    with pytest.raises(ConfigError, match="cannot hold the arm against gravity") as info:
        check_torque_limit((1e-6, 1e-6), arm, "remote")
    assert info.value.field == "remote.torque_limit"


def scenario_doc(**changes: object) -> dict:
    import tomllib

    doc = tomllib.loads((SCENARIO_DIR / "paper-law2.toml").read_text())
    for path, value in changes.items():
        table = doc
        *heads, last = path.split("__")
        for h in heads:
            table = table.setdefault(h, {})
        if value is None:
            table.pop(last, None)
        else:
            table[last] = value
    return doc


def test_scenario_torque_limit_defaults_and_refuses_a_weak_one() -> None:
    sc = parse_scenario(scenario_doc(local__torque_limit=None, remote__torque_limit=None))
    assert sc.local.torque_limit == (200.0, 200.0) and sc.remote.torque_limit == (200.0, 200.0)
    with pytest.raises(ConfigError) as info:
        parse_scenario(scenario_doc(remote__torque_limit=[1e-6, 1e-6]))
    assert info.value.field == "remote.torque_limit"


@pytest.mark.parametrize(
    ("coupling", "field", "why"),
    [
        ({"velocity_limit": "none"}, "station.coupling.velocity_limit", "expected a number"),
        ({"velocity_limit": 1e9}, "station.coupling.velocity_limit[0]", "must be <= 30.0"),
        ({"link_timeout": 100.0}, "station.coupling.link_timeout", "<= 1"),
        ({"link_timeout": 0.0}, "station.coupling.link_timeout", ">= 0.001"),
        ({"startup_tolerance": "none"}, "station.coupling.startup_tolerance", "number"),
    ],
)
def test_dangerous_coupling_settings_are_refused(coupling: dict, field: str, why: str) -> None:
    with pytest.raises(ConfigError) as info:
        load(CouplingParams, coupling, "station.coupling")
    assert info.value.field == field and why in info.value.reason


def applied(p: SafetyParams, q: tuple[float, float], dq: tuple[float, float], *, tau_prev: tuple[float, float] = (0.0, 0.0),
            max_step: float = 1e9) -> tuple[float, ...]:  # fmt: skip
    """The kernel's applied torque (``kernel.coupled``, the stations' torque path) in hold (alpha 0)
    under a zero hold law (no gravity, no damping): the soft zone's push, rate-limited from
    ``tau_prev`` by ``max_step`` (N m), with no saturation in reach."""
    hold = HoldLaw(THETA_NOMINAL_PRESETS["paper_local"], 0.0, 0.0).packed.gains
    safety = kernel.pack_safety(p.q_min, p.q_max, (1e6, 1e6), soft_margin=p.soft_margin,
                                soft_stiffness=p.soft_stiffness, soft_damping=p.soft_damping, max_step=max_step)  # fmt: skip
    x = np.zeros(12)
    x[:4], x[10:] = (*q, *dq), tau_prev
    out = np.zeros(9)
    kernel.coupled(hold, hold, safety, x, 0.0, out)
    return tuple(out[:2].tolist())


def test_position_limits_hard_and_soft() -> None:
    p = SafetyParams(q_min=(-1.0, -2.0), q_max=(1.0, 2.0), soft_margin=0.2, soft_stiffness=100.0, soft_damping=10.0)
    assert position_violation((0.0, 0.0), p) is None and applied(p, (0.0, 0.0), (5.0, 5.0)) == (0.0, 0.0)
    assert position_violation((1.01, 0.0), p) == (0, 1.01, 1.0)
    assert position_violation((0.0, -2.5), p) == (1, -2.5, -2.0)
    tau = applied(p, (0.9, -1.9), (1.0, -1.0))  # 0.1 rad into both soft zones, moving outward
    assert tau[0] == pytest.approx(-100.0 * 0.1 - 10.0 * 1.0) and tau[1] == pytest.approx(100.0 * 0.1 + 10.0 * 1.0)
    back = applied(p, (0.9, 0.0), (-1.0, 0.0))  # moving back inside: spring only, no damping
    assert back == (pytest.approx(-10.0), 0.0)


def test_torque_rate_limit_bounds_every_step() -> None:
    p = SafetyParams(q_min=(-1.0, -2.0), q_max=(1.0, 2.0), soft_margin=0.2, soft_stiffness=100.0, soft_damping=10.0)
    push = applied(p, (0.9, -1.9), (1.0, -1.0))  # (-20, 20) N m
    assert applied(p, (0.9, -1.9), (1.0, -1.0), tau_prev=(-19.5, 19.5), max_step=1.0) == push  # within: as is
    assert applied(p, (0.9, -1.9), (1.0, -1.0), max_step=2.0) == (-2.0, 2.0)


def test_latch_holds_until_explicit_rearm() -> None:
    latch = ReflexLatch(SafetyParams())
    assert latch.trip(1.0, "velocity", own=[0.0, 12.0])
    assert not latch.trip(1.1, "position")  # already latched: not a new trip
    assert latch.latched and not latch.auto_rearm_due(100.0)  # "latch": never by itself
    assert latch.rearm() and not latch.latched and latch.explicit_rearms == 1
    assert latch.stats()["trips"]["velocity"] == 1 and latch.stats()["last_trips"][0]["own"] == [0.0, 12.0]


def test_automatic_recovery_backs_off_and_gives_up() -> None:
    latch = ReflexLatch(SafetyParams(recovery="auto", backoff_s=0.5, backoff_factor=2.0, max_auto_rearms=2))
    latch.trip(0.0, "coordination")
    assert not latch.auto_rearm_due(0.49) and latch.auto_rearm_due(0.5)
    latch.trip(1.0, "coordination")
    assert not latch.auto_rearm_due(1.99) and latch.auto_rearm_due(2.0)  # doubled
    latch.trip(3.0, "coordination")
    assert latch.next_backoff() is None and not latch.auto_rearm_due(1e6)  # two tries spent: latched for good
    assert latch.rearm()


def coupled_remote(coupling: dict | None = None, **safety: object) -> RemoteStation:
    sc = with_station_config(load_scenario("paper-law2"), {"safety": safety, "coupling": coupling or {}})
    station = RemoteStation.from_scenario(sc, epoch=42)
    for k in range(700):
        t = k * DT
        station.step(t, [StateMsg(LOCAL, 5, k + 1, t, t, (1.0, 1.2), (0.0, 0.0))])
    assert station.coupling.mode == CouplingMode.COUPLED
    return station


def test_a_coordination_error_trips_while_coupled_and_the_torque_moves_gently() -> None:
    # the peer's sent velocity is used (zero): a jump of its position is a coordination error only
    station = coupled_remote({"peer_velocity": "sent"}, coordination_error=0.2)
    c = station.coupling
    k0 = 701
    taus = []
    for i in range(50):
        t = (k0 + i) * DT
        q_peer = (
            1.0 + min(0.5, 0.01 * (i + 1)),
            1.2,
        )  # 0.5 rad away in 50 ms (a jump at once is refused as implausible)
        taus.append(station.step(t, [StateMsg(LOCAL, 5, k0 + i, t, t, q_peer, (0.0, 0.0))]).row[7:9])
    assert c.mode == CouplingMode.HOLDING and c.latch.latched
    assert c.stats()["safety"]["trips"]["coordination"] == 1
    step = c.safety.torque_rate * DT
    assert all(abs(b[j] - a[j]) <= step + 1e-9 for a, b in zip(taus, taus[1:], strict=False) for j in range(2))


def test_the_torque_rate_limit_binds() -> None:
    """A slow torque_rate (100 N m/s = 0.1 N m a step) while the law is blended in and pulls the
    arm 0.2-0.3 rad over: every step moves the torque by at most the limit, and it binds."""
    sc = with_station_config(load_scenario("paper-law2"), {"safety": {"torque_rate": 100.0}})
    station = RemoteStation.from_scenario(sc, epoch=42)
    taus = [station.step(k * DT, [StateMsg(LOCAL, 5, k + 1, k * DT, k * DT, (1.0, 1.5), (0.0, 0.0))]).row[7:9]
            for k in range(800)]  # fmt: skip
    steps = [abs(b[j] - a[j]) for a, b in zip(taus, taus[1:], strict=False) for j in range(2)]
    assert max(steps) <= 0.1 + 1e-9
    assert sum(1 for d in steps if d > 0.1 - 1e-9) >= 20  # the limit binds, step after step


def test_a_joint_beyond_its_hard_limit_trips_and_stays_held() -> None:
    station = coupled_remote(q_max=[1.05, math.pi])  # the arm sits at ~1.0 rad: push it past 1.05
    c = station.coupling
    for i in range(400):
        t = (701 + i) * DT
        station.step(t, [StateMsg(LOCAL, 5, 701 + i, t, t, (1.0 + min(0.3, 0.002 * i), 1.2), (0.0, 0.0))])
    assert c.latch.latched and c.stats()["safety"]["trips"]["position"] == 1 and c.mode == CouplingMode.HOLDING
    trip = c.stats()["safety"]["last_trips"][0]
    assert trip["cause"] == "position" and trip["joint"] == 1 and trip["q"] > 1.05


@pytest.mark.multiprocess
def test_station_config_sections_are_applied_or_refused(tmp_path: Path) -> None:
    sc = with_station_config(
        load_scenario("paper-law2"), {"coupling": {"velocity_limit": 1e-4}, "safety": {"recovery": "auto"}}
    )
    station = RemoteStation.from_scenario(sc, epoch=1)
    assert station.coupling.params.velocity_limit == (1e-4, 1e-4) and station.coupling.safety.recovery == "auto"
    cfg = tmp_path / "station.toml"
    cfg.write_text("[station.coupling]\nvelocity_limt = 1.0\n")
    proc = subprocess.run([sys.executable, "-m", "local_station", "--station-config", str(cfg), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and "station.coupling.velocity_limt: unknown field" in proc.stderr, proc.stderr
    cfg.write_text("[station.coupling]\nlink_timeout = 100\n")
    proc = subprocess.run([sys.executable, "-m", "local_station", "--station-config", str(cfg), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and "station.coupling.link_timeout" in proc.stderr and "Traceback" not in proc.stderr
