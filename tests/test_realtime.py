"""Real-time scheduling: values checked, settings applied (root here), refused cleanly without permission."""

from __future__ import annotations

import asyncio
import errno
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
from teleop.shared.config import ConfigError
from teleop.shared.core.scenario import load_scenario
from teleop.shared.protocol.wire import Authenticator
from teleop.shared.runtime import realtime
from teleop.shared.runtime.cli import UsageError
from teleop.shared.runtime.daemon import StationDaemon
from teleop.shared.runtime.daemon_cli import StationSettings, build_parser, settings_from_args
from teleop.shared.runtime.realtime import RealtimeSettings, format_cpus, parse_cpu_list
from teleop.shared.runtime.status import Console
from teleop.shared.runtime.transport.memory import MemoryHub, MemoryTransport

ROOT = Path(__file__).resolve().parents[1]
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def test_cpu_lists_parse_and_name_what_is_wrong() -> None:
    avail = frozenset({0, 1, 2, 3})
    assert parse_cpu_list("0", "--cpu", available=avail) == (0,)
    assert parse_cpu_list("3,0-1", "--cpu", available=avail) == (0, 1, 3)
    assert parse_cpu_list([2, 1], "cpus", available=avail) == (1, 2)
    assert format_cpus([0, 1, 2, 5]) == "0-2,5"
    for bad, why in (
        ("", "empty"),
        ("a", "not a CPU number"),
        ("3-1", "not a valid CPU range"),
        ("-1", "not a CPU number"),
        ("7", "CPU 7 not available here (this process may use CPUs 0-3)"),
    ):
        with pytest.raises(ConfigError, match=re.escape(why)):
            parse_cpu_list(bad, "--cpu", available=avail)
    with pytest.raises(ConfigError, match=r"cpus\[0\]"):
        parse_cpu_list([True], "cpus", available=avail)


def test_station_realtime_table_is_validated() -> None:
    rt = RealtimeSettings.from_config({"priority": 70, "cpus": [0], "lock_memory": True}, "station.realtime")
    assert rt == RealtimeSettings(70, (0,), True) and rt.requested
    assert not RealtimeSettings().requested
    assert RealtimeSettings.from_config({"cpus": "0"}, "r").cpus == (0,)
    for table, why in (({"priority": 100}, "priority: must be <= 99"), ({"priority": -1}, "priority: must be >= 0"),
                       ({"cpus": [99]}, "CPU 99 not available"), ({"lock_memory": 1}, "lock_memory: expected true"),
                       ({"nice": 1}, "unknown field")):  # fmt: skip
        with pytest.raises(ConfigError, match=why):
            RealtimeSettings.from_config(table, "station.realtime")
    s = StationSettings.from_config({"realtime": {"priority": 60}}, "station")
    assert s.realtime.priority == 60


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rt-priority", "0"], "--rt-priority must be 1-99 (a SCHED_FIFO priority), got 0"),
        (["--rt-priority", "100"], "--rt-priority must be 1-99"),
        (["--rt-priority", "high"], "--rt-priority must be an integer, got 'high'"),
        (["--cpu", "99"], "--cpu 99: CPU 99 not available here"),
        (["--cpu", "x"], "--cpu x: 'x' is not a CPU number"),
        (["--status-every", "0"], "--status-every must be > 0"),
        (["--status-every", "-2"], "--status-every must be > 0"),
        (["--operator", "joystick"], "--operator must be one of scripted, zenoh, ros2, got 'joystick'"),
    ],
)
def test_live_flags_are_refused_with_the_reason(argv: list[str], message: str) -> None:
    args = build_parser("local").parse_args(argv)
    with pytest.raises(UsageError) as info:
        settings_from_args(args, load_scenario("paper-law2"))
    assert message in str(info.value)


def test_live_flags_set_the_settings() -> None:
    args = build_parser("local").parse_args(["--rt-priority", "70", "--cpu", "0", "--lock-memory", "--status-every",
                                             "2", "--operator", "zenoh"])  # fmt: skip
    s = settings_from_args(args, load_scenario("paper-law2"))
    assert s.realtime == RealtimeSettings(70, (0,), True) and s.status_every == 2.0 and s.operator.source == "zenoh"
    assert "--operator" not in build_parser("remote").format_help()  # the remote has no operator


def run_alone(settings: StationSettings, console: Console) -> tuple[StationDaemon, dict[str, Any]]:
    """One local daemon on a memory hub with no peer (it waits), for ``settings.duration``.

    Its start 1 s on: start-up (the kernel from numba's cache when there is no AOT build, the
    transport, the threads) took more than the 0.2 s once given, on a loaded VM, and the daemon
    then rightly warns that it started late."""
    daemon = StationDaemon("local", load_scenario("paper-law2"), settings, MemoryTransport(MemoryHub()),
                           session="rt", start_at=time.perf_counter() + 1.0, console=console,
                           auth=Authenticator(bytes(range(32)), "rt"))  # fmt: skip
    return daemon, asyncio.run(daemon.run())


@pytest.mark.timing
@pytest.mark.skipif(not IS_ROOT, reason="needs root to set SCHED_FIFO")
def test_realtime_settings_are_applied_and_read_back() -> None:
    out, err = io.StringIO(), io.StringIO()
    # a receiver thread of its own (--receive thread), so that its priority is set too
    settings = StationSettings(duration=0.8, receive="thread", realtime=RealtimeSettings(priority=70, cpus=(0,)))
    daemon, summary = run_alone(settings, Console(out, err, tty=False))
    rt = summary["realtime"]
    assert summary["exit_code"] == 0 and rt["warnings"] == [] and err.getvalue() == ""
    assert rt["tick"] == {"policy": "SCHED_FIFO", "priority": 70, "cpus": "0"}
    assert rt["receiver"]["policy"] == "SCHED_FIFO" and rt["receiver"]["priority"] == 69
    assert rt["requested"] == {"priority": 70, "cpus": "0", "lock_memory": False}
    assert (
        "teleop-local: realtime tick SCHED_FIFO 70 on CPU 0, receiver SCHED_FIFO 69, memory not locked"
        in out.getvalue()
    )
    assert summary["settings"]["realtime"]["priority"] == 70


@pytest.mark.timing
def test_a_refused_syscall_is_one_warning_and_the_run_goes_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """Only the syscalls fail (as without CAP_SYS_NICE / CAP_IPC_LOCK): one warning each, exit 0."""

    def refuse(*_a: Any) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    monkeypatch.setattr(realtime, "_capable", lambda cap: True)  # so mlockall is tried
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: errno.EPERM)
    out, err = io.StringIO(), io.StringIO()
    settings = StationSettings(duration=0.6, realtime=RealtimeSettings(priority=80, cpus=(0,), lock_memory=True))
    daemon, summary = run_alone(settings, Console(out, err, tty=False))
    warnings = err.getvalue().splitlines()
    assert summary["exit_code"] == 0 and summary["exit_reason"] == "duration" and summary["ticks"] > 300
    assert len(warnings) == 3, warnings
    assert warnings[0].startswith(
        "teleop-local: warning: cannot run the tick thread at SCHED_FIFO 80: Operation not permitted"
    )
    assert "it runs at normal priority" in warnings[0]
    assert warnings[1].startswith("teleop-local: warning: cannot pin the tick thread to CPU 0")
    assert (
        warnings[2]
        == "teleop-local: warning: cannot lock memory: mlockall failed: Operation not permitted; memory stays pageable"
    )
    rt = summary["realtime"]
    assert rt["tick"]["policy"] == "SCHED_OTHER" and rt["memory_locked"] is False and len(rt["warnings"]) == 3


def daemon_cmd(out: Path, *flags: str) -> list[str]:
    return [sys.executable, "-m", "local_station", "--duration", "1", "--out", str(out), "--connect",
            "tcp/127.0.0.1:9", *flags]  # fmt: skip


@pytest.mark.timing
@pytest.mark.multiprocess
@pytest.mark.skipif(not IS_ROOT, reason="needs root (and setpriv) to compare with and without permission")
def test_teleop_local_applies_them_as_root_and_warns_without_permission(tmp_path: Path) -> None:
    """The same command as root and as ``nobody`` (privileges dropped by setpriv, RLIMIT_RTPRIO 0)."""
    flags = ("--rt-priority", "80", "--cpu", "0", "--lock-memory")
    as_root = tmp_path / "root"
    as_nobody = Path(tempfile.mkdtemp(prefix="teleop-nobody-"))  # pytest's tmp_path is 0700: nobody cannot enter
    os.chmod(as_nobody, 0o777)
    env = os.environ | {"PYTHONPATH": str(ROOT), "HOME": "/tmp"}
    drop = ["setpriv", "--reuid", "nobody", "--regid", "nogroup", "--clear-groups", "--inh-caps=-all"]
    probe = subprocess.run([*drop, sys.executable, "-c", "import local_station"], capture_output=True, text=True,
                           cwd="/tmp", env=env, timeout=60)  # fmt: skip
    if probe.returncode != 0:  # a clone (or its venv, or the interpreter) in a folder nobody cannot enter
        why = (probe.stderr.strip().splitlines() or ["no output"])[-1]
        shutil.rmtree(as_nobody, ignore_errors=True)
        pytest.skip(f"nobody cannot run this checkout's {sys.executable} ({why}): clone it where other users can read")
    import pwd

    from teleop.shared.runtime.keys import write_key_file

    key_root = write_key_file(tmp_path / "pair.key")
    key_nobody = write_key_file(as_nobody / "pair.key", bytes.fromhex(key_root.read_text().strip()))
    nobody = pwd.getpwnam("nobody")
    os.chown(key_nobody, nobody.pw_uid, nobody.pw_gid)  # owner-only, and the owner is the user who runs it
    procs = [subprocess.Popen(daemon_cmd(as_root, *flags, "--key-file", str(key_root)), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT),
             subprocess.Popen([*drop, *daemon_cmd(as_nobody, *flags, "--key-file", str(key_nobody))], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd="/tmp", env=env)]  # fmt: skip
    (out_r, err_r), (out_n, err_n) = (p.communicate(timeout=90) for p in procs)
    assert procs[0].returncode == 0 and err_r == "", err_r
    # the peer's states are screened by the tick itself (the default): no receiver thread to schedule
    assert "teleop-local: realtime tick SCHED_FIFO 80 on CPU 0, memory locked" in out_r
    root = json.loads((as_root / "local.summary.json").read_text())["realtime"]
    assert root["tick"] == {"policy": "SCHED_FIFO", "priority": 80, "cpus": "0"} and root["memory_locked"] is True
    assert root["locked_kib"] > 50_000  # the whole process: tens of MiB, not a library's page

    assert procs[1].returncode == 0, err_n
    assert "Traceback" not in err_n
    # nobody cannot write the checkout's numba cache: its first run compiles into its own and says so
    warnings = [line for line in err_n.splitlines() if not line.startswith("compiling the numba kernel")]
    assert len(warnings) == 2, warnings
    assert "cannot run the tick thread at SCHED_FIFO 80: Operation not permitted" in warnings[0]
    assert "RLIMIT_RTPRIO >= 80 (now 0" in warnings[0]
    assert "cannot lock memory: needs root or CAP_IPC_LOCK" in warnings[1]
    nobody = json.loads((as_nobody / "local.summary.json").read_text())["realtime"]
    shutil.rmtree(as_nobody, ignore_errors=True)
    assert nobody["tick"] == {"policy": "SCHED_OTHER", "priority": 0, "cpus": "0"}  # pinning needs no privilege
    assert nobody["memory_locked"] is False
    assert "teleop-local: realtime tick SCHED_OTHER on CPU 0, memory not locked" in out_n
