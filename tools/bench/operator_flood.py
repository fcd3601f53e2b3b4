"""``python -m teleop.tools.bench.operator_flood``: what a set-point flood costs the local station's tick.

Both daemons as processes (loopback, a fresh pair key, ``teleop-local --operator zenoh``), a
genuine operator (50 Hz, signed) throughout, and during ``[FROM, TO)`` s a third Zenoh peer
putting set-points at ``--rate`` per second: ``forged`` (end-effector targets sealed with another
key: refused on the MAC) or ``signed`` (sealed with the operator key, within the clock window, each
needing inverse kinematics: at most ``max_rate`` taken, the rest refused as ``rate`` or
``out_of_order``). Per run, from the local's summary: the tick's step cost p50 / p99 (us, the
whole run; the flood covers most of it), missed deadlines, what the gate refused. A run without
flood comes first. Prints a Markdown table and writes JSON.

    python -m teleop.tools.bench.operator_flood --out out/bench-operator-flood [--rate 10000]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

from teleop.shared.core.operator_input import encode_setpoint
from teleop.shared.protocol.wire import Authenticator, seal
from teleop.shared.runtime.cli import command_parser
from teleop.shared.runtime.keys import read_key_file
from teleop.tools.demo import build_parser as demo_parser
from teleop.tools.pair import KEY_FILE, start_pair, stop_process

FROM, TO = 0.5, 4.5
KINDS = ("forged", "signed")


def one_run(kind: str | None, rate: float, *, duration: float, port: int, out: Path) -> dict[str, Any]:
    """Both daemons, the genuine operator and (unless ``kind`` is None) the flood; the local's figures."""
    from teleop.shared.runtime.transport.interface import operator_key
    from teleop.shared.runtime.transport.settings import TransportConfig
    from teleop.shared.runtime.transport.zenoh_transport import Transport

    session = f"opflood{port}"
    run_dir = out / (kind or "none")
    args = demo_parser().parse_args(["--scenario", "paper-law2", "--duration", str(duration), "--viewer", "none",
                                     "--out", str(run_dir), "--port", str(port), "--session", session])  # fmt: skip
    local, remote, start_at = start_pair(args, extra_local=["--operator", "zenoh"])
    op = Authenticator(read_key_file(run_dir / KEY_FILE), session).derived("operator")
    wrong = Authenticator(bytes(32), session).derived("operator")
    key = operator_key(session, "setpoint")
    sent = genuine = 0
    peer = Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), listen=(f"tcp/127.0.0.1:{port + 1}",),
                                     session=session))  # fmt: skip
    peer.open()
    try:
        pub = peer.publisher(key)
        time.sleep(max(0.0, start_at - time.perf_counter()))
        batch = max(1, int(rate / 1000))
        nxt = time.perf_counter()
        next_genuine = nxt
        while (now := time.perf_counter()) < start_at + duration - 0.2:
            wall = time.time()
            if now >= next_genuine:
                pub.put(seal(encode_setpoint(wall, x=(0.5, 0.9)), op, key))
                genuine += 1
                next_genuine += 0.02
            if kind is not None and start_at + FROM <= now < start_at + TO:
                for i in range(batch):
                    x = (0.4 + 1e-4 * (sent % 1000), 0.8)
                    pub.put(seal(encode_setpoint(wall + 1e-7 * i, x=x), op if kind == "signed" else wrong, key))
                    sent += 1
                nxt += batch / rate
            else:
                nxt = now + 0.001
            time.sleep(max(0.0, min(nxt, next_genuine) - time.perf_counter()))
        codes = {side: stop_process(p, start_at + duration + 15) for side, p in (("local", local), ("remote", remote))}
    finally:
        peer.close()
    s = json.loads((run_dir / "local.summary.json").read_text())
    cost, opst = s["step_cost_us"], s["operator"]
    return {"kind": kind or "none", "rate_hz": rate if kind else 0.0, "sent": sent, "genuine_sent": genuine,
            "exit_codes": codes, "step_cost_p50_us": cost.get("p50"), "step_cost_p99_us": cost.get("p99"),
            "missed_ticks": s["missed_ticks"], "accepted": opst["accepted"], "received": opst["received"],
            "rejected_by_reason": opst["rejected_by_reason"], "out_of_order": opst["out_of_order"],
            "mode": s["coupling"]["mode"]}  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = command_parser("teleop.tools.bench.operator_flood", "What a set-point flood costs the local station's tick.",
                       "python -m teleop.tools.bench.operator_flood --out out/bench-operator-flood")  # fmt: skip
    p.add_argument("--out", default=None, help="output directory (default: a temporary one)")
    p.add_argument("--rate", type=float, default=10_000.0, help="flood set-points per second (default 10000)")
    p.add_argument("--duration", type=float, default=5.0, help="seconds of station time per run (default 5)")
    p.add_argument(
        "--port", type=int, default=7640, help="the remote's port; the flooder listens on PORT+1 (default 7640)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args: argparse.Namespace = p.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-operator-flood-"))
    rows = [one_run(kind, args.rate, duration=args.duration, port=args.port, out=out) for kind in (None, *KINDS)]
    out.mkdir(parents=True, exist_ok=True)
    (out / "operator_flood.json").write_text(json.dumps(rows, indent=2))
    print("| flood | sent/s | step cost p50 us | p99 us | missed | accepted of screened | genuine sent | refused |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        refused = ", ".join(f"{k} {v}" for k, v in sorted(r["rejected_by_reason"].items())) or "-"
        print(
            f"| {r['kind']} | {r['sent'] / (TO - FROM):.0f} | {r['step_cost_p50_us']:.1f} | {r['step_cost_p99_us']:.1f} "
            f"| {r['missed_ticks']} | {r['accepted']} of {r['received']} | {r['genuine_sent']} | {refused} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
