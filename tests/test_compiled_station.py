"""The daemons' compiled station (one ``kernel.station_step`` a tick) against the Python stations.

A pair of Python stations runs tick by tick through their emulated channels while a compiled twin of
each station takes the very same inbox at the very same times: every trace row, every state sent
and every sample booked as new must be equal, bit for bit (the compiled step and the Python stations
do the same IEEE operations in the same order). The drive reaches what the simulator's schedules
never do: missed ticks (the catch-up, reflexes and watchdog included), a peer that vanishes and comes
back, a peer restart (a new epoch), replays of old states, duplicates, states of the wrong side or
size, an explicit re-arm, and the pymunk world stepped between the compiled halves.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation, compiled_station
from teleop.shared.core.compiled_station import CompiledStation
from teleop.shared.core.scenario import Scenario
from teleop.shared.protocol.wire import StateMsg, make_state
from test_kernel_engine import ROUGH, scenario

EPOCH_L, EPOCH_R, EPOCH_R2 = 11, 22, 33


def _junk(rng: random.Random, seen: list[StateMsg], n: int) -> list[StateMsg]:
    """What an attacker or a broken network adds: a replay of an older state, a duplicate, a state of
    the wrong side or of the wrong size."""
    out: list[StateMsg] = []
    roll = rng.random()
    if seen and roll < 0.03:
        out.append(seen[rng.randrange(len(seen))])  # a replay (or a duplicate) of an earlier state
    elif seen and roll < 0.04:
        m = seen[-1]
        out.append(make_state(1 - m.side, m.epoch, m.seq, m.t_sample, m.t_release, m.q, m.dq, m.mode, m.hold))
    elif seen and roll < 0.05:
        m = seen[-1]
        out.append(make_state(m.side, m.epoch, m.seq + 1, m.t_sample, m.t_release, m.q + (0.0,), m.dq + (0.0,)))
    return out


def drive(sc: Scenario, ticks: int, *, seed: int = 7, miss: float = 0.0, restart_at: int | None = None,
          dead: tuple[int, int] | None = None, rearm_at: tuple[int, ...] = (),
          missing: tuple[str, ...] = ("local",)) -> dict[str, Any]:  # fmt: skip
    """Run the Python pair and the compiled twins side by side for ``ticks`` ticks; assert at each tick
    that each twin did what its Python station did. ``miss``: the chance that a station of ``missing``
    misses a tick (its next tick runs the catch-up); ``restart_at``: the tick where the remote Python station
    is replaced by a fresh one of a new epoch (and its twin too); ``dead``: ticks during which the local
    station is told the peer's liveliness token vanished; ``rearm_at``: ticks with an explicit re-arm."""
    rng = random.Random(seed)
    dt = sc.dt
    py = {
        "local": LocalStation.from_scenario(sc, epoch=EPOCH_L),
        "remote": RemoteStation.from_scenario(sc, epoch=EPOCH_R),
    }
    cs = {
        "local": compiled_station(sc, "local", epoch=EPOCH_L),
        "remote": compiled_station(sc, "remote", epoch=EPOCH_R),
    }
    inbox: dict[str, list[StateMsg]] = {"local": [], "remote": []}
    seen: dict[str, list[StateMsg]] = {"local": [], "remote": []}
    modes: dict[str, set[int]] = {"local": set(), "remote": set()}
    booked = {"local": 0, "remote": 0}
    for k in range(ticks):
        t = k * dt
        if restart_at is not None and k == restart_at:
            py["remote"] = RemoteStation.from_scenario(sc, epoch=EPOCH_R2)
            cs["remote"] = compiled_station(sc, "remote", epoch=EPOCH_R2)
        for side, peer in (("local", "remote"), ("remote", "local")):
            if side in missing and k > 0 and rng.random() < miss:
                continue  # a missed tick: what arrived waits for the next one
            box = inbox[side] + _junk(rng, seen[side], sc.dof)
            inbox[side] = []
            alive = not (side == "local" and dead is not None and dead[0] <= k < dead[1])
            kw = {"peer_alive": alive, "rearm": k in rearm_at}
            a = py[side].step(t, box, **kw)
            b = cs[side].step(t, box, **kw)
            assert np.array_equal(b.row, a.row, equal_nan=True), (
                f"{side} row at t = {t:.3f} s: {np.subtract(b.row, a.row)}"
            )
            assert b.outbox == a.outbox and b.configured_delays == a.configured_delays, f"{side} outbox at t = {t:.3f}"
            assert b.accepted == a.accepted, f"{side} accepted at t = {t:.3f}"
            assert cs[side].mode == py[side].coupling.mode
            booked[side] += len(a.accepted)
            modes[side].add(int(cs[side].mode))
            inbox[peer] += list(a.outbox)
            seen[peer] += list(a.outbox)
    for side in ("local", "remote"):
        link_py = py[side].coupling.link.stats()
        link_c = cs[side].link_stats()
        for key in ("received", "lost", "duplicates", "reordered", "too_old", "suspicious", "new_sessions", "sessions"):
            assert link_c[key] == link_py[key], (side, key, link_c[key], link_py[key])
        c_py, c_c = py[side].coupling.stats(), cs[side].stats()
        for key in ("holds", "hold_reasons", "last_hold_reason", "faults", "velocity_trips", "stalls", "peer_deaths",
                    "implausible", "peer_mode", "peer_hold_reason"):  # fmt: skip
            assert c_c[key] == c_py[key], (side, key, c_c[key], c_py[key])
        assert c_c["safety"]["trips"] == c_py["safety"]["trips"]
        assert c_c["safety"]["explicit_rearms"] == c_py["safety"]["explicit_rearms"]
    return {"modes": modes, "booked": booked, "py": py, "cs": cs}


@pytest.mark.parametrize("name", ["paper-law1", "paper-law2", "paper-pdd", "paper-3dof-law2"])
def test_the_shipped_scenarios_step_as_the_python_stations(name: str) -> None:
    physics = "model" if name == "paper-pdd" else "fast-wall"
    out = drive(scenario(name, physics), 1500)
    assert 2 in out["modes"]["local"] and 2 in out["modes"]["remote"]  # they coupled


def test_the_pymunk_world_steps_between_the_compiled_halves() -> None:
    """The remote's world between the halves, its missed ticks run by the caller (PHASE_CATCH_UP), a
    re-arm before them."""
    sc = scenario("paper-law2", "pymunk", station={"coupling": {"link_timeout": 0.02}})
    out = drive(sc, 1500, miss=0.05, missing=("local", "remote"), rearm_at=(900,))
    assert 2 in out["modes"]["remote"]


@pytest.mark.parametrize("station", [
    {"coupling": {"derivative_tau": 0.01, "derivative_time": "receiver"},
     "safety": {"recovery": "auto", "backoff_s": 0.2, "coordination_error": 0.2}},
    {"coupling": {"peer_velocity": "sent", "start": "history", "velocity_limit": 0.6, "rearm_after": 0.02},
     "safety": {"recovery": "auto", "backoff_s": 0.1, "backoff_factor": 1.5, "max_auto_rearms": 5}},
    {"coupling": {"link_timeout": 0.02, "ramp_time": 0.0}},
], ids=["lowpass-receiver-coordination", "sent-history-velocity", "short-timeout-no-ramp"])  # fmt: skip
def test_rough_channels_missed_ticks_and_reflexes(station: dict[str, Any]) -> None:
    out = drive(scenario("paper-law2", "fast-wall", **ROUGH, station=station), 2500, miss=0.05, rearm_at=(1200,))
    assert 3 in out["modes"]["local"] | out["modes"]["remote"]  # the drive reached a hold


def test_a_dead_peer_a_restart_and_long_gaps() -> None:
    """The peer's token vanishes for 0.2 s, then the peer restarts with a new epoch; the local station
    misses a tenth of its ticks, some in runs long enough to pass link_timeout."""
    sc = scenario("paper-law2", "fast-wall", **ROUGH)
    out = drive(sc, 3000, miss=0.1, dead=(800, 1000), restart_at=1800, seed=3)
    stats = out["cs"]["local"].stats()
    assert stats["peer_deaths"] == 1 and stats["hold_reasons"]["peer_dead"] >= 1
    assert stats["link"]["new_sessions"] == 1 and stats["hold_reasons"]["new_session"] == 1
    assert out["cs"]["local"].peer_epoch == EPOCH_R2


def test_a_burst_of_missed_ticks_beyond_the_link_timeout_holds_before_the_catch_up() -> None:
    """60 ticks missed (link_timeout 0.05 s here): the gap is booked as the station's stall and holds
    the coupling before the missed ticks run, as the Python reference does."""
    sc = scenario("paper-law2", "fast-wall", station={"coupling": {"link_timeout": 0.05}})
    dt = sc.dt
    local, remote = CompiledStation(sc, "local", epoch=1), CompiledStation(sc, "remote", epoch=2)
    to_local: list[StateMsg] = []
    to_remote: list[StateMsg] = []
    for k in range(1500):
        r = remote.step(k * dt, to_remote)
        to_remote = []
        if 1000 <= k < 1060:
            to_local += r.outbox
            continue  # the local station's tick thread stalled for 60 ms
        out = local.step(k * dt, to_local)
        to_local = list(r.outbox)
        to_remote += out.outbox
        if k == 999:
            assert local.mode.label == "coupled"
            holds_before = local.holds
    assert local.stats()["hold_reasons"]["stall"] == 1 and local.stats()["stalls"] == 1 and local.holds > holds_before


def test_a_burst_beyond_the_inbox_array_is_booked_whole_and_a_stall_is_a_stall() -> None:
    """80 ms without a tick on a local station (link_timeout 50 ms): the ~80 states that arrived are all
    offered to the link, none counted as lost, as the Python reference books them; the gap is booked
    as the station's own stall, not as the link's timeout."""
    sc = scenario("paper-law2", "fast-wall")
    dt = sc.dt
    py = {"local": LocalStation.from_scenario(sc, epoch=1), "remote": RemoteStation.from_scenario(sc, epoch=2)}
    cs = {"local": compiled_station(sc, "local", epoch=1), "remote": compiled_station(sc, "remote", epoch=2)}
    to_local: list[StateMsg] = []
    to_remote: list[StateMsg] = []
    for k in range(1600):
        r_py = py["remote"].step(k * dt, to_remote)
        r_cs = cs["remote"].step(k * dt, to_remote)
        assert r_cs.outbox == r_py.outbox
        to_remote = []
        to_local += r_py.outbox
        if 1200 <= k < 1280:
            continue  # the local's tick thread stalled for 80 ms
        a, b = py["local"].step(k * dt, to_local), cs["local"].step(k * dt, to_local)
        assert np.array_equal(a.row, b.row, equal_nan=True) and a.accepted == b.accepted, k
        if k == 1280:
            assert len(to_local) > 64  # beyond the inbox array's first size
        to_local = []
        to_remote += a.outbox
    link_py, link_cs = py["local"].coupling.link.stats(), cs["local"].link_stats()
    assert link_cs["lost"] == link_py["lost"] == 0 and link_cs["received"] == link_py["received"]
    stats = cs["local"].stats()
    assert stats["stalls"] == py["local"].coupling.stalls == 1 and stats["hold_reasons"]["stall"] == 1
    assert stats["hold_reasons"]["timeout"] == 0
