"""Fixtures every test file may use.

* ``free_port``: TCP ports on 127.0.0.1 that the kernel says are free now, never the same one
  twice in a session, so tests of two checkouts (or two helpers) running at once do not
  collide on a hard-coded number; under pytest-xdist each worker takes ports from blocks of its
  own, so two workers never get the same port either.
* ``memory_stations``: two (or more) whole station daemons in this process over one in-memory
  hub with an agreed start, run together to the end: the pair many tests drive.
* ``paper_trace``: the full teleop-sim trace of a shipped scenario, computed once a session
  (a 35 s paper run costs 3-6 s here; test_contact, test_metrics and test_fast_wall read the same three);
  under pytest-xdist once per worker that asks for it.
* ``law2_demo_run``: one ``teleop-demo`` of paper-law2 (10.5 s, the viewer saving, ``--mcap``) a
  session, read by test_daemon, test_plot and test_export (all serial).

``make test`` runs the suite in two phases: ``pytest -n 2 -m "not serial"`` (two workers), then
``pytest -p no:xdist -m serial`` (the tests that run daemons at 1 kHz or time something, alone).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Coroutine, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from teleop.remote_station.station import compiled_station
from teleop.shared.core.compiled_station import CompiledStation
from teleop.shared.core.scenario import Scenario, load_scenario
from teleop.shared.protocol.wire import Authenticator
from teleop.shared.runtime.daemon import StationDaemon
from teleop.shared.runtime.daemon_cli import StationSettings
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport

# -- ports ----------------------------------------------------------------------------------


def _bindable(port: int) -> bool:
    """Whether a listener could bind 127.0.0.1:``port`` now (SO_REUSEADDR, as Zenoh's listener)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


PORT_BLOCK = 64  # ports; under pytest-xdist worker i takes only blocks b with b % workers == i


def _xdist_worker() -> tuple[int, int]:
    """(this worker's index, the number of workers); (0, 1) outside pytest-xdist."""
    name, count = os.environ.get("PYTEST_XDIST_WORKER", ""), os.environ.get("PYTEST_XDIST_WORKER_COUNT", "")
    if name.startswith("gw") and name[2:].isdigit() and count.isdigit() and int(count) > 0:
        return int(name[2:]), int(count)
    return 0, 1


class FreePorts:
    """Hands out ports the kernel picked (bind port 0), each with its ``span - 1`` successors free
    too (a demo's router listens on PORT+1, a flooder on PORT+1), none handed out twice. Under
    pytest-xdist each worker keeps to its own blocks of :data:`PORT_BLOCK` ports (the kernel may
    give two processes the same free port one after the other; the blocks make that harmless)."""

    def __init__(self) -> None:
        self.given: set[int] = set()
        self.worker, self.workers = _xdist_worker()

    def _mine(self, port: int, span: int) -> bool:
        block = port // PORT_BLOCK
        return block % self.workers == self.worker and (port + span - 1) // PORT_BLOCK == block

    def __call__(self, span: int = 2) -> int:
        for _ in range(200 * self.workers):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
                sock.bind(("127.0.0.1", 0))
                port = int(sock.getsockname()[1])
            block = range(port, port + span)
            if port + span > 65535 or not self._mine(port, span) or any(p in self.given for p in block):
                continue
            if all(_bindable(p) for p in block[1:]):
                self.given.update(block)
                return port
        raise RuntimeError(f"no {span} consecutive free TCP ports on 127.0.0.1")


@pytest.fixture(scope="session")
def free_port() -> FreePorts:
    """``free_port()``: a free TCP port on 127.0.0.1 (and the next one free too);
    ``free_port(n)``: the first of ``n`` consecutive free ports."""
    return FreePorts()


# -- simulator runs shared by several files ---------------------------------------------------


@pytest.fixture(scope="session")
def paper_trace() -> Callable[[str], dict[str, Any]]:
    """``paper_trace(name)``: ``simulate(load_scenario(name))[0]`` (the scenario's whole duration),
    run once per session per name. Its arrays are read-only: a test that wants to change one copies it.
    (The simulator is causal and seeded: the first ``n`` rows of a run are those of a shorter run of
    ``n`` steps, so a test of a prefix may slice this one.)"""
    from teleop.tools.sim import simulate

    cache: dict[str, dict[str, Any]] = {}

    def get(name: str) -> dict[str, Any]:
        if name not in cache:
            trace, _ = simulate(load_scenario(name))
            for value in trace.values():
                if hasattr(value, "setflags"):
                    value.setflags(write=False)
            cache[name] = trace
        return cache[name]

    return get


# -- the Law 2 demo shared by test_daemon and test_plot --------------------------------------


@dataclass(frozen=True)
class DemoRun:
    """One ``teleop-demo`` process: its folder, the finished process (stdout, stderr, exit code)
    and the ``summary.json`` it wrote ({} when it wrote none)."""

    out: Path
    proc: subprocess.CompletedProcess[str]
    summary: dict[str, Any]


@pytest.fixture(scope="session")
def law2_demo_run(tmp_path_factory: pytest.TempPathFactory, free_port: FreePorts) -> DemoRun:
    """``teleop-demo --duration 10.5 --viewer save --mcap`` as ``make demo`` runs it (a process, the
    viewer saving; and the MCAP export), once a session: test_daemon's checks read [5, 10) s of its traces, test_plot
    reads what it printed and left. Each demo costs two daemon start-ups, so they share this one."""
    out = tmp_path_factory.mktemp("demo-law2") / "demo"
    root = Path(__file__).resolve().parents[1]
    port = free_port()
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.demo", "--scenario", "paper-law2", "--duration", "10.5",
                           "--viewer", "save", "--out", str(out), "--port", str(port), "--session", f"test{port}",
                           "--mcap"],
                          cwd=root, capture_output=True, text=True, timeout=150)  # fmt: skip
    path = out / "summary.json"
    return DemoRun(out, proc, json.loads(path.read_text()) if path.exists() else {})


# -- two whole daemons in one process ------------------------------------------------------


@dataclass
class MemoryStations:
    """Station daemons over one :class:`MemoryHub` that start ticking together at ``start_at``
    (monotonic s; unless given, ``lead_s`` after this object was made): make them with :meth:`daemon`, watch
    the hub with :meth:`spy`, run them (and any helper coroutines) with :meth:`run`."""

    session: str = "mem"
    key: bytes = bytes(range(32))
    lead_s: float = 0.3
    start_at: float | None = None
    hub: MemoryHub = field(default_factory=MemoryHub)
    opened: list[MemoryTransport] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.start_at is None:  # given: shared with stations on other hubs
            self.start_at = time.perf_counter() + self.lead_s
        self.auth = Authenticator(self.key, self.session)

    def daemon(self, station_cls: Any, *, scenario: str | Scenario = "paper-law2", auth: Authenticator | None = None,
               console: Any = None, **settings: Any) -> StationDaemon:  # fmt: skip
        """A daemon of ``station_cls`` on the hub (named after its side); ``settings`` are
        :class:`StationSettings` fields, e.g. ``duration=3.5, out=str(tmp_path), chunk_s=0.25``."""
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        extra: dict[str, Any] = {} if console is None else {"console": console}
        side = station_cls.side_name
        if isinstance(station_cls, type) and issubclass(station_cls, CompiledStation):
            extra["station_factory"] = station_cls  # a test's station (it overrides a hook)
        elif side == "remote":
            extra["station_factory"] = compiled_station  # with its pymunk world
        return StationDaemon(side, sc, StationSettings(**settings), MemoryTransport(self.hub, name=side),
                             session=self.session, start_at=self.start_at, auth=auth or self.auth, **extra)  # fmt: skip

    def spy(self, name: str) -> MemoryTransport:
        """An opened third party on the hub (closed by the fixture, or by the test)."""
        transport = MemoryTransport(self.hub, name=name)
        transport.open()
        self.opened.append(transport)
        return transport

    @staticmethod
    def run(*parts: StationDaemon | Coroutine[Any, Any, Any]) -> list[Any]:
        """Run daemons (their ``run()``) and coroutines together to the end; their results in order."""
        coros = [p.run() if isinstance(p, StationDaemon) else p for p in parts]

        async def together() -> list[Any]:
            return list(await asyncio.gather(*coros))

        return asyncio.run(together())

    def close(self) -> None:
        for transport in self.opened:
            transport.close()


@pytest.fixture(scope="session")
def memory_stations() -> Iterator[Callable[..., MemoryStations]]:
    """``memory_stations(session="mem", key=..., lead_s=0.3, start_at=...)``: a fresh
    :class:`MemoryStations` (session-scoped factory, so module fixtures can use it too)."""
    made: list[MemoryStations] = []

    def make(**kwargs: Any) -> MemoryStations:
        stations = MemoryStations(**kwargs)
        made.append(stations)
        return stations

    yield make
    for stations in made:
        stations.close()
