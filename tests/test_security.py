"""Security: development certificates, access-control rules, and the TLS matrix on loopback.

The matrix uses real Zenoh sessions with mutual TLS: the remote station's session listens
with the access rules of :func:`teleop.shared.runtime.security.station_access_control`; the genuine local
station and three attackers (a certificate from another CA, no certificate, the right CA but
the wrong common name) publish valid-looking state messages on the local station's state
key. Only the genuine local's messages reach the remote's subscriber, and so only they can
be used by its coupling. Two pairs signed by one CA can neither publish on nor subscribe to
each other's keys. (Every message is also authenticated under the pair key: tests/test_auth.py.)
"""

from __future__ import annotations

import json
import os
import stat
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.config import ConfigError
from teleop.shared.core.coupling import CouplingParams, PeerCoupling
from teleop.shared.core.trace import load_trace
from teleop.shared.protocol.channel import DelayLine
from teleop.shared.protocol.delay import ConstantDelay
from teleop.shared.protocol.wire import LOCAL, StateMsg, decode, encode_state, new_epoch
from teleop.shared.runtime.daemon_cli import build_parser as daemon_parser
from teleop.shared.runtime.security import (
    pair_common_name,
    router_access_control,
    station_access_control,
    transport_from_args,
)
from teleop.shared.runtime.transport.interface import clock_key, liveliness_key, state_key
from teleop.shared.runtime.transport.settings import TransportConfig, build_zenoh_config
from teleop.shared.runtime.transport.zenoh_transport import Transport
from teleop.tools.certs import main as certs_main
from teleop.tools.certs import make_dev_pki

INTRUDER = "teleop-intruder"


def common_name_of(cert_path: Path) -> str:
    """The subject common name of a PEM certificate."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    attrs = x509.load_pem_x509_certificate(cert_path.read_bytes()).subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    assert attrs, f"{cert_path}: certificate has no common name"
    return str(attrs[0].value)


FORGED = 1000  # the intruder's forged states (500 a second): a count, whatever CPU its thread gets


def assert_no_hold_but_timing(c: dict[str, Any], link: dict[str, Any], peer: dict[str, Any]) -> None:
    """No hold for a reason hostile input could cause; holds only from stalls or timeouts
    (this VM can stall a process for longer than ``link_timeout``), this station's or its
    peer's (``peer_hold``: the pair holds together, docs/SAFETY.md; a peer holding only for
    this side says "ready", so each needs the peer to have held itself: ``peer``, its coupling)."""
    reasons = c["hold_reasons"]
    assert reasons["new_session"] == reasons["velocity"] == reasons["fault"] == reasons["peer_dead"] == 0, c
    assert c["faults"] == 0 and link["new_sessions"] == 0 and link["sessions"] == 1, (c, link)
    assert c["holds"] == reasons["stall"] + reasons["timeout"] + reasons["peer_hold"], c
    assert reasons["peer_hold"] == 0 or peer["holds"] >= 1, (c, peer)


def peer_summary(out: Path, side: str) -> dict[str, Any]:
    return json.loads((out / f"{'remote' if side == 'local' else 'local'}.summary.json").read_text())


def assert_carried(out: Path, side: str) -> None:
    """The link carried the peer's stream: what this station received against what the peer's
    egress released (both shrink together when this VM starves the pair; a rate would not).
    Nothing is heard that was not sent, and over loopback most of it arrives: the rest is what
    was released before the handshake adopted the peer's epoch and what was in flight at the end."""
    s = json.loads((out / f"{side}.summary.json").read_text())
    released, received = peer_summary(out, side)["egress"]["released"], s["link"]["received"]
    assert released // 2 <= received <= released, (received, released, s["link"])


PAIRS = ("lab", "default", "mtls")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Our CA with the stations of a few pairs and an intruder (right CA, wrong name), and a foreign CA."""
    ours = tmp_path_factory.mktemp("pki")
    foreign = tmp_path_factory.mktemp("foreign")
    make_dev_pki(ours, pairs=PAIRS, extra=[INTRUDER])
    make_dev_pki(foreign, pairs=PAIRS)
    return {"ours": ours, "foreign": foreign}


# -- teleop-certs ---------------------------------------------------------------------------


def test_teleop_certs_makes_a_ca_and_two_certificates_and_a_key_per_pair(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cryptography import x509
    from teleop.shared.runtime.keys import read_key_file

    assert (
        certs_main([str(tmp_path), "lab1", "lab2", "--extra", "tester", "--san", "station-b.lan", "--san", "10.0.0.2"])
        == 0
    )
    assert "teleop-lab2-remote" in capsys.readouterr().out
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    for name in ("teleop-lab1-local", "teleop-lab1-remote", "teleop-lab2-local", "teleop-lab2-remote", "tester"):
        cert = x509.load_pem_x509_certificate((tmp_path / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert common_name_of(tmp_path / f"{name}.pem") == name
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", "station-b.lan"} <= set(san.get_values_for_type(x509.DNSName))
        assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "10.0.0.2"}
        assert stat.S_IMODE(os.stat(tmp_path / f"{name}.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(tmp_path / "ca.key").st_mode) == 0o600
    keys = {pair: read_key_file(tmp_path / f"teleop-{pair}.pairkey") for pair in ("lab1", "lab2")}  # 0600, readable
    assert len(set(keys.values())) == 2 and all(len(k) == 32 for k in keys.values())  # one key per pair
    assert not (tmp_path / "teleop-local.pem").exists()  # no role certificates any more
    # another pair signed later by the same CA; no PAIR: the default session's pair
    other = tmp_path / "more"
    assert certs_main([str(other), "--ca-from", str(tmp_path)]) == 0
    cert = x509.load_pem_x509_certificate((other / "teleop-default-local.pem").read_bytes())
    cert.verify_directly_issued_by(ca)
    assert (other / "teleop-default.pairkey").exists()
    assert not (other / "ca.key").exists()  # the CA key stays where it was
    assert certs_main([str(tmp_path / "bad"), "--extra", "a/b"]) == 2
    assert certs_main([str(tmp_path / "bad2"), "lab/1"]) == 2


# -- access-control rules and daemon flags ----------------------------------------------------


def test_access_control_rules_bind_the_pair_certificate_to_its_pair_s_keys() -> None:
    acl = station_access_control("remote", "lab")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert acl["subjects"][0] == {"id": "paired-station", "cert_common_names": ["teleop-lab-local"]}
    assert acl["subjects"][1:] == [
        {"id": "status-monitor", "cert_common_names": ["teleop-status"]}
    ]  # reads own status only
    local_acl = station_access_control("local", "lab")  # the pair's operator, not any operator
    assert local_acl["subjects"][2] == {"id": "operator", "cert_common_names": ["teleop-lab-operator"]}
    by_id = {r["id"]: r for r in acl["rules"]}
    # the peer may put (and declare its token) only under its own side of this pair...
    assert by_id["peer-publishes-in"]["key_exprs"] == ["teleop/lab/local/**"]
    assert set(by_id["peer-publishes-in"]["messages"]) == {"put", "liveliness_token"}
    assert by_id["peer-publishes-in"]["flows"] == ["ingress"]
    # ...and listen only to our side of it: state, clock, liveliness and any status key
    assert by_id["peer-listens-in"]["key_exprs"] == ["teleop/lab/remote/**"]
    assert "declare_subscriber" in by_id["peer-listens-in"]["messages"]
    assert by_id["own-publishes-out"]["key_exprs"] == ["teleop/lab/remote/**"]
    assert by_id["own-listens-out"]["key_exprs"] == ["teleop/lab/local/**"]  # peer mode needs egress subscriptions
    for key in (
        state_key("lab", "local"),
        clock_key("lab", "local"),
        liveliness_key("lab", "local"),
        "teleop/lab/local/status",
    ):
        assert key.startswith(by_id["peer-publishes-in"]["key_exprs"][0][:-2])
    keys = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert keys == {
        "teleop/lab/local/**",
        "teleop/lab/remote/**",
        "teleop/lab/remote/status",
        "teleop/lab/remote/alive",
    }
    assert acl["policies"][0]["rules"] == list(by_id)[:4]  # the pair; the status monitor's (exact keys) follow
    monitor = {r["id"]: r for r in acl["rules"] if r["id"] in acl["policies"][1]["rules"]}
    assert {k for r in monitor.values() for k in r["key_exprs"]} == {
        "teleop/lab/remote/status",
        "teleop/lab/remote/alive",
    }
    assert station_access_control("local", "lab", "bob")["subjects"][0]["cert_common_names"] == ["bob"]
    assert pair_common_name("lab", "local") == "teleop-lab-local"
    router = router_access_control(["lab1", "lab2"])
    assert {s_["cert_common_names"][0] for s_ in router["subjects"]} == {
        "teleop-lab1-local", "teleop-lab1-remote", "teleop-lab1-operator", "teleop-lab2-local", "teleop-lab2-remote",
        "teleop-lab2-operator", "teleop-status"}  # fmt: skip
    # zenoh 1.10 accepts the section
    cfg = TransportConfig(listen=("tls/127.0.0.1:7447",), root_ca="/c/ca.pem", cert="/c/r.pem", key="/c/r.key",
                          enable_mtls=True, access_control=acl)  # fmt: skip
    assert json.loads(build_zenoh_config(cfg).get_json("access_control"))["rules"][0]["id"] == "peer-publishes-in"


def parse(side: str, argv: list[str]) -> TransportConfig:
    return transport_from_args(daemon_parser(side).parse_args(argv), side)


def test_tls_dir_flag_sets_mtls_and_access_control(pki: dict[str, Path]) -> None:
    d = pki["ours"]
    cfg = parse("remote", ["--listen", "tls/0.0.0.0:7447", "--tls-dir", str(d), "--session", "lab"])
    assert cfg.root_ca == str(d / "ca.pem") and cfg.cert == str(d / "teleop-lab-remote.pem") and cfg.enable_mtls
    assert cfg.key == str(d / "teleop-lab-remote.key")
    assert cfg.access_control == station_access_control("remote", "lab")
    from teleop.shared.protocol.wire import Authenticator, encode_state
    from teleop.shared.runtime.keys import auth_from_args, read_key_file

    a = daemon_parser("remote").parse_args(["--listen", "tls/0.0.0.0:7447", "--tls-dir", str(d), "--session", "lab"])
    auth = auth_from_args(a, "lab", prog="teleop-remote")  # the pair key beside the certificates
    probe = StateMsg(LOCAL, 1, 1, 1.0, 1.0, (0.0, 0.0), (0.0, 0.0))
    assert auth.secure and encode_state(probe, auth) == encode_state(
        probe, Authenticator(read_key_file(d / "teleop-lab.pairkey"), "lab")
    )
    with pytest.raises(ConfigError, match="teleop-certs .* nopair"):  # a pair the directory has no certificates for
        parse("remote", ["--listen", "tls/0.0.0.0:7447", "--tls-dir", str(d), "--session", "nopair"])
    cfg = parse("local", ["--connect", "tls/host:7447", "--tls-dir", str(d), "--peer-cn", "robot-7"])
    assert cfg.access_control["subjects"][0]["cert_common_names"] == ["robot-7"]  # type: ignore[index]
    cfg = parse("local", ["--connect", "tls/host:7447", "--tls-dir", str(d), "--no-access-control"])
    assert cfg.access_control is None and cfg.enable_mtls
    assert parse("local", []).access_control is None and parse("local", []).root_ca is None  # default: plain
    with pytest.raises(ConfigError, match="tls/ endpoints"):
        parse("remote", ["--tls-dir", str(d)])  # default tcp/ endpoint: every message would be denied
    with pytest.raises(ConfigError, match="mutual TLS"):
        parse("local", ["--connect", "tls/127.0.0.1:7447", "--access-control"])
    with pytest.raises(ConfigError, match="not found"):
        parse("remote", ["--listen", "tls/127.0.0.1:7447", "--tls-dir", str(d / "nowhere")])
    cfg = parse("local", ["--connect", "tls/h:1", "--tls-dir", str(d), "--tls-cert", "/x.pem", "--tls-key", "/x.key"])
    assert cfg.cert == "/x.pem" and cfg.key == "/x.key" and cfg.root_ca == str(d / "ca.pem")  # explicit flags win


# -- the matrix on loopback -------------------------------------------------------------------


def tls_config(pki_dir: Path, name: str | None, endpoint: str, *, listen: bool, acl: dict[str, Any] | None,
               session: str) -> TransportConfig:  # fmt: skip
    kw: dict[str, Any] = {"session": session, "root_ca": str(pki_dir / "ca.pem"), "access_control": acl}
    kw["listen" if listen else "connect"] = (endpoint,)
    if name is not None:
        kw.update(cert=str(pki_dir / f"{name}.pem"), key=str(pki_dir / f"{name}.key"), enable_mtls=True)
    return TransportConfig(**kw)


def run_matrix(pki: dict[str, Path], port: int, *, with_acl: bool) -> dict[str, Any]:
    session = "lab"
    ep = f"tls/127.0.0.1:{port}"
    ours, foreign = pki["ours"], pki["foreign"]
    remote = Transport(tls_config(ours, "teleop-lab-remote", ep, listen=True, session=session,
                                  acl=station_access_control("remote", session) if with_acl else None))  # fmt: skip
    remote.open()
    opened: list[Transport] = [remote]
    try:
        inbox = remote.subscribe(state_key(session, "local"), capacity=4096)
        remote_pub = remote.publisher(state_key(session, "remote"))
        peers = {
            "genuine": tls_config(ours, "teleop-lab-local", ep, listen=False, session=session,
                                  acl=station_access_control("local", session) if with_acl else None),
            "other_ca": tls_config(foreign, "teleop-lab-local", ep, listen=False, session=session, acl=None),
            "no_cert": tls_config(ours, None, ep, listen=False, session=session, acl=None),
            "wrong_cn": tls_config(ours, INTRUDER, ep, listen=False, session=session, acl=None),
        }  # fmt: skip
        sessions = {}
        for name, cfg in peers.items():
            t = Transport(cfg)
            t.open()  # succeeds in peer mode even when the handshake is refused
            opened.append(t)
            sessions[name] = t
        pubs = {name: t.publisher(state_key(session, "local")) for name, t in sessions.items()}
        subs = {name: t.subscribe(state_key(session, "remote"), capacity=4096) for name, t in sessions.items()}
        deadline = time.perf_counter() + 3.0
        while len(remote.peers()) < 2 and time.perf_counter() < deadline:  # genuine and wrong_cn connect
            time.sleep(0.02)
        time.sleep(0.3)  # declarations propagate
        epochs = {name: new_epoch() for name in sessions}
        for k in range(1, 101):
            for name, pub in pubs.items():
                pub.put(
                    encode_state(
                        StateMsg(LOCAL, epochs[name], k, 1.0 + k * 1e-3, 1.0 + k * 1e-3, (0.5, 0.5), (0.0, 0.0))
                    )
                )
            remote_pub.put(b"remote-state")
            time.sleep(0.002)
        time.sleep(0.3)
        received = inbox.drain()
        # what the remote's coupling makes of it
        coupling = PeerCoupling("remote", CouplingParams(), DelayLine(ConstantDelay(0.0), seed=0), epoch=1, dt=1e-3)
        coupling.receive(2.0, received)
        by_epoch = dict.fromkeys(sessions, 0)
        for raw in received:
            e = decode(raw).epoch
            for name, ep_ in epochs.items():
                if e == ep_:
                    by_epoch[name] += 1
        return {
            "delivered": by_epoch,
            "peers": {name: len(t.peers()) for name, t in sessions.items()},
            "leaked": {name: len(s.drain()) for name, s in subs.items()},
            "used_epoch": coupling.link.epoch,
            "epochs": epochs,
            "sessions_seen": coupling.link.sessions,
        }
    finally:
        for t in reversed(opened):
            t.close()


@pytest.fixture(scope="module")
def matrices(pki: dict[str, Path], free_port: Any) -> dict[bool, dict[str, Any]]:
    """The matrix with the access rules and without them (the control experiment), side by side on
    two ports at once (each mostly sleeps while declarations propagate and messages arrive): ``{with_acl: result}``."""
    with ThreadPoolExecutor(2) as pool:
        runs = {acl: pool.submit(run_matrix, pki, free_port(), with_acl=acl) for acl in (True, False)}
        return {acl: run.result() for acl, run in runs.items()}


@pytest.mark.serial
def test_only_the_paired_station_can_deliver(matrices: dict[bool, dict[str, Any]]) -> None:
    r = matrices[True]
    assert r["delivered"] == {"genuine": 100, "other_ca": 0, "no_cert": 0, "wrong_cn": 0}, r
    assert r["used_epoch"] == r["epochs"]["genuine"] and r["sessions_seen"] == 1
    # another CA or no certificate: refused at the handshake (open() succeeded all the same)
    assert r["peers"]["other_ca"] == 0 and r["peers"]["no_cert"] == 0
    # right CA, wrong name: connected, but its puts are dropped and it hears nothing
    assert r["peers"]["wrong_cn"] == 1 and r["leaked"]["wrong_cn"] == 0
    assert r["leaked"]["genuine"] == 100


@pytest.mark.serial
def test_without_access_control_the_wrong_name_gets_through(matrices: dict[bool, dict[str, Any]]) -> None:
    """The control experiment: mTLS alone authenticates the CA, not the station."""
    r = matrices[False]
    assert r["delivered"]["genuine"] == 100 and r["delivered"]["wrong_cn"] == 100
    assert r["delivered"]["other_ca"] == r["delivered"]["no_cert"] == 0
    assert r["leaked"]["wrong_cn"] == 100


# -- two pairs signed by one CA ----------------------------------------------------------------


@pytest.mark.serial
def test_two_pairs_from_one_ca_cannot_reach_each_other(tmp_path: Path, free_port: Any) -> None:
    """Pairs lab1 and lab2 from one ``teleop-certs`` CA: each remote listens with its pair's
    rules; each pair's genuine local connects to its own remote, and the other pair's local
    station connects to it too (hostile: no rules of its own). The other pair's certificate
    puts on the state and clock keys, declares a liveliness token, and subscribes to the
    pair's keys (one by one and with a wildcard): nothing gets through either way."""
    from collections import Counter

    d = tmp_path / "certs"
    assert certs_main([str(d), "lab1", "lab2"]) == 0
    ports = {"lab1": free_port(), "lab2": free_port()}
    opened: list[Transport] = []

    def transport(cfg: TransportConfig) -> Transport:
        t = Transport(cfg)
        t.open()
        opened.append(t)
        return t

    try:
        remotes = {pair: transport(tls_config(d, pair_common_name(pair, "remote"), f"tls/127.0.0.1:{port}", listen=True,
                                              acl=station_access_control("remote", pair), session=pair))
                   for pair, port in ports.items()}  # fmt: skip
        at_remote = {pair: {"state": r.subscribe(state_key(pair, "local")), "clock": r.subscribe(clock_key(pair, "local"))}
                     for pair, r in remotes.items()}  # fmt: skip
        watches = {pair: r.watch_liveliness(liveliness_key(pair, "local")) for pair, r in remotes.items()}
        clients = {}
        for cert_pair in ports:
            for target, port in ports.items():
                own = cert_pair == target
                clients[(cert_pair, target)] = transport(tls_config(
                    d, pair_common_name(cert_pair, "local"), f"tls/127.0.0.1:{port}", listen=False, session=target,
                    acl=station_access_control("local", target) if own else None))  # fmt: skip
        listen = {k: [t.subscribe(state_key(k[1], "remote")), t.subscribe(clock_key(k[1], "remote")), t.subscribe(f"teleop/{k[1]}/**")]
                  for k, t in clients.items()}  # fmt: skip
        intruder_tokens = [clients[(c, t)].declare_token(liveliness_key(t, "local")) for c, t in clients if c != t]
        deadline = time.perf_counter() + 5.0
        while any(len(r.peers()) < 2 for r in remotes.values()) and time.perf_counter() < deadline:
            time.sleep(0.02)
        peers = {pair: len(r.peers()) for pair, r in remotes.items()}
        time.sleep(0.5)  # declarations propagate
        intruder_token_seen = {pair: w.alive for pair, w in watches.items()}
        genuine_tokens = [clients[(p, p)].declare_token(liveliness_key(p, "local")) for p in ports]
        pubs = {
            k: (t.publisher(state_key(k[1], "local")), t.publisher(clock_key(k[1], "local")))
            for k, t in clients.items()
        }
        remote_pubs = {
            p: (r.publisher(state_key(p, "remote")), r.publisher(clock_key(p, "remote"))) for p, r in remotes.items()
        }
        for _ in range(50):
            for (cert_pair, target), (ps, pc) in pubs.items():
                tag = b"genuine" if cert_pair == target else b"other-pair"
                ps.put(tag)
                pc.put(tag)
            for ps, pc in remote_pubs.values():
                ps.put(b"remote")
                pc.put(b"remote")
            time.sleep(0.004)
        time.sleep(0.5)
        time.sleep(0.3)
        genuine_token_seen = {pair: w.alive for pair, w in watches.items()}
        delivered = {pair: {key: Counter(ib.drain()) for key, ib in subs.items()} for pair, subs in at_remote.items()}
        heard = {k: Counter(x for ib in subs for x in ib.drain()) for k, subs in listen.items()}
        for tok in (*intruder_tokens, *genuine_tokens):
            tok.undeclare()
    finally:
        for t in reversed(opened):
            t.close()
    assert peers == {"lab1": 2, "lab2": 2}, peers  # the other pair's certificate is from our CA: it connects
    for pair in ports:
        # only the pair's own local reaches its remote, on the state and the clock key alike
        assert delivered[pair] == {"state": Counter({b"genuine": 50}), "clock": Counter({b"genuine": 50})}, delivered
        assert genuine_token_seen[pair] and not intruder_token_seen[pair]  # the other pair's token is not seen
    for (cert_pair, target), got in heard.items():
        if cert_pair == target:
            assert got[b"remote"] == 2 * 50 * 2, (
                cert_pair,
                got,
            )  # state + clock, each by the exact and the ** subscriber
        else:  # subscribed to everything of the other pair and heard nothing of it (only its own puts, in-session)
            assert b"remote" not in got and b"genuine" not in got, (cert_pair, target, got)


# -- both daemons, authenticated, with an intruder forging new sessions -----------------------


@pytest.mark.serial
@pytest.mark.multiprocess
def test_daemons_over_mtls_ignore_an_intruder_forging_sessions(
    pki: dict[str, Path], tmp_path: Path, free_port: Any
) -> None:
    from teleop.tools.demo import build_parser
    from teleop.tools.pair import Placement, start_pair, stop_process

    port, duration = free_port(), 3.0
    ep = f"tls/127.0.0.1:{port}"
    d = str(pki["ours"])
    args = build_parser().parse_args(["--scenario", "paper-law2", "--duration", str(duration), "--viewer", "none",
                                      "--out", str(tmp_path), "--port", str(port), "--session", "mtls"])  # fmt: skip
    placement = Placement(net={"local": ["--connect", ep, "--tls-dir", d], "remote": ["--listen", ep, "--tls-dir", d]})
    local, remote, start_at = start_pair(args, placement=placement)
    intruder = None
    forged = 0
    try:
        time.sleep(max(0.0, start_at - time.perf_counter()))
        intruder = Transport(tls_config(pki["ours"], INTRUDER, ep, listen=False, session=args.session, acl=None))
        intruder.open()
        pub = intruder.publisher(state_key(args.session, "local"))
        for k in range(FORGED):  # valid messages, CRC and all, each a "new session"; late ones go at once
            time.sleep(max(0.0, start_at + k * (duration - 1.0) / FORGED - time.perf_counter()))
            forged += 1
            t = time.perf_counter() - start_at
            pub.put(encode_state(StateMsg(LOCAL, new_epoch(), 1, max(t, 0.0), max(t, 0.0), (0.0, 0.0), (0.0, 0.0))))
        intruder_peers = len(intruder.peers())
        codes = {
            "local": stop_process(local, start_at + duration + 15),
            "remote": stop_process(remote, start_at + duration + 15),
        }
    finally:
        if intruder is not None:
            intruder.close()
        for p in (local, remote):
            if p.poll() is None:
                p.kill()
    assert codes == {"local": 0, "remote": 0}, (tmp_path / "remote.log").read_text()[-2000:]
    assert forged == FORGED and intruder_peers >= 1  # it was connected and sent them all
    for side in ("local", "remote"):
        s = json.loads((tmp_path / f"{side}.summary.json").read_text())
        link, c = s["link"], s["coupling"]
        assert link["sessions"] == 1 and link["new_sessions"] == 0 and link["rejected"] == 0, link
        assert_carried(tmp_path, side)
        assert_no_hold_but_timing(c, link, peer_summary(tmp_path, side)["coupling"])
        assert c["mode"] == "coupled", c
        assert s["clock_offset_us"]["samples"] > 0  # the clock keys pass the rules too
    remote_trace = load_trace(tmp_path / "remote.npz")
    assert np.all(remote_trace["q_l_seen"][remote_trace["t_scenario"] > 1.0] != 0.0)  # never the forged (0, 0)


# -- coverage-guided fuzzing of the decoder (atheris) -----------------------------------------


@pytest.mark.multiprocess
@pytest.mark.fuzz
def test_atheris_fuzz_target_runs_clean(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    """~30 s of libFuzzer on ``tests/fuzz_wire.py``, seeded with genuine messages (``make test-fuzz``:
    skipped unless the fuzz marker is selected, like the long hypothesis run)."""
    import subprocess
    import sys

    if "fuzz" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("fuzz run; select it with -m fuzz")

    try:
        import atheris  # noqa: F401
    except ImportError:
        pytest.skip("atheris is not installed (pip install atheris)")
    from teleop.shared.protocol.wire import PING, ClockMsg, encode_clock

    corpus = tmp_path / "corpus"
    corpus.mkdir()
    from teleop.shared.protocol.wire import Agreement, Authenticator, HelloMsg, encode_hello

    auth = Authenticator(bytes(range(32)), "fuzz")  # the target's key: seeds that pass the MAC
    seeds = [encode_state(StateMsg(LOCAL, 7, k, 1.0, 1.5, (0.1 * k, -0.2), (0.0, 3.0)), auth) for k in range(1, 4)]
    seeds.append(encode_clock(ClockMsg(PING, 1, 9, 2, 1.0, 0.0, 0.0), auth))
    seeds.append(
        encode_hello(
            HelloMsg(1, 5, 1, b"n" * 16, 0, bytes(16), False, Agreement(b"s" * 8, b"h" * 8, b"l" * 8, 2, 1000.0, None)),
            auth,
        )
    )
    for i, raw in enumerate(seeds):
        (corpus / f"seed{i}").write_bytes(raw)
    target = Path(__file__).with_name("fuzz_wire.py")
    proc = subprocess.run(
        [sys.executable, str(target), str(corpus), "-max_total_time=30", "-timeout=5", "-rss_limit_mb=1024"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    tail = proc.stderr[-3000:]
    assert proc.returncode == 0, tail
    assert "Done" in proc.stderr and "crash-" not in proc.stderr, tail


# -- two hosts (network namespaces), authenticated ---------------------------------------------


def _netns_reason() -> str | None:
    from teleop.tools.netns import netns_unavailable_reason

    return netns_unavailable_reason()


@pytest.mark.serial
@pytest.mark.multiprocess
@pytest.mark.netns
@pytest.mark.skipif(_netns_reason() is not None, reason=str(_netns_reason()))
def test_two_hosts_over_mtls_with_access_control(tmp_path: Path, free_port: Any) -> None:
    """docs/SECURITY.md's two-host commands, in two namespaces: certificates with the remote
    host's address as a name, the remote listening on tls/ADDR, the local verifying it."""
    from teleop.tools.demo import build_parser
    from teleop.tools.netns import NetnsLab
    from teleop.tools.pair import Placement, start_pair, stop_process

    port, duration = free_port(), 2.5
    with NetnsLab("tlsec", ["remote", "local"], net=79) as lab:
        addr = lab.address("remote")
        certs = tmp_path / "certs"
        assert certs_main([str(certs), "lab2", "--san", addr]) == 0
        ep = f"tls/{addr}:{port}"
        args = build_parser().parse_args(["--scenario", "paper-law2", "--duration", str(duration), "--viewer", "none",
                                          "--out", str(tmp_path), "--port", str(port), "--session", "lab2"])  # fmt: skip
        placement = Placement(
            prefix={side: lab.exec_prefix(side) for side in ("local", "remote")},
            net={
                "remote": ["--listen", ep, "--tls-dir", str(certs)],
                "local": ["--connect", ep, "--tls-dir", str(certs)],
            },
        )
        local, remote, start_at = start_pair(args, placement=placement)
        codes = {
            "local": stop_process(local, start_at + duration + 15),
            "remote": stop_process(remote, start_at + duration + 15),
        }
    assert codes == {"local": 0, "remote": 0}, (tmp_path / "local.log").read_text()[-2000:]
    for side in ("local", "remote"):
        s = json.loads((tmp_path / f"{side}.summary.json").read_text())
        assert s["coupling"]["mode"] == "coupled", s["coupling"]
        assert_carried(tmp_path, side)


# -- through a router: the router enforces the pair's rules ----------------------------------


@pytest.mark.serial
def test_router_with_access_rules_forwards_only_the_pair(tmp_path: Path, free_port: Any) -> None:
    """``teleop-certs --router`` config on a router; stations in client mode with ``--tls-dir``
    (their own rules then name the router); an intruder with a right-CA certificate."""
    from collections import Counter

    from teleop.tools.certs import make_cert

    d = tmp_path / "certs"
    assert certs_main([str(d), "--router", "--session", "lab3"]) == 0
    make_cert(d, INTRUDER)
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    router = Transport(TransportConfig(mode="router", config_file=str(d / "router.json"), listen=(ep,), session="lab3"))
    router.open()
    opened = [router]
    try:

        def station(side: str) -> Transport:
            t = Transport(parse(side, ["--mode", "client", "--connect", ep, "--tls-dir", str(d), "--session", "lab3"]))
            t.open()
            opened.append(t)
            return t

        local, remote = station("local"), station("remote")
        assert local.config.access_control["subjects"][0]["cert_common_names"] == ["teleop-router"]  # type: ignore[index]
        intruder = Transport(TransportConfig(mode="client", connect=(ep,), session="lab3", root_ca=str(d / "ca.pem"),
                                             cert=str(d / f"{INTRUDER}.pem"), key=str(d / f"{INTRUDER}.key"),
                                             enable_mtls=True))  # fmt: skip
        intruder.open()
        opened.append(intruder)
        at_remote = remote.subscribe(state_key("lab3", "local"))
        at_local = local.subscribe(state_key("lab3", "remote"))
        spy = intruder.subscribe(state_key("lab3", "remote"))
        token = local.declare_token(liveliness_key("lab3", "local"))
        watch = remote.watch_liveliness(liveliness_key("lab3", "local"))
        time.sleep(0.5)
        pubs = {b"L": local.publisher(state_key("lab3", "local")), b"R": remote.publisher(state_key("lab3", "remote")),
                b"I": intruder.publisher(state_key("lab3", "local")), b"X": intruder.publisher(state_key("lab3", "remote"))}  # fmt: skip
        for _ in range(50):
            for tag, pub in pubs.items():
                pub.put(tag)
            time.sleep(0.005)
        time.sleep(0.3)
        assert Counter(at_remote.drain()) == {b"L": 50}
        assert Counter(at_local.drain()) == {b"R": 50}
        assert b"R" not in spy.drain() and watch.alive  # (it hears only its own puts, delivered in-session)
        token.undeclare()
    finally:
        for t in reversed(opened):
            t.close()
