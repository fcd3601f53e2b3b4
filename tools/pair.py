"""Starting and watching a pair of station daemons as processes (``teleop-demo``, ``teleop-soak``).

Where each daemon runs (:class:`Placement`), its command line (:func:`daemon_command`), a fresh pair
key per run, :func:`start_pair` with an agreed start, the fail-fast :class:`PairWatch`, a clean
:func:`stop_process`, free ports (:func:`resolve_network`) and the progress read back from the
daemons' logs. No threads: the caller's loop polls.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from teleop.shared.runtime.cli import UsageError, check_number
from teleop.shared.side import SIDES

DEFAULT_PORT = 7447
#: s from both daemons saying ready to their agreed first tick: the rest of a start-up after the
#: ready line takes ~0.1-0.3 s idle, ~1 s on a loaded VM (ready itself, 1.2-9 s, is waited for).
LEAD_TIME_S = 1.5
START_FILE = "pair-start"  # in --out: the agreed start; PATH.<side>.ready beside it while starting


@dataclass(frozen=True)
class Placement:
    """Where each daemon runs and how it reaches the other (one host, two namespaces, a router)."""

    prefix: dict[str, list[str]] = field(default_factory=lambda: {"local": [], "remote": []})
    net: dict[str, list[str]] = field(default_factory=dict)


def meeting(endpoint: str, *, router: bool, prefix: dict[str, list[str]] | None = None) -> Placement:
    """Both daemons as clients of a router at ``endpoint``, else the remote listening there."""
    client = ["--mode", "client", "--connect", endpoint]
    net = (
        {"local": client, "remote": client}
        if router
        else {"local": ["--connect", endpoint], "remote": ["--listen", endpoint]}
    )
    return Placement(prefix=prefix or {"local": [], "remote": []}, net=net)


def placement_words(placement: Placement, *, hosts: str, router: bool) -> str:
    """Where the daemons were and how they met, e.g. ``both daemons on this host, the remote listening on ...``."""
    net = placement.net.get("remote", [])
    endpoint = next(
        (value for flag, value in zip(net, net[1:], strict=False) if flag in ("--listen", "--connect")), "?"
    )
    where = "both daemons on this host" if hosts == "one" else "the daemons in two network namespaces joined by veth"
    how = f"through a teleop-router at {endpoint}" if router else f"the remote listening on {endpoint}"
    return f"{where}, {how}"


def daemon_command(
    side: str, args: argparse.Namespace, start: Path | float, extra: list[str], placement: Placement
) -> list[str]:
    """One daemon's command line; ``start``: the pair's start file, or an agreed start already known
    (monotonic s: a daemon restarted into a running pair keeps its time origin)."""
    when = ["--start-at-file", str(start)] if isinstance(start, Path) else ["--start-at", repr(start)]
    viewer = f"save={Path(args.out) / f'{side}.rrd'}" if args.viewer.startswith("save") else args.viewer
    return [
        *placement.prefix[side],
        sys.executable, "-m", f"teleop.{side}_station",  # the package's name: works from any directory
        "--scenario", args.scenario,
        "--duration", str(args.duration),
        "--out", str(args.out),
        "--session", args.session,
        *when,
        "--viewer", viewer,
        *placement.net[side],
        *live_flags(args, side),
        *extra,
    ]  # fmt: skip


KEY_FILE = "pair.key"  # a fresh key per run in --out (mode 0600), never on a command line


def live_flags(args: argparse.Namespace, side: str) -> list[str]:
    """The real-time, status and operator flags of ``args`` for one daemon (``--realtime``:
    SCHED_FIFO :data:`~teleop.shared.runtime.realtime.DEFAULT_PRIORITY`, memory locked, the two ticks on the
    first two available CPUs, local first). Fields absent from ``args`` add nothing."""
    from teleop.shared.runtime.realtime import DEFAULT_PRIORITY, available_cpus

    out: list[str] = []
    rate = getattr(args, "rate", None)
    if rate is not None:
        out += ["--rate", repr(float(rate))]  # exactly the rate checked (:g would round 1234.5678 to 1234.57)
    receive = getattr(args, "receive", None)
    if receive is not None:
        out += ["--receive", receive]
    rt = bool(getattr(args, "realtime", False))
    priority = getattr(args, "rt_priority", None) or (DEFAULT_PRIORITY if rt else None)
    if priority:
        out += ["--rt-priority", str(priority)]
    spec = getattr(args, "cpu", None)
    if spec:
        parts = str(spec).split(":")
        cpu = parts[0] if side == "local" or len(parts) == 1 else parts[1]
        out += ["--cpu", cpu]
    elif rt:
        cpus = sorted(available_cpus())
        if len(cpus) >= 2:
            out += ["--cpu", str(cpus[0] if side == "local" else cpus[1])]
    if getattr(args, "lock_memory", False) or rt:
        out += ["--lock-memory"]
    every = getattr(args, "status_every", None)
    if every:
        out += ["--status-every", f"{float(every):g}"]
    operator = getattr(args, "operator", None)
    if operator and side == "local":
        out += ["--operator", operator]
    return out


def check_live_args(args: argparse.Namespace) -> None:
    """One-line :class:`UsageError` for a bad ``--rate``, ``--receive``, ``--rt-priority``, ``--cpu``,
    ``--status-every`` or ``--operator`` (before anything starts): the daemons' own checks, ``--cpu`` as LIST or LOCAL:REMOTE."""
    from teleop.shared.config import ConfigError
    from teleop.shared.runtime.daemon_cli import StationSettings, live_settings_from_args, rate_flag
    from teleop.shared.runtime.realtime import parse_cpu_list

    if getattr(args, "rate", None) is not None:
        args.rate = rate_flag(args.rate)
    if getattr(args, "receive", None) is not None:
        try:
            StationSettings.from_config({"receive": args.receive}, "")
        except ConfigError as exc:
            raise UsageError(f"--receive {exc.reason}") from exc

    checked = live_settings_from_args(argparse.Namespace(**{**vars(args), "cpu": None}), StationSettings())
    if getattr(args, "rt_priority", None) is not None:
        args.rt_priority = checked.realtime.priority
    spec = getattr(args, "cpu", None)
    if spec is not None:
        parts = str(spec).split(":")
        if len(parts) > 2:
            raise UsageError(f"--cpu {spec}: give LIST for both daemons or LOCAL:REMOTE, e.g. 0:1")
        for part in parts:
            try:
                parse_cpu_list(part, "--cpu")
            except ConfigError as exc:
                raise UsageError(f"--cpu {spec}: {exc.reason}") from exc


def station_progress(out: Path) -> dict[str, dict[str, Any]]:
    """Each daemon's latest status line (parsed) and mode line from its log in ``out``."""
    from teleop.shared.runtime.status import parse_mode_change_line, parse_status_line

    found: dict[str, dict[str, Any]] = {}
    for side in SIDES:
        try:
            with open(out / f"{side}.log", "rb") as fh:
                fh.seek(0, 2)
                fh.seek(max(0, fh.tell() - 8192))
                tail = fh.read().decode(errors="replace").splitlines()
        except OSError:
            continue
        for line in reversed(tail):
            if (status := parse_status_line(line)) is not None:
                found[side] = status
                break
            if (mode := parse_mode_change_line(line)) is not None:
                found[side] = {"mode": mode["new"], "t": mode["t"]}
                break
    return found


def progress_line(label: str, elapsed: float, total: float, stations: dict[str, dict[str, Any]]) -> str:
    """``demo [########....] 7/20 s | local coupled 1000 Hz late 95 us |e| 0.0041 | remote ...``."""
    frac = min(1.0, max(0.0, elapsed / total)) if total > 0 else 1.0
    bar = "#" * int(frac * 20) + "." * (20 - int(frac * 20))
    parts = [f"{label} [{bar}] {max(0.0, elapsed):4.0f}/{total:g} s"]
    for side in SIDES:
        st = stations.get(side)
        if st is None:
            parts.append(f"{side} starting")
            continue
        rate, late, err = st.get("rate_hz"), st.get("lateness_p99_us"), st.get("error_rad")
        parts.append(f"{side} {st.get('mode', '?')}" + (f" {rate:.0f} Hz" if rate is not None else "")
                     + (f" late {late:.0f} us" if late is not None else "") + (f" |e| {err:.4f}" if err is not None else ""))  # fmt: skip
    return " | ".join(parts)


class Display:
    """One progress line: redrawn in place on a terminal (``width`` characters at most), printed every
    ``every`` s otherwise."""

    def __init__(self, tty: bool, every: float = 1.0, width: int = 200) -> None:
        self.tty = tty
        self.every = every
        self.width = width
        self._next = 0.0

    def show(self, line: str, *, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            sys.stdout.write("\r\x1b[K" + line[: self.width])
            sys.stdout.flush()
        elif force or now >= self._next:
            self._next = now + self.every
            print(line, flush=True)

    def close(self) -> None:
        if self.tty:
            sys.stdout.write("\n")
            sys.stdout.flush()


def start_pair(
    args: argparse.Namespace,
    *,
    extra_local: list[str] | None = None,
    extra_remote: list[str] | None = None,
    lead_time: float | None = None,
    placement: Placement | None = None,
) -> tuple[subprocess.Popen[bytes], subprocess.Popen[bytes], float]:
    """Start remote then local (``--start-at-file out/pair-start``), wait until both are ready (or one
    exited), write their first tick ``lead_time`` s on (default :data:`LEAD_TIME_S`); returns (local,
    remote, the start, monotonic s). Both get a fresh ``--key-file`` (:data:`KEY_FILE`) unless the
    arguments already say ``--key-file`` or ``--insecure``."""
    from teleop.shared.runtime.daemon_cli import START_FILE_TIMEOUT_S, ready_path, write_start_file
    from teleop.shared.runtime.keys import write_key_file

    placement = placement or meeting(f"tcp/127.0.0.1:{args.port}", router=False)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start_file = (out / START_FILE).resolve()
    tidy_start(out)
    given = [*(extra_local or []), *(extra_remote or []), *(flag for net in placement.net.values() for flag in net)]
    if "--key-file" not in given and "--insecure" not in given:
        from teleop.shared.protocol.wire import derive_key
        from teleop.shared.runtime.keys import read_key_file

        pair_key = write_key_file(out / KEY_FILE, force=True).resolve()
        operator = derive_key(read_key_file(pair_key), "operator")  # for teleop-operator and teleop-status beside it
        write_key_file(out / "operator.key", operator, force=True)
        write_key_file(out / "status.key", derive_key(operator, "status"), force=True)
        key = ["--key-file", str(pair_key)]
        extra_local, extra_remote = [*(extra_local or []), *key], [*(extra_remote or []), *key]
    env = os.environ | {"RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}
    logs = {str(side): open(out / f"{side}.log", "wb") for side in SIDES}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    ready = [ready_path(start_file, side) for side in SIDES]
    give_up = time.perf_counter() + START_FILE_TIMEOUT_S
    try:
        for side, extra in (("remote", extra_remote), ("local", extra_local)):
            cmd = daemon_command(side, args, start_file, extra or [], placement)
            with held_signals():
                procs[side] = subprocess.Popen(cmd, stdout=logs[side], stderr=subprocess.STDOUT, env=env)
        while not all(r.exists() for r in ready) and time.perf_counter() < give_up:
            if any(p.poll() is not None for p in procs.values()):
                break
            time.sleep(0.01)
    except BaseException:  # Ctrl-C or SIGTERM of the caller while they start: never leave them waiting
        with held_signals():
            for proc in procs.values():
                send_stop(proc)
            for proc in procs.values():
                stop_process(proc, time.perf_counter())
        raise
    start_at = time.perf_counter() + (LEAD_TIME_S if lead_time is None else lead_time)
    write_start_file(start_file, start_at)
    return procs["local"], procs["remote"], start_at


@contextlib.contextmanager
def held_signals() -> Iterator[None]:
    """SIGINT and SIGTERM held for the block (main thread only), then raised again once: around a spawn
    (no started daemon without its Popen) and the stopping of the daemons (none left running)."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread takes signals
        yield
        return
    held: list[int] = []
    kept = {
        sig: signal.signal(sig, lambda signum, frame: held.append(signum)) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for sig, handler in kept.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        if held:
            signal.raise_signal(held[0])


def tidy_start(out: Path) -> None:
    """Remove the pair's start file and any ready file left beside it."""
    from teleop.shared.runtime.daemon_cli import ready_path

    start_file = out / START_FILE
    for path in (start_file, *(ready_path(start_file, side) for side in SIDES)):
        path.unlink(missing_ok=True)


def catches_sigterm(pid: int) -> bool | None:
    """Whether process ``pid`` has a SIGTERM handler installed (Linux ``/proc``), None when unknown."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    except (OSError, ValueError):
        return None
    return None


def send_stop(proc: subprocess.Popen[bytes], wait_s: float = 2.0) -> None:
    """SIGTERM ``proc`` once it catches SIGTERM (``teleop.shared.runtime.early_signals``; earlier it
    would die of it, -15), waiting at most ``wait_s`` for that."""
    give_up = time.perf_counter() + wait_s
    while proc.poll() is None and catches_sigterm(proc.pid) is False and time.perf_counter() < give_up:
        time.sleep(0.01)
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)


def stop_process(proc: subprocess.Popen[bytes], deadline: float) -> int:
    """Wait until ``deadline`` (monotonic), then SIGTERM (:func:`send_stop`), then SIGKILL; returns the exit code."""
    try:
        return proc.wait(timeout=max(0.0, deadline - time.perf_counter()))
    except subprocess.TimeoutExpired:
        send_stop(proc)
    try:
        return proc.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def add_live_args(p: argparse.ArgumentParser, *, operator: bool = True) -> None:
    """``--rate``, ``--realtime``, ``--rt-priority``, ``--cpu``, ``--lock-memory``, ``--status-every`` and
    (``operator``) ``--operator`` (teleop-demo, teleop-soak)."""
    g = p.add_argument_group("tick rate, real-time scheduling, status and operator (passed to both daemons)")
    g.add_argument(
        "--rate",
        metavar="HZ",
        help="both daemons' tick rate, 10-10000 Hz, e.g. 4000 (default: the scenario's [station], else 1000)",
    )
    g.add_argument(
        "--receive",
        metavar="{tick,thread}",
        help="who screens the peer's states in each daemon: the tick thread polling each period, or a receiver "
        "thread (default: the scenario's [station] receive, else tick)",
    )
    g.add_argument(
        "--realtime",
        action="store_true",
        help="tick threads SCHED_FIFO 80, memory locked, the two ticks on different CPUs when there are two",
    )
    g.add_argument(
        "--rt-priority",
        metavar="N",
        help="tick threads SCHED_FIFO at N (1-99), receivers at N-1 (default: normal scheduling, 80 with --realtime)",
    )
    g.add_argument(
        "--cpu",
        metavar="LIST[:LIST]",
        help="tick CPUs: one list for both, or LOCAL:REMOTE (e.g. 0:1) (default: any CPU; two CPUs with --realtime)",
    )
    g.add_argument("--lock-memory", action="store_true", help="mlockall in both daemons after start-up")
    g.add_argument(
        "--status-every", default="1", metavar="S", help="status line period in the daemons' logs (s, default 1)"
    )
    if operator:
        g.add_argument(
            "--operator",
            metavar="SOURCE",
            help="the local station's operator: scripted (default) or zenoh (teleop-operator --session NAME ...)",
        )


@contextmanager
def placement_for(args: argparse.Namespace) -> Iterator[Placement]:
    """The placement of ``--hosts`` / ``--router``; starts and stops a router and namespaces as needed."""
    router_proc = None
    lab = None
    prefix = None
    try:
        if args.hosts == "two":
            from teleop.tools.netns import NetnsLab

            hosts = ["remote", "local"] + (["router"] if args.router else [])
            lab = NetnsLab(f"tl{args.port % 100000}"[:8], hosts).__enter__()
            prefix = {str(side): lab.exec_prefix(side) for side in SIDES}
            endpoint = f"tcp/{lab.address('router' if args.router else 'remote')}:{args.port}"
        else:
            endpoint = f"tcp/127.0.0.1:{args.port + 1 if args.router else args.port}"
        if args.router:
            router_proc = start_router(endpoint, lab.exec_prefix("router") if lab is not None else [])
        yield meeting(endpoint, router=bool(args.router), prefix=prefix)
    finally:
        if router_proc is not None:
            stop_process(router_proc, time.perf_counter())
        if lab is not None:
            lab.cleanup()


def start_router(endpoint: str, prefix: list[str]) -> subprocess.Popen[bytes]:
    """``teleop-router --listen ENDPOINT`` (inside a namespace when ``prefix`` says so); waits until it listens."""
    proc = subprocess.Popen([*prefix, sys.executable, "-m", "teleop.tools.router", "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
    assert proc.stdout is not None
    deadline = time.perf_counter() + 15.0
    for line in proc.stdout:
        if b"listening" in line or time.perf_counter() > deadline:
            break
    return proc


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a listener could bind ``host:port`` now (SO_REUSEADDR, as Zenoh's listener)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A TCP port the kernel says is free on loopback now (and the next one too, for a router)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = int(sock.getsockname()[1])
        if port < 65535 and port_is_free(port + 1):
            return port
    raise UsageError("no free TCP port on loopback")


def resolve_network(
    args: argparse.Namespace, say: Any = None, *, default_port: int = DEFAULT_PORT, prog: str = "teleop-demo"
) -> None:
    """Fill in ``args.session`` (a fresh name per run) and ``args.port``: a taken ``--port`` is refused,
    a taken default replaced by a free one (said through ``say``); ``--hosts two`` keeps it."""
    if not getattr(args, "session", None):
        args.session = f"{prog.removeprefix('teleop-')}-{secrets.token_hex(4)}"
    explicit = getattr(args, "port", None) is not None
    port = args.port if explicit else default_port
    check_number(port, "--port", low=1, high=65534)
    if args.hosts == "one":
        needed = [port + 1] if args.router else [port]
        if not all(port_is_free(p) for p in needed):
            if explicit:
                raise UsageError(f"--port {port}: address already in use on 127.0.0.1 (is another teleop-demo or "
                                 "teleop-remote running? pick another --port, or leave it out to get a free one)")  # fmt: skip
            port = free_port()
            if say is not None:
                say(
                    f"{prog}: port {default_port} is in use (another teleop daemon?); using {port + 1 if args.router else port}"
                )
    args.port = port


def last_error_line(log: Path) -> str:
    """The last line of a daemon's log that says something (not its JSON result line)."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    from teleop.shared.runtime.status import is_status_line

    for line in reversed(lines):
        text = line.strip()
        if text and not text.startswith("{") and not is_status_line(text):
            return text
    return ""


class PairWatch:
    """Watches the daemons of a run (``procs`` by name, due to end at ``expected_end``, monotonic s) and
    fails fast: one that ends early stops the others. :meth:`check` while waiting, :meth:`finish` at the end."""

    def __init__(self, procs: dict[str, subprocess.Popen[bytes]], expected_end: float, logs: dict[str, Path]) -> None:
        self.procs = procs
        self.expected_end = expected_end
        self.logs = logs
        self.failed: str | None = None
        self.reason = ""

    def check(self) -> bool:
        """True while every daemon is running; on the first early or failed exit, stop the rest."""
        if self.failed is not None:
            return False
        for name, proc in self.procs.items():
            code = proc.poll()
            if code is None:
                continue
            early = time.perf_counter() < self.expected_end - 1.0
            if code != 0 or early:
                self.failed = name
                line = last_error_line(self.logs[name]) if name in self.logs else ""
                what = f"exited with {code}" if code != 0 else "stopped early"
                self.reason = f"the {name} daemon {what}" + (f": {line}" if line else "")
                for other, p in self.procs.items():
                    if other != name and p.poll() is None:
                        send_stop(p)
                return False
        return any(p.poll() is None for p in self.procs.values())

    def wait(self, deadline: float, poll_s: float = 0.1) -> None:
        """Wait until every daemon exited, one failed, or ``deadline`` (monotonic s) passed."""
        while time.perf_counter() < deadline and self.check():
            time.sleep(poll_s)

    def finish(self, deadline: float) -> dict[str, int]:
        """Stop what still runs (SIGTERM after ``deadline``, then SIGKILL); the exit codes."""
        if self.failed is not None:
            deadline = min(deadline, time.perf_counter())
        return {name: stop_process(p, deadline) for name, p in self.procs.items()}
