"""``python -m teleop.tools.bench_flood``: what a flood of refused messages costs a station daemon.

Both daemons run as processes (loopback, a fresh pair key); during ``[FROM, TO)`` s a third Zenoh
peer sends one kind of message at a target rate to the key the remote listens on: ``garbage``
(random bytes), ``forged`` (right header and length, tagged with the public key: refused on the
MAC), ``version1`` (a version-1 state with its CRC), ``replay`` (genuine states captured a second
earlier: booked as too old or duplicates), ``ping-forged`` and ``ping-replay`` (the same for PINGs on
the clock key). Per run, from the remote's summary and trace: missed deadlines in the flood window,
lateness, refusals per second, genuine samples, overflows, holds, beside an idle probe process over
the same window; a run without flood comes first. Prints a Markdown table and writes JSON.

    python -m teleop.tools.bench_flood --out out/bench-flood [--duration 6] [--rates 5000,20000]
"""

from __future__ import annotations

import argparse
import json
import random
import struct
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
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
    args = demo_parser().parse_args(["--scenario", "paper-law2", "--duration", str(duration), "--viewer", "none",
                                     "--out", str(run_dir), "--port", str(port), "--session", session])  # fmt: skip
    local, remote, start_at = start_pair(args)
    probe = start_probe(duration, start_at, run_dir / "probe")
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
        "throttled_s": link.get("receiver_throttled_s"),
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
        "python -m teleop.tools.bench_flood",
        "What a flood of refused messages costs a station daemon: both daemons as processes on loopback, "
        "a third process floods garbage or forged messages, and the lateness is compared with a quiet run.",
        "python -m teleop.tools.bench_flood --duration 6 --rates 5000,20000 --out out/flood",
    )
    p.add_argument("--out", default=None, help="keep the runs and flood.json here (default: a temporary folder)")
    p.add_argument("--duration", type=float, default=6.0, help="seconds per run (the flood is 1.5-5 s)")
    p.add_argument("--rates", default="5000,20000", help="flood rates for garbage and forged (msg/s, comma-separated)")
    p.add_argument("--kinds", default=",".join(KINDS), help=f"kinds to run ({', '.join(KINDS)})")
    p.add_argument("--port", type=int, default=17861, help="TCP port the remote listens on")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-flood-"))
    out.mkdir(parents=True, exist_ok=True)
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
