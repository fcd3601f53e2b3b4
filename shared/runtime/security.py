"""Zenoh access control for a station pair: only the pair's certificates, only the pair's keys.

Certificates name a **pair**, not a role: ``teleop-certs DIR PAIR`` issues ``teleop-PAIR-local``,
``teleop-PAIR-remote`` and ``teleop-PAIR-operator`` (:func:`pair_common_name`), and the pair runs
under session ``PAIR`` (keys ``teleop/PAIR/...``). :func:`station_access_control` builds a station's
``access_control`` section (eclipse-zenoh 1.10 schema) with ``default_permission = "deny"``: the
paired station's certificate (the one subject; Zenoh knows it only over mutual TLS) may put and
declare tokens on its own side's keys ``teleop/PAIR/{peer}/**`` and listen on ours, in both flows;
the lab-wide monitor (``teleop-status``) may only read the station's status key and watch its
token; the pair's operator may only put set-points for its local station and hear the feedback.
A station of another pair from the same CA is a subject of no rule: denied everything. Through a
router, :func:`router_access_control` enforces the same per station. Independently, every message
carries a MAC under the pair key (:mod:`teleop.shared.protocol.wire`). See docs/SECURITY.md.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError
from teleop.shared.runtime.keys import add_key_args
from teleop.shared.runtime.transport.interface import liveliness_key, operator_key, status_key, validate_session
from teleop.shared.side import SIDES

MONITOR_COMMON_NAME = "teleop-status"
"""The certificate common name of ``teleop-status`` (``teleop-certs`` makes one; lab-wide, read-only)."""

PAIR_ROLES = ("local", "remote", "operator")


def pair_common_name(pair: str, side: str) -> str:
    """The certificate common name of ``side`` (``local``, ``remote`` or ``operator``) of
    pair ``pair``: ``teleop-PAIR-SIDE``."""
    if side not in PAIR_ROLES:
        raise ValueError(f"side must be one of {', '.join(PAIR_ROLES)}, got {side!r}")
    return f"teleop-{validate_session(pair, field_name='pair')}-{side}"


def pair_keys(pair: str, side: str) -> str:
    """Every key of ``side`` in pair ``pair``: ``teleop/PAIR/SIDE/**``."""
    return f"teleop/{validate_session(pair, field_name='pair')}/{side}/**"


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


_PUBLISH = ["put", "liveliness_token"]
_LISTEN = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def _ids(rules: list[dict[str, Any]]) -> list[str]:
    return [r["id"] for r in rules]


def _section(rules: list[dict[str, Any]], grants: list[tuple[str, str, str, list[str]]]) -> dict[str, Any]:
    """An ``access_control`` section: deny by default, ``rules``, and per grant ``(subject id,
    certificate CN, policy id, rule ids)`` a subject and its policy."""
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": who, "cert_common_names": [cn]} for who, cn, _, _ in grants],
        "policies": [{"id": policy, "rules": ids, "subjects": [who]} for who, _, policy, ids in grants],
    }


def station_access_control(side: str, session: str, peer_common_name: str | None = None, *,
                           monitor_common_name: str | None = MONITOR_COMMON_NAME,
                           operator_common_name: str | None = "",
                           relay: bool = False) -> dict[str, Any]:  # fmt: skip
    """The ``access_control`` section of ``side``'s Zenoh config for pair ``session`` (JSON-ready).

    The subjects: the paired station (``peer_common_name``, default :func:`pair_common_name`), a
    monitor and (local side) an operator (their CNs; None: none; ``""``: ``teleop-PAIR-operator``).
    ``relay``: the peer is a router (client mode) and relays the monitor's and the operator's
    traffic too, so it gets their rules (the router checks who sends).
    """
    if side not in SIDES:
        raise ValueError(f"side must be local or remote, got {side!r}")
    peer = "remote" if side == "local" else "local"
    cn = peer_common_name or pair_common_name(session, peer)
    if operator_common_name == "":
        operator_common_name = pair_common_name(session, "operator")
    own, theirs = [pair_keys(session, side)], [pair_keys(session, peer)]
    pair_rules = [
        _rule("peer-publishes-in", "ingress", _PUBLISH, theirs),
        _rule("peer-listens-in", "ingress", _LISTEN, own),
        _rule("own-publishes-out", "egress", _PUBLISH, own),
        _rule("own-listens-out", "egress", _LISTEN, theirs),
    ]
    own_status, own_alive = [status_key(session, side)], [liveliness_key(session, side)]
    status_rules = [  # exact keys: the monitor reads the status and watches the token, nothing else
        _rule("status-interest-in", "ingress", ["declare_subscriber"], own_status),
        _rule("status-watch-in", "ingress", _WATCH, own_alive),
        _rule("own-status-out", "egress", ["put"], own_status),
        _rule("own-token-to-monitor", "egress", ["liveliness_token"], own_alive),
    ]
    setpoint, feedback = [operator_key(session, "setpoint")], [operator_key(session, "feedback")]
    operator_rules = [
        _rule("operator-puts-in", "ingress", ["put"], setpoint),
        _rule("operator-interest-out", "egress", ["declare_subscriber"], setpoint),
        _rule("feedback-interest-in", "ingress", ["declare_subscriber"], feedback),
        _rule("own-feedback-out", "egress", ["put"], feedback),
    ] if side == "local" else []  # fmt: skip
    relayed = _ids(status_rules + operator_rules) if relay else []  # a router relays the monitor and the operator
    grants = [("paired-station", cn, "pair", _ids(pair_rules) + relayed)]
    if monitor_common_name:
        grants.append(("status-monitor", monitor_common_name, "monitor", _ids(status_rules)))
    if operator_rules and operator_common_name:
        grants.append(("operator", operator_common_name, "operator", _ids(operator_rules)))
    return _section(pair_rules + status_rules + operator_rules, grants)


# Daemon flags: --tls-dir, --peer-cn, --access-control, --key-file, --insecure --------------------


def add_security_args(parser: Any) -> Any:
    """Add ``--key-file``, ``--insecure``, ``--tls-dir``, ``--peer-cn`` and ``--[no-]access-control``."""
    add_key_args(parser.add_argument_group("authentication of every message (pair key)"))
    g = parser.add_argument_group("mutual TLS and access control")
    g.add_argument(
        "--tls-dir",
        metavar="DIR",
        help="teleop-certs directory: ca.pem and teleop-<session>-<side>.pem/.key, mutual TLS, access "
        "control allowing only the paired station on the pair's keys (use tls/ endpoints), and the pair key "
        "(default: no TLS)",
    )
    g.add_argument(
        "--peer-cn",
        metavar="NAME",
        help="certificate common name of the paired station (default teleop-<session>-<peer>); implies --access-control",
    )
    g.add_argument(
        "--access-control",
        dest="access_control",
        action="store_true",
        default=None,
        help="only the paired station's certificate may publish its keys or receive ours",
    )
    g.add_argument("--no-access-control", dest="access_control", action="store_false", help="no access rules")
    return parser


def tls_files_from_args(args: Any, side: str, session: str = "default") -> dict[str, Any]:
    """The TLS fields ``--tls-dir`` implies (CA, this pair's certificate and key for ``side``, mutual TLS)."""
    if getattr(args, "tls_dir", None) is None:
        return {}
    d, own = Path(args.tls_dir), pair_common_name(session, side)
    for name in ("ca.pem", f"{own}.pem", f"{own}.key"):
        if not (d / name).is_file():
            raise ConfigError("tls_dir", f"{d / name} not found (make it with: teleop-certs {d} {session})")
    return {
        "root_ca": str(d / "ca.pem"),
        "cert": str(d / f"{own}.pem"),
        "key": str(d / f"{own}.key"),
        "enable_mtls": True,
    }


def security_from_args(args: Any, side: str, cfg: Any) -> Any:
    """Add the access rules the flags ask for to a built :class:`~teleop.shared.runtime.transport.settings.TransportConfig`.

    Access control is on with ``--access-control``, ``--peer-cn`` or ``--tls-dir`` (unless
    ``--no-access-control``). The subject is ``--peer-cn``, by default the other station's
    ``teleop-certs`` name for this pair, or ``teleop-router`` in client mode (the router then enforces
    which station may publish what). It needs mutual TLS and ``tls/`` (or ``quic/``) endpoints (on
    another link no certificate names the peer: everything would be denied), else :class:`ConfigError`.
    """
    peer = "remote" if side == "local" else "local"
    acl = getattr(args, "access_control", None)
    peer_cn = getattr(args, "peer_cn", None)
    if acl is None:
        acl = getattr(args, "tls_dir", None) is not None or peer_cn is not None
    if not acl:
        return cfg
    if peer_cn is None:  # through a router, the station's only link is to the router
        peer_cn = ROUTER_COMMON_NAME if cfg.mode == "client" else pair_common_name(cfg.session, peer)
    out = replace(cfg, access_control=station_access_control(side, cfg.session, peer_cn, relay=cfg.mode == "client"))
    if not out.enable_mtls:
        raise ConfigError("access_control", "needs mutual TLS (--tls-dir, or --tls-mtls with CA, cert and key)")
    used = (*out.connect, *(() if out.mode == "client" else out.listen))  # a client does not listen
    plain = [ep for ep in used if not ep.startswith(("tls/", "quic/"))]
    if plain:
        raise ConfigError("access_control", f"needs tls/ endpoints; plain ones would deny everything: {plain}")
    return out


def transport_from_args(args: Any, side: str) -> Any:
    """A daemon's :class:`~teleop.shared.runtime.transport.settings.TransportConfig` from its flags:
    the TLS files ``--tls-dir`` implies first (explicit ``--tls-*`` flags override them), then the
    access rules (:func:`security_from_args`)."""
    from teleop.shared.runtime.transport.settings import default_for_side, transport_config_from_args

    base = default_for_side(side)
    base = replace(base, **tls_files_from_args(args, side, getattr(args, "session", None) or base.session))
    return security_from_args(args, side, transport_config_from_args(args, side, base=base))


ROUTER_COMMON_NAME = "teleop-router"
"""The certificate common name ``teleop-certs --router`` gives a router."""


def router_access_control(
    pairs: str | list[str] | tuple[str, ...], *, monitor_cn: str = MONITOR_COMMON_NAME
) -> dict[str, Any]:
    """The ``access_control`` section of a router between the stations of ``pairs`` (client mode).

    Each station's certificate (``teleop-PAIR-SIDE``) may put only on its own side's keys of its own
    pair and subscribe only to the other side's (the router forwards only those); the pair's operator
    may put set-points for its local station and hear the feedback; the monitor may subscribe to
    every status key and watch every token. Anyone else is denied everything.
    """
    rules: list[dict[str, Any]] = []
    grants: list[tuple[str, str, str, list[str]]] = []

    def grant(who: str, cn: str, mine: list[dict[str, Any]]) -> None:
        rules.extend(mine)
        grants.append((who, cn, f"{who}-policy", _ids(mine)))

    statuses: list[str] = []
    tokens: list[str] = []
    for pair in [pairs] if isinstance(pairs, str) else list(pairs):
        setpoint, feedback = [operator_key(pair, "setpoint")], [operator_key(pair, "feedback")]
        for side in SIDES:
            peer = "remote" if side == "local" else "local"
            own, other = [pair_keys(pair, side)], [pair_keys(pair, peer)]
            tag = f"{pair}-{side}"
            mine = [
                _rule(f"{tag}-publishes-in", "ingress", _PUBLISH, own),
                _rule(f"{tag}-listens-in", "ingress", _LISTEN, other),
                _rule(f"{tag}-gets-out", "egress", _PUBLISH, other),
                _rule(f"{tag}-interest-out", "egress", _LISTEN, own),
            ]
            if side == "local":  # the pair's operator, relayed to and from its local station
                mine += [
                    _rule(f"{tag}-setpoint-interest-in", "ingress", ["declare_subscriber"], setpoint),
                    _rule(f"{tag}-setpoint-out", "egress", ["put"], setpoint),
                    _rule(f"{tag}-feedback-in", "ingress", ["put"], feedback),
                    _rule(f"{tag}-feedback-interest-out", "egress", ["declare_subscriber"], feedback),
                ]
            grant(f"{tag}-station", pair_common_name(pair, side), mine)
            statuses.append(status_key(pair, side))
            tokens.append(liveliness_key(pair, side))
        grant(f"{pair}-operator", pair_common_name(pair, "operator"), [
            _rule(f"{pair}-operator-setpoint-in", "ingress", ["put"], setpoint),
            _rule(f"{pair}-operator-setpoint-interest-out", "egress", ["declare_subscriber"], setpoint),
            _rule(f"{pair}-operator-feedback-interest-in", "ingress", ["declare_subscriber"], feedback),
            _rule(f"{pair}-operator-feedback-out", "egress", ["put"], feedback),
        ])  # fmt: skip
    grant("monitor", monitor_cn, [
        _rule("monitor-interest-in", "ingress", ["declare_subscriber"], statuses),
        _rule("monitor-watches-in", "ingress", _WATCH, tokens),
        _rule("monitor-status-out", "egress", ["put"], statuses),
        _rule("monitor-tokens-out", "egress", ["liveliness_token"], tokens),
    ])  # fmt: skip
    return _section(rules, grants)


def monitor_access_control(session: str, *, relay: bool = False,
                           station_cns: dict[str, str] | None = None) -> dict[str, Any]:  # fmt: skip
    """The ``access_control`` section of ``teleop-status`` over mutual TLS: ``{side}/status`` and the
    liveliness tokens only from ``{side}``'s certificate of pair ``session``, or with ``relay``
    (client mode) from the router's, which enforces the same itself (:func:`router_access_control`)."""
    rules: list[dict[str, Any]] = []
    grants: list[tuple[str, str, str, list[str]]] = []
    stations = station_cns or {side: pair_common_name(session, side) for side in SIDES}
    for who, cn in ({"router": ROUTER_COMMON_NAME} if relay else stations).items():
        sides = SIDES if who == "router" else (who,)
        statuses = [status_key(session, side) for side in sides]
        tokens = [liveliness_key(session, side) for side in sides]
        mine = [
            _rule(f"{who}-status-in", "ingress", ["put"], statuses),
            _rule(f"{who}-token-in", "ingress", ["liveliness_token"], tokens),
            _rule(f"{who}-interest-out", "egress", ["declare_subscriber"], statuses),
            _rule(f"{who}-watch-out", "egress", _WATCH, tokens),
        ]
        rules += mine
        grants.append((who, cn, f"{who}-policy", _ids(mine)))
    return _section(rules, grants)


def router_config(directory: str, pairs: str | list[str] | tuple[str, ...]) -> dict[str, Any]:
    """A zenoh JSON config for ``teleop-router --config``: mutual TLS with the ``teleop-certs``
    files in ``directory`` and :func:`router_access_control` for ``pairs``."""
    d = Path(directory).resolve()
    cert, key = str(d / f"{ROUTER_COMMON_NAME}.pem"), str(d / f"{ROUTER_COMMON_NAME}.key")
    return {
        "mode": "router",
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
            "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key,
        }}},
        "access_control": router_access_control(pairs),
    }  # fmt: skip
