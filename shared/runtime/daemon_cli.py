"""The station daemon's command line and settings: :class:`StationSettings`, the parser of
``teleop-local`` / ``teleop-remote``, the scenario's ``[station]``, ``--station-config`` and the
flags combined (each overrides the last; a flag's error names the flag), ``--rearm``.

No threads: it all runs on the main thread before the daemon starts; the settings are frozen.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import time
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import psutil
from teleop.shared.config import ConfigError, check_keys, field_spec, get_table, load
from teleop.shared.core.coupling import CouplingParams
from teleop.shared.core.operator_input import SOURCES as OPERATOR_SOURCES
from teleop.shared.core.operator_input import OperatorInputParams
from teleop.shared.core.safety import SafetyParams
from teleop.shared.core.scenario import Scenario
from teleop.shared.runtime import realtime
from teleop.shared.runtime.cli import EXIT_OK, UsageError, command_parser, float_flag, int_flag, writable_dir
from teleop.shared.runtime.realtime import RealtimeSettings
from teleop.shared.runtime.ros2_publisher import add_ros2_args
from teleop.shared.runtime.security import add_security_args
from teleop.shared.runtime.transport.settings import DEFAULT_ENDPOINT, add_transport_args


@dataclass(frozen=True, slots=True)
class StationSettings:
    """Run-time settings of one daemon (``[station]`` of the scenario or ``--station-config``).
    The ``coupling`` and ``safety`` sub-tables are the station's own (:data:`STATION_SUBTABLES`)."""

    rate_hz: float = field_spec(1000.0, unit="Hz", ge=10.0, le=10000.0, help="tick rate; the plant step is 1 / rate_hz")
    spin_us: float = field_spec(100.0, unit="us", ge=0.0, le=10000.0, help="busy-wait before each deadline")
    duration: float = field_spec(0.0, unit="s", ge=0.0, help="stop after this much station time; 0 runs until "
        "signalled")  # fmt: skip
    out: str = field_spec("", help="directory for <side>.npz, its chunks and <side>.summary.json (empty: none)")
    trace_decimation: int = field_spec(1, ge=1, help="keep every n-th tick in the trace (1: all)")
    chunk_s: float = field_spec(1.0, unit="s", ge=0.05, help="seconds of trace per chunk file")
    clock_offset: float = field_spec(0.0, unit="s", ge=-60.0, le=60.0, help="added to this station's clock: an "
        "injectable skew for tests")  # fmt: skip
    clock_sync_hz: float = field_spec(20.0, unit="Hz", ge=0.1, le=1000.0, help="ping rate of the clock-offset exchange")
    inbox_capacity: int = field_spec(256, unit="messages", ge=1, help="bounded receive queue; the oldest are "
        "dropped beyond it")  # fmt: skip
    viewer: str = field_spec("none", help="rerun viewer: none, save[=PATH], spawn, connect=URL")
    receive: str = field_spec("tick", choices=("tick", "thread"), help="who screens the peer's states (MAC, "
        "decode, epoch): the tick thread polling the raw ring each period, or a receiver thread of their own")  # fmt: skip
    switch_interval_us: float = field_spec(200.0, unit="us", ge=10.0, help="the interpreter's GIL switch interval, "
        "small so the tick thread gets the GIL soon after waking")  # fmt: skip
    max_disk_mb: float = field_spec(2048.0, unit="MiB", ge=1.0, le=1e7, help="disk budget of the trace chunks, and "
        "separately of the saved recording segments; beyond it the oldest are deleted")  # fmt: skip
    status_every: float = field_spec(0.0, unit="s", ge=0.0, le=3600.0, help="print a status line this often (0: "
        "every second on a terminal, never otherwise)")  # fmt: skip
    realtime: RealtimeSettings = field_spec(RealtimeSettings(), help="[station.realtime]: "
        "SCHED_FIFO priority, CPU affinity, memory locking (nothing by default)")  # fmt: skip
    operator: OperatorInputParams = field_spec(OperatorInputParams(), help="[station.operator]: where the local "
        "station's operator comes from (the scenario's script by default)")  # fmt: skip

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str, base: StationSettings | None = None) -> StationSettings:
        """Parse a ``[station]`` table over ``base`` (defaults when None)."""
        return load(cls, table, where, base=base, extra=STATION_SUBTABLES)


#: Flags that set a :class:`StationSettings` field: (flag, field).
SETTINGS_FLAGS = (
    ("--rate", "rate_hz"),
    ("--duration", "duration"),
    ("--out", "out"),
    ("--clock-offset", "clock_offset"),
    ("--viewer", "viewer"),
    ("--trace-decimation", "trace_decimation"),
    ("--max-disk", "max_disk_mb"),
    ("--receive", "receive"),
)


def rate_flag(text: Any, flag: str = "--rate") -> float:
    """``--rate``'s text as a tick rate [Hz] within :attr:`StationSettings.rate_hz`'s bounds (10-10000),
    else a one-line :class:`UsageError`: the daemons' check, which teleop-demo, teleop-soak and
    teleop-sim make too (one implementation)."""
    value = float_flag(text, flag)
    try:
        return StationSettings.from_config({"rate_hz": value}, "").rate_hz
    except ConfigError as exc:
        raise UsageError(f"{flag} {exc.reason}") from exc


START_FILE_TIMEOUT_S = 120.0  # s a daemon waits in --start-at-file for the pair's agreed start


def build_parser(side: str) -> argparse.ArgumentParser:
    peer = "remote" if side == "local" else "local"
    listen = "--listen tcp/0.0.0.0:7447" if side == "remote" else "--connect tcp/10.0.0.2:7447"
    parser = command_parser(
        f"teleop-{side}",
        f"The {side} station daemon: runs its station at a fixed rate over Zenoh, coupled to teleop-{peer}. "
        "Flags left out take the scenario's [station] table (and --station-config's), else the defaults shown.",
        [
            f"teleop-{side} --scenario paper-law2 --duration 20 --out out/{side} --key-file lab1.key {listen}",
            f"teleop-{side} --rearm",
        ],
        epilog="Exit status: 0 clean stop, 1 a failure while running, 2 bad configuration or a "
        "start-up error (one line on stderr; --debug adds the traceback).",
    )
    parser.add_argument("--scenario", default="paper-law2", help="scenario name (scenarios/NAME.toml) or path")
    parser.add_argument(
        "--station-config",
        metavar="FILE",
        help="TOML file with a [station] table over the scenario's (every field: scenarios/station-example.toml; "
        "default: the scenario's alone)",
    )
    parser.add_argument(
        "--rate", metavar="HZ", help="tick rate, 10-10000 Hz (default: the scenario's [station], else 1000)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S > 0 seconds of station time (default: until signalled)",
    )
    parser.add_argument(
        "--receive",
        metavar="{tick,thread}",
        help="who screens the peer's states: the tick thread polling each period, or a receiver thread "
        "(default: the scenario's [station] receive, else tick)",
    )
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="directory for the trace and summary (created; must be writable; default: none written)",
    )
    parser.add_argument(
        "--start-at",
        type=float,
        metavar="T",
        help="agreed start on the monotonic clock (s), set by teleop-demo (default: 0.5 s after start-up)",
    )
    parser.add_argument(
        "--start-at-file",
        metavar="PATH",
        help="say ready in PATH.<side>.ready once started up, then wait (at most "
        f"{START_FILE_TIMEOUT_S:g} s) for the agreed start that teleop-demo / teleop-soak write into PATH "
        "when both daemons are ready (default: --start-at)",
    )
    parser.add_argument(
        "--clock-offset", type=float, metavar="S", help="add S seconds to this station's clock (tests; default 0)"
    )
    parser.add_argument(
        "--viewer",
        help="rerun viewer: none | save[=PATH] | spawn | connect=URL (default: the scenario's [station], else none)",
    )
    parser.add_argument(
        "--trace-decimation", type=int, metavar="N", help="keep every N-th tick in the trace (N >= 1; default 1)"
    )
    parser.add_argument(
        "--max-disk",
        type=float,
        metavar="MB",
        help="disk budget of the trace, and of the saved recording (MiB each; oldest dropped first; default 2048)",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    parser.add_argument("--rearm", action="store_true",
                        help=f"re-arm the running teleop-{side} daemons on this host (of --session, if given) "
                        "after a safety reflex latched them (sends SIGUSR1), then exit")  # fmt: skip
    add_live_args(parser, side)
    add_transport_args(
        parser,
        connect=DEFAULT_ENDPOINT if side == "local" else "none",
        listen=DEFAULT_ENDPOINT if side == "remote" else "none",
        tls="none, or --tls-dir's",
    )
    add_security_args(parser)
    add_ros2_args(parser)
    return parser


STATION_SUBTABLES = ("coupling", "safety")


def station_config_doc(path: str | None) -> Mapping[str, Any]:
    """The ``[station]`` table of a ``--station-config`` file (empty without one)."""
    if not path:
        return {}
    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("", f"{path}: {exc}") from exc
    check_keys(doc, {"station"}, "")
    return get_table(doc, "station", "")


def with_station_config(scenario: Scenario, station: Mapping[str, Any]) -> Scenario:
    """The scenario with a ``--station-config``'s ``[station.coupling]`` / ``[station.safety]``
    applied over its own, key by key, and checked (an unknown key is refused)."""
    merged = dict(scenario.station)
    for name in STATION_SUBTABLES:
        if name in station:
            merged[name] = dict(get_table(scenario.station, name, "station")) | dict(
                get_table(station, name, "station")
            )
    load(CouplingParams, get_table(merged, "coupling", "station"), "station.coupling")
    load(SafetyParams, get_table(merged, "safety", "station"), "station.safety")
    return replace(scenario, station=merged)


def add_live_args(parser: argparse.ArgumentParser, side: str) -> None:
    """Real-time scheduling, status lines and (local side) the operator's source."""
    g = parser.add_argument_group("real-time scheduling and live status")
    g.add_argument(
        "--rt-priority",
        metavar="N",
        help="run the tick thread SCHED_FIFO at priority N (1-99), the receiver at N-1 "
        "(needs root or CAP_SYS_NICE; a warning otherwise) [station.realtime] priority (default: normal scheduling)",
    )
    g.add_argument(
        "--cpu",
        metavar="LIST",
        help="pin the tick thread to these CPUs, e.g. 1 or 0,2-3 [station.realtime] cpus (default: any CPU)",
    )
    g.add_argument(
        "--lock-memory",
        action="store_true",
        default=None,
        help="mlockall after start-up (needs root or CAP_IPC_LOCK) [station.realtime] lock_memory",
    )
    g.add_argument(
        "--status-every",
        metavar="S",
        help="print a status line every S seconds (default: every second on a terminal, else only mode changes)",
    )
    if side == "local":
        g.add_argument(
            "--operator",
            metavar="SOURCE",
            help="scripted (the scenario's set-points), zenoh (set-points on "
            "teleop/<session>/operator/setpoint, e.g. from teleop-operator) or ros2 (JointState/PoseStamped on "
            "/teleop/<session>/operator/{joint,pose}_setpoint; needs --ros2 and --ros2-tls-dir) "
            "[station.operator] source (default scripted)",
        )


def live_settings_from_args(args: argparse.Namespace, settings: StationSettings) -> StationSettings:
    """``--rt-priority``, ``--cpu``, ``--lock-memory``, ``--status-every``, ``--operator`` over ``settings``."""
    rt = settings.realtime
    if getattr(args, "rt_priority", None) is not None:
        n = int_flag(args.rt_priority, "--rt-priority")
        lo, hi = realtime.PRIORITY_RANGE
        if not lo <= n <= hi:
            raise UsageError(f"--rt-priority must be {lo}-{hi} (a SCHED_FIFO priority), got {n}")
        rt = replace(rt, priority=n)
    if getattr(args, "cpu", None) is not None:
        try:
            rt = replace(rt, cpus=realtime.parse_cpu_list(args.cpu, "--cpu"))
        except ConfigError as exc:
            raise UsageError(f"--cpu {args.cpu}: {exc.reason}") from exc
    if getattr(args, "lock_memory", None):
        rt = replace(rt, lock_memory=True)
    settings = replace(settings, realtime=rt)
    if getattr(args, "status_every", None) is not None:
        every = float_flag(args.status_every, "--status-every", low=0.0, low_open=True, high=3600.0)
        settings = replace(settings, status_every=every)
    source = getattr(args, "operator", None)
    if source is not None:
        if source not in OPERATOR_SOURCES:
            raise UsageError(f"--operator must be one of {', '.join(OPERATOR_SOURCES)}, got {source!r}")
        settings = replace(settings, operator=replace(settings.operator, source=source))
    return settings


def settings_from_args(args: argparse.Namespace, scenario: Scenario) -> StationSettings:
    """Scenario ``[station]``, then ``--station-config``, then flags (each overrides the last), every
    value checked (a flag's error names the flag); ``--out`` must be writable."""
    settings = StationSettings.from_config(scenario.station, "station")
    if args.station_config:
        settings = StationSettings.from_config(station_config_doc(args.station_config), "station", settings)
    for flag, name in SETTINGS_FLAGS:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None:
            continue
        if name == "rate_hz":
            value = rate_flag(value, flag)
        if name == "duration" and value <= 0:
            raise UsageError(f"--duration must be > 0 s, got {value:g} (leave it out to run until signalled)")
        try:
            settings = StationSettings.from_config({name: value}, "", settings)
        except ConfigError as exc:
            raise UsageError(f"{flag} {exc.reason}") from exc
    settings = live_settings_from_args(args, settings)
    if settings.out:
        writable_dir(settings.out, "--out")
    kind, _, target = settings.viewer.partition("=")
    if kind.strip() == "save" and target.strip():
        path = Path(target.strip())
        writable_dir(path.parent if path.suffix == ".rrd" else path, "--viewer save")
    return settings


def ready_path(start_file: Path, side: str) -> Path:
    """Where ``side`` says it is ready (``PATH.<side>.ready``) for a ``--start-at-file PATH``."""
    return start_file.with_name(f"{start_file.name}.{side}.ready")


def write_start_file(start_file: Path, start_at: float) -> None:
    """The pair's side: the agreed start (monotonic s) into ``start_file``, atomically."""
    tmp = start_file.with_name(start_file.name + ".tmp")
    tmp.write_text(repr(start_at))
    os.replace(tmp, start_file)


def wait_for_start(start_file: Path, side: str, *, timeout: float = START_FILE_TIMEOUT_S,
                   stop_pending: Callable[[], bool] = lambda: False) -> float | None:  # fmt: skip
    """The daemon's side of ``--start-at-file``: say ready, wait for the agreed start and return it
    (monotonic s), None when a stop (SIGTERM) came first; the ready file is gone again afterwards.
    :class:`UsageError` when the folder cannot be written, the file read or parsed, or no start came
    within ``timeout`` s (the pair that started this daemon is gone)."""
    flag = f"--start-at-file {start_file}"
    ready = ready_path(start_file, side)
    try:
        ready.write_text(f"{os.getpid()}\n")
    except OSError as exc:
        raise UsageError(f"{flag}: cannot say ready there ({exc.strerror or exc})") from None
    try:
        deadline = time.perf_counter() + timeout
        while not start_file.exists():
            if stop_pending():
                return None
            if time.perf_counter() > deadline:
                raise UsageError(f"{flag}: no agreed start after {timeout:g} s (is the pair that started this "
                                 "daemon gone?)")  # fmt: skip
            time.sleep(0.01)
        try:
            text = start_file.read_text().strip()
        except OSError as exc:
            raise UsageError(f"{flag}: cannot read the agreed start ({exc.strerror or exc})") from None
        try:
            return float(text)
        except ValueError:
            raise UsageError(f"{flag}: expected a time in seconds, got {text[:40]!r}") from None
    finally:
        ready.unlink(missing_ok=True)  # read (or given up): the pair may tidy up


def check_start_at(start_at: float, duration: float, *, lead_max: float = 60.0, flag: str = "--start-at") -> None:
    """``--start-at`` (monotonic s; or the start read through ``flag``) must be finite, at most
    ``lead_max`` ahead, and leave a run."""
    now = time.perf_counter()
    if not math.isfinite(start_at):
        raise UsageError(f"{flag} must be a finite time on the monotonic clock, got {start_at}")
    if start_at > now + lead_max:
        raise UsageError(f"{flag} {start_at:.6g} is {start_at - now:.3g} s ahead (at most {lead_max:g} s; "
                         "it is on the monotonic clock, time.perf_counter(), not wall-clock time)")  # fmt: skip
    if duration and start_at + duration <= now:
        raise UsageError(
            f"{flag} {start_at:.3f} with --duration {duration:g} ended {now - start_at - duration:.1f} s ago"
        )


def rearm_running(side: str, session: str | None) -> int:
    """SIGUSR1 to every running ``teleop-<side>`` daemon of this host (of ``session``, if given)."""
    me = os.getpid()
    found = []
    for proc in psutil.process_iter(["pid", "cmdline"]):
        cmd = proc.info.get("cmdline") or []
        if proc.info["pid"] == me or "--rearm" in cmd:
            continue
        is_side = f"{side}_station" in cmd or any(Path(c).name == f"teleop-{side}" for c in cmd[:2])
        if not is_side or (session is not None and not _has_session(cmd, session)):
            continue
        try:
            proc.send_signal(signal.SIGUSR1)
            found.append(proc.info["pid"])
        except psutil.Error:
            continue
    if not found:
        raise UsageError(
            f"no running teleop-{side} daemon" + (f" of session {session}" if session else "") + " on this host"
        )
    print(f"teleop-{side}: re-arm sent to pid {', '.join(map(str, found))}", flush=True)
    return EXIT_OK


def _has_session(cmd: list[str], session: str) -> bool:
    return (
        any(a == "--session" and b == session for a, b in zip(cmd, cmd[1:], strict=False))
        or f"--session={session}" in cmd
    )
