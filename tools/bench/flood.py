"""``python -m teleop.tools.bench.flood``: what a flood of refused messages costs a station daemon.

Both daemons run as processes (loopback, a fresh pair key); during ``[FROM, TO)`` s a third Zenoh
peer sends one kind of message at a target rate to the key the remote listens on: ``garbage``
(random bytes), ``forged`` (right header and length, tagged with the public key: refused on the
MAC), ``version1`` (a version-1 state with its CRC), ``replay`` (genuine states captured a second
earlier: booked as too old or duplicates), ``ping-forged`` and ``ping-replay`` (the same for PINGs on
the clock key). Per run, from the remote's summary and trace: missed deadlines in the flood window,
lateness, refusals per second, genuine samples, overflows, holds, beside an idle probe process over
the same window; a run without flood comes first. Prints a Markdown table and writes JSON.

``--matrix`` (issue 25) runs instead, beside the probe, forged states on the state key and forged
PINGs on the clock key from 1, 2 and 4 flooding Zenoh sessions (``--total`` msg/s in all, 20 000 by
default), and reports for each: the share of the flood window both stations were coupled, the
largest sample age the remote's age guard let through, what it refused, holds, what the raw rings
dropped and the budgets shed, CPU, and how long after the flood the pair was coupled again.

    python -m teleop.tools.bench.flood --out out/bench-flood [--duration 6] [--rates 5000,20000]
    python -m teleop.tools.bench.flood --matrix --out out/bench-flood-matrix
"""

from __future__ import annotations

import argparse
import json
import random
import struct
import tempfile
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.trace import load_trace
from teleop.shared.protocol.wire import STATE, VERSION, insecure, state_size
from teleop.shared.runtime.cli import command_parser
from teleop.tools.demo import build_parser as demo_parser
from teleop.tools.pair import start_pair, stop_process
from teleop.tools.soak.run import probe_result, start_probe

KINDS = ("garbage", "forged", "version1", "replay", "ping-forged", "ping-replay")
FROM, TO = 1.5, 5.0


def payloads(
    kind: str, session: str, captured: dict[str, list[bytes]], rng: random.Random, n: int = 2000
) -> list[bytes]:
    """A pool of flood messages of one kind (built before the flood, so generation costs nothing)."""
    public = insecure(session)
    out: list[bytes] = []
    for _ in range(n):
        if kind == "garbage":
            out.append(rng.randbytes(rng.randrange(0, 121)))
        elif kind == "forged":
            body = b"TLOP" + bytes((VERSION, STATE, 0, 2)) + rng.randbytes(state_size(2) - 8 - 16)
            out.append(body + public.tag(body))
        elif kind == "version1":
            v1 = struct.pack("<4sBBBBQQ6d", b"TLOP", 1, STATE, 0, 2, rng.getrandbits(64) | 1, rng.getrandbits(32), 1.0, 1.0,
                             rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0, 0.0)  # fmt: skip
            out.append(v1 + struct.pack("<I", zlib.crc32(v1)))
        elif kind == "ping-forged":
            body = struct.pack(
                "<4sBBBBQQ3d", b"TLOP", VERSION, 2, 0, 0, rng.getrandbits(64) | 1, rng.getrandbits(32), 1.0, 0.0, 0.0
            )
            out.append(body + public.tag(body))
        elif kind in ("replay", "ping-replay"):
            pool = captured["state" if kind == "replay" else "ping"]
            if pool:
                out.append(pool[rng.randrange(len(pool))])
    return out


def pair_beside_probe(run_dir: Path, duration: float, port: int, session: str) -> tuple[Any, Any, float, Any]:
    """Both daemons of a paper-law2 pair on loopback (no viewer, into ``run_dir``) and an idle probe over
    the same ``duration`` (s): (local, remote, the agreed start on the monotonic clock, the probe)."""
    args = demo_parser().parse_args(["--scenario", "paper-law2", "--duration", str(duration), "--viewer", "none",
                                     "--out", str(run_dir), "--port", str(port), "--session", session])  # fmt: skip
    local, remote, start_at = start_pair(args)
    return local, remote, start_at, start_probe(duration, start_at, run_dir / "probe")


class Flood:
    """``sessions`` Zenoh sessions, each its own link to ``port`` (and a thread putting its share),
    together sending ``pool`` at ``rate`` msg/s on ``key`` during [``t_from``, ``t_to``) (monotonic
    s): :meth:`start`, then :meth:`join` (the sessions close). ``sent``: messages put in all."""

    def __init__(self, key: str, pool: list[bytes], rate: float, sessions: int, *, port: int, session: str) -> None:
        from teleop.shared.runtime.transport.settings import TransportConfig
        from teleop.shared.runtime.transport.zenoh_transport import Transport

        self.key, self.pool, self.rate, self.sessions = key, pool, rate, sessions
        self.transports = [Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), session=session))
                           for _ in range(sessions)]  # fmt: skip
        for t in self.transports:
            t.open()
        self.sent = [0] * sessions
        self.flood_s = 0.0
        self.window = (0.0, 0.0)
        self._threads: list[threading.Thread] = []

    def _run(self, i: int, t_from: float, t_to: float) -> None:
        pub = self.transports[i].publisher(self.key)
        pool, share = self.pool, self.rate / self.sessions
        batch = max(1, int(share / 1000))  # one batch a millisecond
        time.sleep(max(0.0, t_from - time.perf_counter()))
        nxt, n = time.perf_counter(), 0
        while time.perf_counter() < t_to:
            for _ in range(batch):
                pub.put(pool[(n + i) % len(pool)])
                n += 1
            nxt += batch / share
            pause = nxt - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
        self.sent[i] = n

    def start(self, t_from: float, t_to: float) -> Flood:
        """Flood during [``t_from``, ``t_to``) (monotonic s), or, if ``t_from`` has passed (the
        sessions took long to open), for as long from now: the window flooded is ``window``."""
        late = time.perf_counter() - t_from
        if late > 0.0:
            t_from, t_to = t_from + late, t_to + late
        self.window = (t_from, t_to)
        self.flood_s = t_to - t_from
        self._threads = [threading.Thread(target=self._run, args=(i, t_from, t_to), daemon=True)
                         for i in range(self.sessions)]  # fmt: skip
        for th in self._threads:
            th.start()
        return self

    def join(self) -> int:
        for th in self._threads:
            th.join()
        for t in self.transports:
            t.close()
        return sum(self.sent)


def window_figures(trace: dict[str, np.ndarray], side: str, t0: float, t1: float) -> dict[str, Any]:
    """Of one station's trace in [``t0``, ``t1``) (scenario time, s): the share of its rows coupled,
    and (s) how long after ``t1`` it was coupled again (0: coupled at ``t1``; None: never by the end)."""
    t, mode = trace["t_scenario"], trace[f"mode_{side[0]}"]
    inside = (t >= t0) & (t < t1)
    coupled = mode == CouplingMode.COUPLED
    share = float(coupled[inside].mean()) if inside.any() else None
    after = np.nonzero((t >= t1) & coupled)[0]
    first_after = (t >= t1).argmax() if (t >= t1).any() else None
    if not len(after):
        recouple = None
    elif first_after is not None and coupled[first_after] and coupled[inside][-1:].all():
        recouple = 0.0
    else:
        recouple = float(t[after[0]] - t1)
    return {"coupled_share": share, "recoupled_after_s": recouple}


def forged_pool(key_kind: str, session: str, rng: random.Random, n: int = 2000) -> list[bytes]:
    """Forged states (``state``) or forged PINGs (``clock``): right header and length, refused on the MAC."""
    return payloads("forged" if key_kind == "state" else "ping-forged", session, {}, rng, n)


def missed_in_window(trace: dict[str, np.ndarray], t0: float, t1: float, dt: float) -> int:
    """Grid deadlines with no tick between ``t0`` and ``t1`` (scenario time, s)."""
    t = trace["t_scenario"]
    m = (t[1:] >= t0) & (t[1:] < t1)
    gaps = np.round(np.diff(t) / dt) - 1
    return int(gaps[m].clip(min=0).sum())


def one_run(kind: str | None, rate: float, *, duration: float, port: int, out: Path, seed: int = 5) -> dict[str, Any]:
    """Both daemons, the probe and (unless ``kind`` is None) the flood; the remote's figures."""
    from teleop.shared.runtime.transport.interface import clock_key, state_key
    from teleop.shared.runtime.transport.settings import TransportConfig
    from teleop.shared.runtime.transport.zenoh_transport import Transport

    session = f"flood{port}"
    run_dir = out / f"{kind or 'none'}-{int(rate)}"
    local, remote, start_at, probe = pair_beside_probe(run_dir, duration, port, session)
    sent = 0
    flood_s = 0.0
    flooder = None
    try:
        time.sleep(max(0.0, start_at - 1.0 - time.perf_counter()))
        flooder = Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), listen=(f"tcp/127.0.0.1:{port + 1}",),
                                            session=session))  # fmt: skip
        flooder.open()
        captured: dict[str, list[bytes]] = {"state": [], "ping": []}
        subs = {"state": flooder.subscribe(state_key(session, "local"), 20_000),
                "ping": flooder.subscribe(clock_key(session, "local"), 20_000)}  # fmt: skip
        target = clock_key(session, "local") if kind and kind.startswith("ping") else state_key(session, "local")
        pub = flooder.publisher(target)
        time.sleep(max(0.0, start_at + FROM - 0.2 - time.perf_counter()))
        captured["state"] = [p for p in subs["state"].drain() if len(p) == state_size(2)]
        captured["ping"] = [p for p in subs["ping"].drain() if len(p) == 64 and p[5] == 2]
        pool = payloads(kind, session, captured, random.Random(seed)) if kind else []
        time.sleep(max(0.0, start_at + FROM - time.perf_counter()))
        begin = time.perf_counter()
        if pool and rate > 0:
            batch = max(1, int(rate / 1000))  # one batch a millisecond
            nxt = begin
            while time.perf_counter() < start_at + TO:
                for _ in range(batch):
                    pub.put(pool[sent % len(pool)])
                    sent += 1
                nxt += batch / rate
                pause = nxt - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
        flood_s = time.perf_counter() - begin
        codes = {side: stop_process(p, start_at + duration + 15) for side, p in (("local", local), ("remote", remote))}
    finally:
        if flooder is not None:
            flooder.close()
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
        probe_s = probe_result(probe, run_dir / "probe", 30)
    s = json.loads((run_dir / "remote.summary.json").read_text())
    trace = load_trace(run_dir / "remote.npz")
    link, clock = s["link"], s["auth"]["clock"]
    refused = link["rejected"] + sum(clock.get("rejected_by_reason", {}).values()) + clock.get("replayed", 0)
    refused += link["duplicates"] + link["reordered"]  # (too_old is a part of reordered)
    window = TO - FROM
    return {
        "kind": kind or "none",
        "target_rate": rate,
        "sent_per_s": sent / flood_s if flood_s else 0.0,
        "refused_per_s": refused / window,
        "rejected_by_reason": link["rejected_by_reason"],
        "clock_rejected_by_reason": clock.get("rejected_by_reason", {}),
        "genuine_received": link["received"] - link["duplicates"] - link["reordered"],
        "shed": sum(r.get("shed", 0) for r in link.get("receivers", {}).values()),
        "inbox_overflow": link["inbox_overflow"],
        "missed_in_flood": missed_in_window(trace, FROM, TO, 1e-3),
        "deadlines_in_flood": int(round(window / 1e-3)),
        "missed_ticks": s["missed_ticks"],
        "lateness_us": s["lateness_us"],
        "cpu_percent": s["cpu_percent"],
        "holds": s["coupling"]["hold_reasons"],
        "mode": s["coupling"]["mode"],
        "codes": codes,
        "probe": {"missed_ticks": probe_s.get("missed_ticks"), "lateness_us": probe_s.get("lateness_us")},
    }


def matrix_run(key_kind: str | None, sessions: int, total: float, *, duration: float, port: int, out: Path,
               seed: int = 5) -> dict[str, Any]:  # fmt: skip
    """Both daemons and the probe; unless ``key_kind`` is None, a flood of ``total`` msg/s from
    ``sessions`` sessions on the local's ``key_kind`` key ("state", "clock") to the remote during
    [FROM, TO); the pair's figures (see the module doc)."""
    from teleop.shared.runtime.transport.interface import clock_key, state_key

    session = f"flood{port}"
    run_dir = out / f"{key_kind or 'none'}-{sessions}"
    local, remote, start_at, probe = pair_beside_probe(run_dir, duration, port, session)
    sent, flood = 0, None
    try:
        if key_kind is not None:
            key = (state_key if key_kind == "state" else clock_key)(session, "local")
            time.sleep(max(0.0, start_at - 1.0 - time.perf_counter()))
            pool = forged_pool(key_kind, session, random.Random(seed))
            flood = Flood(key, pool, total, sessions, port=port, session=session).start(start_at + FROM, start_at + TO)
            sent = flood.join()
        codes = {side: stop_process(p, start_at + duration + 15) for side, p in (("local", local), ("remote", remote))}
    finally:
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
        probe_s = probe_result(probe, run_dir / "probe", 30)
    return pair_figures(run_dir, FROM, TO) | {"key": key_kind or "none", "sessions": sessions if key_kind else 0,
                                               "sent_per_s": sent / (TO - FROM), "codes": codes,
                                               "probe": {"missed_ticks": probe_s.get("missed_ticks"),
                                                         "lateness_us": probe_s.get("lateness_us")}}  # fmt: skip


def pair_figures(run_dir: Path, t0: float, t1: float) -> dict[str, Any]:
    """From both summaries and traces of a run: each station's coupled share of [t0, t1) and its
    re-coupling time, and the remote's age guard, refusals, drops, holds, reflexes and CPU."""
    s = {side: json.loads((run_dir / f"{side}.summary.json").read_text()) for side in ("local", "remote")}
    traces = {side: load_trace(run_dir / f"{side}.npz") for side in ("local", "remote")}
    win = {side: window_figures(traces[side], side, t0, t1) for side in ("local", "remote")}
    r = s["remote"]
    link = r["link"]
    shares = [w["coupled_share"] for w in win.values() if w["coupled_share"] is not None]
    backs = [w["recoupled_after_s"] for w in win.values()]
    return {
        "coupled_share": min(shares) if len(shares) == 2 else None,
        "recoupled_after_s": None if None in backs else max(b for b in backs if b is not None),
        "window": win,
        "age_guard": link.get("age_guard", {}),
        "receivers": link.get("receivers", {}),
        "rejected_mac": link["rejected_by_reason"].get("mac", 0)
        + r["auth"]["clock"].get("rejected_by_reason", {}).get("mac", 0),
        "holds": {side: {k: v for k, v in s[side]["coupling"]["hold_reasons"].items() if v} for side in s},
        "latched": {side: s[side]["coupling"]["safety"]["latched"] for side in s},
        "trips": {side: {k: v for k, v in s[side]["coupling"]["safety"]["trips"].items() if v} for side in s},
        "cpu_percent": {side: s[side]["cpu_percent"] for side in s},
        "missed_in_flood": missed_in_window(traces["remote"], t0, t1, 1e-3),
        "exit_codes": {side: s[side]["exit_code"] for side in s},
    }


def matrix_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| flood (to the remote) | sent/s | coupled share of the flood (min of both) | re-coupled after (s) | largest age used (ms) | too old / no offset | ring dropped / shed | MAC refusals | holds (local; remote) | CPU % (local / remote) | missed (remote) | probe missed / p99 (us) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|",
    ]  # fmt: skip
    for r in rows:
        g, rx = r["age_guard"], r["receivers"]
        key = r["key"] if r["key"] == "none" else "state" if r["key"] == "state" else "clock"
        ring = rx.get(key, {}) if key != "none" else {}
        holds = "; ".join(", ".join(f"{k} {v}" for k, v in h.items()) or "0" for h in r["holds"].values())
        p = r["probe"]
        p99 = (p.get("lateness_us") or {}).get("p99")
        share = r["coupled_share"]
        lines.append(
            f"| {r['key']} x {r['sessions']} | {r['sent_per_s']:.0f} | {'-' if share is None else f'{100 * share:.1f} %'} | "
            f"{r['recoupled_after_s']} | {g.get('max_admitted_age_ms')} | {g.get('too_old_at_arrival')} / {g.get('no_offset')} | "
            f"{ring.get('ring_dropped', '-')} / {ring.get('shed', '-')} | {r['rejected_mac']} | {holds} | "
            f"{r['cpu_percent']['local']:.0f} / {r['cpu_percent']['remote']:.0f} | {r['missed_in_flood']} | "
            f"{p.get('missed_ticks')} / {'-' if p99 is None else f'{p99:.0f}'} |"
        )  # fmt: skip
    return "\n".join(lines)


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| flood (to the remote) | sent/s | refused/s | missed deadlines in the 3.5 s flood (of 3500) | lateness p99 (us) | probe missed / p99 (us) | remote CPU % | genuine received | holds |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]  # fmt: skip
    for r in rows:
        holds = ", ".join(f"{k} {v}" for k, v in r["holds"].items() if v) or "0"
        p = r["probe"]
        p99 = (p.get("lateness_us") or {}).get("p99")
        late = (r["lateness_us"] or {}).get("p99")
        lines.append(
            f"| {r['kind']} {int(r['target_rate'])}/s | {r['sent_per_s']:.0f} | {r['refused_per_s']:.0f} | {r['missed_in_flood']} | "
            f"{late:.0f} | {p.get('missed_ticks')} / {p99:.0f} | {r['cpu_percent']:.0f} | {r['genuine_received']} | {holds} |"
            if late is not None and p99 is not None else f"| {r['kind']} | - | - | - | - | - | - | - | {holds} |"
        )  # fmt: skip
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "python -m teleop.tools.bench.flood",
        "What a flood of refused messages costs a station daemon: both daemons as processes on loopback, "
        "a third process floods garbage or forged messages, and the lateness is compared with a quiet run.",
        "python -m teleop.tools.bench.flood --duration 6 --rates 5000,20000 --out out/flood",
    )
    p.add_argument("--out", default=None, help="keep the runs and flood.json here (default: a temporary folder)")
    p.add_argument("--duration", type=float, default=6.0, help="seconds per run (the flood is 1.5-5 s)")
    p.add_argument("--rates", default="5000,20000", help="flood rates for garbage and forged (msg/s, comma-separated)")
    p.add_argument("--kinds", default=",".join(KINDS), help=f"kinds to run ({', '.join(KINDS)})")
    p.add_argument("--port", type=int, default=17861, help="TCP port the remote listens on")
    p.add_argument("--matrix", action="store_true", help="instead: state and clock key, from --sessions flooders")
    p.add_argument("--sessions", default="1,2,4", help="--matrix: flooding sessions per run (comma-separated)")
    p.add_argument("--total", type=float, default=20_000.0, help="--matrix: msg/s of all flooding sessions together")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-flood-"))
    out.mkdir(parents=True, exist_ok=True)
    if args.matrix:
        plan_m: list[tuple[str | None, int]] = [(None, 0)]
        plan_m += [(k, int(n)) for k in ("state", "clock") for n in args.sessions.split(",") if n]
        rows_m = []
        for i, (key, n) in enumerate(plan_m):
            rows_m.append(matrix_run(key, n, args.total, duration=args.duration, port=args.port + 4 * i, out=out))
            print(json.dumps(rows_m[-1]), flush=True)
        (out / "flood-matrix.json").write_text(json.dumps(rows_m, indent=2))
        print(matrix_table(rows_m))
        return 0
    rates = [float(r) for r in args.rates.split(",") if r]
    plan: list[tuple[str | None, float]] = [(None, 0.0)]
    plan += [(k, r) for k in args.kinds.split(",") for r in (rates if k in ("garbage", "forged") else rates[-1:])]
    rows = []
    for i, (kind, rate) in enumerate(plan):
        rows.append(one_run(kind, rate, duration=args.duration, port=args.port + 4 * i, out=out))
        print(json.dumps(rows[-1]), flush=True)
    (out / "flood.json").write_text(json.dumps(rows, indent=2))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
