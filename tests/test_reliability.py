"""Reliability: a killed, frozen or restarted peer; reordering, duplication and loss; floods.

Multi-process tests (marked ``multiprocess``) run both daemons on loopback through
``teleop.tools.demo`` with a short test scenario (Law 2, 10 ms each way, an operator swinging the
master between two poses every 1.5 s) and check each station's own trace:

* hold latency: from the last sample received from the peer (a change in ``q_*_seen``) to
  ``mode == HOLDING`` is at most ``link_timeout`` plus two ticks;
* torques stay within the scenario's ``torque_limit`` throughout;
* recovery: both stations are ``COUPLED`` again within 1 s of the returning peer's first tick;
* position-jump bound: from the loss of the peer to 0.5 s after the recovery, no joint of
  the remote arm moves faster than :data:`MAX_SPEED_REMOTE` (2 rad/s, i.e. 2 mrad per 1 ms
  plant step, including the up-to-200 catch-up sub-steps of a resumed station, see
  :func:`plant_speed`), nor the master faster than the velocity limit (10 rad/s: while it
  holds, the simulated operator moves it freely); while the remote holds it drifts at most
  :data:`MAX_HOLD_DRIFT` (0.15 rad) from where the coupling dropped: it coasts to rest under
  the hold damping (5 N m s/rad) from the ~0.4 rad/s it had, then barely sags (nominal
  gravity compensation).

The sans-I/O tests (not marked) push 100 000 messages through a jittered, duplicating, lossy
:class:`~teleop.shared.protocol.channel.DelayLine` into a station's receive path.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.core.coupling import CouplingMode, CouplingParams, PeerCoupling
from teleop.shared.core.trace import load_trace
from teleop.shared.protocol.channel import DelayLine
from teleop.shared.protocol.delay import ConstantDelay, JitterDelay
from teleop.shared.protocol.loss import BernoulliLoss
from teleop.shared.protocol.wire import LOCAL, STATE, VERSION, StateMsg, decode, encode_state, insecure, state_size
from teleop.tools.demo import build_parser
from teleop.tools.pair import daemon_command, meeting, start_pair, stop_process

DT = 0.001
LINK_TIMEOUT = 0.05  # s, CouplingParams default
GRID_EPS = 1e-9  # s: times on the 1 ms grid differ from whole ticks by rounding (52 ticks read 0.052000000000000046)
TORQUE_LIMIT = 80.0  # N m, per joint, in MOTION below
VELOCITY_LIMIT = 10.0  # rad/s, CouplingParams default
MAX_SPEED_REMOTE = 2.0  # rad/s in plant time: the stated position-jump bound of the remote arm (2 mrad a tick)
MAX_SPEED_LOCAL = VELOCITY_LIMIT  # rad/s: the master, which the operator moves freely while it holds
MAX_HOLD_DRIFT = 0.15  # rad: how far the remote arm may coast and sag while it holds (it was moving at ~0.4 rad/s)
RECOVERY = 1.0  # s

MOTION = """
[scenario]
name = "reliability-motion"
description = "Law 2, 10 ms each way, the operator swings the master between two poses (tests)"
law = "law2"
duration = 60.0
dt = 0.001
seed = 7

[local]
q0 = [1.1, 0.9]
torque_limit = [80.0, 80.0]

[remote]
q0 = [1.0, 1.2]
torque_limit = [80.0, 80.0]
physics = "pymunk"

[gains.law2]
lam = 3.0
k_t = 15.0
k_s = 45.0
k_d = 5.0
beta = 0.5
gamma = 0.6
theta_threshold = 0.1

[disturbance]
w = { offset = 0.0, terms = [[0.2, 2.0]] }
w0 = { offset = 0.0, terms = [] }
sides = ["local", "remote"]

[operator]
stiffness = 300.0
torque_limit = [60.0, 60.0]
damping = 10.0
repeat_period = 3.0

[[operator.setpoints]]
t = 0.5
q = [0.8, 1.2]

[[operator.setpoints]]
t = 2.0
q = [1.3, 0.8]

[channel.local_to_remote]
delay = { kind = "constant", seconds = 0.01 }

[channel.remote_to_local]
delay = { kind = "constant", seconds = 0.01 }
"""


# -- helpers --------------------------------------------------------------------------------


def motion_scenario(directory: Path) -> Path:
    path = directory / "motion.toml"
    path.write_text(MOTION)
    return path


def pair_args(out: Path, port: int, duration: float, scenario: Path) -> argparse.Namespace:
    return build_parser().parse_args(
        ["--scenario", str(scenario), "--duration", str(duration), "--viewer", "none", "--out", str(out),
         "--port", str(port), "--session", f"rel{port}"]
    )  # fmt: skip


def spawn(side: str, args: argparse.Namespace, start_at: float, key_file: Path) -> subprocess.Popen[bytes]:
    """One daemon of the pair (a restart), on the pair's time origin and key, logging to its out dir."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = os.environ | {"RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}
    log = open(out / f"{side}.log", "wb")  # noqa: SIM115 (the child keeps it)
    cmd = daemon_command(
        side, args, start_at, ["--key-file", str(key_file)], meeting(f"tcp/127.0.0.1:{args.port}", router=False)
    )
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def sleep_until(start_at: float, t_station: float) -> None:
    time.sleep(max(0.0, start_at + t_station - time.perf_counter()))


def arrivals(trace: dict[str, np.ndarray], seen: str) -> np.ndarray:
    """Station times (s) of the ticks at which a new peer sample was in use."""
    t, q = trace["t_scenario"], trace[seen]
    changed = np.any(np.diff(q, axis=0) != 0.0, axis=1)
    return t[1:][changed]


def hold_latency(trace: dict[str, np.ndarray], seen: str, mode: str, before: float) -> tuple[float, float, float]:
    """(last arrival before ``before``, first CouplingMode.HOLDING after it, latency) in station time (s)."""
    t = trace["t_scenario"]
    arr = arrivals(trace, seen)
    last = float(arr[arr < before].max())
    i_last = int(np.searchsorted(t, last))
    assert trace[mode][i_last] == CouplingMode.COUPLED, "the pair was not coupled when the peer went away"
    held = np.nonzero((t > last) & (trace[mode] == CouplingMode.HOLDING))[0]
    t_hold = float(t[held[0]])
    return last, t_hold, t_hold - last


def first_coupled_after(trace: dict[str, np.ndarray], mode: str, after: float) -> float:
    t = trace["t_scenario"]
    idx = np.nonzero((t >= after) & (trace[mode] == CouplingMode.COUPLED))[0]
    assert len(idx), f"{mode} never coupled again after t = {after:.3f} s"
    return float(t[idx[0]])


def plant_speed(trace: dict[str, np.ndarray], q: str, start: float, stop: float) -> float:
    """Largest joint speed (rad/s) between consecutive trace rows in plant time.

    A tick that comes ``n`` periods after the previous one first integrates the missed
    ``n - 1`` plant steps (at most 200 in all, ``MAX_CATCH_UP``), so the change between two
    rows is divided by the plant time it covers: a position jump shows up as an unphysical
    speed, a resumed station's 0.2 s of catch-up does not.
    """
    t = trace["t_scenario"]
    sub = np.clip(np.round(np.diff(t) / DT), 1, 200)
    v = np.abs(np.diff(trace[q], axis=0)).max(axis=1) / (sub * DT)
    m = (t[1:] >= start) & (t[1:] <= stop)
    return float(v[m].max())


def drift(trace: dict[str, np.ndarray], q: str, start: float, stop: float) -> float:
    """Largest joint excursion (rad) from the position at ``start`` over [start, stop]."""
    t = trace["t_scenario"]
    m = (t >= start) & (t <= stop)
    return float(np.abs(trace[q][m] - trace[q][m][0]).max())


def summary(out: Path, side: str) -> dict[str, Any]:
    return json.loads((out / f"{side}.summary.json").read_text())


# -- SIGKILL and restart ----------------------------------------------------------------------

KILL_AT, RESTART_AT, KILL_RUN = 3.0, 4.0, 7.5  # s of station time


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory: pytest.TempPathFactory, free_port: Any) -> dict[str, Any]:
    """The local station is SIGKILLed during coupled motion and restarted 1 s later."""
    out = tmp_path_factory.mktemp("sigkill")
    args = pair_args(out, free_port(), KILL_RUN, motion_scenario(out))
    local, remote, start_at = start_pair(args)
    try:
        sleep_until(start_at, KILL_AT)
        local.send_signal(signal.SIGKILL)
        local.wait(timeout=10)
        t_kill = time.perf_counter() - start_at
        sleep_until(start_at, RESTART_AT)
        args2 = argparse.Namespace(**(vars(args) | {"out": str(out / "restarted")}))
        local2 = spawn("local", args2, start_at, out / "pair.key")  # the same pair, restarted: same key
        codes = {
            "local2": stop_process(local2, start_at + KILL_RUN + 15),
            "remote": stop_process(remote, start_at + KILL_RUN + 15),
        }
    finally:
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
    return {"out": out, "t_kill": t_kill, "codes": codes}


@pytest.mark.timing  # the hold comes within 2 ticks of link_timeout: a missed tick beside another pair adds one
@pytest.mark.multiprocess
def test_sigkilled_peer_hold_then_recovery(killed_run: dict[str, Any]) -> None:
    out, t_kill = killed_run["out"], killed_run["t_kill"]
    assert killed_run["codes"] == {"local2": 0, "remote": 0}, (out / "remote.log").read_text()[-2000:]
    remote = load_trace(out / "remote.npz")
    local2 = load_trace(out / "restarted" / "local.npz")
    t_first = float(local2["t_scenario"][0])  # the restarted peer's first tick
    last, t_hold, latency = hold_latency(remote, "q_l_seen", "mode_r", before=t_first - 0.1)
    assert last <= t_kill + 0.005
    assert latency <= LINK_TIMEOUT + 2 * DT + GRID_EPS, latency
    # no torque beyond the limits, ever; nothing from the peer while it is gone
    assert np.abs(remote["tau_r"]).max() <= TORQUE_LIMIT + 1e-9
    t = remote["t_scenario"]
    gone = (t >= t_hold) & (t < t_first)
    assert np.all(remote["mode_r"][gone] == CouplingMode.HOLDING) and np.all(remote["alpha_r"][gone] == 0.0)
    # recovery within 1 s of the restarted peer's first tick, on both sides
    t_r = first_coupled_after(remote, "mode_r", t_first)
    t_l = first_coupled_after(local2, "mode_l", t_first)
    assert t_r - t_first <= RECOVERY and t_l - t_first <= RECOVERY, (t_r - t_first, t_l - t_first)
    # the surviving arm moves smoothly through loss, hold and re-coupling
    step = plant_speed(remote, "q_r", last - 0.1, t_r + 0.5)
    sag = drift(remote, "q_r", t_hold, t_first)
    assert step <= MAX_SPEED_REMOTE and sag <= MAX_HOLD_DRIFT, (step, sag)
    assert np.abs(remote["dq_r"]).max() <= VELOCITY_LIMIT
    s = summary(out, "remote")
    c = s["coupling"]
    assert c["holds"] >= 1 and c["hold_reasons"]["peer_dead"] + c["hold_reasons"]["timeout"] >= 1
    assert s["link"]["new_sessions"] == 1 and c["faults"] == 0
    # coupled from the recovery on (the final mode is a race: whichever station stops first
    # leaves the other holding for its last ticks, so judge the span before the end)
    span = (t >= t_r) & (t < KILL_RUN - 0.2)
    assert np.mean(remote["mode_r"][span] == CouplingMode.COUPLED) >= 0.95
    print(json.dumps({"hold_latency_ms": 1e3 * latency, "recovery_remote_s": t_r - t_first,
                      "recovery_local_s": t_l - t_first, "max_speed_remote": step, "hold_drift_rad": sag,
                      "hold_reason": c["last_hold_reason"], "restart_first_tick_after_kill_s": t_first - t_kill}))  # fmt: skip


@pytest.mark.timing  # the hold comes within 2 ticks of link_timeout: a missed tick beside another pair adds one
@pytest.mark.multiprocess
def test_chunked_trace_of_the_killed_station_loads_minus_its_last_chunk(killed_run: dict[str, Any]) -> None:
    out, t_kill = killed_run["out"], killed_run["t_kill"]
    assert not (out / "local.npz").exists()  # it never finalised
    chunks = out / "local.chunks"
    trace = load_trace(chunks)
    assert trace, "no readable chunk"
    t = trace["t_scenario"]
    chunk_s = 1.0  # StationSettings default: a chunk per second of wall time
    assert t[0] < 0.1 and np.all(np.diff(t) > 0)
    assert t[-1] >= t_kill - chunk_s - 0.3, (t[-1], t_kill)  # at most the chunk being filled is lost
    # the same through the trace's own name (no npz: falls back to the chunk directory)
    assert len(load_trace(out / "local.npz")["t"]) == len(t)
    # a chunk cut short mid-write (no atomic rename) is skipped, the rest still loads
    names = sorted(p.name for p in chunks.glob("[0-9]*.npz"))
    broken = chunks / f"{int(names[-1][:6]) + 1:06d}.npz"
    broken.write_bytes((chunks / names[-1]).read_bytes()[:100])
    assert len(load_trace(chunks)["t"]) == len(t)


# -- SIGSTOP / SIGCONT ----------------------------------------------------------------------

# frozen 1.5 s (7x the 0.2 s catch-up bound and 30x link_timeout: the stall shows as one), then 2 s
# for the recovery (within 1 s) and the speed window after it
FREEZE_AT, FREEZE_S, FREEZE_RUN = 3.0, 1.5, 6.5


@pytest.mark.timing  # the hold comes within 2 ticks of link_timeout: a missed tick beside another pair adds one
@pytest.mark.multiprocess
def test_frozen_peer_hold_then_recovery(tmp_path: Path, free_port: Any) -> None:
    """The remote station is frozen (SIGSTOP) for FREEZE_S during coupled motion, then resumed."""
    args = pair_args(tmp_path, free_port(), FREEZE_RUN, motion_scenario(tmp_path))
    local, remote, start_at = start_pair(args)
    try:
        sleep_until(start_at, FREEZE_AT)
        remote.send_signal(signal.SIGSTOP)
        t_stop = time.perf_counter() - start_at
        time.sleep(FREEZE_S)
        remote.send_signal(signal.SIGCONT)
        codes = {
            "local": stop_process(local, start_at + FREEZE_RUN + 15),
            "remote": stop_process(remote, start_at + FREEZE_RUN + 15),
        }
    finally:
        for p in (local, remote):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
    assert codes == {"local": 0, "remote": 0}
    ltr, rtr = load_trace(tmp_path / "local.npz"), load_trace(tmp_path / "remote.npz")
    rt = rtr["t_scenario"]
    gap = int(np.argmax(np.diff(rt)))
    assert np.diff(rt)[gap] >= FREEZE_S - 0.1
    t_resume = float(rt[gap + 1])  # the frozen peer's first tick after SIGCONT
    last, t_hold, latency = hold_latency(ltr, "q_r_seen", "mode_l", before=t_resume - 0.1)
    assert last <= t_stop + 0.005 and latency <= LINK_TIMEOUT + 2 * DT + GRID_EPS, latency
    assert np.abs(ltr["tau_l"]).max() <= TORQUE_LIMIT + 1e-9 and np.abs(rtr["tau_r"]).max() <= TORQUE_LIMIT + 1e-9
    # the resumed station knows it stalled: it holds at once, does not use its backlog
    assert rtr["mode_r"][gap + 1] == CouplingMode.HOLDING
    t_l = first_coupled_after(ltr, "mode_l", t_resume)
    t_r = first_coupled_after(rtr, "mode_r", t_resume)
    assert t_l - t_resume <= RECOVERY and t_r - t_resume <= RECOVERY, (t_l - t_resume, t_r - t_resume)
    step_l = plant_speed(ltr, "q_l", last - 0.1, t_l + 0.5)
    step_r = plant_speed(rtr, "q_r", t_resume - 0.5, t_r + 0.5)  # includes the catch-up sub-steps
    assert step_l <= MAX_SPEED_LOCAL and step_r <= MAX_SPEED_REMOTE, (step_l, step_r)
    ls, rs = summary(tmp_path, "local")["coupling"], summary(tmp_path, "remote")["coupling"]
    assert ls["hold_reasons"]["timeout"] >= 1 and rs["stalls"] >= 1 and rs["hold_reasons"]["stall"] >= 1
    assert ls["mode"] == rs["mode"] == "coupled"
    print(json.dumps({"hold_latency_ms": 1e3 * latency, "recovery_local_s": t_l - t_resume,
                      "recovery_remote_s": t_r - t_resume, "max_speed_local": step_l, "max_speed_remote": step_r}))  # fmt: skip


# -- flood by a third peer ------------------------------------------------------------------

# 2.5 s of flood (3750 rounds) from 2 s (the flooder has captured ~2000 genuine states by then to
# replay), then 1 s of calm to compare the error with
FLOOD_FROM, FLOOD_TO, FLOOD_RUN, FLOOD_HZ = 2.0, 4.5, 5.5, 1500.0
FLOOD_ROUNDS = int(FLOOD_HZ * (FLOOD_TO - FLOOD_FROM))  # sent whatever CPU the flooder gets (a count)


class Flooder:
    """A third Zenoh peer on the remote's endpoint: captures both state streams and floods both
    state keys with random bytes, truncated and bit-flipped copies, and replays (same key and
    the other side's) of captured genuine messages."""

    def __init__(self, endpoint: str, listen: str, session: str, seed: int = 3) -> None:
        import zenoh
        from teleop.shared.runtime.transport.interface import state_key
        from teleop.shared.runtime.transport.settings import TransportConfig
        from teleop.shared.runtime.transport.zenoh_transport import Transport

        self.keys = {side: state_key(session, side) for side in ("local", "remote")}
        # it also listens: peers learn its locator by gossip and connect to it too
        self.transport = Transport(TransportConfig(connect=(endpoint,), listen=(listen,), session=session))
        self.transport.open()
        self.pubs = {side: self.transport.publisher(k) for side, k in self.keys.items()}
        self.captured: dict[str, list[bytes]] = {"local": [], "remote": []}
        self._lock = threading.Lock()
        self.subs = [self.transport.session.declare_subscriber(k, self._capture(side)) for side, k in self.keys.items()]
        self.rng = random.Random(seed)
        self.public = insecure(session)  # all a forger without the pair key can do
        self.sent: dict[str, int] = {}
        self._zenoh = zenoh

    def _capture(self, side: str):  # noqa: ANN202
        code = 0 if side == "local" else 1

        def cb(sample: Any) -> None:  # also sees our own puts: keep what looks like the side's state
            raw = sample.payload.to_bytes()  # (it cannot check the MAC: it has no key)
            if len(raw) == state_size(2) and raw[:4] == b"TLOP" and raw[5] == STATE and raw[6] == code:
                with self._lock:
                    buf = self.captured[side]
                    if len(buf) < 20_000:
                        buf.append(raw)

        return cb

    def one(self, side: str) -> tuple[str, bytes]:
        rng = self.rng
        with self._lock:
            own, other = self.captured[side][-2000:], self.captured["remote" if side == "local" else "local"][-200:]
        kind = rng.choice(("random", "truncated", "bitflip", "replay", "replay", "cross", "crc_ok_garbage"))
        if not own and kind != "random":
            kind = "random"
        if kind == "random":
            return kind, rng.randbytes(rng.randrange(0, 120))
        if kind == "crc_ok_garbage":  # right header and length, random body, tagged with the public key
            body = b"TLOP" + bytes((VERSION, STATE, 0 if side == "local" else 1, 2)) + rng.randbytes(state_size(2) - 24)
            return kind, body + self.public.tag(body)
        genuine = rng.choice(own[:-50] or own)  # at least ~50 ms old when possible
        if kind == "truncated":
            return kind, genuine[: rng.randrange(0, len(genuine))]
        if kind == "bitflip":
            bad = bytearray(genuine)
            for _ in range(rng.randrange(1, 4)):
                bad[rng.randrange(len(bad))] ^= 1 << rng.randrange(8)
            return kind, bytes(bad)
        if kind == "cross" and other:
            return kind, rng.choice(other)
        return "replay", genuine

    def flood(self, start: float, rounds: int, rate_hz: float) -> float:
        """``rounds`` rounds (one message to each station) on a ``rate_hz`` grid from ``start``
        (monotonic s): a starved thread sends its late rounds at once, never fewer (a count,
        not a rate). Returns when the last one went (monotonic s)."""
        for k in range(rounds):
            time.sleep(max(0.0, start + k / rate_hz - time.perf_counter()))
            for side in ("local", "remote"):
                kind, payload = self.one(side)
                self.pubs[side].put(payload)
                self.sent[kind] = self.sent.get(kind, 0) + 1
        return time.perf_counter()

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.transport.close()


def assert_no_hold_but_timing(c: dict[str, Any], link: dict[str, Any], peer: dict[str, Any]) -> None:
    """No hold for a reason hostile input could cause; holds only from timing: this station's
    stalls or timeouts, or its peer's (``peer_hold``: a peer that holds for a reason of its own
    says so in its states and this station holds with it, docs/SAFETY.md "Both sides hold
    together"). A peer holding only for this side says "ready" (code 0), so a ``peer_hold`` never
    echoes back: each needs the peer to have held itself (``peer``: its summary's ``coupling``)."""
    reasons = c["hold_reasons"]
    assert reasons["new_session"] == reasons["velocity"] == reasons["fault"] == reasons["peer_dead"] == 0, c
    assert reasons["position"] == reasons["coordination"] == 0, c
    assert c["faults"] == 0 and link["new_sessions"] == 0 and link["sessions"] == 1, (c, link)
    assert c["holds"] == reasons["stall"] + reasons["timeout"] + reasons["peer_hold"], c
    assert reasons["peer_hold"] == 0 or peer["holds"] >= 1, (c, peer)


def not_coupled_explained(trace: dict[str, np.ndarray], mode: str, peer: dict[str, np.ndarray], holds: int,
                          params: dict[str, float]) -> tuple[float, float]:  # fmt: skip
    """(time not coupled after the first coupling, the time the design allows for it) in s.

    Nothing but a hold leaves ``COUPLED``, and a hold ends once its cause does: a station that
    did not run (a gap in its own rows) or a peer that did not (a gap in the peer's rows: no
    fresh sample, ``timeout`` / ``peer_hold`` here), then ``rearm_after`` and the ramp. So the
    rows not coupled are bounded by the stalls both traces show plus, per hold counted,
    ``link_timeout + rearm_after + ramp_time`` and a tick of slack each way: a bound on what
    the counted stalls explain, not a share of the run (which a loaded VM moves)."""
    t, m = trace["t_scenario"], trace[mode]
    first = int(np.argmax(m == CouplingMode.COUPLED))
    dt = np.diff(t[first:], append=t[-1])
    not_coupled = float(dt[m[first:] != CouplingMode.COUPLED].sum())
    t0 = float(t[first])

    def stalled(tt: np.ndarray) -> float:
        gaps = np.diff(tt[tt >= t0 - 1.0])
        return float(gaps[gaps > params["link_timeout"]].sum())

    per_hold = params["link_timeout"] + params["rearm_after"] + params["ramp_time"] + 2 * DT
    return not_coupled, stalled(t) + stalled(peer["t_scenario"]) + holds * per_hold


def used_sample_indices(
    receiver: dict[str, np.ndarray], seen: str, sender: dict[str, np.ndarray], q: str
) -> np.ndarray:
    """For each receiver tick, the sender tick whose state it used (exact float match), or -1."""
    index = {row.tobytes(): i for i, row in enumerate(np.ascontiguousarray(sender[q]))}
    return np.array([index.get(row.tobytes(), -1) for row in np.ascontiguousarray(receiver[seen])])


@pytest.mark.serial
@pytest.mark.multiprocess
def test_flood_of_garbage_and_replays_is_rejected_and_never_used(tmp_path: Path, free_port: Any) -> None:
    port = free_port()
    args = pair_args(tmp_path, port, FLOOD_RUN, motion_scenario(tmp_path))
    local, remote, start_at = start_pair(args)
    flooder = None
    try:
        time.sleep(max(0.0, start_at - 1.0 - time.perf_counter()))
        flooder = Flooder(f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{port + 1}", args.session)
        sleep_until(start_at, FLOOD_FROM)
        peers = len(flooder.transport.peers())
        flood_end = flooder.flood(start_at + FLOOD_FROM, FLOOD_ROUNDS, FLOOD_HZ) - start_at  # station time (s)
        codes = {
            "local": stop_process(local, start_at + FLOOD_RUN + 15),
            "remote": stop_process(remote, start_at + FLOOD_RUN + 15),
        }
    finally:
        if flooder is not None:
            flooder.close()
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
    assert codes == {"local": 0, "remote": 0}
    assert sum(flooder.sent.values()) == 2 * FLOOD_ROUNDS, flooder.sent
    params = {k: getattr(CouplingParams(), k) for k in ("link_timeout", "rearm_after", "ramp_time")}
    ltr, rtr = load_trace(tmp_path / "local.npz"), load_trace(tmp_path / "remote.npz")
    report: dict[str, Any] = {
        "sent": flooder.sent,
        "flooder_peers": peers,
        "captured": {k: len(v) for k, v in flooder.captured.items()},
    }
    for side, trace, seen, peer_trace, peer_q, mode, e in (
        ("remote", rtr, "q_l_seen", ltr, "q_l", "mode_r", "e_r"),
        ("local", ltr, "q_r_seen", rtr, "q_r", "mode_l", "e_l"),
    ):
        s = summary(tmp_path, side)
        link, c = s["link"], s["coupling"]
        t = trace["t_scenario"]
        # nothing forged was used: no hold but one that timing explains (this VM can stall a
        # process for longer than link_timeout; none on a quiet machine), coupled at the end, and
        # the time not coupled no more than the stalls both traces show and the holds counted allow
        assert_no_hold_but_timing(c, link, summary(tmp_path, "local" if side == "remote" else "remote")["coupling"])
        assert c["mode"] == "coupled" and np.any(trace[mode] == CouplingMode.COUPLED), c
        not_coupled, allowed = not_coupled_explained(trace, mode, peer_trace, c["holds"], params)
        assert not_coupled <= allowed, (side, not_coupled, allowed, c)
        # every sample in use is a genuine state of the peer, and never an older one than before
        # (from the first one used: waiting, nothing of the peer is; a late start moves that)
        idx = used_sample_indices(trace, seen, peer_trace, peer_q)
        after = trace[mode] != CouplingMode.WAITING
        assert np.all(idx[after] >= 0), "a sample in use is not a state the peer sent"
        assert np.all(np.diff(idx[after]) >= 0), "an older (replayed or reordered) sample was used"
        flood = (t >= FLOOD_FROM) & (t < flood_end)
        coupled = trace[mode] == CouplingMode.COUPLED
        calm = coupled & ((t >= flood_end + 0.5) | (t < FLOOD_FROM))
        assert np.any(calm) and np.any(flood), (side, flood_end, float(t[0]))
        e_flood, e_calm = float(np.abs(trace[e][flood]).max()), float(np.abs(trace[e][calm]).max())
        report[side] = {"rejected": link["rejected"], "by_reason": link["rejected_by_reason"],
                        "duplicates": link["duplicates"], "reordered": link["reordered"], "too_old": link["too_old"],
                        "stale_epoch": link["stale_epoch"], "e_flood": e_flood, "e_calm": e_calm,
                        "inbox_overflow": link["inbox_overflow"]}  # fmt: skip
        if side == "remote":  # the flooder is connected to the remote: it sees all of it
            assert link["rejected"] > 0 and link["duplicates"] + link["reordered"] > 0, link
            assert link["inbox_overflow"] == 0
        assert e_flood <= 1.5 * e_calm + 0.02, (side, e_flood, e_calm)
    print(json.dumps(report))


# -- reordering, duplication and loss (sans-I/O, 100 000 messages) --------------------------


def test_reordered_duplicated_lossy_stream_only_newer_samples_are_used() -> None:
    n, loss_p, dup_p = 100_000, 0.03, 0.05
    line = DelayLine(
        JitterDelay(ConstantDelay(0.02), "uniform", 0.0013), BernoulliLoss(loss_p), seed=11, duplicate=dup_p
    )
    rx = PeerCoupling("remote", CouplingParams(), DelayLine(ConstantDelay(0.0), seed=0), epoch=1, dt=DT)
    last_seq, accepted, offered = 0, 0, 0
    for k in range(n + 100):
        t = k * DT
        if k < n:
            line.push(t, k + 1)
        for r in line.pop_ready(t):
            seq = r.message
            m = StateMsg(LOCAL, 7, seq, r.sent_time, t, (seq * 1e-6, 0.0), (0.0, 0.0))
            offered += 1
            if rx.receive(t, [encode_state(m)]):
                assert seq > last_seq, (seq, last_seq)  # never an older or repeated sample
                assert rx.peer_q == m.q
                last_seq = seq
                accepted += 1
            else:
                assert rx.link.newest is not None and seq <= rx.link.newest.seq
    link, stats = rx.link, line.stats
    assert len(line) == 0 and offered == stats.released == link.received
    reorder_rate = stats.reordered / stats.released
    assert 0.17 <= reorder_rate <= 0.23, reorder_rate  # ~20 % of the deliveries are out of order
    assert link.duplicates == stats.duplicated  # every extra copy recognised
    assert accepted + link.duplicates + link.reordered == link.received
    assert link.too_old == 0 and link.rejected == 0
    measured = link.lost / n
    assert abs(measured - loss_p) <= 0.01 and abs(measured - stats.dropped / n) < 1e-9, (measured, stats.dropped)


def test_every_single_bit_flip_of_random_states_is_detected() -> None:
    rng = random.Random(5)
    for _ in range(30):
        m = StateMsg(rng.randrange(2), rng.randrange(1, 2**64), rng.randrange(2**64), rng.random() * 100,
                     100 + rng.random(), (rng.uniform(-3, 3), rng.uniform(-3, 3)), (rng.uniform(-9, 9), 0.0))  # fmt: skip
        raw = encode_state(m)
        assert decode(raw) == m
        for i in range(len(raw)):
            for bit in range(8):
                bad = bytearray(raw)
                bad[i] ^= 1 << bit
                with pytest.raises(ValueError):
                    decode(bytes(bad))
