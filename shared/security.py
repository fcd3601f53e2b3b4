"""Zenoh access control for a station pair: only the paired station may publish its keys.

:func:`station_access_control` builds the ``access_control`` section of a station's Zenoh
configuration (eclipse-zenoh 1.10 schema: ``enabled``, ``default_permission``, ``rules``,
``subjects``, ``policies``). With ``default_permission = "deny"`` every message that no
rule allows is dropped, in both directions, so the rules list exactly what a station pair
exchanges on ``teleop/{session}/...``:

=========  ======================================  =========================================
flow       what the peer (certificate CN = peer)   keys
=========  ======================================  =========================================
ingress    ``put``                                 ``{peer}/state``, ``{peer}/clock``
ingress    ``declare_subscriber``                  ``{own}/state``, ``{own}/clock``
ingress    ``liveliness_token``                    ``{peer}/alive``
ingress    ``declare_liveliness_subscriber``,      ``{own}/alive``
           ``liveliness_query``
egress     ``put``                                 ``{own}/state``, ``{own}/clock``
egress     ``declare_subscriber``                  ``{peer}/state``, ``{peer}/clock``
egress     ``liveliness_token``                    ``{own}/alive``
egress     ``declare_liveliness_subscriber``,      ``{peer}/alive``
           ``liveliness_query``
=========  ======================================  =========================================

Beside the pair, a station's status record (``{own}/status``, :mod:`shared.status`) may go
to a monitor (``teleop-status``, certificate CN ``teleop-status``: it may subscribe to that
key and watch the station's liveliness, nothing else), and a local station's external
operator (CN ``teleop-operator``) may put on ``operator/setpoint`` and hear
``operator/feedback``. Only the station's own certificate publishes its status key: no
rule lets any subject put a status on ingress, and through a router the router's rules
(:func:`router_access_control`) take ``{side}/status`` from ``{side}``'s certificate only.

The subject is the peer's certificate common name (``cert_common_names``), which Zenoh
only knows on a TLS link with mutual authentication (``enable_mtls``): with plain TCP no
subject matches and everything is denied. Egress ``declare_subscriber`` is needed in peer
mode (FIELD_NOTES): a publisher only sends to peers whose subscriptions it has heard of.
Zenoh ids are not authenticated and are never used as identities here.

A certificate from another CA, or none, is refused at the TLS handshake (``open()`` still
succeeds in peer mode: the session simply has no peer). A certificate from the right CA
with another common name connects, but no rule names it, so its puts are dropped on
ingress and nothing is sent to it.
"""

from __future__ import annotations

from typing import Any

from shared.transport import clock_key, liveliness_key, operator_key, state_key, status_key

DEFAULT_COMMON_NAMES = {"local": "teleop-local", "remote": "teleop-remote"}
"""The certificate common names ``teleop-certs`` gives the two stations."""

MONITOR_COMMON_NAME = "teleop-status"
"""The certificate common name of ``teleop-status`` (``teleop-certs`` makes one)."""

OPERATOR_COMMON_NAME = "teleop-operator"
"""The certificate common name of ``teleop-operator`` (``teleop-certs`` makes one)."""


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


def station_access_control(side: str, session: str, peer_common_name: str | None = None, *,
                           monitor_common_name: str | None = MONITOR_COMMON_NAME,
                           operator_common_name: str | None = OPERATOR_COMMON_NAME,
                           relay: bool = False) -> dict[str, Any]:  # fmt: skip
    """The ``access_control`` section of ``side``'s Zenoh config for experiment ``session``.

    Args:
        side: ``"local"`` or ``"remote"`` (this station).
        session: the experiment name (second key chunk).
        peer_common_name: the paired station's certificate CN (default: the ``teleop-certs``
            name of the other side).
        monitor_common_name: the CN of a ``teleop-status`` that may read this station's status
            (None: none).
        operator_common_name: the CN of an external operator that may drive a local station
            (None: none; the remote has no operator).
        relay: the peer subject is a router (client mode): it relays the monitor's and the
            operator's traffic too, so it gets their rules (the router checks who sends).

    Returns:
        A JSON-ready dict for :attr:`shared.transport.TransportConfig.access_control`.
    """
    if side not in DEFAULT_COMMON_NAMES:
        raise ValueError(f"side must be local or remote, got {side!r}")
    peer = "remote" if side == "local" else "local"
    cn = peer_common_name or DEFAULT_COMMON_NAMES[peer]
    own_data = [state_key(session, side), clock_key(session, side)]
    peer_data = [state_key(session, peer), clock_key(session, peer)]
    own_alive, peer_alive = [liveliness_key(session, side)], [liveliness_key(session, peer)]
    live_sub = ["declare_liveliness_subscriber", "liveliness_query"]
    rules = [
        _rule("peer-puts-in", "ingress", ["put"], peer_data),
        _rule("peer-subscribes-in", "ingress", ["declare_subscriber"], own_data),
        _rule("peer-token-in", "ingress", ["liveliness_token"], peer_alive),
        _rule("peer-watches-in", "ingress", live_sub, own_alive),
        _rule("own-puts-out", "egress", ["put"], own_data),
        _rule("own-subscribes-out", "egress", ["declare_subscriber"], peer_data),
        _rule("own-token-out", "egress", ["liveliness_token"], own_alive),
        _rule("own-watches-out", "egress", live_sub, peer_alive),
    ]
    pair = [r["id"] for r in rules]
    own_status = [status_key(session, side)]
    status_rules = [
        _rule("status-interest-in", "ingress", ["declare_subscriber"], own_status),
        _rule("status-watch-in", "ingress", live_sub, own_alive),
        _rule("own-status-out", "egress", ["put"], own_status),
    ]
    setpoint, feedback = [operator_key(session, "setpoint")], [operator_key(session, "feedback")]
    operator_rules = [
        _rule("operator-puts-in", "ingress", ["put"], setpoint),
        _rule("operator-interest-out", "egress", ["declare_subscriber"], setpoint),
        _rule("feedback-interest-in", "ingress", ["declare_subscriber"], feedback),
        _rule("own-feedback-out", "egress", ["put"], feedback),
    ] if side == "local" else []  # fmt: skip
    rules += status_rules + operator_rules
    subjects = [{"id": "paired-station", "cert_common_names": [cn]}]
    policies = [{"id": "pair", "rules": pair, "subjects": ["paired-station"]}]
    if relay:  # a router in between: it relays the status and the operator (it checks who sends what)
        policies[0]["rules"] = pair + [r["id"] for r in status_rules + operator_rules]
    if monitor_common_name:
        subjects.append({"id": "status-monitor", "cert_common_names": [monitor_common_name]})
        policies.append({"id": "monitor", "rules": [r["id"] for r in status_rules] + ["own-token-out"],
                         "subjects": ["status-monitor"]})  # fmt: skip
    if operator_rules and operator_common_name:
        subjects.append({"id": "operator", "cert_common_names": [operator_common_name]})
        policies.append({"id": "operator", "rules": [r["id"] for r in operator_rules], "subjects": ["operator"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------------------------
# Daemon flags: --tls-dir, --peer-cn, --access-control
# --------------------------------------------------------------------------------------------


def add_security_args(parser: Any) -> Any:
    """Add ``--tls-dir``, ``--peer-cn`` and ``--[no-]access-control`` to a daemon's parser."""
    g = parser.add_argument_group("authentication (mTLS + access control)")
    g.add_argument(
        "--tls-dir",
        default=None,
        metavar="DIR",
        help="teleop-certs directory: ca.pem and teleop-<side>.pem/.key, mutual TLS, and access "
        "control allowing only the paired station (use tls/ endpoints)",
    )
    g.add_argument(
        "--peer-cn",
        default=None,
        metavar="NAME",
        help="certificate common name of the paired station (default teleop-<peer>); implies --access-control",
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


def tls_files_from_args(args: Any, side: str) -> dict[str, Any]:
    """The TLS fields ``--tls-dir`` implies (CA, this side's certificate and key, mutual TLS)."""
    from pathlib import Path

    from shared.config import ConfigError

    tls_dir = getattr(args, "tls_dir", None)
    if tls_dir is None:
        return {}
    d = Path(tls_dir)
    own = DEFAULT_COMMON_NAMES[side]
    for name in ("ca.pem", f"{own}.pem", f"{own}.key"):
        if not (d / name).is_file():
            raise ConfigError("tls_dir", f"{d / name} not found (make it with: teleop-certs {d})")
    return {"root_ca": str(d / "ca.pem"), "cert": str(d / f"{own}.pem"), "key": str(d / f"{own}.key"), "enable_mtls": True}


def security_from_args(args: Any, side: str, cfg: Any) -> Any:
    """Add the access rules the flags ask for to a built :class:`~shared.transport.TransportConfig`.

    Access control is on with ``--access-control``, ``--peer-cn`` or ``--tls-dir`` (unless
    ``--no-access-control``). The subject is ``--peer-cn``, by default the other station's
    ``teleop-certs`` name, or ``teleop-router`` in client mode (the router then enforces which
    station may publish what: :func:`router_access_control`). It needs mutual TLS and ``tls/`` (or ``quic/``) endpoints: on
    another link no certificate names the peer, so every message would be denied; both are
    refused with :class:`~shared.config.ConfigError`.
    """
    from dataclasses import replace

    from shared.config import ConfigError

    peer = "remote" if side == "local" else "local"
    acl = getattr(args, "access_control", None)
    peer_cn = getattr(args, "peer_cn", None)
    if acl is None:
        acl = getattr(args, "tls_dir", None) is not None or peer_cn is not None
    if not acl:
        return cfg
    if peer_cn is None:  # through a router, the station's only link is to the router
        peer_cn = ROUTER_COMMON_NAME if cfg.mode == "client" else DEFAULT_COMMON_NAMES[peer]
    out = replace(cfg, access_control=station_access_control(side, cfg.session, peer_cn, relay=cfg.mode == "client"))
    if not out.enable_mtls:
        raise ConfigError("access_control", "needs mutual TLS (--tls-dir, or --tls-mtls with CA, cert and key)")
    used = (*out.connect, *(() if out.mode == "client" else out.listen))  # a client does not listen
    plain = [ep for ep in used if not ep.startswith(("tls/", "quic/"))]
    if plain:
        raise ConfigError("access_control", f"needs tls/ endpoints; plain ones would deny everything: {plain}")
    return out


def transport_from_args(args: Any, side: str) -> Any:
    """A daemon's :class:`~shared.transport.TransportConfig` from its flags, security included.

    ``--tls-dir`` fills in the TLS files first, so explicit ``--tls-*`` flags override them;
    then the access rules (:func:`security_from_args`).
    """
    from dataclasses import replace

    from shared.transport import default_for_side, transport_config_from_args

    base = default_for_side(side)
    files = tls_files_from_args(args, side)
    base = replace(base, **files) if files else base
    return security_from_args(args, side, transport_config_from_args(args, side, base=base))


ROUTER_COMMON_NAME = "teleop-router"
"""The certificate common name ``teleop-certs --router`` gives a router."""


def router_access_control(session: str, local_cn: str = "teleop-local", remote_cn: str = "teleop-remote", *,
                          monitor_cn: str = MONITOR_COMMON_NAME, operator_cn: str = OPERATOR_COMMON_NAME) -> dict[str, Any]:  # fmt: skip
    """The ``access_control`` section of a router between the two stations (client mode).

    Each station's certificate may put only its own ``state`` / ``clock`` / ``status`` keys
    and declare its own liveliness token, and subscribe only to the other's; the router
    forwards only those (egress rules per destination station). The monitor's certificate
    (``teleop-status``) may subscribe to both status keys and watch both tokens; the
    operator's (``teleop-operator``) may put set-points for the local station and hear its
    feedback. Anyone else is denied everything.
    """
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects = []
    for side, cn in (("local", local_cn), ("remote", remote_cn)):
        peer = "remote" if side == "local" else "local"
        own = [state_key(session, side), clock_key(session, side)]
        other = [state_key(session, peer), clock_key(session, peer)]
        live_sub = ["declare_liveliness_subscriber", "liveliness_query"]
        mine = [
            _rule(f"{side}-puts-in", "ingress", ["put"], own),
            _rule(f"{side}-subscribes-in", "ingress", ["declare_subscriber"], other),
            _rule(f"{side}-token-in", "ingress", ["liveliness_token"], [liveliness_key(session, side)]),
            _rule(f"{side}-watches-in", "ingress", live_sub, [liveliness_key(session, peer)]),
            _rule(f"{side}-gets-out", "egress", ["put"], other),
            _rule(f"{side}-interest-out", "egress", ["declare_subscriber"], own),
            _rule(f"{side}-peer-token-out", "egress", ["liveliness_token"], [liveliness_key(session, peer)]),
            _rule(f"{side}-watchers-out", "egress", live_sub, [liveliness_key(session, side)]),
            _rule(f"{side}-status-in", "ingress", ["put"], [status_key(session, side)]),
            _rule(f"{side}-status-interest-out", "egress", ["declare_subscriber"], [status_key(session, side)]),
        ]
        if side == "local":
            mine += [
                _rule("local-setpoint-interest-in", "ingress", ["declare_subscriber"], [operator_key(session, "setpoint")]),
                _rule("local-setpoint-out", "egress", ["put"], [operator_key(session, "setpoint")]),
                _rule("local-feedback-in", "ingress", ["put"], [operator_key(session, "feedback")]),
                _rule("local-feedback-interest-out", "egress", ["declare_subscriber"], [operator_key(session, "feedback")]),
            ]
        rules += mine
        subjects.append({"id": f"{side}-station", "cert_common_names": [cn]})
        policies.append({"id": f"{side}-policy", "rules": [r["id"] for r in mine], "subjects": [f"{side}-station"]})
    statuses = [status_key(session, side) for side in ("local", "remote")]
    tokens = [liveliness_key(session, side) for side in ("local", "remote")]
    monitor = [
        _rule("monitor-interest-in", "ingress", ["declare_subscriber"], statuses),
        _rule("monitor-watches-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], tokens),
        _rule("monitor-status-out", "egress", ["put"], statuses),
        _rule("monitor-tokens-out", "egress", ["liveliness_token"], tokens),
    ]
    operator = [
        _rule("operator-setpoint-in", "ingress", ["put"], [operator_key(session, "setpoint")]),
        _rule("operator-setpoint-interest-out", "egress", ["declare_subscriber"], [operator_key(session, "setpoint")]),
        _rule("operator-feedback-interest-in", "ingress", ["declare_subscriber"], [operator_key(session, "feedback")]),
        _rule("operator-feedback-out", "egress", ["put"], [operator_key(session, "feedback")]),
    ]
    for name, cn, mine in (("monitor", monitor_cn, monitor), ("operator", operator_cn, operator)):
        rules += mine
        subjects.append({"id": name, "cert_common_names": [cn]})
        policies.append({"id": f"{name}-policy", "rules": [r["id"] for r in mine], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def monitor_access_control(session: str, *, relay: bool = False,
                           station_cns: dict[str, str] | None = None) -> dict[str, Any]:  # fmt: skip
    """The ``access_control`` section of ``teleop-status`` over mutual TLS.

    It takes ``{side}/status`` only from ``{side}``'s certificate (each station its own key)
    and their liveliness tokens; with ``relay`` (client mode) from the router's certificate,
    which enforces the same itself (:func:`router_access_control`). The keys are exact, as
    everywhere in these rules: one session.
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    names = {"router": ROUTER_COMMON_NAME} if relay else dict(station_cns or DEFAULT_COMMON_NAMES)
    for who, cn in names.items():
        sides = ("local", "remote") if who == "router" else (who,)
        statuses = [status_key(session, side) for side in sides]
        tokens = [liveliness_key(session, side) for side in sides]
        mine = [
            _rule(f"{who}-status-in", "ingress", ["put"], statuses),
            _rule(f"{who}-token-in", "ingress", ["liveliness_token"], tokens),
            _rule(f"{who}-interest-out", "egress", ["declare_subscriber"], statuses),
            _rule(f"{who}-watch-out", "egress", ["declare_liveliness_subscriber", "liveliness_query"], tokens),
        ]
        rules += mine
        subjects.append({"id": who, "cert_common_names": [cn]})
        policies.append({"id": f"{who}-policy", "rules": [r["id"] for r in mine], "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(directory: str, session: str) -> dict[str, Any]:
    """A zenoh JSON config for ``teleop-router --config``: mutual TLS with the ``teleop-certs``
    files in ``directory`` and :func:`router_access_control` for ``session``."""
    from pathlib import Path

    d = Path(directory).resolve()
    cert, key = str(d / f"{ROUTER_COMMON_NAME}.pem"), str(d / f"{ROUTER_COMMON_NAME}.key")
    return {
        "mode": "router",
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
            "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key,
        }}},
        "access_control": router_access_control(session),
    }  # fmt: skip
