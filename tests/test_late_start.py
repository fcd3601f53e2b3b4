"""A daemon ready after the agreed start (``--start-at`` already passed) says so once, records
how late in its summary, and begins station time there: it never pretends to have started at 0."""

from __future__ import annotations

import io
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation
from teleop.shared.core.trace import load_trace
from teleop.shared.runtime.status import Console

pytestmark = pytest.mark.serial  # two daemons at 1 kHz in this process

LATE_S = 0.6  # the agreed start lies this far in the past when the daemons are made


def test_a_daemon_ready_after_the_agreed_start_says_so(tmp_path: Path, memory_stations: Any) -> None:
    stations = memory_stations(session="late", start_at=time.perf_counter() - LATE_S)
    errs = {side: io.StringIO() for side in ("local", "remote")}
    daemons = [
        stations.daemon(cls, duration=1.5, out=str(tmp_path), chunk_s=0.25,
                        console=Console(io.StringIO(), errs[cls.side_name], tty=False))
        for cls in (LocalStation, RemoteStation)
    ]  # fmt: skip
    for side, summary in zip(("local", "remote"), stations.run(*daemons), strict=True):
        assert summary["exit_code"] == 0, summary["failures"]
        assert LATE_S <= summary["late_start_s"] < 1.5, summary["late_start_s"]
        lines = [line for line in errs[side].getvalue().splitlines() if "after the agreed start" in line]
        assert len(lines) == 1 and lines[0].startswith(f"teleop-{side}: warning: ready "), lines
        t = load_trace(tmp_path / f"{side}.npz")["t_scenario"]
        assert t[0] >= summary["late_start_s"] - 0.002 and t[-1] < 1.5, (t[0], t[-1])  # no row before it


def test_a_daemon_on_time_records_no_late_start(tmp_path: Path, memory_stations: Any) -> None:
    stations = memory_stations(session="ontime", lead_s=1.5)  # ample, even on a loaded VM
    daemons = [stations.daemon(cls, duration=0.3, out=str(tmp_path)) for cls in (LocalStation, RemoteStation)]
    for summary in stations.run(*daemons):
        assert summary["late_start_s"] == 0.0 and summary["exit_code"] == 0
        assert np.isfinite(summary["t_origin"])
