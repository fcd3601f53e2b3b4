"""The daemon's lifecycle and its one door, in one process over the in-memory transport.

Two whole :class:`StationDaemon` (tick threads, receiver threads, clock exchange,
supervision, traces) run in one asyncio loop on a :class:`MemoryTransport` hub: no sockets.
"""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation, compiled_station
from teleop.shared.core.compiled_station import CompiledStation
from teleop.shared.core.coupling import CouplingMode, CouplingParams
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import load_trace
from teleop.shared.protocol.wire import Authenticator
from teleop.shared.runtime.daemon import StationDaemon
from teleop.shared.runtime.daemon_cli import StationSettings
from teleop.shared.runtime.transport.interface import state_key
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport

SESSION = "mem"
REPLAY_ROUNDS = 100  # of 16 captured states each: a count, whatever CPU the replaying thread gets
PAIR_S, REPLAY_FROM = 3.0, 1.6  # the memory pair's run; the replays from then, 10 ms apart (to 2.6 s)
AUTH = Authenticator(bytes(range(32)), SESSION)


def pair(stations: Any, local_cls: Any, remote_cls: Any, out: Path, *, duration: float,
         local_out: Path | None = None) -> tuple[StationDaemon, StationDaemon]:  # fmt: skip
    """The two daemons of a test, on ``stations`` (conftest's ``memory_stations``)."""
    local = stations.daemon(local_cls, duration=duration, out=str(local_out or out), chunk_s=0.25)
    return local, stations.daemon(remote_cls, duration=duration, out=str(out), chunk_s=0.25)


def assert_coupled_but_for_timing(s: dict[str, Any], trace_path: Path) -> None:
    """Coupled at the end, unless a hold that only timing explains (a stall or a timeout of
    this loaded VM, or the peer's: ``peer_hold``) came too late to re-arm by then: within
    ``link_timeout + rearm_after + ramp_time`` (plus the longest gap in the rows) of the end."""
    c = s["coupling"]
    reasons = c["hold_reasons"]
    assert c["holds"] == reasons["stall"] + reasons["timeout"] + reasons["peer_hold"], c
    if c["mode"] == "coupled":
        return
    trace = load_trace(trace_path)
    t, mode = trace["t_scenario"], trace[f"mode_{s['side'][0]}"]
    left = np.nonzero((mode[:-1] == CouplingMode.COUPLED) & (mode[1:] != CouplingMode.COUPLED))[0]
    p = CouplingParams()
    recovery = p.link_timeout + p.rearm_after + p.ramp_time + float(np.diff(t).max())
    assert c["holds"] >= 1 and len(left) and t[-1] - t[left[-1] + 1] <= recovery, (c, t[-1], recovery)


@pytest.fixture(scope="module")
def memory_pair(tmp_path_factory: pytest.TempPathFactory, memory_stations: Any) -> dict[str, Any]:
    """A 3 s paper-law2 pair; a third party on the hub replays captured genuine local states
    to the remote from 1.6 s on, while another thread hammers both daemons' live snapshots."""
    out = tmp_path_factory.mktemp("memory-pair")
    stations = memory_stations(session=SESSION)
    start_at = stations.start_at
    local, remote = pair(stations, LocalStation, RemoteStation, out, duration=PAIR_S)
    spy = stations.spy("replayer")
    captured = spy.subscriber(state_key(SESSION, "local"), capacity=100_000)
    replayer = spy.publisher(state_key(SESSION, "local"))
    stats = {"replayed": 0, "snapshots": 0, "errors": []}
    stop = threading.Event()

    def replay() -> None:  # genuine messages, captured in [1, 1.5) s, sent again from 1.6 s (0.6-1.6 s old)
        # (~1600/s: well within what the receiver handles, so no genuine sample queues behind them)
        time.sleep(max(0.0, start_at + 1.0 - time.perf_counter()))
        kept: list[bytes] = []  # the first 16 from 1 s on (however late the pair began)
        while len(kept) < 16 and captured.ring.wait(5.0):
            kept += [payload for _, payload in captured.ring.take()]
        captured.close()
        for k in range(REPLAY_ROUNDS):  # on a 10 ms grid from 1.6 s; a starved thread sends late rounds at once
            time.sleep(max(0.0, start_at + REPLAY_FROM + 0.01 * k - time.perf_counter()))
            for payload in kept[:16]:
                replayer.put(payload)
                stats["replayed"] += 1

    def hammer() -> None:  # the supervisor's view, taken far more often than it does
        while not stop.is_set():
            for d in (local, remote):
                try:
                    snap = d.live_snapshot()
                    if snap is not None:
                        snap.ticks.summary()
                        snap.as_stats()
                        stats["snapshots"] += 1
                except Exception as exc:  # noqa: BLE001 - the test reports any error
                    stats["errors"].append(repr(exc))
            time.sleep(0.005)  # 200 Hz, far above the supervisor's 1 Hz, without starving the ticks it reads

    threads = [threading.Thread(target=replay, daemon=True), threading.Thread(target=hammer, daemon=True)]
    for th in threads:
        th.start()
    try:
        s_local, s_remote = stations.run(local, remote)
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=5.0)
        spy.close()
    return {"out": out, "local": s_local, "remote": s_remote, "daemons": (local, remote), "stats": stats}


@pytest.mark.serial
def test_two_daemons_couple_over_the_memory_transport(memory_pair: dict[str, Any]) -> None:
    out = memory_pair["out"]
    for side in ("local", "remote"):
        s = memory_pair[side]
        assert s["exit_code"] == 0 and s["exit_reason"] == "duration" and s["failures"] == [], s
        peer = memory_pair["remote" if side == "local" else "local"]
        assert_coupled_but_for_timing(s, out / f"{side}.npz")
        # the peer's egress line took one state per tick it ran (fewer when this VM stalls it: a
        # count, not a rate) and released all but those still in its delay; this station heard
        # what was released, bar the few before it had adopted the peer's epoch
        egress = peer["egress"]
        sent = egress["released"]
        assert egress["pushed"] == peer["ticks"] and sent + egress["pending"] == egress["pushed"] > 0, egress
        link = s["link"]
        new = link["received"] - link["duplicates"] - link["reordered"]  # the replays come on top, counted
        assert sent - 5 <= link["received"] and new <= sent and link["rejected"] == 0, (sent, link)
        assert s["clock_offset_us"]["samples"] > 10 and abs(s["clock_offset_us"]["estimate"]) < 2000.0
        trace = load_trace(out / f"{side}.npz")
        assert len(trace["t"]) == s["ticks"] and np.all(np.diff(trace["t_scenario"]) > 0)  # every tick run
        # the grid: 1 kHz from the agreed start to the end (3 s), or from when the daemon was ready when
        # its start-up (two daemons in one process on a loaded VM) outlasted the lead (late_start_s)
        late = s["late_start_s"]
        assert abs(s["ticks"] + s["missed_ticks"] - 1000.0 * (PAIR_S - late)) <= 10, (
            s["ticks"],
            s["missed_ticks"],
            late,
        )
        assert abs(trace["t_scenario"][0] - late) < 0.01 and trace["t_scenario"][-1] > PAIR_S - 0.1
    local = load_trace(out / "local.npz")
    late = local["t_scenario"] > 2.0
    assert np.abs(local["e_l"][late]).max() < 0.1  # coordinated, replays or not


@pytest.mark.timing  # its latency tail is compared across the two directions: alone, never beside another pair
def test_replayed_genuine_traffic_is_counted_and_never_timed(memory_pair: dict[str, Any]) -> None:
    """The replayer sent thousands of captured genuine messages seconds old: the age guard (or the
    link: duplicates, or reordered: older than the newest) counts them, nothing uses them, and the transport latency (booked only for samples accepted as new)
    stays at an in-process level, not the seconds a replay's old stamps would give."""
    remote, stats = memory_pair["remote"], memory_pair["stats"]
    assert stats["replayed"] == 16 * REPLAY_ROUNDS
    link = remote["link"]  # seconds old on arrival: the age guard refuses them before the link sees them
    refused = link["duplicates"] + link["reordered"] + link["age_guard"]["too_old_at_arrival"]
    assert refused >= 0.9 * stats["replayed"], (link, stats["replayed"])
    # side by side in the same run: the attacked direction against the other one (this VM's stalls
    # and the shared GIL of two daemons in one process move both alike); a replay timed would read seconds
    p99 = remote["transport_latency_us"]["p99"]
    other = memory_pair["local"]["transport_latency_us"]["p99"]
    assert p99 is not None and other is not None
    assert p99 < max(5.0 * other, 5_000.0) and p99 < 100_000.0, (remote["transport_latency_us"], other)
    assert remote["transport_latency_us"]["max"] < 400_000.0  # a replay here is 0.6-1.6 s old
    reasons = remote["coupling"]["hold_reasons"]  # replays cause no hold; only this VM's stalls may
    assert remote["coupling"]["holds"] == reasons["stall"] + reasons["timeout"] + reasons["peer_hold"], remote[
        "coupling"
    ]


@pytest.mark.serial
def test_live_snapshots_can_be_read_from_any_thread(memory_pair: dict[str, Any]) -> None:
    """Another thread read both daemons' snapshots ~thousands of times while the ticks ran."""
    stats = memory_pair["stats"]
    assert stats["errors"] == [] and stats["snapshots"] > 100


@pytest.mark.serial
def test_snapshots_are_copies(memory_pair: dict[str, Any]) -> None:
    local, _ = memory_pair["daemons"]
    snap = local.live_snapshot()
    assert snap is not None
    before = snap.ticks.lateness_hist.count
    local.tick_stats.record(0.001, 0.0001, 100.0)
    assert snap.ticks.lateness_hist.count == before  # a later tick never changes an old snapshot


class ExplodingLocal(CompiledStation):
    """A local station whose step raises after 0.5 s (a bug in a law, say)."""

    side_name = "local"

    def step(self, t: float, inbox: Any, **kwargs: Any) -> Any:
        if t > 0.5:
            raise RuntimeError("boom in the law")
        return super().step(t, inbox, **kwargs)


@pytest.mark.serial
def test_a_tick_thread_that_dies_is_a_failure_with_exit_code_1(tmp_path: Path, memory_stations: Any) -> None:
    stations = memory_stations(session=SESSION)
    local, remote = pair(stations, ExplodingLocal, RemoteStation, tmp_path, duration=1.0)
    s_local, s_remote = stations.run(local, remote)
    assert local.exit_code == 1 and s_local["exit_code"] == 1
    assert s_local["exit_reason"] == "tick thread died"
    assert any("boom in the law" in f for f in s_local["failures"]), s_local["failures"]
    assert "RuntimeError" in local.tracebacks[0]
    assert s_remote["exit_code"] == 0  # the peer stopped at its duration, holding
    # What ran is on disk: a row for every tick, on the 1 ms grid, up to the death at 0.5 s. A stall of
    # this VM skips deadlines (missed_ticks) and so takes rows away, never the grid or the count.
    t = load_trace(tmp_path / "local.npz")["t"]
    steps = np.diff(t) / 1e-3
    assert len(t) == s_local["ticks"] and np.allclose(steps, np.round(steps), atol=1e-6) and t[-1] - t[0] <= 0.5
    assert s_local["ticks"] + s_local["missed_ticks"] >= 490, (s_local["ticks"], s_local["missed_ticks"])


def test_a_failed_start_leaks_nothing(tmp_path: Path) -> None:
    """A transport that cannot open: StartupError, and the tick thread never started."""
    from teleop.shared.runtime.station_transport import StartupError

    class Broken(MemoryTransport):
        def open(self) -> None:
            raise OSError("Address already in use (os error 98)")

    sc = load_scenario("paper-law2")
    d = StationDaemon("remote", sc, StationSettings(duration=1.0, out=str(tmp_path)), Broken(), session=SESSION,
                      auth=AUTH, station_factory=compiled_station)  # fmt: skip
    before = threading.active_count()
    with pytest.raises(StartupError, match="cannot"):
        asyncio.run(d.run())
    assert threading.active_count() <= before and d.tick_stats.ticks == 0


def test_memory_subscriber_stamps_on_arrival_drops_the_oldest_and_wakes_on_close() -> None:
    """The in-memory subscriber has Zenoh's semantics: each payload stamped when it arrives (the
    publisher's thread), at most ``capacity`` kept (the oldest dropped, counted), a waiting consumer
    woken by data or by the close."""
    hub = MemoryHub()
    a, b = MemoryTransport(hub), MemoryTransport(hub)
    a.open()
    b.open()
    sub = b.subscriber("teleop/x/local/state", capacity=3)
    pub = a.publisher("teleop/x/local/state")
    before = time.perf_counter()
    for k in range(5):
        pub.put(bytes([k]))
    after = time.perf_counter()
    assert sub.ring.wait(0.0)
    taken = sub.ring.take()
    assert [p for _, p in taken] == [b"\x02", b"\x03", b"\x04"] and all(before <= t <= after for t, _ in taken)
    assert (sub.ring.arrived, sub.ring.dropped) == (5, 2) and sub.ring.take() == []
    woke: list[bool] = []
    th = threading.Thread(target=lambda: woke.append(sub.ring.wait(5.0)))
    th.start()
    time.sleep(0.05)
    sub.close()
    th.join(timeout=2.0)
    assert woke == [True] and sub.closed


SHARED_LAYERS = {"config": 0, "histogram": 0, "side": 0, "model": 1, "protocol": 2, "ros2": 2, "core": 3, "runtime": 4}
"""shared/'s layers, lowest first: a module may import its own layer or a lower one (shared/__init__.py)."""


def _module_imports(*, strings: bool = False) -> dict[str, set[str]]:
    """Every module of shared/, the stations and tools/ (dotted, under ``teleop``) and the ``teleop``
    modules it imports anywhere in its body (function-level imports included), parsed, not run.

    ``strings``: also count a string constant naming a module (``importlib.import_module(...)``, a
    ``python -m ...`` child): a dependency, though not an import that can close a cycle.
    """
    import ast

    root = Path(__file__).resolve().parents[1]
    modules: dict[str, Path] = {}
    for top in ("shared", "local_station", "remote_station", "tools"):
        for path in sorted((root / top).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(("teleop",) + (parts[:-1] if parts[-1] == "__init__" else parts))
            modules[name] = path
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: resolve against the package
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            elif strings and isinstance(node, ast.Constant) and isinstance(node.value, str):
                targets = [node.value] if node.value.startswith("teleop.") else []
            for target in targets:
                while target and target not in modules:  # "pkg.mod.Name" -> "pkg.mod"
                    target = target.rpartition(".")[0]
                if target and target != name:
                    found.add(target)
        graph[name] = found
    return graph


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return SHARED_LAYERS.get(parts[2]) if len(parts) > 2 and parts[1] == "shared" else None


def test_import_layers_and_no_cycles() -> None:
    """The rule of shared/__init__.py: a lower layer of shared/ never imports a higher one, shared/
    imports no station and no tool; and no import cycle between modules anywhere, tools included."""
    graph = _module_imports()
    assert "teleop.shared.runtime.transport.interface" in graph and "teleop.tools.soak.run" in graph
    for module, targets in _module_imports(strings=True).items():
        for target in targets:
            if module.startswith("teleop.shared."):
                assert target.startswith("teleop.shared."), (
                    f"{module} imports {target} (shared imports no station, no tool)"
                )
                low, high = _layer(module), _layer(target)
                assert low is not None and high is not None and high <= low, (
                    f"{module} (layer {low}) imports {target} (layer {high})"
                )
    # cycles: depth-first search; a back edge closes a loop
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                loop = stack[stack.index(nxt) :] + [nxt]
                raise AssertionError("import cycle: " + " -> ".join(loop))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)


@pytest.mark.serial
def test_a_lost_transport_is_a_failure_with_exit_code_1(tmp_path: Path, memory_stations: Any) -> None:
    """The local's transport closes under it mid-run: its tick cannot publish, it stops, exit 1."""
    stations = memory_stations(session=SESSION)
    local, remote = pair(stations, LocalStation, RemoteStation, tmp_path, duration=1.4)

    async def cut() -> None:
        await asyncio.sleep(max(0.0, stations.start_at + 0.6 - time.perf_counter()))
        local.transport.close()

    s_local, s_remote, _ = stations.run(local, remote, cut())
    assert s_local["exit_code"] == 1, s_local["failures"]
    assert any("TransportClosedError" in f or "transport was lost" in f for f in s_local["failures"]), s_local[
        "failures"
    ]
    assert (
        s_remote["exit_code"] == 0
        and s_remote["coupling"]["hold_reasons"]["peer_dead"] + s_remote["coupling"]["hold_reasons"]["timeout"] >= 1
    )


@pytest.fixture
def full_disk(tmp_path: Path) -> Any:
    """A 64 KiB tmpfs (root only): a trace of a third of a second (~190 bytes a tick) does not fit."""
    import subprocess

    mount = tmp_path / "tiny"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


@pytest.mark.serial
def test_a_full_disk_never_stops_control_and_exits_1(tmp_path: Path, full_disk: Path, memory_stations: Any) -> None:
    """The local's trace goes to a full disk: writes fail and are counted, the pair stays
    coupled to the end, the local exits 1 naming the cause; the remote's trace is whole."""
    stations = memory_stations(session=SESSION)
    local, remote = pair(stations, LocalStation, RemoteStation, tmp_path, duration=1.5, local_out=full_disk)
    s_local, s_remote = stations.run(local, remote)
    assert local.exit_code == 1 and local.trace_write_errors >= 1
    assert any("No space left" in f for f in local.failures), local.failures
    for s in (s_local, s_remote):
        assert s["exit_reason"] == "duration" and s["coupling"]["mode"] == "coupled" and s["coupling"]["holds"] == 0
    trace = load_trace(tmp_path / "remote.npz")
    assert len(trace["t"]) == s_remote["ticks"]


@pytest.mark.multiprocess
def test_a_full_disk_exits_1_through_the_command_line(full_disk: Path) -> None:
    """The real entry point (``main_for``, its ``os._exit``): a trace that cannot be written
    is one line on stderr and exit 1, after a run that controlled to the end."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "local_station", "--duration", "1", "--out", str(full_disk),
                           "--session", "fulldisk", "--listen", "tcp/127.0.0.1:0", "--insecure"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "No space left" in proc.stderr and "Traceback" not in proc.stderr
    assert '"exit_reason": "duration"' in proc.stdout


def catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler installed for ``sig`` now (Linux ``/proc``: SigCgt)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            return any(line.startswith("SigCgt:") and int(line.split()[1], 16) >> (sig - 1) & 1 for line in fh)
    except OSError:
        return False


@pytest.mark.serial
@pytest.mark.multiprocess
def test_rearm_reaches_the_running_daemon(tmp_path: Path) -> None:
    """``teleop-local --rearm --session S`` finds the running daemon and signals it (SIGUSR1):
    the daemon survives, counts the request, and exits 0; with nothing running: one line, 2.
    The re-arm goes once the daemon's SIGUSR1 handler is up (``/proc``; before, the signal is
    ignored on purpose), the daemon then stops on SIGTERM (a clean stop, exit 0): no sleeps."""
    import json
    import signal
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "local_station", "--session", "rearmtest", "--listen", "tcp/127.0.0.1:0", "--insecure"]
    daemon_proc = subprocess.Popen([*cmd, "--duration", "60", "--out", str(tmp_path)],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    nobody = subprocess.Popen([sys.executable, "-m", "local_station", "--rearm", "--session", "nobody-runs-this"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        give_up = time.monotonic() + 60.0
        while (
            daemon_proc.poll() is None and not catches(daemon_proc.pid, signal.SIGUSR1) and time.monotonic() < give_up
        ):
            time.sleep(0.01)
        sent = subprocess.run([sys.executable, "-m", "local_station", "--rearm", "--session", "rearmtest"],
                              capture_output=True, text=True, timeout=30)  # fmt: skip
        survived = daemon_proc.poll() is None
        daemon_proc.send_signal(signal.SIGTERM)
        out, err = daemon_proc.communicate(timeout=30)
        none_out, none_err = nobody.communicate(timeout=30)
    finally:
        for proc in (daemon_proc, nobody):
            if proc.poll() is None:
                proc.kill()
    assert sent.returncode == 0 and f"pid {daemon_proc.pid}" in sent.stdout, sent.stderr
    assert survived and daemon_proc.returncode == 0, err
    summary = json.loads((tmp_path / "local.summary.json").read_text())
    assert summary["rearm_requests"] == 1 and summary["exit_reason"] == "SIGTERM", summary["exit_reason"]
    assert nobody.returncode == 2 and "no running teleop-local" in none_err and "Traceback" not in none_err, none_err


def test_the_repository_stands_alone() -> None:
    """No tracked file points at the team's notes outside the repository."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    words = ["../" + "shared", "DESIGN" + ".md", "FIELD" + "_NOTES", "PAPER" + "_NOTES"]
    found = subprocess.run(["git", "grep", "-n", *sum((["-e", w] for w in words), [])], cwd=root,
                           capture_output=True, text=True)  # fmt: skip
    if found.returncode not in (0, 1):
        pytest.skip("not a git checkout")
    assert found.stdout == "", found.stdout


def test_a_module_over_600_lines_says_why_at_its_top() -> None:
    """The house rule: no module of the product over ~600 lines without its reason in its first lines."""
    root = Path(__file__).resolve().parents[1]
    long = []
    for path in sorted(root.glob("**/*.py")):
        rel = path.relative_to(root)
        if (
            rel.parts[0] in ("tests", "build")
            or rel.parts[0].startswith(".")
            or len(path.read_text().splitlines()) <= 600
        ):
            continue
        if not path.read_text().startswith("# Over 600 lines on purpose: "):
            long.append(str(rel))
    assert long == [], long


# -- latencies timed before the first clock estimate ------------------------------------------


def test_without_a_clock_estimate_the_stations_never_couple(tmp_path: Path, memory_stations: Any) -> None:
    """A PING only goes out once per ``1 / clock_sync_hz`` (here 10 s, the first one before the
    start: station time < 0 pings nothing), so in a 1 s run no estimate ever comes: the age guard
    cannot tell a fresh state from an old one and refuses every one (``no_offset``); the stations
    hold throughout, time nothing, and say so."""
    stations = memory_stations(session=SESSION, lead_s=1.5)
    daemons = [stations.daemon(cls, duration=1.0, out=str(tmp_path), chunk_s=0.25, clock_sync_hz=0.1)
               for cls in (LocalStation, RemoteStation)]  # fmt: skip
    for s in stations.run(*daemons):
        assert s["exit_code"] == 0 and s["clock_offset_us"]["estimate"] is None, s["clock_offset_us"]
        assert s["transport_latency_us"]["p50"] is None
        link = s["link"]
        assert link["received"] == 0 and link["age_guard"]["no_offset"] > 100, link
        assert link["age_guard"]["admitted"] == 0 and s["coupling"]["mode"] != "coupled", s["coupling"]


# -- SIGTERM while a daemon starts ------------------------------------------------------------


def test_a_sigterm_while_the_daemon_starts_stops_it_before_its_first_tick(tmp_path: Path, memory_stations: Any) -> None:
    """The signal came while ``main_for`` was still building (its deferring handler recorded it):
    the daemon stops at once once its own handler is up, exit 0, ``exit_reason`` SIGTERM, a line."""
    import os
    import signal

    from teleop.shared.runtime.early_signals import defer_stop, take_pending_stop

    lines: list[str] = []

    class Lines:
        def warning(self, line: str) -> None:
            lines.append(line)

        def __getattr__(self, name: str) -> Any:
            return lambda *args, **kwargs: None

    before = signal.getsignal(signal.SIGTERM)
    try:
        defer_stop()
        os.kill(os.getpid(), signal.SIGTERM)  # run on this (the main) thread before kill returns
        stations = memory_stations(session=SESSION, lead_s=0.3)
        local = stations.daemon(LocalStation, duration=2.0, out=str(tmp_path), chunk_s=0.25, console=Lines())
        (s,) = stations.run(local)
    finally:
        signal.signal(signal.SIGTERM, before)
        take_pending_stop()
    assert s["exit_code"] == 0 and s["exit_reason"] == "SIGTERM" and s["ticks"] == 0, s["exit_reason"]
    assert lines == ["teleop-local: SIGTERM while starting: stopping before the first tick"], lines


def test_a_sigterm_during_the_imports_is_a_clean_stop(tmp_path: Path) -> None:
    """The entry point's first statement catches SIGTERM: sent during the heavy imports that
    follow (here as soon as ``/proc`` shows the handler) it exits 0 with one line, not -15."""
    import subprocess
    import sys

    from teleop.tools.pair import send_stop

    proc = subprocess.Popen([sys.executable, "-m", "teleop.local_station", "--duration", "1", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        send_stop(proc, wait_s=30.0)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = err.decode()
    assert proc.returncode == 0, (proc.returncode, text)
    assert ("teleop-local: stopped by SIGTERM while starting" in text
            or "teleop-local: SIGTERM while starting: stopping before the first tick" in text), text  # fmt: skip
