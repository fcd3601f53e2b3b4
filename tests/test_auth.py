"""Authenticated by default: a hostile peer that knows the format and the code, and the pair
agreement, with two whole daemons in one process over the in-memory hub (no sockets).

The hostile peer sits on the hub from the start: it reads everything (states, HELLOs with
their nonces, PINGs and PONGs: the format is public) and, for a second of coupled motion,
sends all it can make without the pair key, together with every genuine message it captured:
forged fresh-epoch states, same-epoch states with ``seq + 1000`` and ``2**64 - 1``, wild
positions, forged HELLOs echoing the genuine nonces, forged PONGs 5 s off, reflected and
replayed PINGs and PONGs, replayed states and HELLOs, the other side's states, version-1
messages and garbage. The daemons are the real ones (tick, receiver and clock threads,
handshake, supervision, traces).
"""

from __future__ import annotations

import asyncio
import random
import struct
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.trace import load_trace
from teleop.shared.protocol.wire import (
    HELLO,
    LOCAL,
    PING,
    PONG,
    REMOTE,
    STATE,
    U64_MAX,
    VERSION,
    Agreement,
    Authenticator,
    ClockMsg,
    HelloMsg,
    StateMsg,
    encode_clock,
    encode_hello,
    encode_state,
    insecure,
    new_epoch,
    state_size,
)
from teleop.shared.runtime.daemon import StationDaemon
from teleop.shared.runtime.transport.interface import clock_key, state_key
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport
from teleop.shared.side import SIDES

SESSION = "auth"
KEY = bytes(range(7, 39))
AUTH = Authenticator(KEY, SESSION)
ATTACK_FROM, ATTACK_TO, RUN = 1.0, 2.0, 3.2
ROUNDS = 150  # the in-process attack: this many rounds, spread over [ATTACK_FROM, ATTACK_TO) (a count, not a rate)
# what a round puts on a station's state key that is refused on its MAC: forged states (wrong key),
# a tampered genuine one (a changed body), random bytes behind the right header and length
ZENOH_ROUNDS = 100  # the Zenoh test's attack: this many rounds over its window (a count, not a rate)
MAC_STATE_KINDS = ("fresh_epoch", "wild_50", "seq_jump", "max_seq", "tampered", "right_length_garbage")


def daemon(stations: Any, station_cls: Any, out: Path, *, duration: float, scenario: str = "paper-law2",
           rate_hz: float = 1000.0, auth: Authenticator | None = None) -> StationDaemon:  # fmt: skip
    """A daemon on ``stations`` (conftest's ``memory_stations``), with this file's key unless ``auth``."""
    return stations.daemon(station_cls, scenario=scenario, auth=auth, duration=duration, out=str(out), chunk_s=0.25,
                           rate_hz=rate_hz)  # fmt: skip


class Hostile:
    """A third party on the hub (or a Zenoh network): captures everything, then sends what it
    can make without the key. ``where``: a :class:`MemoryHub`, or an unopened Zenoh transport."""

    def __init__(self, where: Any, seed: int = 12, session: str = SESSION) -> None:
        self.t = MemoryTransport(where, name="hostile") if isinstance(where, MemoryHub) else where
        self.t.open()
        self.session = session
        self.keys = {(side, kind): (state_key if kind == "state" else clock_key)(session, side)
                     for side in SIDES for kind in ("state", "clock")}  # fmt: skip
        self.subs = {k: self.t.subscribe(key, capacity=200_000) for k, key in self.keys.items()}
        self.pubs = {k: self.t.publisher(key) for k, key in self.keys.items()}
        self.captured: dict[tuple[str, str], list[bytes]] = {k: [] for k in self.keys}
        self.public = insecure(session)
        self.guess = Authenticator(bytes(32), session)  # a wrong key
        self.rng = random.Random(seed)
        self.sent: dict[str, int] = {}
        self.sent_to: dict[tuple[str, str], int] = {}  # (kind, station it was sent to): count
        self.rounds = 0
        self.mine: set[bytes] = set()
        self.forged_q: set[tuple[float, float]] = set()

    def capture(self) -> None:
        """What the stations sent (the hub also hands back our own puts: those are left out)."""
        for k, sub in self.subs.items():
            self.captured[k].extend(p for p in sub.drain() if p[:4] == b"TLOP" and p not in self.mine)

    def latest(self, side: str, kind: str, msg_kind: int) -> bytes | None:
        for raw in reversed(self.captured[(side, kind)][-400:]):
            if raw[5] == msg_kind and raw[6] == (LOCAL if side == "local" else REMOTE):
                return raw
        return None

    def put(self, kind: str, to: str, payload: bytes) -> None:
        """Send on the key station ``to`` listens to (its peer's): the clock key for HELLO, PING, PONG."""
        side = "remote" if to == "local" else "local"
        self.mine.add(payload)
        self.pubs[(side, "clock" if kind.startswith(("hello", "ping", "pong", "clock")) else "state")].put(payload)
        self.sent[kind] = self.sent.get(kind, 0) + 1
        self.sent_to[(kind, to)] = self.sent_to.get((kind, to), 0) + 1

    def forged_state(
        self, side: int, epoch: int, seq: int, t: float, q: tuple[float, float], auth: Authenticator
    ) -> bytes:
        self.forged_q.add(q)
        return encode_state(StateMsg(side, epoch, seq, t, t, q, (0.0, 0.0), mode=CouplingMode.COUPLED), auth)

    def round(self, t: float) -> None:
        """One of everything, to both stations."""
        self.rounds += 1
        rng = self.rng
        self.capture()
        for to in SIDES:
            sender = "remote" if to == "local" else "local"
            code = LOCAL if sender == "local" else REMOTE
            genuine = self.latest(sender, "state", STATE)
            wild = (round(rng.uniform(2.0, 2.5), 3), round(rng.uniform(-1.5, -1.0), 3))
            auth = rng.choice((self.public, self.guess))
            self.put("fresh_epoch", to, self.forged_state(code, new_epoch(), 1, max(t, 0.0), wild, auth))
            self.put("wild_50", to, self.forged_state(code, new_epoch(), 1, max(t, 0.0), (50.0, -50.0), auth))
            if genuine is not None:
                epoch, seq = struct.unpack_from("<QQ", genuine, 8)
                self.put("seq_jump", to, self.forged_state(code, epoch, seq + 1000, max(t, 0.0), wild, auth))
                self.put("max_seq", to, self.forged_state(code, epoch, U64_MAX, max(t, 0.0), wild, auth))
                retagged = bytearray(genuine)  # a genuine message with its q changed, tag kept
                struct.pack_into("<d", retagged, 42, 2.0)
                self.put("tampered", to, bytes(retagged))
                old = self.captured[(sender, "state")]
                self.put("replay_state", to, old[rng.randrange(max(1, len(old) - 300))])
                own = self.latest(to, "state", STATE)  # the receiver's own state, reflected to it
                if own is not None:
                    self.put("reflected_state", to, own)
            hello = self.latest(sender, "clock", HELLO)
            own_hello = self.latest(to, "clock", HELLO)
            if hello is not None and own_hello is not None:
                # a fresh epoch echoing the receiver's real epoch and nonce, as if it had answered
                (epoch_to,) = struct.unpack_from("<Q", own_hello, 8)
                nonce_to = own_hello[24:40]
                agree = Agreement(hello[65:73], hello[73:81], hello[81:89], hello[7], *struct.unpack_from("<d", hello, 89),
                                  struct.unpack_from("<d", hello, 97)[0] if hello[64] & 2 else None)  # fmt: skip
                forged = HelloMsg(code, new_epoch(), 1, rng.randbytes(16), epoch_to, nonce_to, True, agree)
                self.put("hello_forged", to, encode_hello(forged, auth))
                self.put("hello_replay", to, hello)
                self.put("hello_reflected", to, own_hello)
            ping = self.latest(to, "clock", PING)  # the receiver's own PING: forge the PONG it waits for
            if ping is not None:
                epoch, seq, t0 = struct.unpack_from("<QQd", ping, 8)
                pong = ClockMsg(PONG, code, epoch, seq, t0, t0 + 5.0, t0 + 5.0)
                self.put("pong_forged", to, encode_clock(pong, auth))
                self.put("ping_reflected", to, ping)
            their_pong = self.latest(sender, "clock", PONG)
            if their_pong is not None:
                self.put("pong_replay", to, their_pong)  # already used once: matches nothing now
            own_pong = self.latest(to, "clock", PONG)
            if own_pong is not None:
                self.put("pong_reflected", to, own_pong)
            their_ping = self.latest(sender, "clock", PING)
            if their_ping is not None:
                self.put("ping_replay", to, their_ping)
            self.put("ping_forged", to, encode_clock(ClockMsg(PING, code, new_epoch(), 1, max(t, 0.0), 0.0, 0.0), auth))
            v1 = struct.pack("<4sBBBBQQ6d", b"TLOP", 1, STATE, code, 2, new_epoch(), 1, 1.0, 1.0, *wild, 0.0, 0.0)
            self.put("version1", to, v1 + struct.pack("<I", zlib.crc32(v1)))
            self.put("garbage", to, rng.randbytes(rng.randrange(0, 130)))
            self.put("clock_garbage", to, rng.randbytes(rng.randrange(0, 130)))
            self.put(
                "right_length_garbage",
                to,
                b"TLOP" + bytes((VERSION, STATE, code, 2)) + rng.randbytes(state_size(2) - 8),
            )

    def close(self) -> None:
        self.t.close()


def assert_never_fooled(out: Path, summaries: dict[str, Any], hostile: Hostile, attack_to: float) -> None:
    """No forged or replayed sample used, one session, coupled from a second after the attack."""
    ltr, rtr = load_trace(out / "local.npz"), load_trace(out / "remote.npz")
    for side, trace, seen, peer, q, mode in (("remote", rtr, "q_l_seen", ltr, "q_l", "mode_r"),
                                            ("local", ltr, "q_r_seen", rtr, "q_r", "mode_l")):  # fmt: skip
        s = summaries[side]
        t = trace["t_scenario"]
        idx = used_sample_indices(trace, seen, peer, q)
        used = trace[mode] != 0  # from the first sample on (waiting: nothing received yet)
        assert np.all(idx[used] >= 0), f"{side} used a sample its peer never sent"
        assert np.all(np.diff(idx[used]) >= 0), f"{side} used an older (replayed) sample"
        assert not any(tuple(row) in hostile.forged_q for row in trace[seen])
        assert np.all(trace[mode][t >= attack_to + 1.0] == CouplingMode.COUPLED), (
            f"{side} not coupled a second after the attack"
        )
        link, c, auth = s["link"], s["coupling"], s["auth"]
        assert link["sessions"] == 1 and link["new_sessions"] == 0 and link["suspicious"] == 0, link
        assert link["unpaired"] == 0 and link["stale_epoch"] == 0, link  # nothing authentic but the peer
        assert auth["handshake"]["adopted"] == 1 and auth["handshake"]["replaced"] == 0 and auth["peer_adopted"], auth
        reasons = c["hold_reasons"]
        assert reasons["new_session"] == reasons["velocity"] == reasons["fault"] == reasons["peer_dead"] == 0, c
        assert c["implausible"] == 0 and c["faults"] == 0
        # a starved tick (this loaded VM) may hold on its own (stall, timeout) and then its peer
        # holds with it (peer_hold): the attack itself never causes a hold
        starved = reasons["stall"] + reasons["timeout"]
        assert c["mode"] == "coupled" and c["holds"] == starved + reasons["peer_hold"] and starved <= 2, c


def used_sample_indices(
    receiver: dict[str, np.ndarray], seen: str, sender: dict[str, np.ndarray], q: str
) -> np.ndarray:
    """For each receiver tick, the sender tick whose state it used (exact float match), or -1."""
    index = {row.tobytes(): i for i, row in enumerate(np.ascontiguousarray(sender[q]))}
    return np.array([index.get(row.tobytes(), -1) for row in np.ascontiguousarray(receiver[seen])])


@pytest.fixture(scope="module")
def attacked(tmp_path_factory: pytest.TempPathFactory, memory_stations: Any) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("attacked")
    stations = memory_stations(session=SESSION, key=KEY, lead_s=0.4)
    hostile = Hostile(stations.hub)
    start_at = stations.start_at
    local = daemon(stations, LocalStation, out, duration=RUN)
    remote = daemon(stations, RemoteStation, out, duration=RUN)
    stop = threading.Event()
    errors: list[str] = []

    ended: list[float] = []

    def attack() -> None:
        """ROUNDS rounds on a grid over the attack window: a starved thread catches up on late
        rounds 2 ms apart (never a burst beyond what the receivers' budget, 10 000 a second, and the subscriber's
        1024 slots absorb, so nothing sent is dropped uncounted), and may end after ATTACK_TO:
        the checks use the time it really ended. Never fewer rounds."""
        try:
            for k in range(ROUNDS):
                when = start_at + ATTACK_FROM + k * (ATTACK_TO - ATTACK_FROM) / ROUNDS
                time.sleep(max(0.002, when - time.perf_counter()))
                if stop.is_set():
                    break
                hostile.round(time.perf_counter() - start_at)
            ended.append(time.perf_counter() - start_at)
        except Exception as exc:  # noqa: BLE001 - reported by the test
            errors.append(repr(exc))

    th = threading.Thread(target=attack, daemon=True)
    th.start()
    try:
        s_local, s_remote = stations.run(local, remote)
    finally:
        stop.set()
        th.join(timeout=5.0)
        hostile.close()
    return {"out": out, "local": s_local, "remote": s_remote, "hostile": hostile, "errors": errors,
            "attack_to": ended[0] if ended else RUN}  # fmt: skip


@pytest.mark.serial
def test_the_attack_ran_and_every_kind_was_refused_and_counted(attacked: dict[str, Any]) -> None:
    """Counts, not rates: the attack is ROUNDS rounds whatever CPU it got, and each station
    refused on its MAC exactly the forged and tampered states sent to it (the hub delivers in
    order and loses nothing below its capacity; the attack ends over a second before the run)."""
    hostile = attacked["hostile"]
    assert attacked["errors"] == [] and hostile.rounds == ROUNDS
    assert len(hostile.sent) == 20, hostile.sent
    for kind in (
        "fresh_epoch",
        "wild_50",
        "version1",
        "garbage",
        "clock_garbage",
        "right_length_garbage",
        "ping_forged",
    ):
        assert hostile.sent[kind] == 2 * ROUNDS, (kind, hostile.sent)  # sent unconditionally, to both stations
    for side in SIDES:
        s = attacked[side]
        by_reason, hs, clock = s["link"]["rejected_by_reason"], s["auth"]["handshake"], s["auth"]["clock"]
        forged = sum(hostile.sent_to.get((kind, side), 0) for kind in MAC_STATE_KINDS)
        assert by_reason["mac"] == forged, (by_reason, forged)
        assert by_reason["version"] == hostile.sent_to[("version1", side)], by_reason
        assert by_reason.get("length", 0) + by_reason.get("magic", 0) == hostile.sent_to[("garbage", side)], by_reason

        def to_me(*kinds: str) -> int:
            return sum(hostile.sent_to.get((kind, side), 0) for kind in kinds)  # noqa: B023 - used at once

        assert by_reason["side"] == to_me("reflected_state"), by_reason  # its own states, reflected
        old = s["link"]["age_guard"]["too_old_at_arrival"]  # replays older than max_sample_age: refused before the link
        assert s["link"]["duplicates"] + s["link"]["reordered"] + old == to_me("replay_state"), s["link"]  # not used
        assert hs["replayed"] + hs["stale"] == to_me("hello_replay") and hs["side"] == to_me("hello_reflected"), hs
        assert clock["unmatched"] == to_me("pong_replay") and clock["replayed"] == to_me("ping_replay"), clock
        assert clock["side"] == to_me("ping_reflected", "pong_reflected"), clock
        clock_refused = clock["rejected_by_reason"]
        assert clock_refused["mac"] == to_me("hello_forged", "pong_forged", "ping_forged"), clock
        assert clock_refused.get("length", 0) + clock_refused.get("magic", 0) == to_me("clock_garbage"), clock
        n = ROUNDS // 3  # each conditional kind (it needs a captured message: there from the first round on)
        assert min(to_me(kind) for kind in ("replay_state", "hello_replay", "pong_replay", "ping_replay")) >= n


@pytest.mark.serial
def test_no_forged_sample_was_ever_used_and_the_pair_is_never_locked_out(attacked: dict[str, Any]) -> None:
    """Every sample in use is a genuine state of the peer, never an older one; one session;
    coupled within a second of the attack's end (here: throughout, bar a hold that only a
    stall of this loaded VM explains)."""
    assert_never_fooled(attacked["out"], attacked, attacked["hostile"], attacked["attack_to"])
    for side, mode in (("local", "mode_l"), ("remote", "mode_r")):
        trace = load_trace(attacked["out"] / f"{side}.npz")
        assert np.mean(trace[mode][trace["t_scenario"] >= ATTACK_FROM] == CouplingMode.COUPLED) >= 0.8, side


@pytest.mark.serial
def test_the_latency_books_are_untouched(attacked: dict[str, Any]) -> None:
    """Forged PONGs 5 s off never reached the offset estimate; replays were never timed."""
    for side in SIDES:
        s = attacked[side]
        offset = s["clock_offset_us"]
        assert offset["samples"] > 20 and abs(offset["estimate"]) < 2000.0, offset  # one clock: the offset is 0
        lat = s["transport_latency_us"]
        assert lat["p99"] is not None and lat["p99"] < 30_000.0 and lat["max"] < 200_000.0, (
            lat
        )  # a replay would read > 1e6


# -- the pair agreement -------------------------------------------------------------------------


@pytest.mark.serial
def test_peers_that_disagree_or_hold_another_key_never_couple(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], memory_stations: Any
) -> None:
    """Three pairs at once on three hubs: Law 1 against Law 2, and 500 Hz against 1 kHz (each
    station says it on one line of stderr, in its summary, and exits 1; none couples), and a
    pair whose remote holds another pair's key (nothing verifies, nothing is adopted)."""
    law = memory_stations(session=SESSION, key=KEY, lead_s=0.4)
    rate, key = (memory_stations(session=SESSION, key=KEY, start_at=law.start_at) for _ in range(2))
    for name in ("law", "rate", "key"):
        (tmp_path / name).mkdir()
    daemons = [
        daemon(law, LocalStation, tmp_path / "law", duration=1.5, scenario="paper-law1"),
        daemon(law, RemoteStation, tmp_path / "law", duration=1.5, scenario="paper-law2"),
        daemon(rate, LocalStation, tmp_path / "rate", duration=1.5, rate_hz=500.0),
        daemon(rate, RemoteStation, tmp_path / "rate", duration=1.5),
        daemon(key, LocalStation, tmp_path / "key", duration=1.5),
        daemon(key, RemoteStation, tmp_path / "key", duration=1.5, auth=Authenticator(bytes(32), SESSION)),
    ]
    summaries = law.run(*daemons)
    law_l, law_r, rate_l, rate_r, key_l, key_r = summaries
    for s in (law_l, law_r):
        assert s["agreement"]["ok"] is False and "law" in s["agreement"]["mismatch"], s["agreement"]
        assert {"scenario", "scenario_hash"} <= set(s["agreement"]["mismatch"])
    for s in (rate_l, rate_r):
        assert s["agreement"]["ok"] is False and s["agreement"]["mismatch"] == ["rate"], s["agreement"]
    for s, peer in zip(
        summaries[:4], (law_r, law_l, rate_r, rate_l), strict=True
    ):  # never adopted: no run key, so neither sends a state (v3; before, each was "unpaired" here)
        assert s["coupling"]["mode"] == "waiting" and s["link"]["received"] == 0, s["link"]
        assert s["link"]["unpaired"] == 0 and peer["egress"]["released"] > 50, (s["link"], peer["egress"])
        assert not s["auth"]["peer_adopted"] and s["exit_code"] == 1
        assert any("disagrees on" in f and "refusing to couple" in f for f in s["failures"]), s["failures"]
    for s in (key_l, key_r):  # another pair's key: nothing verifies, nothing is adopted
        assert s["coupling"]["mode"] == "waiting" and s["link"]["received"] == 0 and not s["auth"]["peer_adopted"]
        assert s["agreement"]["ok"] is None
        # every HELLO the peer sent was refused by its MAC; with no run key neither sends a state
        mac = s["auth"]["clock"]["rejected_by_reason"].get("mac", 0)
        assert s["link"]["rejected_by_reason"] == {} and mac >= 10, (s["link"], s["auth"]["clock"])
    err = capsys.readouterr().err.splitlines()
    lines = [line for line in err if "disagrees on" in line]
    assert len(lines) == 4, err  # one line on each station's stderr
    assert sum("teleop-local: the remote station disagrees on rate" in line for line in lines) == 1, lines
    assert sum(line.startswith("teleop-remote: the local station disagrees on scenario, scenario_hash, law:")
               for line in lines) == 1, lines  # fmt: skip


@pytest.mark.serial
def test_matching_peers_agree_and_couple(attacked: dict[str, Any]) -> None:
    for side in SIDES:
        a = attacked[side]["agreement"]
        assert a["ok"] is True and a["mismatch"] == [] and a["ours"]["law"] == "law2" and a["ours"]["rate"] == 1000.0


@pytest.mark.serial
def test_a_restarted_peer_is_adopted_only_through_the_handshake(tmp_path: Path, memory_stations: Any) -> None:
    """The local stops at 1.0 s; a new local process (new epoch, same key) starts at 1.4 s:
    the remote holds, adopts the new epoch by the redone handshake (the old one is stale
    from then on), and both couple again."""
    stations = memory_stations(session=SESSION, key=KEY, lead_s=0.4)
    first = daemon(stations, LocalStation, tmp_path / "first", duration=1.0)
    remote = daemon(stations, RemoteStation, tmp_path, duration=3.0)
    second = daemon(stations, LocalStation, tmp_path / "second", duration=3.0)

    async def later() -> Any:
        await asyncio.sleep(max(0.0, stations.start_at + 1.4 - time.perf_counter()))
        return await second.run()

    _, s_remote, s_second = stations.run(first, remote, later())
    hs = s_remote["auth"]["handshake"]
    assert hs["adopted"] == 2 and hs["replaced"] == 1 and s_remote["auth"]["stale_peer_epochs"] == 1, hs
    assert s_remote["link"]["new_sessions"] == 1 and s_remote["link"]["sessions"] == 2
    assert s_remote["coupling"]["hold_reasons"]["peer_dead"] + s_remote["coupling"]["hold_reasons"]["timeout"] >= 1
    assert s_remote["coupling"]["mode"] == "coupled" and s_second["coupling"]["mode"] == "coupled"
    assert s_second["auth"]["handshake"]["adopted"] == 1


@pytest.mark.serial
@pytest.mark.multiprocess
def test_daemons_over_zenoh_are_not_fooled_by_a_hostile_peer(tmp_path: Path, free_port: Any) -> None:
    """The real thing: both daemons as processes (``teleop-demo``'s start, a fresh key per
    run, plain TCP on loopback: no TLS, no access rules) and the hostile peer as a third Zenoh
    peer on the remote's endpoint, for 1 s of coupled motion."""
    from teleop.shared.runtime.transport.settings import TransportConfig
    from teleop.shared.runtime.transport.zenoh_transport import Transport
    from teleop.tools.demo import build_parser
    from teleop.tools.pair import start_pair, stop_process

    port, run_s, attack_from, attack_to = free_port(), 3.5, 1.0, 2.0
    session = f"hostile{port}"
    args = build_parser().parse_args(["--scenario", "paper-law2", "--duration", str(run_s), "--viewer", "none",
                                      "--out", str(tmp_path), "--port", str(port), "--session", session])  # fmt: skip
    local, remote, start_at = start_pair(args)
    hostile = None
    try:
        time.sleep(max(0.0, start_at - 1.0 - time.perf_counter()))
        hostile = Hostile(Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), listen=(f"tcp/127.0.0.1:{port + 1}",),
                                                    session=session)), session=session)  # fmt: skip
        time.sleep(max(0.0, start_at + attack_from - time.perf_counter()))
        peers = len(hostile.t.peers())
        for k in range(ZENOH_ROUNDS):  # a count on a grid over the window: late rounds go at once
            time.sleep(
                max(0.0, start_at + attack_from + k * (attack_to - attack_from) / ZENOH_ROUNDS - time.perf_counter())
            )
            hostile.round(time.perf_counter() - start_at)
        attack_end = max(attack_to, time.perf_counter() - start_at)  # a starved thread ends late: judged from then
        codes = {
            "local": stop_process(local, start_at + run_s + 15),
            "remote": stop_process(remote, start_at + run_s + 15),
        }
    finally:
        if hostile is not None:
            hostile.close()
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
    assert codes == {"local": 0, "remote": 0}, (tmp_path / "remote.log").read_text()[-2000:]
    assert peers >= 1 and hostile.rounds == ZENOH_ROUNDS and len(hostile.sent) == 20, (peers, hostile.sent)
    assert hostile.sent["fresh_epoch"] == 2 * ZENOH_ROUNDS, hostile.sent  # sent unconditionally, to both
    import json

    summaries = {side: json.loads((tmp_path / f"{side}.summary.json").read_text()) for side in SIDES}
    assert_never_fooled(tmp_path, summaries, hostile, attack_end)
    remote_s = summaries["remote"]  # the hostile peer is connected to the remote: it got (most of) it

    def to_remote(*kinds: str) -> int:
        return sum(hostile.sent_to.get((kind, "remote"), 0) for kind in kinds)

    # what the remote refused on its MAC against what was sent to it (counts of one run, not
    # rates): nothing refused that was not sent, and over loopback most of it arrives
    forged, mac = to_remote(*MAC_STATE_KINDS), remote_s["link"]["rejected_by_reason"].get("mac", 0)
    assert forged // 2 <= mac <= forged, (mac, forged, remote_s["link"])
    replayed, unmatched = to_remote("pong_replay"), remote_s["auth"]["clock"]["unmatched"]
    assert replayed // 2 <= unmatched <= replayed, (unmatched, replayed, remote_s["auth"]["clock"])
    for side in SIDES:
        offset = summaries[side]["clock_offset_us"]
        assert offset["samples"] > 20 and abs(offset["estimate"]) < 2000.0, offset  # forged PONGs were 5 s off
        # a sanity bound, not a benchmark (a latency bound on a shared VM is one: make bench): a
        # replayed state is >= 300 states old (>= 0.3 s) and one in every ~15 samples, so a replay
        # ever timed would put the p99 above 0.3 s; this VM under load read 67 ms
        lat = summaries[side]["transport_latency_us"]
        assert lat["p99"] is not None and lat["p99"] < 250_000.0, lat
    print(json.dumps({"sent": hostile.sent, **{side: {
        "rejected": s["link"]["rejected_by_reason"], "replays": [s["link"]["duplicates"], s["link"]["reordered"]],
        "handshake": s["auth"]["handshake"], "clock": s["auth"]["clock"], "adopted_at_s": s["auth"]["adopted_at_s"],
        "holds": s["coupling"]["holds"], "missed_ticks": s["missed_ticks"], "latency_p99_us": s["transport_latency_us"]["p99"],
        "offset_us": s["clock_offset_us"]["estimate"]} for side, s in summaries.items()}}))  # fmt: skip
