"""A daemon ready after the agreed start (``--start-at`` already passed) says so once, records
how late in its summary, and begins station time there: it never pretends to have started at 0.
And the pair's way round it: ``--start-at-file``, the start agreed once both daemons are ready."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation
from teleop.shared.core.trace import load_trace
from teleop.shared.runtime.cli import UsageError
from teleop.shared.runtime.daemon_cli import ready_path, wait_for_start, write_start_file
from teleop.shared.runtime.status import Console

pytestmark = pytest.mark.serial  # two daemons at 1 kHz in this process

LATE_S = 0.6  # the agreed start lies this far in the past when the daemons are made


def test_a_daemon_ready_after_the_agreed_start_says_so(tmp_path: Path, memory_stations: Any) -> None:
    stations = memory_stations(session="late", start_at=time.perf_counter() - LATE_S)
    errs = {side: io.StringIO() for side in ("local", "remote")}
    daemons = [
        stations.daemon(cls, duration=3.0, out=str(tmp_path), chunk_s=0.25,
                        console=Console(io.StringIO(), errs[cls.side_name], tty=False))
        for cls in (LocalStation, RemoteStation)
    ]  # fmt: skip
    for side, summary in zip(("local", "remote"), stations.run(*daemons), strict=True):
        assert summary["exit_code"] == 0, summary["failures"]
        assert LATE_S <= summary["late_start_s"] < 3.0, summary["late_start_s"]
        lines = [line for line in errs[side].getvalue().splitlines() if "after the agreed start" in line]
        assert len(lines) == 1 and lines[0].startswith(f"teleop-{side}: warning: ready "), lines
        t = load_trace(tmp_path / f"{side}.npz")["t_scenario"]
        assert t[0] >= summary["late_start_s"] - 0.002 and t[-1] < 3.0, (t[0], t[-1])  # no row before it


def test_a_daemon_on_time_records_no_late_start(tmp_path: Path, memory_stations: Any) -> None:
    stations = memory_stations(session="ontime", lead_s=1.5)  # ample, even on a loaded VM
    daemons = [stations.daemon(cls, duration=0.3, out=str(tmp_path)) for cls in (LocalStation, RemoteStation)]
    for summary in stations.run(*daemons):
        assert summary["late_start_s"] == 0.0 and summary["exit_code"] == 0
        assert np.isfinite(summary["t_origin"])


# -- the pair's start file: ready first, then the agreed start ------------------------------------


def test_the_start_is_agreed_after_the_daemon_says_ready(tmp_path: Path) -> None:
    start_file = tmp_path / "pair-start"
    ready = ready_path(start_file, "local")

    def pair() -> None:  # what teleop.tools.pair.start_pair does once both are ready
        while not ready.exists():
            time.sleep(0.005)
        write_start_file(start_file, 1234.5)

    thread = threading.Thread(target=pair)
    thread.start()
    assert wait_for_start(start_file, "local", timeout=10.0) == 1234.5
    thread.join()
    assert not ready.exists()  # read: nothing left to tidy but the start itself


def test_the_start_file_refuses_nonsense_a_lost_pair_and_stops_on_sigterm(tmp_path: Path) -> None:
    start_file = tmp_path / "pair-start"
    with pytest.raises(UsageError, match=r"no agreed start after 0.05 s \(is the pair"):
        wait_for_start(start_file, "remote", timeout=0.05)
    assert wait_for_start(start_file, "remote", timeout=10.0, stop_pending=lambda: True) is None
    start_file.write_text("soon")
    with pytest.raises(UsageError, match="expected a time in seconds, got 'soon'"):
        wait_for_start(start_file, "remote")
    with pytest.raises(UsageError, match="cannot say ready there"):
        wait_for_start(tmp_path / "missing" / "pair-start", "remote")


def test_start_at_and_start_at_file_together_is_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "teleop.local_station", "--duration", "1", "--insecure", "--start-at", "1",
         "--start-at-file", str(tmp_path / "pair-start")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == ["teleop-local: give --start-at or --start-at-file, not both"]


def test_the_early_stop_code_is_the_clean_exit() -> None:
    from teleop.shared.runtime.cli import EXIT_OK
    from teleop.shared.runtime.early_signals import STOPPED_CLEANLY

    assert STOPPED_CLEANLY == EXIT_OK  # a SIGTERM while starting is a clean stop, as one after it
