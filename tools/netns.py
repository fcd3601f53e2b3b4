"""Hosts on one machine for two-host runs: network namespaces joined by veth pairs and a bridge.

``with NetnsLab("tl1", ["remote", "local"]) as lab:`` makes a namespace ``tl1-<host>`` per host, its
``eth0`` at ``10.<net>.0.<i+1>/24`` on a bridge in the root namespace, and removes it all on exit.
Needs root and iproute2.
"""

from __future__ import annotations

import shutil
import subprocess


class NetnsError(RuntimeError):
    """ip netns is unavailable here (not root, no iproute2, or a kernel without netns)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def netns_unavailable_reason() -> str | None:
    """None when namespaces can be created here, else why not (for pytest skips)."""
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    probe = _ip("netns", "add", "teleop-probe", check=False)
    if probe.returncode != 0:
        return f"ip netns unavailable: {probe.stderr.strip()}"
    _ip("netns", "del", "teleop-probe", check=False)
    return None


class NetnsLab:
    """Namespaces ``<prefix>-<host>`` (``hosts`` in address order, the first .1) on 10.``net``.0.0/24,
    joined by a bridge; ``prefix`` (<= 8 characters) also names the bridge and the veths."""

    def __init__(self, prefix: str, hosts: list[str], *, net: int = 77) -> None:
        if len(prefix) > 8:
            raise ValueError("prefix must be at most 8 characters (interface names are <= 15)")
        self.prefix = prefix
        self.hosts = list(hosts)
        self.net = net
        self.bridge = f"{prefix}br"

    def namespace(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def address(self, host: str) -> str:
        return f"10.{self.net}.0.{self.hosts.index(host) + 1}"

    def exec_prefix(self, host: str) -> list[str]:
        """Command prefix that runs a program inside ``host``'s namespace."""
        return ["ip", "netns", "exec", self.namespace(host)]

    def __enter__(self) -> NetnsLab:
        self.cleanup()  # leftovers of a crashed run
        try:
            _ip("link", "add", self.bridge, "type", "bridge")
            _ip("link", "set", self.bridge, "up")
            for i, host in enumerate(self.hosts):
                ns = self.namespace(host)
                _ip("netns", "add", ns)
                veth = f"{self.prefix}v{i}"
                _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("link", "set", veth, "master", self.bridge, "up")
                _ip("-n", ns, "addr", "add", f"{self.address(host)}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except Exception:
            self.cleanup()
            raise
        return self

    def cleanup(self) -> None:
        for host in self.hosts:
            _ip("netns", "del", self.namespace(host), check=False)
        _ip("link", "del", self.bridge, check=False)

    def __exit__(self, *exc_info: object) -> None:
        self.cleanup()
