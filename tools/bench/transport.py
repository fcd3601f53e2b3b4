"""``teleop-bench-transport``: loopback round trip, raw UDP vs Zenoh, paced like the control tick.

Per variant a fresh pair of processes (Zenoh reads ``ZENOH_RUNTIME`` once per process): an echo
server and a pinger that sends one message a tick (sleep, then spin the last ~100 us) while a
receiver thread stamps each echo. Variants: ``udp`` (raw datagrams), ``zenoh`` (the project's
Transport, peer over tcp/127.0.0.1, default runtime), ``zenoh-lowlat`` (ZENOH_RUNTIME merged).
They run back to back (``--rounds`` repeats the cycle), each round after an idle pacing probe.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from teleop.shared.runtime.cli import command_parser

if TYPE_CHECKING:  # imported where used: Zenoh reads ZENOH_RUNTIME when it is first imported
    from teleop.shared.runtime.transport.zenoh_transport import Transport

from teleop.shared.histogram import percentiles

VARIANTS = ("udp", "zenoh", "zenoh-lowlat")
PING_KEY = "bench/transport/ping"
PONG_KEY = "bench/transport/pong"
_HEADER = struct.Struct("<QQ")  # sequence, send time [ns, perf_counter_ns]
SPIN_S = 100e-6


def wait_until(deadline: float) -> float:
    """Sleep until ~100 us before ``deadline`` (perf_counter s), spin the rest; return lateness."""
    remaining = deadline - time.perf_counter() - SPIN_S
    if remaining > 0:
        time.sleep(remaining)
    # Pure spin (holds the GIL for <= ~100 us; time.sleep(0) would cost the 50 us timer slack)
    while (now := time.perf_counter()) < deadline:
        pass
    return now - deadline


def percentiles_us(samples: Sequence[int] | Sequence[float], scale: float = 1e-3) -> dict:
    """``n`` and p50 / p99 / p99.9 / max of ``samples`` in microseconds, to 0.1 us (``scale`` converts to us)."""
    p = percentiles(samples)
    return {"n": len(samples)} | {k: None if v is None else round(v * scale, 1) for k, v in p.items()}


def idle_probe(seconds: float, rate: float) -> dict:
    """The shared idle probe at ``rate``: its lateness p50 / p99 / p99.9 / max [us] and ``missed_ticks``."""
    from teleop.shared.runtime.pacing import idle_probe as probe

    s = probe(seconds, 1.0 / rate, spin_s=SPIN_S)
    return {k: None if v is None else round(v, 1) for k, v in s["lateness_us"].items()} | {
        "missed_ticks": s["missed_ticks"]
    }


def echo_udp(port: int) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    print(f"ready {sock.getsockname()[1]}", flush=True)
    while True:
        data, addr = sock.recvfrom(65535)
        sock.sendto(data, addr)


def _zenoh_transport(variant: str, *, listen: str | None = None, connect: str | None = None) -> Transport:
    from teleop.shared.runtime.transport.settings import TransportConfig
    from teleop.shared.runtime.transport.zenoh_transport import Transport

    tx_queue = os.environ.get("TELEOP_BENCH_TX_QUEUE")
    cfg = TransportConfig(
        tx_queue_real_time=int(tx_queue) if tx_queue else TransportConfig.tx_queue_real_time,
        listen=(listen,) if listen else (),
        connect=(connect,) if connect else (),
        session="bench",
        low_latency_runtime=variant == "zenoh-lowlat",
    )
    return Transport(cfg)


def echo_zenoh(variant: str, port: int) -> None:
    import zenoh

    t = _zenoh_transport(variant, listen=f"tcp/127.0.0.1:{port}")
    t.open()
    pub = t.publisher(PONG_KEY)
    sub = t.session.declare_subscriber(PING_KEY, zenoh.handlers.FifoChannel(4096))
    print(f"ready {port}", flush=True)
    while True:
        sample = sub.recv()  # blocks with the GIL released
        pub.put(sample.payload.to_bytes())


def ping(variant: str, port: int, *, seconds: float, rate: float, size: int, warmup: float) -> dict:
    period = 1.0 / rate
    n_warm = int(warmup * rate)
    n = n_warm + int(seconds * rate)
    recv_ns = [0] * n
    sent_ns = [0] * n
    pad = b"\0" * max(0, size - _HEADER.size)

    def record(payload: bytes) -> None:
        now = time.perf_counter_ns()
        seq, _t = _HEADER.unpack_from(payload)
        if 0 <= seq < n and recv_ns[seq] == 0:
            recv_ns[seq] = now

    send: Callable[[bytes], object]
    recv: Callable[[], bytes]
    if variant == "udp":
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.connect(("127.0.0.1", port))
        send, recv, closer = sock.send, lambda: sock.recv(65535), sock.close
    else:
        import zenoh

        t = _zenoh_transport(variant, connect=f"tcp/127.0.0.1:{port}")
        t.open()
        pub = t.publisher(PING_KEY)
        sub = t.session.declare_subscriber(PONG_KEY, zenoh.handlers.FifoChannel(4096))
        end = time.monotonic() + 5.0
        while not pub.matching and time.monotonic() < end:
            time.sleep(0.001)
        if not pub.matching:
            raise RuntimeError("echo server never matched")
        send, recv, closer = pub.put, lambda: sub.recv().payload.to_bytes(), t.close

    def rx() -> None:
        try:
            while True:
                record(recv())
        except Exception:  # OSError or zenoh.ZError once the socket or session closes
            return

    threading.Thread(target=rx, daemon=True).start()

    late: list[float] = []
    t0 = time.perf_counter() + 0.01
    for k in range(n):
        late.append(wait_until(t0 + k * period))
        now = time.perf_counter_ns()
        sent_ns[k] = now
        send(_HEADER.pack(k, now) + pad)
    time.sleep(0.2)  # grace for the last replies
    closer()

    rtt = [recv_ns[k] - sent_ns[k] for k in range(n_warm, n) if recv_ns[k]]
    lost = (n - n_warm) - len(rtt)
    return {
        "variant": variant,
        "rtt_ns": rtt,
        "lost": lost,
        "sent": n - n_warm,
        "pacing_late_us": percentiles_us(late[n_warm:], scale=1e6),
        "runtime": os.environ.get("ZENOH_RUNTIME", ""),
    }


def _child(args: list[str], tx_queue: int | None = None) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if tx_queue is not None:
        env["TELEOP_BENCH_TX_QUEUE"] = str(tx_queue)
    return subprocess.Popen(
        [sys.executable, "-m", "teleop.tools.bench.transport", *args], env=env, stdout=subprocess.PIPE, text=True
    )


def run_variant(
    variant: str, *, seconds: float, rate: float, size: int, port_base: int, tx_queue: int | None = None
) -> dict:
    from teleop.tools.pair import port_is_free

    port = 0 if variant == "udp" else next((p for p in range(port_base, port_base + 200) if port_is_free(p)), -1)
    if port < 0:
        raise RuntimeError(f"no free TCP port from {port_base}")
    echo = _child(["--role", "echo", "--variant", variant, "--port", str(port)], tx_queue)
    try:
        assert echo.stdout is not None
        line = echo.stdout.readline().split()
        if not line or line[0] != "ready":
            raise RuntimeError(f"{variant} echo server did not start")
        port = int(line[1])
        pinger = _child(["--role", "ping", "--variant", variant, "--port", str(port), "--seconds", str(seconds),
                         "--rate", str(rate), "--size", str(size)], tx_queue)  # fmt: skip
        out, _ = pinger.communicate(timeout=seconds + 30)
        if pinger.returncode != 0:
            raise RuntimeError(f"{variant} pinger failed (exit {pinger.returncode})")
        return json.loads(out.strip().splitlines()[-1])
    finally:
        echo.terminate()
        try:
            echo.wait(timeout=5)
        except subprocess.TimeoutExpired:
            echo.kill()
            echo.wait()


def measure(
    variants: Sequence[str], rounds: int, probe_s: float, errors: list[str] | None, log: bool, **run: Any
) -> dict:
    """``rounds`` of an idle probe then each variant (:func:`run_variant` with ``run``): their :func:`summarise`.
    A variant that fails is raised, or, with an ``errors`` list, noted there and dropped."""
    results: dict[str, list[dict]] = {v: [] for v in variants}
    probes = []
    port_base = run.pop("port_base")
    for r in range(rounds):
        probes.append(idle_probe(probe_s, run["rate"]))
        for i, variant in enumerate(variants):
            if variant not in results:
                continue
            if log:
                print(f"round {r + 1}: {variant} ...", file=sys.stderr, flush=True)
            try:
                results[variant].append(run_variant(variant, port_base=port_base + i, **run))
            except Exception as exc:
                if errors is None:
                    raise
                results.pop(variant)
                errors.append(f"{variant}: {exc}")
    return summarise(results, probes)


def summarise(results: dict[str, list[dict]], probes: list[dict]) -> dict:
    summary: dict[str, Any] = {"variants": {}, "idle_probe_late_us": probes}
    for variant, runs in results.items():
        rtt = [x for r in runs for x in r["rtt_ns"]]
        stats = percentiles_us(rtt)
        summary["variants"][variant] = {
            "rtt_us": stats,
            "one_way_us": {k: (round(v / 2, 1) if isinstance(v, float) else v) for k, v in stats.items()},
            "lost": sum(r["lost"] for r in runs),
            "sent": sum(r["sent"] for r in runs),
            "pacing_late_us": [r["pacing_late_us"] for r in runs],
        }
    udp = summary["variants"].get("udp")
    ratios = {}
    for variant, v in summary["variants"].items():
        if variant == "udp" or udp is None or not udp["rtt_us"]["n"] or not v["rtt_us"]["n"]:
            continue
        ratios[variant] = {q: round(v["rtt_us"][q] / udp["rtt_us"][q], 1) for q in ("p50", "p99", "p999", "max")}
    summary["ratio_to_udp"] = ratios
    return summary


#: The console table's columns and their widths; the first is left-aligned, the others right.
_HEADS = ("variant", "n", "lost", "p50", "p99", "p99.9", "max", "1-way p50", "1-way p99", "pace p99")
_WIDTHS = (13, 6, 5, 8, 8, 8, 8, 9, 9, 8)


def _line(cells: Sequence[Any]) -> str:
    return " ".join(format(c, f"{'>' if i else '<'}{w}") for i, (c, w) in enumerate(zip(cells, _WIDTHS, strict=True)))


def print_table(summary: dict, *, seconds: float, rate: float, size: int, rounds: int) -> None:
    load = summary.get("params", {}).get("loadavg_before")
    print(f"loopback round trip, {rate:g} Hz, {size} B, {seconds:g} s x {rounds} round(s)")
    if load:
        print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    for i, p in enumerate(summary["idle_probe_late_us"]):
        print(f"idle probe before round {i + 1}: late p50 {p['p50']} p99 {p['p99']} max {p['max']} us")
    print(head := _line(_HEADS))
    print("-" * len(head))
    for variant, v in summary["variants"].items():
        r = {k: ("-" if x is None else x) for k, x in v["rtt_us"].items()}
        o = {k: ("-" if x is None else x) for k, x in v["one_way_us"].items()}
        pace = max((p["p99"] or 0.0) for p in v["pacing_late_us"])
        print(_line([variant, r["n"], v["lost"], r["p50"], r["p99"], r["p999"], r["max"], o["p50"], o["p99"], pace]))
    print("(round trip and one-way = RTT/2 in us; 'pace p99' = pinger's own wake-up lateness)")
    for variant, q in summary["ratio_to_udp"].items():
        print(f"{variant}/udp: p50 x{q['p50']}  p99 x{q['p99']}  p99.9 x{q['p999']}  max x{q['max']}")


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-bench-transport",
        "Loopback round trip, raw UDP vs Zenoh, paced like the control tick: a fresh pair of processes per "
        "variant, an idle probe per round, medians and tails side by side.",
        ["teleop-bench-transport --seconds 5 --rounds 2", "teleop-bench-transport --variants udp,zenoh-peer --json"],
    )
    p.add_argument("--seconds", type=float, default=5.0, help="measured time per variant [s]")
    p.add_argument("--rate", type=float, default=1000.0, help="ping rate [Hz]")
    p.add_argument("--size", type=int, default=96, help="payload size [bytes] (>= 16)")
    p.add_argument("--rounds", type=int, default=1, help="repeat the variant cycle N times")
    p.add_argument("--warmup", type=float, default=0.5, help="discarded start of each run [s]")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {', '.join(VARIANTS)}")
    p.add_argument("--port-base", type=int, default=7460, help="first TCP port for Zenoh")
    p.add_argument("--probe-seconds", type=float, default=1.0, help="idle probe per round [s]")
    p.add_argument(
        "--tx-queue", type=int, default=None,
        help="Zenoh REAL_TIME tx queue size [batches, 1-16] (default: TransportConfig's; zenoh's is 2)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--role", choices=("echo", "ping"), help=argparse.SUPPRESS)
    p.add_argument("--variant", choices=VARIANTS, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.role == "echo":
        with contextlib.suppress(KeyboardInterrupt):
            echo_udp(args.port) if args.variant == "udp" else echo_zenoh(args.variant, args.port)
        return 0
    if args.role == "ping":
        res = ping(args.variant, args.port, seconds=args.seconds, rate=args.rate, size=args.size, warmup=args.warmup)
        print(json.dumps(res), flush=True)
        return 0

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown or args.size < _HEADER.size or args.rate <= 0 or args.seconds <= 0:
        print(f"bad arguments (unknown variants {unknown}?)", file=sys.stderr)
        return 2
    load_before = [round(x, 2) for x in os.getloadavg()]
    run = {k: getattr(args, k) for k in ("seconds", "rate", "size", "port_base", "tx_queue")}
    summary = measure(variants, args.rounds, args.probe_seconds, None, not args.json, **run)
    params = {k: getattr(args, k) for k in ("seconds", "rate", "size", "rounds")}
    summary["params"] = params | {"cpus": os.cpu_count(), "tx_queue": args.tx_queue, "loadavg_before": load_before}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print_table(summary, seconds=args.seconds, rate=args.rate, size=args.size, rounds=args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
