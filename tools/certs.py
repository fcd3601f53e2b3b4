"""``teleop-certs DIR [PAIR ...]``: a development CA, each pair's certificates and a key per pair.

Certificates name a pair, not a role: ``teleop-PAIR-local``, ``-remote``, ``-operator`` (and
``teleop-status``, ``teleop-router``, ``--extra``'s) are the common names the access rules of
:mod:`teleop.shared.runtime.security` bind to (docs/SECURITY.md). Every certificate has ``serverAuth``
and ``clientAuth`` (a Zenoh peer listens and connects with one certificate) and the SANs ``localhost``,
``127.0.0.1``, ``::1`` plus ``--san``'s; keys are mode 0600. For development and tests only.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

from teleop.shared.runtime.cli import UsageError, command_parser, run_command, wants_debug, writable_dir

DEFAULT_PAIR = "default"
CLIENT_NAMES = ("teleop-status",)
DEFAULT_SANS = ("localhost", "127.0.0.1", "::1")


def _write(path: Path, data: bytes, *, private: bool = False) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _issue(
    directory: Path, stem: str, common_name: str, days: int, *, ca_dir: Path | None = None, sans: Sequence[str] = ()
) -> tuple[Path, Path]:
    """``STEM.pem`` / ``.key`` (mode 0600) in ``directory``: a fresh ECDSA P-256 key and its certificate for
    ``common_name``, valid from 5 minutes ago for ``days``; a self-signed CA without ``ca_dir``, else an
    end entity (server and client auth, ``sans``) signed by the CA (``ca.pem``, ``ca.key``) in ``ca_dir``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    sans_entries: list = []
    for name in dict.fromkeys(sans):  # de-duplicate, keep order
        try:
            sans_entries.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            sans_entries.append(x509.DNSName(name))
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    ca = ca_dir is None
    issuer, signer = subject, cast(Any, key)
    if ca_dir is not None:
        ca_cert = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
        issuer, signer = ca_cert.subject, serialization.load_pem_private_key((ca_dir / "ca.key").read_bytes(), None)
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, key_cert_sign=ca, crl_sign=ca, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )  # fmt: skip
    if ca_dir is not None:
        usage = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
        issuer_id = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_cert.public_key())  # type: ignore[arg-type]
        builder = (
            builder.add_extension(usage, critical=False)
            .add_extension(x509.SubjectAlternativeName(sans_entries), critical=False)
            .add_extension(issuer_id, critical=False)
        )
    directory.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = directory / f"{stem}.pem", directory / f"{stem}.key"
    _write(cert_path, builder.sign(signer, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
    no_password = serialization.NoEncryption()
    _write(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, no_password),
           private=True)  # fmt: skip
    return cert_path, key_path


def make_cert(
    directory: Path,
    common_name: str,
    *,
    ca_dir: Path | None = None,
    sans: Sequence[str] = DEFAULT_SANS,
    days: int = 825,
) -> tuple[Path, Path]:
    """Create ``<common_name>.pem`` / ``.key`` in ``directory``, signed by the CA (``ca.pem``, ``ca.key``) in
    ``ca_dir`` (default: ``directory``)."""
    return _issue(directory, common_name, common_name, days, ca_dir=directory if ca_dir is None else ca_dir, sans=sans)


def make_dev_pki(
    directory: str | os.PathLike[str],
    *,
    pairs: Sequence[str] = (DEFAULT_PAIR,),
    extra: Sequence[str] = (),
    sans: Sequence[str] = (),
    ca_from: str | os.PathLike[str] | None = None,
) -> dict[str, tuple[Path, Path]]:
    """The whole development set: CA (new, or ``ca_from``'s), each pair's certificates and key, ``extra``
    names; returns ``{name: (cert, key)}`` with ``"ca"`` and ``{"teleop-PAIR": (key file, key file)}``."""
    from teleop.shared.runtime.keys import pair_key_name, write_key_file
    from teleop.shared.runtime.security import pair_common_name

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    if ca_from is None:
        ca = _issue(d, "ca", "teleop development CA", 3650)
        ca_dir = d
    else:
        ca_dir = Path(ca_from)
        ca = (ca_dir / "ca.pem", ca_dir / "ca.key")
        if ca_dir.resolve() != d.resolve():
            _write(d / "ca.pem", ca[0].read_bytes())
            ca = (d / "ca.pem", ca[1])
    out = {"ca": ca}
    all_sans = [*DEFAULT_SANS, *sans]
    names = [pair_common_name(pair, side) for pair in pairs for side in ("local", "remote", "operator")]
    for name in dict.fromkeys((*names, *CLIENT_NAMES, *extra)):
        out[name] = make_cert(d, name, ca_dir=ca_dir, sans=all_sans)
    for pair in pairs:
        key = write_key_file(d / pair_key_name(pair), force=True)
        out[f"teleop-{pair}"] = (key, key)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-certs",
        "A development CA, each pair's certificates (teleop-PAIR-local, -remote, -operator) and a key per pair "
        "(teleop-PAIR.pairkey), plus teleop-status's certificate, all written into DIR (keys mode 0600). "
        "For development and tests: real deployments use their own PKI.",
        ["teleop-certs out/pki lab1", "teleop-certs out/pki lab1 lab2 --router --san remote.lan"],
    )
    p.add_argument("dir", help="output directory")
    p.add_argument(
        "pairs",
        nargs="*",
        metavar="PAIR",
        help=f"pair (session) names: certificates teleop-PAIR-local/-remote and a key per pair (default {DEFAULT_PAIR})",
    )
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="NAME",
        help="one more certificate with common name NAME (repeatable; default: none)",
    )
    p.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="HOST",
        help="extra subject alternative name (DNS name or IP) on every certificate (repeatable; default: none)",
    )
    p.add_argument(
        "--ca-from",
        metavar="DIR",
        help="sign with the CA in DIR (ca.pem, ca.key) instead of creating a new one (default: a new CA)",
    )
    p.add_argument(
        "--router",
        action="store_true",
        help="also a teleop-router certificate and DIR/router.json (mTLS + access rules) for teleop-router --config",
    )
    p.add_argument(
        "--session",
        help="one PAIR, the older spelling (router access rules and certificates; default: the PAIR arguments)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command("teleop-certs", lambda: _run(args), debug=wants_debug(argv))


def _run(args: argparse.Namespace) -> int:
    from teleop.shared.config import ConfigError
    from teleop.shared.runtime.transport.interface import validate_session

    writable_dir(args.dir, "DIR")
    for name in args.extra:
        if not name or "/" in name or name in ("ca",):
            raise UsageError(f"bad --extra name {name!r}")
    pairs = list(dict.fromkeys([*args.pairs, *([args.session] if args.session else [])])) or [DEFAULT_PAIR]
    for pair in pairs:
        try:
            validate_session(pair, field_name="PAIR")
        except ConfigError as exc:
            raise UsageError(f"PAIR {exc.reason}") from exc
    extra = [*args.extra, *(["teleop-router"] if args.router else [])]
    made = make_dev_pki(args.dir, pairs=pairs, extra=extra, sans=args.san, ca_from=args.ca_from)
    for name, (cert, key) in made.items():
        print(f"{name:24} {cert}" + (f"  {key}" if key != cert else "  (pair key, mode 0600)"))
    if args.router:
        import json

        from teleop.shared.runtime.security import router_config

        path = Path(args.dir) / "router.json"
        path.write_text(json.dumps(router_config(args.dir, pairs), indent=2))
        print(f"{'router config':24} {path}  (teleop-router --config {path} --listen tls/0.0.0.0:7447)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
