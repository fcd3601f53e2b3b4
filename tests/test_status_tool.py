"""``teleop-status``: two running pairs (one through a router) listed; mTLS rules for the status key."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from subprocess import PIPE
from typing import Any

import pytest
from teleop.shared.runtime.security import station_access_control, transport_from_args
from teleop.shared.runtime.status import STATUS_FIELDS, encode_status
from teleop.shared.runtime.transport.interface import liveliness_key, status_key
from teleop.shared.runtime.transport.settings import TransportConfig
from teleop.shared.runtime.transport.zenoh_transport import Transport
from teleop.tools.certs import main as certs_main
from teleop.tools.certs import make_cert
from teleop.tools.status import Listener, build_parser, config_from_args

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Done:
    """A finished ``teleop-status`` run: its exit code and output (as ``subprocess.run`` gives them)."""

    proc: subprocess.Popen[str]
    stdout: str
    stderr: str

    @property
    def returncode(self) -> int:
        return int(self.proc.returncode)


def status_cmd(*argv: str) -> list[str]:
    return [sys.executable, "-m", "teleop.tools.status", *argv]


@pytest.mark.serial
@pytest.mark.multiprocess
def test_teleop_status_lists_two_pairs_one_through_a_router(tmp_path: Path, free_port: Any) -> None:
    """Pair A peer-to-peer (the remote listens), pair B through a teleop-router; one
    teleop-status connected to A's remote and to the router finds all four stations."""
    from teleop.tools.demo import build_parser as demo_parser
    from teleop.tools.pair import meeting, send_stop, start_pair, start_router, stop_process

    port_a, port_router, duration = free_port(), free_port(), 120.0  # stopped once the queries are done

    def args(session: str, out: Path) -> Any:
        return demo_parser().parse_args(["--duration", str(duration), "--viewer", "none", "--out", str(out),
                                          "--port", str(port_a), "--session", session])  # fmt: skip

    router = start_router(f"tcp/127.0.0.1:{port_router}", [])
    placements = {"pairA": meeting(f"tcp/127.0.0.1:{port_a}", router=False),
                  "pairB": meeting(f"tcp/127.0.0.1:{port_router}", router=True)}  # fmt: skip
    pairs: dict[str, Any] = {}
    procs: list[Any] = []
    try:
        # The two pairs start side by side (each start_pair waits for its own pair's ready lines:
        # ~2-5 s of imports each, overlapped here); each pair's processes are kept at once, so a
        # failing start of one never leaves the other running.
        with ThreadPoolExecutor(2) as pool:  # waits for both starts, also when one fails
            futures = {s: pool.submit(start_pair, args(s, tmp_path / s[-1].lower()), placement=placements[s])
                       for s in placements}  # fmt: skip
        for session, future in futures.items():
            if future.exception() is None:
                pairs[session] = future.result()
                procs += list(pairs[session][:2])
        for future in futures.values():
            future.result()  # the first failed start, raised once every started process is in procs
        a, b = pairs["pairA"], pairs["pairB"]
        # The two queries that need the stations alive run side by side inside the pairs' run,
        # from 1 s after the later pair's first tick (their own start-ups, ~1 s, come before they
        # listen: they see both pairs coupled and each station's status records); the pairs are
        # then stopped (SIGTERM: a clean stop), and the query that finds nothing needs no station
        # and runs after.
        time.sleep(max(0.0, max(a[2], b[2]) + 1.0 - time.perf_counter()))
        listed_p = subprocess.Popen(status_cmd("--connect", f"tcp/127.0.0.1:{port_a}", "--connect", f"tcp/127.0.0.1:{port_router}",
                                               "--json", "--wait", "2.5"), stdout=PIPE, stderr=PIPE, text=True, cwd=ROOT)  # fmt: skip
        table_p = subprocess.Popen(status_cmd("--mode", "client", "--connect", f"tcp/127.0.0.1:{port_router}", "--watch",
                                              "--count", "2", "--every", "0.5", "--wait", "1.5", "--session", "pairB"),
                                   stdout=PIPE, stderr=PIPE, text=True, cwd=ROOT)  # fmt: skip
        listed = Done(listed_p, *listed_p.communicate(timeout=60))
        table = Done(table_p, *table_p.communicate(timeout=60))
        alive_until = time.perf_counter()
        for p in procs:  # SIGTERM all four at once: each then writes its trace and summary, side by side
            send_stop(p)
        codes = [stop_process(p, time.perf_counter() + 30.0) for p in procs]
        nothing = subprocess.run(status_cmd("--mode", "client", "--connect", f"tcp/127.0.0.1:{port_router}", "--session",
                                            "nosuch", "--wait", "1.5"), capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        router.terminate()
        router.wait(timeout=10)
    assert codes == [0, 0, 0, 0]
    assert alive_until < min(a[2], b[2]) + duration, "the status queries outlasted the pairs: the test proves nothing"
    assert listed.returncode == 0, listed.stderr
    assert listed.stdout.count("\n") == 1, listed.stdout  # one JSON document, nothing else on stdout
    rows = json.loads(listed.stdout)["stations"]
    found = {(r["session"], r["side"]): r for r in rows}
    assert set(found) == {("pairA", "local"), ("pairA", "remote"), ("pairB", "local"), ("pairB", "remote")}, rows
    for (session, side), r in found.items():
        assert r["alive"] and not r["stale"] and set(STATUS_FIELDS) <= set(r), r
        assert r["mode"] in ("ramping", "coupled", "holding") and r["scenario"] == "paper-law2" and r["dof"] == 2
        assert r["rate_hz"] is None or 0 < r["rate_hz"] <= 1010  # ticks run in its last second: never above the grid
        summary = json.loads((tmp_path / ("a" if session == "pairA" else "b") / f"{side}.summary.json").read_text())
        assert r["epoch"] == f"{summary['epoch']:016x}"  # the very daemons that ran
    assert table.returncode == 0, table.stderr
    blocks = [b for b in table.stdout.strip().split("\n\n") if b.strip()]
    assert len(blocks) == 2 and all(b.startswith("SESSION") for b in blocks), table.stdout
    assert all("pairB" in b and "pairA" not in b and b.count("alive") == 2 for b in blocks), table.stdout
    assert nothing.returncode == 1 and "no station found" in nothing.stderr and "(session nosuch)" in nothing.stderr


@pytest.mark.multiprocess
def test_teleop_status_flags_are_checked() -> None:
    proc = subprocess.run(status_cmd("--wait", "-1"), capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and proc.stderr.strip() == "teleop-status: --wait must be > 0, got -1"
    args = build_parser().parse_args(["--connect", "tcp/10.0.0.2:7447"])
    cfg = config_from_args(args)
    assert cfg.mode == "peer" and cfg.connect == ("tcp/10.0.0.2:7447",) and cfg.listen == ("tcp/127.0.0.1:0",)
    assert config_from_args(build_parser().parse_args(["--mode", "client", "--connect", "tcp/r:7447"])).listen == ()


def record(side: str, session: str, mode: str) -> Callable[[], bytes]:
    """A station's status record, as it publishes one a second: each call a fresh one (its
    ``uptime_s`` grows, as a daemon's does: the board drops a record not newer than the last),
    sealed (here under the public key's status key)."""
    from teleop.shared.protocol.wire import insecure, seal

    def fresh() -> bytes:
        rec: dict[str, Any] = dict.fromkeys(STATUS_FIELDS) | {"v": 2, "side": side, "session": session, "mode": mode,
                                                              "epoch": "00", "uptime_s": time.perf_counter()}  # fmt: skip
        return seal(
            encode_status(rec), insecure(session).derived("operator").derived("status"), status_key(session, side)
        )

    return fresh


def poll_until(listener: Listener, pubs: list[tuple[Any, Callable[[], bytes]]], seconds: float = 1.5) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        for pub, payload in pubs:
            pub.put(payload())
        listener.poll()
        time.sleep(0.05)


@pytest.mark.serial
def test_over_mtls_through_a_router_each_status_key_is_its_stations_alone(tmp_path: Path, free_port: Any) -> None:
    """Real Zenoh sessions with mutual TLS: the router (teleop-certs --router config), the two
    stations in client mode (their --tls-dir rules), teleop-status with its certificate.
    Forgeries: the local's certificate putting the remote's status, an intruder (right CA,
    another name) putting the local's: neither reaches teleop-status."""
    d = tmp_path / "certs"
    session = "lab5"
    assert certs_main([str(d), "--router", "--session", session]) == 0
    make_cert(d, "teleop-intruder")
    ep = f"tls/127.0.0.1:{free_port()}"
    router = Transport(
        TransportConfig(mode="router", config_file=str(d / "router.json"), listen=(ep,), session=session)
    )
    router.open()
    opened = [router]
    try:

        def station(side: str) -> Transport:
            from teleop.shared.runtime.daemon_cli import build_parser as daemon_parser

            a = daemon_parser(side).parse_args(
                ["--mode", "client", "--connect", ep, "--tls-dir", str(d), "--session", session]
            )
            t = Transport(transport_from_args(a, side))
            t.open()
            opened.append(t)
            return t

        local, remote = station("local"), station("remote")
        intruder = Transport(TransportConfig(mode="client", connect=(ep,), session=session, root_ca=str(d / "ca.pem"),
                                             cert=str(d / "teleop-intruder.pem"), key=str(d / "teleop-intruder.key"),
                                             enable_mtls=True))  # fmt: skip
        intruder.open()
        opened.append(intruder)
        monitor = Transport(config_from_args(build_parser().parse_args(["--mode", "client", "--connect", ep, "--tls-dir",
                                                                        str(d), "--session", session])))  # fmt: skip
        monitor.open()
        opened.append(monitor)
        listener = Listener(monitor, session)
        tokens = [
            local.declare_token(liveliness_key(session, "local")),
            remote.declare_token(liveliness_key(session, "remote")),
        ]
        time.sleep(0.5)
        pubs = [
            (local.publisher(status_key(session, "local")), record("local", session, "coupled")),
            (remote.publisher(status_key(session, "remote")), record("remote", session, "coupled")),
            (local.publisher(status_key(session, "remote")), record("remote", session, "FORGED")),
            (intruder.publisher(status_key(session, "local")), record("local", session, "FORGED")),
        ]
        poll_until(listener, pubs)
        rows = listener.rows(session, 3.0)
        for tok in tokens:
            tok.undeclare()
    finally:
        for t in reversed(opened):
            t.close()
    assert [(r["side"], r["mode"], r["alive"]) for r in rows] == [
        ("local", "coupled", True),
        ("remote", "coupled", True),
    ]
    assert listener.board.rejected == {}  # the forgeries never arrived: the router dropped them


@pytest.mark.serial
def test_over_mtls_peer_to_peer_the_monitor_reads_the_stations_own_status(tmp_path: Path, free_port: Any) -> None:
    """A remote station listening with its station rules; teleop-status (its certificate,
    its own rules) connects; an intruder connected to the remote puts a forged remote
    status: teleop-status shows only the genuine one."""
    d = tmp_path / "certs"
    session = "lab6"
    assert certs_main([str(d), session, "--extra", "teleop-intruder"]) == 0
    ep = f"tls/127.0.0.1:{free_port()}"
    tls = {"root_ca": str(d / "ca.pem"), "enable_mtls": True, "session": session}

    def files(name: str) -> dict[str, str]:
        return {"cert": str(d / f"{name}.pem"), "key": str(d / f"{name}.key")}

    remote = Transport(TransportConfig(listen=(ep,), access_control=station_access_control("remote", session),
                                       **tls, **files(f"teleop-{session}-remote")))  # fmt: skip
    remote.open()
    opened = [remote]
    try:
        intruder = Transport(TransportConfig(connect=(ep,), **tls, **files("teleop-intruder")))
        intruder.open()
        opened.append(intruder)
        monitor = Transport(config_from_args(build_parser().parse_args(["--connect", ep, "--tls-dir", str(d), "--session",
                                                                        session])))  # fmt: skip
        monitor.open()
        opened.append(monitor)
        listener = Listener(monitor, session)
        token = remote.declare_token(liveliness_key(session, "remote"))
        time.sleep(0.5)
        pubs = [
            (remote.publisher(status_key(session, "remote")), record("remote", session, "coupled")),
            (intruder.publisher(status_key(session, "remote")), record("remote", session, "FORGED")),
        ]
        poll_until(listener, pubs)
        rows = listener.rows(session, 3.0)
        token.undeclare()
    finally:
        for t in reversed(opened):
            t.close()
    assert [(r["side"], r["mode"], r["alive"]) for r in rows] == [("remote", "coupled", True)]
