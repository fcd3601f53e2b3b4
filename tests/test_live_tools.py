"""teleop-demo / teleop-soak pass the real-time, status and operator flags through; progress and verdict lines."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from teleop.shared.runtime.cli import UsageError
from teleop.shared.runtime.realtime import DEFAULT_PRIORITY, available_cpus
from teleop.tools.demo import build_parser
from teleop.tools.pair import check_live_args, live_flags, progress_line, station_progress


def demo(*argv: str):
    args = build_parser().parse_args(list(argv))
    check_live_args(args)
    return args


def test_realtime_defaults_put_the_two_ticks_on_different_cpus() -> None:
    args = demo("--realtime")
    local, remote = live_flags(args, "local"), live_flags(args, "remote")
    assert (
        local[:2] == ["--rt-priority", str(DEFAULT_PRIORITY)] and "--lock-memory" in local and "--lock-memory" in remote
    )
    cpus = sorted(available_cpus())
    if len(cpus) >= 2:
        assert local[local.index("--cpu") + 1] == str(cpus[0]) and remote[remote.index("--cpu") + 1] == str(cpus[1])
    assert "--operator" not in local


def test_explicit_flags_win_and_split_the_cpus() -> None:
    args = demo("--rt-priority", "60", "--cpu", "1:0", "--status-every", "2", "--operator", "zenoh")
    assert live_flags(args, "local") == [
        "--rt-priority",
        "60",
        "--cpu",
        "1",
        "--status-every",
        "2",
        "--operator",
        "zenoh",
    ]
    assert live_flags(args, "remote") == ["--rt-priority", "60", "--cpu", "0", "--status-every", "2"]
    assert live_flags(demo("--cpu", "0"), "remote")[:2] == ["--cpu", "0"]
    assert live_flags(demo(), "local") == ["--status-every", "1"]  # nothing real-time unless asked


@pytest.mark.parametrize(("argv", "message"), [
    (["--rt-priority", "0"], "--rt-priority must be 1-99"),
    (["--rt-priority", "x"], "--rt-priority must be an integer"),
    (["--cpu", "0:1:2"], "LOCAL:REMOTE"),
    (["--cpu", "0:77"], "--cpu 0:77: CPU 77 not available here"),
    (["--status-every", "0"], "--status-every must be > 0"),
    (["--operator", "mouse"], "--operator must be one of scripted, zenoh"),
])  # fmt: skip
def test_bad_flags_are_refused_before_anything_starts(argv: list[str], message: str) -> None:
    with pytest.raises(UsageError, match=message):
        demo(*argv)


def test_progress_is_read_from_the_daemons_status_lines(tmp_path: Path) -> None:
    (tmp_path / "local.log").write_text(
        "teleop-local: mode coupled (was ramping) at 0.862 s: ramp done; remote epoch 00000000000000ff\n"
        "teleop-local: status 3.0 s coupled 1000 Hz late p99 95 us net 210/880 us loss 0.00% |e| 0.0041 rad holds 0\n"
        '{"side": "local"}\n')  # fmt: skip
    (tmp_path / "remote.log").write_text(
        "teleop-remote: mode ramping (was waiting) at 0.551 s: fresh samples; local epoch -\n"
    )
    found = station_progress(tmp_path)
    assert found["local"]["rate_hz"] == 1000 and found["remote"] == {"mode": "ramping", "t": 0.551}
    line = progress_line("teleop-demo", 7.2, 20.0, found)
    assert line == ("teleop-demo [#######.............]    7/20 s | local coupled 1000 Hz late 95 us |e| 0.0041 "
                    "| remote ramping")  # fmt: skip
    assert "local starting" in progress_line("teleop-demo", 0.0, 20.0, {})


@pytest.mark.multiprocess
@pytest.mark.serial
@pytest.mark.parametrize("when", ["starting", "starting, twice", "running"])
def test_a_sigterm_to_teleop_demo_stops_both_daemons(tmp_path: Path, free_port: Any, when: str) -> None:
    """SIGTERM to the orchestrator, while its daemons start or while they run: it stops them (no
    daemon left waiting for a start, or running on), says so and exits non-zero, at once."""
    import contextlib
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    import psutil

    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "teleop.tools.demo", "--duration", "60", "--viewer", "none", "--port",
           str(free_port()), "--out", str(out)]  # fmt: skip
    demo = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ | {"PYTHONUNBUFFERED": "1"})  # fmt: skip
    me = psutil.Process(demo.pid)
    give_up = time.monotonic() + 60.0
    daemons: list[psutil.Process] = []
    while time.monotonic() < give_up and demo.poll() is None:
        daemons = me.children()
        if len(daemons) == 2 and (when != "running" or (out / "pair-start").exists()):  # written once both are ready
            break
        time.sleep(0.005)
    assert len(daemons) == 2, "the demo never started its two daemons"
    if when == "running":
        start_at = float((out / "pair-start").read_text())  # the agreed start (monotonic s, this clock)
        time.sleep(max(0.0, start_at + 0.5 - time.perf_counter()))  # past it: the stations tick
    demo.send_signal(signal.SIGTERM)
    if when == "starting, twice":  # a supervisor insisting, or Ctrl-C pressed twice: while it stops them
        time.sleep(0.03)
        with contextlib.suppress(ProcessLookupError):
            demo.send_signal(signal.SIGTERM)
    stdout, stderr = demo.communicate(timeout=30)
    gone, alive = psutil.wait_procs(daemons, timeout=10)
    logs = {p.name: p.read_text(errors="replace")[-600:] for p in out.glob("*.log")}
    assert not alive, f"daemons left behind: {alive}; {logs}"
    assert demo.returncode != 0, (stdout, stderr)
    assert "interrupted" in stdout + stderr, (stdout, stderr)
    if when == "running":  # what ran is kept: both stations' summaries and the pair's
        summary = json.loads((out / "summary.json").read_text())
        assert summary["failed"]["reason"] == "interrupted" and set(summary["exit_codes"]) == {"local", "remote"}
