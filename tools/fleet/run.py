"""One fleet run: the router(s), N pairs of station daemons as real processes, the idle probe, the
console, the resource samples, a router kill and restart, and (optionally) one pair's station killed
and restarted periodically (churn). :func:`run_size` runs one size and returns what it saw; the
figures are made from it (and the daemons' summaries) by :mod:`teleop.tools.fleet.report`.

Who connects to whom (``--routers 2``: router ``b`` connects to router ``a``; each pair's local
station is a client of ``a``, its remote of ``b``, so every message crosses the mesh)::

    local-i --client--> router a <--- router b <--client-- remote-i     (1 router: both to a)

No threads: the caller's loop polls (one process owns every Popen).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
from teleop.shared.side import SIDES
from teleop.tools.pair import (
    KEY_FILE,
    START_FILE,
    Placement,
    daemon_command,
    free_port,
    held_signals,
    send_stop,
    stop_process,
)

ROUTER_NAMES = ("a", "b")
READY_TIMEOUT_S = 120.0  # s every daemon may take to say ready (the daemons' own wait for the start)
GRACE_S = 15.0  # s a daemon may overrun its duration before it is signalled
SAMPLE_EVERY_S = 0.5  # s between resource samples
TRACE_DECIMATION = 10  # every 10th tick in a station's trace: the fleet reads summaries, not traces


@dataclass(frozen=True)
class FleetPlan:
    """What one size runs: ``pairs`` pairs at ``rate_hz`` through ``routers`` routers for ``duration_s``
    s; the stations as ``station_mode`` (client of a router, or a peer it routes); the router killed at
    ``router_restart_at_s`` (station time, 0: never) and back ``router_down_s`` later; with
    ``churn_every_s`` > 0, pair 0's remote SIGKILLed and restarted that often (from ``churn_from_s``);
    ``isolation_check``: an intruder, a remote station with pair 0's key on the last pair's session."""

    pairs: int
    rate_hz: float = 1000.0
    routers: int = 1
    duration_s: float = 20.0
    scenario: str = "paper-law2"
    station_mode: str = "client"
    router_restart_at_s: float = 0.0
    router_down_s: float = 1.0
    churn_every_s: float = 0.0
    churn_from_s: float = 3.0
    low_latency_router: bool = False
    console: bool = True
    isolation_check: bool = False
    variant: str = "base"  # the A/B variant this plan is (teleop-fleet --variants)
    repeat: int = 0  # which repetition of the variants (teleop-fleet --repeat)

    @property
    def dir_name(self) -> str:
        """``pairs-N[-VARIANT][-rK][-churn]``: this plan's folder in the run's output."""
        return (f"pairs-{self.pairs}" + (f"-{self.variant}" if self.variant != "base" else "")
                + (f"-r{self.repeat}" if self.repeat else "") + ("-churn" if self.churn_every_s else ""))  # fmt: skip


@dataclass
class Proc:
    """A process of the run: its Popen, its log, and its psutil handle for samples."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    ps: psutil.Process | None = None
    samples: list[tuple[float, float, float]] = field(default_factory=list)  # (t station s, cpu %, rss MiB)

    def sample(self, t: float) -> None:
        try:
            if self.ps is None or self.ps.pid != self.popen.pid:
                self.ps = psutil.Process(self.popen.pid)
                self.ps.cpu_percent(None)
                return
            self.samples.append((t, self.ps.cpu_percent(None), self.ps.memory_info().rss / 2**20))
        except psutil.Error:
            self.ps = None


@dataclass
class SizeRun:
    """What :func:`run_size` saw: directories, sessions, routes, events (station time s), samples, exit codes."""

    plan: FleetPlan
    out: Path
    sessions: list[str]
    routes: list[dict[str, str]]
    endpoints: dict[str, str]
    start_at: float = 0.0
    spawned_at: float = 0.0
    ready_s: float | None = None  # s from the first spawn until every daemon said ready
    router_events: list[dict[str, float]] = field(default_factory=list)
    churn_events: list[dict[str, float]] = field(default_factory=list)
    samples: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)
    exit_codes: dict[str, int] = field(default_factory=dict)
    failed: str | None = None
    loadavg: dict[str, list[float]] = field(default_factory=dict)  # the 1/5/15-min load at the start and end


def pair_dir(out: Path, i: int) -> Path:
    return out / f"pair-{i}"


def router_command(name: str, endpoint: str, connect: list[str], low_latency: bool) -> list[str]:
    """``teleop-router`` listening on ``endpoint`` (and connecting to ``connect``: the mesh)."""
    cmd = [sys.executable, "-m", "teleop.tools.router", "--listen", endpoint]
    for ep in connect:
        cmd += ["--connect", ep]
    return cmd + (["--low-latency-runtime"] if low_latency else [])


def start_router(name: str, endpoint: str, connect: list[str], out: Path, low_latency: bool) -> Proc:
    """One router, its output appended to ``out/router-NAME.log``; waits (<= 15 s) until it says ready."""
    log = out / f"router-{name}.log"
    start = log.stat().st_size if log.exists() else 0
    with open(log, "ab") as fh, held_signals():
        popen = subprocess.Popen(router_command(name, endpoint, connect, low_latency), stdout=fh,
                                 stderr=subprocess.STDOUT, env=os.environ | {"PYTHONUNBUFFERED": "1"})  # fmt: skip
    deadline = time.perf_counter() + 15.0
    while time.perf_counter() < deadline and popen.poll() is None:
        with open(log, "rb") as fh:
            fh.seek(start)
            if b"\nready" in b"\n" + fh.read():
                break
        time.sleep(0.02)
    return Proc(name=f"router-{name}", popen=popen, log=log)


def station_net(plan: FleetPlan, side: str, endpoints: dict[str, str], out: Path) -> tuple[list[str], str]:
    """The daemon's network flags and the router it goes through: a client of its router, or a peer
    that connects to it and listens on an ephemeral loopback port, so that Zenoh's gossip links the two
    peers of a pair directly (a router does not route between peers of its own subsystem: a peer that
    listens nowhere never hears its pair)."""
    router = "a" if plan.routers == 1 or side == "local" else "b"
    if plan.station_mode == "client":
        return ["--mode", "client", "--connect", endpoints[router]], router
    return ["--mode", "peer", "--connect", endpoints[router], "--listen", "tcp/127.0.0.1:0"], router


def daemon_args(plan: FleetPlan, out: Path, session: str) -> argparse.Namespace:
    """What :func:`teleop.tools.pair.daemon_command` reads for one pair's daemons."""
    return argparse.Namespace(scenario=plan.scenario, duration=plan.duration_s, out=str(out), session=session,
                              viewer="none", rate=plan.rate_hz, status_every=1.0)  # fmt: skip


def spawn_station(plan: FleetPlan, run: SizeRun, i: int, side: str, start: Path | float) -> Proc:
    """Pair ``i``'s ``side`` daemon (its log appended to: a restarted station keeps its history)."""
    d = pair_dir(run.out, i)
    net, _ = station_net(plan, side, run.endpoints, run.out)
    extra = ["--key-file", str((d / KEY_FILE).resolve()), "--trace-decimation", str(TRACE_DECIMATION)]
    placement = Placement(net={side: net})
    cmd = daemon_command(side, daemon_args(plan, d, run.sessions[i]), start, extra, placement)
    env = os.environ | {"RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}
    log = d / f"{side}.log"
    with open(log, "ab") as fh, held_signals():
        popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
    return Proc(name=f"pair-{i}-{side}", popen=popen, log=log)


INTRUDER = "intruder"


def spawn_intruder(plan: FleetPlan, run: SizeRun) -> Proc:
    """A remote station with pair 0's key on the last pair's session (``out/intruder/``): everything it
    sends there fails the MAC, and so does everything it hears."""
    d = run.out / INTRUDER
    d.mkdir(parents=True, exist_ok=True)
    net, _ = station_net(plan, "remote", run.endpoints, run.out)
    extra = [
        "--key-file",
        str((pair_dir(run.out, 0) / KEY_FILE).resolve()),
        "--trace-decimation",
        str(TRACE_DECIMATION),
    ]
    cmd = daemon_command(
        "remote", daemon_args(plan, d, run.sessions[-1]), run.start_at, extra, Placement(net={"remote": net})
    )
    log = d / "remote.log"
    with open(log, "ab") as fh, held_signals():
        popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=os.environ | {"PYTHONUNBUFFERED": "1"})
    return Proc(name=INTRUDER, popen=popen, log=log)


def start_console(run: SizeRun) -> Proc:
    """``teleop-status --watch --fleet --key-dir`` as a client of router a, for the whole run (its RSS is
    sampled): it checks each pair's status records with that pair's status key (``out/keys/``)."""
    log = run.out / "console.log"
    cmd = [sys.executable, "-m", "teleop.tools.status", "--mode", "client", "--connect", run.endpoints["a"],
           "--watch", "--fleet", "--every", "1", "--wait", "1", "--key-dir", str(run.out / "keys")]  # fmt: skip
    with open(log, "wb") as fh, held_signals():
        popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
    return Proc(name="console", popen=popen, log=log)


def station_time(run: SizeRun) -> float:
    return time.perf_counter() - run.start_at


def run_size(plan: FleetPlan, out: Path, say: Any = print) -> SizeRun:
    """Run ``plan`` into ``out`` (prepared, empty): returns what it saw; the daemons' summaries are in
    ``out/pair-i/``, the probe's in ``out/probe.json``; ``out/run.json`` (sessions, router endpoints,
    the agreed start) is written as the daemons are told to start."""
    from teleop.shared.protocol.wire import derive_key
    from teleop.shared.runtime.daemon_cli import ready_path, write_start_file
    from teleop.shared.runtime.keys import read_key_file, write_key_file
    from teleop.tools.soak.run import probe_result, start_probe

    port = free_port()  # and port + 1 (free_port checks both): router a, router b
    endpoints = {name: f"tcp/127.0.0.1:{port + k}" for k, name in enumerate(ROUTER_NAMES[: plan.routers])}
    tag = secrets.token_hex(3)
    sessions = [f"fleet-{tag}-{i}" for i in range(plan.pairs)]
    run = SizeRun(plan=plan, out=out, sessions=sessions, routes=[], endpoints=endpoints)
    run.loadavg["start"] = [round(x, 2) for x in os.getloadavg()]
    for i in range(plan.pairs):
        d = pair_dir(out, i)
        d.mkdir(parents=True, exist_ok=True)
        key = write_key_file(d / KEY_FILE, force=True)
        status = derive_key(derive_key(read_key_file(key), "operator"), "status")
        write_key_file(out / "keys" / f"{sessions[i]}.status.key", status, force=True)  # the console's
        run.routes.append({side: station_net(plan, side, endpoints, out)[1] for side in SIDES})
    routers: dict[str, Proc] = {}
    stations: dict[str, Proc] = {}
    extra: dict[str, Proc] = {}
    probe = None
    try:
        for k, name in enumerate(ROUTER_NAMES[: plan.routers]):
            routers[name] = start_router(name, endpoints[name], [endpoints["a"]] if k else [], out,
                                         plan.low_latency_router)  # fmt: skip
        if plan.console:
            extra["console"] = start_console(run)
        run.spawned_at = time.perf_counter()
        for i in range(plan.pairs):
            for side in ("remote", "local"):
                stations[f"pair-{i}-{side}"] = spawn_station(
                    plan, run, i, side, (pair_dir(out, i) / START_FILE).resolve()
                )
        ready = [ready_path(pair_dir(out, i) / START_FILE, side) for i in range(plan.pairs) for side in SIDES]
        give_up = time.perf_counter() + READY_TIMEOUT_S
        while not all(r.exists() for r in ready) and time.perf_counter() < give_up:
            if any(p.popen.poll() is not None for p in stations.values()):
                break
            time.sleep(0.02)
        run.ready_s = time.perf_counter() - run.spawned_at
        run.start_at = time.perf_counter() + 1.5 + 0.1 * plan.pairs
        for i in range(plan.pairs):
            write_start_file(pair_dir(out, i) / START_FILE, run.start_at)
        (out / "run.json").write_text(json.dumps({"sessions": sessions, "endpoints": endpoints, "routes": run.routes,
                                                  "start_at": run.start_at}))  # fmt: skip
        probe = start_probe(plan.duration_s, run.start_at, out / "probe", rate_hz=plan.rate_hz)
        if plan.isolation_check and plan.pairs >= 2:
            extra[INTRUDER] = spawn_intruder(plan, run)
        say(f"teleop-fleet: {plan.pairs} pair(s) ready after {run.ready_s:.1f} s, running {plan.duration_s:g} s")
        watch_run(plan, run, routers, stations, extra)
    finally:
        with held_signals():
            end = run.start_at + plan.duration_s + GRACE_S if run.start_at else time.perf_counter()
            for name, p in stations.items():
                run.exit_codes[name] = stop_process(p.popen, end)
            if INTRUDER in extra:
                run.exit_codes[INTRUDER] = stop_process(extra.pop(INTRUDER).popen, end)
            for p in [*extra.values(), *routers.values()]:
                send_stop(p.popen, wait_s=0.5)
                run.exit_codes[p.name] = stop_process(p.popen, time.perf_counter() + 5.0)
            if probe is not None:
                probe_result(probe, out / "probe", 30)
        for i in range(plan.pairs):
            (pair_dir(out, i) / KEY_FILE).unlink(missing_ok=True)
            for path in pair_dir(out, i).glob(f"{START_FILE}*"):
                path.unlink(missing_ok=True)
    for p in [*routers.values(), *stations.values(), *extra.values()]:
        run.samples.setdefault(p.name, []).extend(p.samples)
    run.loadavg["end"] = [round(x, 2) for x in os.getloadavg()]
    return run


def watch_run(plan: FleetPlan, run: SizeRun, routers: dict[str, Proc], stations: dict[str, Proc],
              extra: dict[str, Proc]) -> None:  # fmt: skip
    """Until the daemons' end: samples, the router's kill and restart, churn; a station that fails
    stops the run (``run.failed``)."""
    end = run.start_at + plan.duration_s
    next_sample = time.perf_counter()
    restart_due = run.start_at + plan.router_restart_at_s if plan.router_restart_at_s > 0 else None
    churn_due = run.start_at + plan.churn_from_s if plan.churn_every_s > 0 else None
    while time.perf_counter() < end + GRACE_S:
        now = time.perf_counter()
        if all(p.popen.poll() is not None for p in stations.values()):
            break
        for name, p in stations.items():
            code = p.popen.poll()
            if code is not None and (code != 0 or now < end - 1.0):
                run.failed = run.failed or f"{name} exited with {code} at {now - run.start_at:.1f} s (see {p.log})"
        if run.failed:
            for p in stations.values():
                if p.popen.poll() is None:
                    send_stop(p.popen)
            break
        if now >= next_sample:
            next_sample += SAMPLE_EVERY_S
            for p in [*routers.values(), *stations.values(), *extra.values()]:
                p.sample(now - run.start_at)
        if restart_due is not None and now >= restart_due:
            restart_due = None
            restart_router(plan, run, routers)
        if churn_due is not None and now >= churn_due and now < end - plan.churn_every_s:
            churn_due = now + plan.churn_every_s
            name = "pair-0-remote"
            old = stations[name]
            t_kill = station_time(run)
            old.popen.kill()
            old.popen.wait()
            stations[name] = spawn_station(plan, run, 0, "remote", run.start_at)
            stations[name].samples = old.samples
            run.churn_events.append({"killed_s": t_kill, "spawned_s": station_time(run)})
        time.sleep(0.05)


def restart_router(plan: FleetPlan, run: SizeRun, routers: dict[str, Proc]) -> None:
    """SIGKILL router a, wait ``router_down_s``, start it again on the same endpoint (the stations,
    and router b, reconnect by themselves): the times booked in ``run.router_events`` (station time)."""
    old = routers["a"]
    killed = station_time(run)
    old.popen.send_signal(signal.SIGKILL)
    old.popen.wait()
    time.sleep(plan.router_down_s)
    spawned = station_time(run)
    new = start_router("a", run.endpoints["a"], [], run.out, plan.low_latency_router)
    new.samples = old.samples
    routers["a"] = new
    run.router_events.append({"killed_s": killed, "spawned_s": spawned, "ready_s": station_time(run)})
