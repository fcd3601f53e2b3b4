"""The coupling state machine and the stations' limits, sans-I/O (no clock, no network).

Watchdog and safe hold, re-arm and ramp, the start-up tolerance, the velocity limit, the
liveliness input, a stalled station, non-finite values, and link hygiene at the station
level: stale epochs, replays, duplicates and reordered samples are never used.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teleop.remote_station.station import RemoteStation
from teleop.shared.config import ConfigError, load
from teleop.shared.core.coupling import HOLD_CODES, HOLD_NAMES, CouplingMode, CouplingParams, PeerCoupling
from teleop.shared.core.scenario import load_scenario
from teleop.shared.model.laws import HoldLaw
from teleop.shared.protocol.channel import DelayLine
from teleop.shared.protocol.delay import ConstantDelay
from teleop.shared.protocol.wire import LOCAL, REMOTE, StateMsg, encode_state

DT = 0.001


def coupling(**params: object) -> PeerCoupling:
    return PeerCoupling("remote", CouplingParams(**params), DelayLine(ConstantDelay(0.0), seed=0), epoch=9, dt=DT)  # type: ignore[arg-type]


def msg(seq: int, t: float, q: tuple[float, float] = (1.0, 1.0), *, epoch: int = 5, side: int = LOCAL) -> StateMsg:
    return StateMsg(side, epoch, seq, t, t, q, (0.0, 0.0))


def run(
    c: PeerCoupling,
    t0: float,
    t1: float,
    *,
    feed: bool = True,
    seq0: int = 0,
    epoch: int = 5,
    q: tuple[float, float] | None = None,
    dq: tuple[float, float] | None = None,
    peer_alive: bool = True,
) -> tuple[float, list[tuple[float, int, float]]]:
    """Tick from t0 to t1 (excluded), one fresh peer sample a tick when ``feed``."""
    log = []
    k = 0
    t = t0
    while t < t1 - 1e-12:
        if feed:
            c.receive(t, [msg(seq0 + k + 1, t, epoch=epoch)])
        alpha = c.update(t, q, dq, peer_alive=peer_alive)
        log.append((t, c.mode, alpha))
        k += 1
        t = t0 + k * DT
    return t, log


def first(log: list[tuple[float, int, float]], mode: int) -> float:
    return next(t for t, m, _ in log if m == mode)


# -- watchdog, re-arm, ramp -----------------------------------------------------------------


def test_waits_then_rearms_then_ramps_smoothly() -> None:
    c = coupling(rearm_after=0.05, ramp_time=0.3)
    assert c.update(0.0) == 0.0 and c.mode == CouplingMode.WAITING  # nothing received yet
    _, log = run(c, 0.0, 0.5)
    t_ramp, t_coupled = first(log, CouplingMode.RAMPING), first(log, CouplingMode.COUPLED)
    assert t_ramp == pytest.approx(0.05, abs=1.5 * DT)
    assert t_coupled - t_ramp == pytest.approx(0.3, abs=1.5 * DT)
    alphas = [a for _, m, a in log if m == CouplingMode.RAMPING]
    assert alphas == sorted(alphas) and alphas[0] == 0.0 and alphas[-1] <= 1.0
    assert max(b - a for a, b in zip(alphas, alphas[1:], strict=False)) < 1.6 * DT / 0.3  # smoothstep slope <= 1.5


def test_watchdog_holds_within_link_timeout_and_needs_rearm_after() -> None:
    c = coupling(link_timeout=0.05, rearm_after=0.05, ramp_time=0.1)
    t, _ = run(c, 0.0, 0.5)
    assert c.mode == CouplingMode.COUPLED
    last_rx = t - DT
    t, log = run(c, t, t + 0.2, feed=False)  # the peer goes silent
    t_hold = first(log, CouplingMode.HOLDING)
    assert 0.05 <= t_hold - last_rx <= 0.05 + 2 * DT
    assert all(a == 0.0 for tt, _, a in log if tt >= t_hold)
    assert c.holds == 1 and c.hold_reasons["timeout"] == 1 and c.last_hold_reason == "timeout"
    t_back = t
    _, log = run(c, t, t + 0.5, seq0=1000)  # samples again: hold for rearm_after, then ramp
    assert first(log, CouplingMode.RAMPING) - t_back == pytest.approx(0.05, abs=1.5 * DT)
    assert c.mode == CouplingMode.COUPLED


def test_new_session_holds_and_rearms() -> None:
    c = coupling()
    t, _ = run(c, 0.0, 0.5)
    assert c.mode == CouplingMode.COUPLED
    _, log = run(c, t, t + 0.5, epoch=77)  # the peer restarted: a new epoch
    assert log[0][1] == CouplingMode.HOLDING and c.hold_reasons["new_session"] == 1
    assert c.link.new_sessions == 1 and c.mode == CouplingMode.COUPLED


def test_peer_liveliness_lost_holds_at_once() -> None:
    c = coupling()
    t, _ = run(c, 0.0, 0.5)
    _, log = run(c, t, t + 0.1, peer_alive=False)  # samples still arrive (in flight), the token is gone
    assert log[0][1] == CouplingMode.HOLDING and all(m == CouplingMode.HOLDING for _, m, _ in log)
    assert c.peer_deaths == 1 and c.hold_reasons["peer_dead"] == 1
    run(c, t + 0.1, t + 0.6, seq0=600)
    assert c.mode == CouplingMode.COUPLED and c.peer_deaths == 1


def test_a_stalled_station_holds_and_rearms() -> None:
    c = coupling(link_timeout=0.05)
    t, _ = run(c, 0.0, 0.5)
    t += 3.0  # this process was frozen for 3 s; its inbox now holds a backlog
    c.receive(t, [msg(5000 + i, t - 3.0 + i * DT) for i in range(100)])
    assert c.update(t) == 0.0 and c.mode == CouplingMode.HOLDING
    assert c.stalls == 1 and c.hold_reasons["stall"] == 1


def test_velocity_limit_trips_latches_and_rearms_only_when_told() -> None:
    c = coupling(velocity_limit=(2.0, 3.0), rearm_after=0.05, ramp_time=0.1)
    t, _ = run(c, 0.0, 0.3, dq=(0.5, 0.5))
    assert c.mode == CouplingMode.COUPLED
    t, log = run(c, t, t + 0.1, seq0=300, dq=(0.5, 3.5))  # joint 2 too fast
    assert log[0][1] == CouplingMode.HOLDING and c.velocity_trips == 1 and c.hold_reasons["velocity"] == 1
    t, log = run(c, t, t + 1.0, seq0=400, dq=(0.5, 0.5))  # slow again: still held (latched)
    assert all(m == CouplingMode.HOLDING for _, m, _ in log) and c.latch.latched
    trip = c.stats()["safety"]["last_trips"][-1]
    assert trip["cause"] == "velocity" and trip["own"] == [0.5, 3.5] and trip["limit"] == [2.0, 3.0]
    assert c.rearm() and not c.latch.latched
    t_rearm = t
    _, log = run(c, t, t + 0.3, seq0=1400, dq=(0.5, 0.5))
    assert first(log, CouplingMode.RAMPING) - t_rearm == pytest.approx(0.05, abs=1.5 * DT)
    assert c.velocity_trips == 1 and c.latch.explicit_rearms == 1  # one trip per excursion


def test_velocity_limit_also_applies_to_the_peer_velocity() -> None:
    c = coupling(velocity_limit=(2.0, 2.0), peer_velocity="sent")
    t, _ = run(c, 0.0, 0.5)
    c.receive(t, [StateMsg(LOCAL, 5, 501, t, t, (1.0, 1.0), (9.0, 0.0))])
    assert c.update(t, (1.0, 1.0), (0.0, 0.0)) == 0.0 and c.hold_reasons["velocity"] == 1


def test_startup_tolerance_stretches_the_ramp() -> None:
    def ramp_duration(q: tuple[float, float], **kw: object) -> float:
        c = coupling(ramp_time=0.2, **kw)
        _, log = run(c, 0.0, 5.0, q=q)  # the peer sits at (1, 1)
        return first(log, CouplingMode.COUPLED) - first(log, CouplingMode.RAMPING)

    assert ramp_duration((1.3, 1.0)) == pytest.approx(0.2, abs=2 * DT)  # default 0.35 rad: |e| = 0.3 within
    assert ramp_duration((1.7, 1.0)) == pytest.approx(0.2 * 0.7 / 0.35, abs=2 * DT)  # default, |e| = 2 tol
    assert ramp_duration((1.05, 1.0), startup_tolerance=0.1) == pytest.approx(0.2, abs=2 * DT)  # within
    assert ramp_duration((1.5, 1.0), startup_tolerance=0.1) == pytest.approx(0.2 * 5, abs=2 * DT)  # |e| = 5 tol
    assert ramp_duration((3.0, 1.0), startup_tolerance=0.1, max_ramp_stretch=4.0) == pytest.approx(0.8, abs=2 * DT)


def test_fault_holds_latched_and_counts() -> None:
    c = coupling()
    t, _ = run(c, 0.0, 0.5)
    c.fault()
    assert c.mode == CouplingMode.HOLDING and c.faults == 1 and c.hold_reasons["fault"] == 1
    _, log = run(c, t, t + 0.5, seq0=1000)
    assert all(m == CouplingMode.HOLDING for _, m, _ in log) and c.stats()["safety"]["trips"]["fault"] == 1
    stats = c.stats()
    for key in ("mode", "holds", "hold_reasons", "faults", "velocity_trips", "stalls", "peer_deaths"):
        assert key in stats


def test_params_from_config() -> None:
    p = load(CouplingParams, {"velocity_limit": [3.0, 4.0], "startup_tolerance": 0.2}, "station.coupling")
    assert p.velocity_limit == (3.0, 4.0) and p.startup_tolerance == 0.2
    assert load(CouplingParams, {"velocity_limit": 5}, "c").velocity_limit == (5.0,)  # one for every joint
    assert load(CouplingParams, {}, "c").velocity_limit == (10.0,)
    assert load(CouplingParams, {}, "c").for_joints(3).velocity_limit == (10.0, 10.0, 10.0)
    assert p.for_joints(2) is p
    with pytest.raises(ConfigError, match="velocity_limit: expected 3 numbers"):
        p.for_joints(3)
    assert load(CouplingParams, {}, "c").startup_tolerance == 0.35
    for bad in ({"velocity_limit": [0.0, 1.0]}, {"velocity_limit": []}, {"startup_tolerance": -1.0},
                {"max_ramp_stretch": 0.5}, {"velocity_limt": 1.0}, {"velocity_limit": "none"},
                {"velocity_limit": 1e9}, {"link_timeout": 100.0}, {"link_timeout": 0.0},
                {"startup_tolerance": "none"}):  # fmt: skip
        with pytest.raises(ConfigError):
            load(CouplingParams, bad, "station.coupling")


def test_history_start_couples_from_zero_on_the_peers_initial_state() -> None:
    """Theorem 2's initial history: full weight from t = 0 on the peer's q0, then the real samples."""
    q0, dq0 = (1.1, 0.9), (0.0, 0.0)
    c = PeerCoupling("remote", CouplingParams(start="history"), DelayLine(ConstantDelay(0.0), seed=0), epoch=9, dt=DT,
                     history=(q0, dq0))  # fmt: skip
    assert c.mode == CouplingMode.COUPLED and c.alpha == 1.0 and c.peer_q == q0
    _, log = run(c, 0.0, 0.5, feed=False)  # no sample yet (a 0.5 s delay): coupled on the history
    assert all(m == CouplingMode.COUPLED and a == 1.0 for _, m, a in log) and c.peer_q == q0 and c.holds == 0
    _, log = run(c, 0.5, 0.6, seq0=0)  # the first real samples: stays coupled, uses them
    assert all(m == CouplingMode.COUPLED for _, m, _ in log) and c.peer_q == (1.0, 1.0) and c.holds == 0
    # the default waits for a sample and ramps, and the history is ignored without start = "history"
    d = PeerCoupling(
        "remote", CouplingParams(), DelayLine(ConstantDelay(0.0), seed=0), epoch=9, dt=DT, history=(q0, dq0)
    )
    assert d.mode == CouplingMode.WAITING and d.update(0.0) == 0.0


def test_history_start_holds_when_no_sample_comes_by_the_horizon() -> None:
    c = PeerCoupling("remote", CouplingParams(start="history", history_horizon=0.2), DelayLine(ConstantDelay(0.0), seed=0),
                     epoch=9, dt=DT, history=((1.0, 1.0), (0.0, 0.0)))  # fmt: skip
    _, log = run(c, 0.0, 0.3, feed=False)
    assert first(log, CouplingMode.HOLDING) == pytest.approx(0.201) and c.hold_reasons["timeout"] == 1
    c2 = PeerCoupling("remote", CouplingParams(start="history"), DelayLine(ConstantDelay(0.0), seed=0), epoch=9, dt=DT,
                      history=((1.0, 1.0), (0.0, 0.0)))  # fmt: skip
    assert (
        c2.update(0.0, (0.0, 0.0), (50.0, 0.0)) == 0.0 and c2.mode == CouplingMode.HOLDING
    )  # the velocity limit still applies


def test_receiver_time_derivative_keeps_one_minus_the_delay_rate() -> None:
    """q_peer = v t_s through a delay growing at T' = 0.2: d/dt q(t - T(t)) = v (1 - T') = 0.8 v."""
    v = 0.5
    sender, receiver = (PeerCoupling("local", CouplingParams(derivative_time=mode), DelayLine(ConstantDelay(0.0), seed=0),
                                     epoch=9, dt=DT) for mode in ("sender", "receiver"))  # fmt: skip
    for k in range(400):
        t_s = k * 0.8 * DT  # arrivals every tick carry samples 0.8 ms apart: dt_s/dt = 1 - T' = 0.8
        t = k * DT
        m = StateMsg(REMOTE, 5, k + 1, t_s, t_s, (v * t_s, 0.0), (0.0, 0.0))
        sender.receive(t, [m])
        receiver.receive(t, [m])
    assert sender.peer_dq[0] == pytest.approx(v)  # d/dt_s
    assert receiver.peer_dq[0] == pytest.approx(0.8 * v)  # d/dt = d/dt_s * (1 - T')
    assert load(CouplingParams, {"derivative_time": "receiver", "start": "history"}, "c").start == "history"
    with pytest.raises(ConfigError, match="start"):
        load(CouplingParams, {"start": "now"}, "station.coupling")
    with pytest.raises(ConfigError, match="derivative_time"):
        load(CouplingParams, {"derivative_time": "peer"}, "station.coupling")


# -- the station: limits, non-finite values, link hygiene ------------------------------------


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper-law2")


def remote_station(scenario) -> RemoteStation:  # noqa: ANN001
    return RemoteStation.from_scenario(scenario, epoch=42)


def couple(station: RemoteStation, steps: int = 600, *, epoch: int = 5) -> int:
    """Feed a smooth genuine stream until coupled; returns the next seq."""
    for k in range(steps):
        t = k * DT
        station.step(t, [msg(k + 1, t, (1.0 + 0.1 * math.sin(t), 1.2), epoch=epoch)])
    assert station.coupling.mode == CouplingMode.COUPLED
    return steps + 1


def test_station_never_uses_stale_replayed_duplicate_or_reordered_samples(scenario) -> None:  # noqa: ANN001
    st_ = remote_station(scenario)
    c = st_.coupling
    seq = couple(st_)
    t = (seq - 1) * DT
    genuine = [msg(seq + i, t + i * DT, (1.0 + 0.001 * i, 1.2), epoch=5) for i in range(10)]
    st_.step(t, [genuine[0], genuine[1], genuine[3], genuine[4]])  # 2 is late
    assert c.peer_q == genuine[4].q
    used = c.peer_q
    hostile = [
        encode_state(genuine[4]),  # replay of the newest (bytes): duplicate
        encode_state(genuine[1]),  # replay of an older one: duplicate
        genuine[0],  # duplicate, decoded
        genuine[2],  # never seen but older than the newest: reordered, not used
    ]
    st_.step(t + DT, hostile)
    assert c.peer_q == used and c.mode == CouplingMode.COUPLED
    assert c.link.duplicates == 3 and c.link.reordered == 1
    # reordered arrival: 9 before 6..8; 6..8 arrive late and are not used
    st_.step(t + 2 * DT, [genuine[9], genuine[6], genuine[7], genuine[8]])
    assert c.peer_q == genuine[9].q and c.link.reordered == 4
    # the peer restarts (epoch 6): a new session, hold, re-arm
    st_.step(t + 3 * DT, [msg(1, t + 3 * DT, (1.1, 1.1), epoch=6)])
    assert c.mode == CouplingMode.HOLDING and c.link.new_sessions == 1 and c.peer_q == (1.1, 1.1)
    # the old incarnation's messages still in flight: stale, never used, even with higher seqs
    st_.step(t + 4 * DT, [msg(seq + 500, t + 4 * DT, (7.0, 7.0), epoch=5)])
    assert c.peer_q == (1.1, 1.1) and c.link.stale_epoch == 1 and c.link.new_sessions == 1
    # garbage and a state of the wrong side are rejected and counted
    own = StateMsg(REMOTE, 6, 2, t, t, (3.0, 3.0), (0.0, 0.0))
    st_.step(t + 5 * DT, [b"\x00" * 76, encode_state(own)[:-1], encode_state(own)])
    assert c.link.rejected == 3 and c.peer_q == (1.1, 1.1)


def test_tick_record_names_only_the_samples_accepted_as_new(scenario) -> None:  # noqa: ANN001
    """The record's ``accepted`` lists (inbox index, t_release) of new samples only: a replay,
    a duplicate, a late one, garbage are counted by the link and never listed (never timed)."""
    st_ = remote_station(scenario)
    seq = couple(st_)
    t = (seq - 1) * DT
    new = [msg(seq + i, t, (1.0, 1.2)) for i in range(3)]
    inbox = [encode_state(new[0]), b"garbage", encode_state(new[0]), new[2], new[1]]
    tick = st_.step(t, inbox)
    assert tick.accepted == ((0, new[0].t_release), (3, new[2].t_release))
    assert st_.coupling.link.duplicates == 1 and st_.coupling.link.reordered == 1
    assert st_.coupling.link.rejected == 1
    replayed = st_.step(t + DT, [encode_state(new[2]), encode_state(new[0])])
    assert replayed.accepted == ()
    assert isinstance(tick.outbox, tuple) and len(tick.configured_delays) == len(tick.outbox)


def test_station_peer_fast_motion_trips_the_velocity_limit(scenario) -> None:  # noqa: ANN001
    """A plausible but fast peer (0.03 rad a tick: 30 rad/s) is taken and trips the limit."""
    st_ = remote_station(scenario)
    c = st_.coupling
    seq = couple(st_)
    t = (seq - 1) * DT
    q0 = c.peer_q
    tick = None
    for i in range(3):
        tick = st_.step(t + i * DT, [msg(seq + i, t + i * DT, (q0[0] + 0.03 * (i + 1), q0[1]))])
    assert abs(c.peer_dq[0]) > 10.0 and c.implausible == 0
    assert c.mode == CouplingMode.HOLDING and c.hold_reasons["velocity"] == 1
    assert tick is not None and all(math.isfinite(x) and abs(x) <= 200.0 for x in tick.row[7:9])


@pytest.mark.parametrize("jump", [1.0, 0.5])
def test_station_refuses_a_peer_position_jump_and_holds_if_it_persists(scenario, jump: float) -> None:  # noqa: ANN001
    """A jump in 1 ms (an authentic but wild sample) is refused and counted, and so is the rest
    of that stream while the law runs: the watchdog holds after link_timeout; in hold the
    samples are taken again (no velocity estimate across the gap: no velocity trip) and the
    coupling re-arms over rearm_after and the ramp (no lock-out), unless the safety layer's
    coordination reflex finds the arms too far apart for that."""
    st_ = remote_station(scenario)
    c = st_.coupling
    seq = couple(st_)
    t = (seq - 1) * DT
    before = c.peer_q
    wild = (before[0] + jump, before[1])
    for i in range(45):  # 45 ms of the wild position, even ones a fast arm could reach by then
        st_.step(t + i * DT, [msg(seq + i, t + i * DT, wild)])
    assert c.peer_q == before and c.implausible == 45 and c.mode == CouplingMode.COUPLED
    assert c.last_implausible is not None and c.last_implausible["jump_rad"][0] > jump - 0.01
    k = 45
    while c.mode != CouplingMode.HOLDING:
        st_.step(t + k * DT, [msg(seq + k, t + k * DT, wild)])
        k += 1
    assert c.hold_reasons["timeout"] == 1 and 49 <= k <= 53
    assert c.peer_q == before  # never used while the law ran
    while c.mode not in (CouplingMode.RAMPING, CouplingMode.COUPLED) and k < 1000:
        st_.step(t + k * DT, [msg(seq + k, t + k * DT, wild)])
        k += 1
    assert c.peer_q == wild and c.hold_reasons["velocity"] == 0, c.stats()["safety"]
    assert c.mode in (CouplingMode.RAMPING, CouplingMode.COUPLED) and k < 150, (k, c.blocking, c.stats()["safety"])


def test_sent_states_carry_the_mode_and_hold_code_and_the_peer_s_are_kept() -> None:
    c = coupling()
    t, _ = run(c, 0.0, 0.5)
    assert c.mode == CouplingMode.COUPLED
    c.receive(
        t,
        [StateMsg(LOCAL, 5, 501, t, t, (1.0, 1.0), (0.0, 0.0), mode=CouplingMode.HOLDING, hold=HOLD_CODES["velocity"])],
    )
    assert c.peer_mode == CouplingMode.HOLDING and c.peer_hold_code == HOLD_CODES["velocity"]
    assert c.stats()["peer_mode"] == "holding" and c.stats()["peer_hold_reason"] == "velocity"
    out, _ = c.send(t, (1.0, 1.0), (0.0, 0.0))
    assert out[-1].mode == CouplingMode.COUPLED and out[-1].hold == 0
    c.fault()  # a latching reflex: the station holds and says why, as when sampled
    out, _ = c.send(t + DT, (1.0, 1.0), (0.0, 0.0))
    assert (
        out[-1].mode == CouplingMode.HOLDING and out[-1].hold == c.hold_code and HOLD_NAMES[out[-1].hold] == c.blocking
    )
    assert HOLD_NAMES[0] == "" and sorted(HOLD_CODES.values()) == list(range(len(HOLD_CODES)))


@pytest.mark.parametrize("bad", ["e", "de", "w0"])
def test_non_finite_law_input_is_a_fault_and_the_hold_is_used(scenario, bad: str) -> None:  # noqa: ANN001
    st_ = remote_station(scenario)
    c = st_.coupling
    couple(st_)
    q, dq = st_.plant.q, st_.plant.dq
    w0 = (math.nan, 0.0) if bad == "w0" else (0.0, 0.0)
    if bad == "e":
        c.peer_q = (math.inf, 1.0)
    elif bad == "de":
        c.peer_dq = (0.0, -math.inf)
    tau, out, e, alpha = st_.applied_torque(q, dq, 1.0, w0)
    hold = HoldLaw(st_.side.theta0, c.params.hold_damping, st_.side.arm.gravity).torque(q, dq)
    assert tau == pytest.approx(hold, rel=1e-14) and alpha == 0.0 and e == (0.0, 0.0) and out.s == dq
    assert c.faults == 1 and c.mode == CouplingMode.HOLDING and c.hold_reasons["fault"] == 1


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)), min_size=5, max_size=60))
def test_station_torque_always_within_limits(peer_qs: list[tuple[float, float]]) -> None:
    sc = load_scenario("paper-law2")
    station = RemoteStation.from_scenario(sc, epoch=42)
    limit = sc.remote.torque_limit
    assert limit is not None
    k = 0
    for q in peer_qs:
        for _ in range(10):
            k += 1
            tau = station.step(k * DT, [msg(k, k * DT, q)]).row[7:9]
            assert abs(tau[0]) <= limit[0] and abs(tau[1]) <= limit[1]


def test_after_missed_ticks_the_sampled_state_is_the_state_at_t(scenario) -> None:  # noqa: ANN001
    """A late tick first brings the arm to time t: sent positions stay consistent with their
    times (no spurious speed for the peer's velocity estimate, no velocity trip)."""
    from teleop.local_station.station import LocalStation

    station = LocalStation.from_scenario(scenario, epoch=3)
    rows, sent = [], []
    ticks = [*range(0, 10_400), *range(10_410, 10_500)]  # 10 missed ticks at t = 10.4 s (operator active)
    for k in ticks:
        tick = station.step(k * DT, [])
        rows.append(tick.row)
        sent.extend(tick.outbox)
    t = [r[0] for r in rows]
    q = [r[1] for r in rows]
    dq = [r[3] for r in rows]
    i = t.index(10.41)
    speed_across_gap = (q[i] - q[i - 1]) / (t[i] - t[i - 1])
    assert speed_across_gap == pytest.approx(dq[i - 1], rel=0.2, abs=0.01)
    speed_after = (q[i + 1] - q[i]) / DT
    assert speed_after == pytest.approx(dq[i], rel=0.2, abs=0.01)
    assert abs(dq[i]) > 0.05  # the master is moving


def test_a_starved_station_stays_stable(scenario) -> None:  # noqa: ANN001
    """Ticks only every 30 ms (a starved process) while coupled: the missed steps run the law
    at their own times (the arm's servo loop kept running), so the stiff law stays stable and
    the velocity limit never trips; only the network side (the peer sample) is late."""
    station = remote_station(scenario)
    c = station.coupling
    k = couple(station)  # coupled at 1 kHz, peer sinusoid around (1.0, 1.2)
    t0 = (k - 1) * DT
    speeds = []
    for i in range(1, 80):  # 2.4 s at ~33 Hz
        t = t0 + i * 0.030
        station.step(t, [msg(k + i, t, (1.0 + 0.1 * math.sin(t), 1.2))])
        speeds.append(max(abs(station.plant.dq[0]), abs(station.plant.dq[1])))
    assert c.velocity_trips == 0 and c.holds == 0 and c.mode == CouplingMode.COUPLED
    assert max(speeds) < 1.0


def test_a_state_of_the_wrong_dof_is_counted_and_refused_never_run(scenario) -> None:  # noqa: ANN001
    """A 3-joint state sent to a 2-joint station, as wire bytes through Station.step: counted as
    rejected_by_reason["dof"], never booked (the peer sample and the coupling stay as they were)."""
    st_ = remote_station(scenario)
    c = st_.coupling
    seq = couple(st_)
    peer_q, received_before = c.peer_q, c.link.stats()["received"]
    t = (seq - 1) * DT
    wrong = encode_state(StateMsg(LOCAL, 5, seq, t, t, (0.3, 0.2, 0.1), (0.0, 0.0, 0.0)))
    result = st_.step(t, [wrong])
    stats = c.link.stats()
    assert stats["rejected_by_reason"].get("dof") == 1 and stats["rejected"] == 1
    assert result.accepted == () and c.peer_q == peer_q and stats["received"] == received_before
    assert c.mode == CouplingMode.COUPLED  # refused, not a fault
    q_next = (peer_q[0] + 1e-4, peer_q[1])  # the right dof, a plausible step: taken
    right = encode_state(StateMsg(LOCAL, 5, seq + 1, t + DT, t + DT, q_next, (0.0, 0.0)))
    assert st_.step(t + DT, [right]).accepted == ((0, t + DT),) and c.peer_q == q_next


def test_the_transport_receiver_refuses_a_state_of_the_wrong_dof() -> None:
    """The daemons' receiver thread (StampedInbox, the real receive path) counts a state whose dof is
    not the scenario's as rejected["dof"] and never queues it for the tick."""
    import time

    from teleop.shared.protocol.handshake import SessionView
    from teleop.shared.protocol.wire import Authenticator
    from teleop.shared.runtime.receivers import StampedInbox
    from teleop.shared.runtime.transport.interface import state_key
    from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport

    auth = Authenticator(bytes(range(32)), "dof-test")
    hub = MemoryHub()
    sender, receiver = MemoryTransport(hub), MemoryTransport(hub)
    sender.open()
    receiver.open()
    key = state_key("dof-test", "local")
    inbox = StampedInbox(receiver.subscriber(key, capacity=16), lambda: 0.0, 16, peer_code=LOCAL,
                         session=lambda: SessionView(5, frozenset(), auth), dof=2)  # fmt: skip
    pub = sender.publisher(key)
    try:
        pub.put(encode_state(StateMsg(LOCAL, 5, 1, 1.0, 1.0, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0)), auth))
        pub.put(encode_state(StateMsg(LOCAL, 5, 2, 1.0, 1.0, (0.1, 0.2), (0.0, 0.0)), auth))
        # wait for what the receiver lets through, not for its arrival count (it counts an arrival
        # before screening and queueing it)
        taken: list[int] = []
        t0 = time.perf_counter()
        while not taken and time.perf_counter() - t0 < 5.0:
            taken += [m.seq for _, m in inbox.drain()]
            time.sleep(0.005)
        assert taken == [2] and inbox.rejected["dof"] == 1
    finally:
        inbox.close()
        sender.close()
        receiver.close()
