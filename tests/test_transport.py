"""Transport tests: real Zenoh sessions on 127.0.0.1 only (scouting off), and the in-memory twin."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from teleop.shared.config import ConfigError
from teleop.shared.runtime.transport.interface import (
    Inbox,
    LivelinessWatch,
    Publisher,
    TransportLike,
    clock_key,
    liveliness_key,
    state_key,
    validate_session,
)
from teleop.shared.runtime.transport.memory import MemoryTransport, key_matches
from teleop.shared.runtime.transport.settings import (
    TransportConfig,
    add_transport_args,
    build_zenoh_config,
    default_for_side,
    transport_config_from_args,
    validate_endpoint,
)
from teleop.shared.runtime.transport.zenoh_transport import LOW_LATENCY_RUNTIME, Transport

ROOT = Path(__file__).resolve().parents[1]


def wait_until(pred: Callable[[], bool], timeout: float = 2.0, step: float = 0.002) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


@pytest.fixture
def zenoh_pair(free_port: Any) -> Iterator[tuple[Transport, Transport]]:
    """(remote listening, local connected) peers on a fresh loopback port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    remote = Transport(default_for_side("remote", listen=(ep,), session="t"))
    local = Transport(default_for_side("local", connect=(ep,), session="t"))
    remote.open()
    local.open()
    try:
        assert wait_until(lambda: bool(remote.peers()) and bool(local.peers()))
        yield remote, local
    finally:
        local.close()
        remote.close()


def collect(inbox: Inbox, n: int, timeout: float = 2.0) -> list[bytes]:
    got: list[bytes] = []

    def enough() -> bool:
        got.extend(inbox.drain())
        return len(got) >= n

    wait_until(enough, timeout)
    return got


def wait_matching(pub: Publisher, timeout: float = 2.0) -> None:
    if hasattr(pub, "matching"):
        assert wait_until(lambda: bool(pub.matching), timeout), "subscriber never matched"


# --- keys and validation ----------------------------------------------------------------------


def test_keys() -> None:
    assert state_key("run1", "local") == "teleop/run1/local/state"
    assert clock_key("run1", "remote") == "teleop/run1/remote/clock"
    assert liveliness_key("s", "remote") == "teleop/s/remote/alive"
    assert key_matches("teleop/*/local/**", "teleop/run1/local/state")
    assert not key_matches("teleop/*/local", "teleop/run1/local/state")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "what?", "#1", " pad"])
def test_session_validation(bad: str) -> None:
    with pytest.raises(ConfigError) as err:
        validate_session(bad)
    assert err.value.field == "transport.session"
    with pytest.raises(ConfigError):
        state_key(bad, "local")
    with pytest.raises(ConfigError):
        Transport(TransportConfig(session=bad))


def test_side_validation() -> None:
    with pytest.raises(ConfigError):
        state_key("s", "master")
    with pytest.raises(ConfigError):
        default_for_side("both")


@pytest.mark.parametrize(
    "bad",
    ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp//7447", "tcp/127.0.0.1:99999", "tcp/::1:7447", "tcp"],
)
def test_endpoint_validation(bad: str) -> None:
    with pytest.raises(ConfigError) as err:
        build_zenoh_config(TransportConfig(connect=(bad,)))
    assert err.value.field == "transport.connect[0]"


def test_queue_options() -> None:
    zc = build_zenoh_config(TransportConfig(wait_before_drop_us=100))
    assert json.loads(zc.get_json("transport/link/tx/queue/size/real_time")) == 16  # default
    zc2 = build_zenoh_config(TransportConfig(tx_queue_real_time=None))
    assert json.loads(zc2.get_json("transport/link/tx/queue/size/real_time")) == 2  # zenoh's
    drop = json.loads(zc.get_json("transport/link/tx/queue/congestion_control/drop"))
    assert drop["wait_before_drop"] == 100
    with pytest.raises(ConfigError):
        build_zenoh_config(TransportConfig(tx_queue_real_time=17))


def test_endpoint_forms_accepted() -> None:
    for ep in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/host.lan:9", "tls/localhost:7447"):
        assert validate_endpoint(ep, field_name="x", listen=False) == ep
    assert validate_endpoint("tcp/0.0.0.0:0", field_name="x", listen=True)
    with pytest.raises(ConfigError):
        validate_endpoint("tcp/127.0.0.1:0", field_name="x", listen=False)
    assert validate_endpoint("unixsock-stream//tmp/z.sock", field_name="x", listen=True)


def test_config_defaults_and_retry() -> None:
    remote = build_zenoh_config(default_for_side("remote"))
    local = build_zenoh_config(default_for_side("local"))
    assert json.loads(remote.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(remote.get_json("connect/endpoints")) == []
    assert json.loads(local.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(local.get_json("listen/endpoints")) == []
    retry = json.loads(local.get_json("connect/retry"))
    assert retry["period_init_ms"] == 50 and retry["period_max_ms"] == 200
    assert json.loads(local.get_json("scouting/multicast/enabled")) is False
    assert json.loads(local.get_json("mode")) == "peer"
    with pytest.raises(ConfigError):
        build_zenoh_config(TransportConfig(mode="client"))  # client without a router


def test_tls_and_access_control_keys() -> None:
    rules = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {
                "id": "state",
                "messages": ["put", "declare_subscriber"],
                "flows": ["ingress", "egress"],
                "permission": "allow",
                "key_exprs": ["teleop/**"],
            }
        ],
        "subjects": [{"id": "stations", "cert_common_names": ["local", "remote"]}],
        "policies": [{"rules": ["state"], "subjects": ["stations"]}],
    }
    cfg = TransportConfig(
        listen=("tls/127.0.0.1:7447",),
        root_ca="/certs/ca.pem",
        cert="/certs/remote.pem",
        key="/certs/remote.key",
        enable_mtls=True,
        access_control=rules,
    )
    zc = build_zenoh_config(cfg)
    tls = json.loads(zc.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == "/certs/ca.pem"
    assert tls["listen_certificate"] == tls["connect_certificate"] == "/certs/remote.pem"
    assert tls["listen_private_key"] == tls["connect_private_key"] == "/certs/remote.key"
    assert tls["enable_mtls"] is True
    ac = json.loads(zc.get_json("access_control"))
    assert ac["enabled"] is True and ac["subjects"][0]["cert_common_names"] == ["local", "remote"]
    with pytest.raises(ConfigError):
        build_zenoh_config(TransportConfig(cert="/c.pem"))  # key missing
    with pytest.raises(ConfigError):
        build_zenoh_config(TransportConfig(listen=("tls/127.0.0.1:7447",)))  # no cert


def test_cli_flags() -> None:
    import argparse

    parser = add_transport_args(argparse.ArgumentParser())
    args = parser.parse_args(
        ["--mode", "client", "-e", "tcp/10.0.0.1:7448", "-e", "tcp/10.0.0.2:7448", "--session", "x"]
    )
    cfg = transport_config_from_args(args, "local")
    assert cfg.mode == "client" and cfg.session == "x"
    assert cfg.connect == ("tcp/10.0.0.1:7448", "tcp/10.0.0.2:7448")
    assert cfg.multicast_scouting is False
    cfg = transport_config_from_args(parser.parse_args([]), "remote")
    assert cfg == default_for_side("remote")
    cfg = transport_config_from_args(parser.parse_args(["--multicast-scouting"]), "remote")
    assert cfg.multicast_scouting is True and cfg.listen == ("tcp/127.0.0.1:7447",)
    cfg = transport_config_from_args(parser.parse_args(["--tx-queue", "4"]), "local")
    assert cfg.tx_queue_real_time == 4
    with pytest.raises(ConfigError):
        transport_config_from_args(parser.parse_args(["--listen", "nonsense"]), "remote")


def test_config_file_is_the_base(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:17001"] }, /* comment */ }')
    zc = build_zenoh_config(TransportConfig(config_file=str(f)))
    assert json.loads(zc.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17001"]
    zc = build_zenoh_config(TransportConfig(config_file=str(f), listen=("tcp/127.0.0.1:17002",)))
    assert json.loads(zc.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17002"]
    with pytest.raises(ConfigError):
        build_zenoh_config(TransportConfig(config_file=str(tmp_path / "missing.json5")))


# --- real Zenoh on loopback ---------------------------------------------------------------------


@pytest.mark.serial
def test_two_sessions_exchange_200_in_order(free_port: Any) -> None:
    # The default 16-batch REAL_TIME queue (zenoh's is 2) rides out vCPU stalls of several ms:
    # with express=True and DROP, a stalled transmit thread otherwise drops the newest puts.
    ep = f"tcp/127.0.0.1:{free_port()}"
    remote = Transport(default_for_side("remote", listen=(ep,), session="t"))
    local = Transport(default_for_side("local", connect=(ep,), session="t"))
    with remote, local:
        _exchange_200(remote, local)


def _exchange_200(remote: Transport, local: Transport) -> None:
    inbox = remote.subscribe(state_key("t", "local"), capacity=256)
    pub = local.publisher(state_key("t", "local"))
    wait_matching(pub)
    sent = [i.to_bytes(4, "little") + b"x" * 60 for i in range(200)]
    for payload in sent:  # paced like the 1 kHz tick: DROP congestion may drop bursts
        pub.put(payload)
        time.sleep(0.0005)
    assert collect(inbox, 200) == sent
    assert inbox.drain() == []


@pytest.mark.serial
def test_ring_inbox_keeps_newest(zenoh_pair: tuple[Transport, Transport]) -> None:
    remote, local = zenoh_pair
    inbox = remote.subscribe(state_key("t", "remote"), capacity=8)
    pub = local.publisher(state_key("t", "remote"))
    wait_matching(pub)
    for i in range(50):
        pub.put(bytes([i]))
        time.sleep(0.0002)
    # let everything arrive before the one and only drain
    time.sleep(0.3)
    assert inbox.drain() == [bytes([i]) for i in range(42, 50)]


@pytest.mark.serial
def test_liveliness_alive_then_gone(zenoh_pair: tuple[Transport, Transport]) -> None:
    remote, local = zenoh_pair
    key = liveliness_key("t", "remote")
    remote.declare_token(key)
    watch = local.watch_liveliness(key)
    assert isinstance(watch, LivelinessWatch)
    assert wait_until(lambda: watch.alive, 1.0)
    assert watch.alive_keys == {key}
    remote.close()
    assert wait_until(lambda: not watch.alive, 1.0)


@pytest.mark.serial
def test_closed_transport(free_port: Any) -> None:
    t = Transport(TransportConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    t.open()
    pub = t.publisher(state_key("default", "local"))
    inbox = t.subscribe(state_key("default", "remote"))
    t.close()
    assert not t.is_open and t.peers() == []
    assert inbox.drain() == []
    with pytest.raises(RuntimeError):
        pub.put(b"x")
    t.close()  # idempotent


def _exchange(a: TransportLike, b: TransportLike) -> dict[str, object]:
    """The same small scenario on any implementation; returns what was observed."""
    a.open()
    b.open()
    try:
        wait_until(lambda: bool(a.peers()))
        in_b = b.subscribe(state_key("m", "local"), capacity=4)
        in_a = a.subscribe(clock_key("m", "remote"))
        pub_a = a.publisher(state_key("m", "local"))
        pub_b = b.publisher(clock_key("m", "remote"), priority="interactive_high", express=False)
        wait_matching(pub_a)
        wait_matching(pub_b)
        for i in range(3):
            pub_a.put(b"s%d" % i)
        pub_b.put(b"ping")
        first = collect(in_b, 3)
        pong = collect(in_a, 1)
        for i in range(6):
            pub_a.put(b"r%d" % i)
        time.sleep(0.2)
        ring = in_b.drain()
        token = a.declare_token(liveliness_key("m", "local"))
        watch = b.watch_liveliness("teleop/m/*/alive")
        alive = wait_until(lambda: watch.alive, 1.0)
        token.undeclare()
        gone = wait_until(lambda: not watch.alive, 1.0)
        return {
            "first": first,
            "pong": pong,
            "ring": ring,
            "alive": alive,
            "gone": gone,
            "peers": len(a.peers()),
        }
    finally:
        a.close()
        b.close()


@pytest.mark.serial
def test_memory_transport_matches_zenoh(free_port: Any) -> None:
    port = free_port()
    zen = _exchange(
        Transport(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), session="m")),
        Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), session="m")),
    )
    mem = _exchange(*MemoryTransport.pair())
    assert mem == zen
    assert mem["first"] == [b"s0", b"s1", b"s2"]
    assert mem["ring"] == [b"r2", b"r3", b"r4", b"r5"]
    assert mem["alive"] and mem["gone"]


def test_memory_transport_interface() -> None:
    a, b = MemoryTransport.pair()
    with a, b:
        assert isinstance(a, TransportLike)
        inbox = b.subscribe("teleop/x/**")
        pub = a.publisher("teleop/x/local/state")
        assert isinstance(pub, Publisher) and isinstance(inbox, Inbox)
        pub.put(b"1")
        a.publisher("teleop/y/local/state").put(b"other")
        assert inbox.drain() == [b"1"]
        assert a.peers() == ["remote"]
    assert a.peers() == []
    with pytest.raises(RuntimeError):
        pub.put(b"2")


# --- runtime threads ----------------------------------------------------------------------------

_THREADS_SCRIPT = """
import os, subprocess, sys
from teleop.shared.runtime.transport.settings import TransportConfig
from teleop.shared.runtime.transport.zenoh_transport import Transport
t = Transport(TransportConfig(low_latency_runtime=sys.argv[1] == "1"))
t.open()
names = subprocess.run(["ps", "-T", "-p", str(os.getpid()), "-o", "comm="],
                       capture_output=True, text=True).stdout.split()
print(os.environ.get("ZENOH_RUNTIME", ""), "|", ",".join(sorted(set(names))), flush=True)
t.close()
"""


@pytest.mark.multiprocess
@pytest.mark.parametrize("low", [False, True])
def test_low_latency_runtime_merges_threads(low: bool) -> None:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    out = subprocess.run(
        [sys.executable, "-c", _THREADS_SCRIPT, "1" if low else "0"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 0, out.stderr
    runtime, threads = (s.strip() for s in out.stdout.split("|"))
    names = set(threads.split(","))
    if low:
        assert runtime == LOW_LATENCY_RUNTIME
        assert not any(n.startswith(("net-", "acc-", "rx-", "tx-")) for n in names), names
    else:
        assert runtime == ""
        assert any(n.startswith("net-") for n in names), names


# --- router -------------------------------------------------------------------------------------


@pytest.mark.serial
@pytest.mark.multiprocess
def test_router_relays_between_clients(free_port: Any) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "teleop.tools.router", "--listen", ep],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        lines = []
        for line in proc.stdout:
            lines.append(line.strip())
            if line.strip() == "ready":
                break
        assert lines[-1:] == ["ready"], (lines, proc.stderr.read() if proc.stderr else "")
        assert any(line == f"listening {ep}" for line in lines)
        zid = next(line.split()[1] for line in lines if line.startswith("zid "))
        a = Transport(TransportConfig(mode="client", connect=(ep,), session="r"))
        b = Transport(TransportConfig(mode="client", connect=(ep,), session="r"))
        with a, b:
            assert a.routers() == [zid] and b.routers() == [zid]
            inbox = b.subscribe(state_key("r", "local"))
            pub = a.publisher(state_key("r", "local"))
            wait_matching(pub)
            # Two DROP hops (client -> router -> client): check delivery and order, and
            # tolerate the odd drop of a stalled vCPU rather than assert all 20 arrive.
            got: list[int] = []
            for i in range(20):
                pub.put(b"via-router-%d" % i)
                time.sleep(0.001)
                got.extend(int(p.rsplit(b"-", 1)[1]) for p in inbox.drain())
            got.extend(int(p.rsplit(b"-", 1)[1]) for p in collect(inbox, 20 - len(got), 1.0))
            assert got == sorted(set(got)) and len(got) >= 15, got
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.serial
@pytest.mark.multiprocess
def test_bench_transport_smoke(capsys: pytest.CaptureFixture[str], free_port: Any) -> None:
    from teleop.tools.bench import transport as bench_transport

    argv = ["--seconds", "0.2", "--warmup", "0.1", "--probe-seconds", "0.1"]
    argv += ["--variants", "udp,zenoh", "--port-base", str(free_port()), "--json"]
    assert bench_transport.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    for variant in ("udp", "zenoh"):
        v = summary["variants"][variant]
        assert v["sent"] == 200 and v["rtt_us"]["n"] + v["lost"] == 200
        assert v["rtt_us"]["n"] >= 190 and 0 < v["rtt_us"]["p50"] < 1e5
    assert "zenoh" in summary["ratio_to_udp"]
