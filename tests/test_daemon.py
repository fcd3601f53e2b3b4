"""Both daemons as real processes over Zenoh on loopback (multi-process, marked)."""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import load_trace
from teleop.tools.demo import build_parser, run_demo
from teleop.tools.netns import netns_unavailable_reason
from teleop.tools.sim import simulate

pytestmark = pytest.mark.multiprocess


def demo_args(tmp_path, port: int, duration: float, scenario: str = "paper-law2", session: str | None = None,
              viewer: str = "none") -> argparse.Namespace:  # fmt: skip
    return build_parser().parse_args(
        ["--scenario", scenario, "--duration", str(duration), "--viewer", viewer, "--out", str(tmp_path),
         "--port", str(port), "--session", session or f"test{port}"]
    )  # fmt: skip


def max_error(trace: dict, key: str, start: float, stop: float) -> float:
    t = trace["t_scenario"] if "t_scenario" in trace else trace["t"]
    mask = (t >= start) & (t < stop)
    return float(np.abs(trace[key][mask]).max())


@pytest.fixture(scope="module")
def law2_demo(law2_demo_run):
    """The session's 10.5 s teleop-demo process (conftest; the checks read [5, 10) s): folder, exit code, summary."""
    run = law2_demo_run
    return run.out, run.proc.returncode, run.summary


def assert_carried(out: pathlib.Path, side: str) -> None:
    """The link carried the peer's stream: what this station received against what the peer's
    egress released (both counts shrink together when this VM starves the pair; a rate would not).
    Nothing is heard that was not sent, and over loopback most of it arrives: the rest is the
    states released before the handshake adopted the peer's epoch and those in flight at the end."""
    s, peer = (
        json.loads((out / f"{name}.summary.json").read_text())
        for name in (side, "remote" if side == "local" else "local")
    )
    released, received = peer["egress"]["released"], s["link"]["received"]
    assert released // 2 <= received <= released, (received, released, s["link"])


def rms_error(trace: dict, key: str, start: float, stop: float) -> float:
    t = trace["t_scenario"] if "t_scenario" in trace else trace["t"]
    mask = (t >= start) & (t < stop)
    return float(np.sqrt((trace[key][mask] ** 2).mean()))


@pytest.mark.serial
def test_demo_law2_coordinates_in_real_time(law2_demo):
    """|e| < 0.1 rad over [5, 10) s, and the real-time run stays close to teleop-sim.

    "Close": RMS error within 10x the simulator's or 0.01 rad above it, whichever is larger.
    The simulator's error is tiny (~1e-3 rad); the daemons add ~0.5 ms of transport and tick
    phase and, on this VM, missed ticks, worth a few 1e-3 rad.
    """
    out, code, summary = law2_demo
    assert code == 0, summary
    local, remote = load_trace(out / "local.npz"), load_trace(out / "remote.npz")
    e_l, e_r = max_error(local, "e_l", 5, 10), max_error(remote, "e_r", 5, 10)
    assert e_l < 0.1 and e_r < 0.1
    sim, _ = simulate(load_scenario("paper-law2"), duration=10.0)
    for trace, key in ((local, "e_l"), (remote, "e_r")):
        real, ideal = rms_error(trace, key, 5, 10), rms_error(sim, key, 5, 10)
        assert real <= max(10.0 * ideal, ideal + 0.01), (key, real, ideal)


@pytest.mark.serial
def test_demo_with_the_viewer_saving_writes_one_recording(law2_demo):
    """The default demo path: both daemons' telemetry workers save, the demo merges them."""
    from teleop.tools.recording import summarize_recording

    out, code, summary = law2_demo
    assert code == 0 and summary["ok"], summary.get("failed")
    for side in ("local", "remote"):
        assert summary[side]["exit_code"] == 0 and summary[side]["failures"] == []
    info = summarize_recording(out / "recording.rrd")
    for side in ("local", "remote"):
        assert sum(1 for k in info["entities"] if k.startswith(f"/{side}/")) >= 5


@pytest.mark.serial
def test_demo_ticks_at_1khz_and_writes_the_summary(law2_demo):
    out, _, summary = law2_demo
    on_disk = json.loads((out / "summary.json").read_text())
    for side in ("local", "remote"):
        s = on_disk[side]
        for key in ("ticks", "rate_hz", "missed_ticks", "lateness_us", "step_cost_us", "link",
                    "transport_latency_us", "emulated_delay_error_us", "clock_offset_us"):  # fmt: skip
            assert key in s, (side, key)
        for key in ("received", "lost", "duplicates", "reordered", "rejected"):
            assert key in s["link"]
        # the grid holds 1000 Hz +- 1% (no drift); ticks actually run lose what the VM's stalls skip
        assert abs(s["deadline_rate_hz"] - 1000.0) <= 10.0, (side, s["deadline_rate_hz"])
        # how many ticks ran depends on the CPU the VM gave (rate_hz fell to < 900 at a load of 3.7):
        # what the design guarantees is that each tick run is a trace row on the 1 ms grid and the
        # steps of that grid it skipped between rows are ticks counted as missed
        trace = load_trace(out / f"{side}.npz")
        steps = np.diff(trace["t"]) * 1000.0  # the scenario's 1 kHz
        assert len(trace["t"]) == s["ticks"] and np.allclose(steps, np.round(steps), atol=1e-3), (side, s["ticks"])
        gaps = int(np.round(steps).sum()) - len(steps)  # a skip may also fall outside the traced rows
        assert gaps <= s["missed_ticks"], (side, gaps, s["missed_ticks"])
        assert s["link"]["rejected"] == 0
        assert_carried(out, side)
        assert s["transport_latency_us"]["p50"] is not None and s["transport_latency_us"]["p50"] > 0
        assert abs(s["clock_offset_us"]["estimate"]) < 1000.0  # same host, same clock
        trace = load_trace(out / f"{side}.npz")
        assert trace["t"][0] > 0 and np.all(np.diff(trace["t"]) > 0)
        # what can hold the tick up is counted: collections by thread, the tick thread's faults and preemptions
        own = json.loads((out / f"{side}.summary.json").read_text())
        gc_, thread = own["gc"], own["tick_thread"]
        assert gc_["on_tick_thread"] == gc_["by_thread"].get("tick", 0) <= gc_["collections"], gc_
        assert (
            0.0 <= gc_["on_tick_thread_ms_max"] <= gc_["pause_ms_max"] <= gc_["pause_ms_total"]
            or not gc_["collections"]
        )
        assert thread["voluntary_switches"] >= s["ticks"] // 2, thread  # it sleeps before each deadline
        assert thread["preemptions"] >= 0 and thread["minor_faults"] >= 0 and 0.0 < thread["cpu_s"] < 60.0, thread


@pytest.mark.serial
def test_demo_summary_says_whether_control_worked(law2_demo):
    """The verdict and quality figures come from the two traces (teleop.shared.core.metrics, as in teleop-sim)."""
    out, _, summary = law2_demo
    control = json.loads((out / "summary.json").read_text())["control"]
    assert control["verdict"].startswith("verdict: control worked; coupled"), control["verdict"]
    local, remote = load_trace(out / "local.npz"), load_trace(out / "remote.npz")
    settled = max(max_error(local, "e_l", 5, 10), max_error(remote, "e_r", 5, 10))
    # the remote view is resampled onto the local ticks: within a few % of the raw maximum
    assert control["settled_max_abs_e_rad"] == pytest.approx(settled, rel=0.05)
    assert control["chatter"]["max_Nm"] < 0.5 and min(control["coupled_share_l"], control["coupled_share_r"]) > 0.9
    assert (
        control["holds_l"] + control["holds_r"]
        == summary["local"]["coupling"]["holds"] + summary["remote"]["coupling"]["holds"]
    )


@pytest.mark.serial
def test_router_carries_a_pair_and_measures_a_shifted_clock(tmp_path, free_port):
    """One demo through a teleop-router with 0.2375 s added to the remote station's clock: the
    router carries both streams, each side measures the other's offset, and the offset-corrected
    one-way latency stays physical despite the skew (one run: each costs a daemon start-up)."""
    shift = 0.2375  # s, added to the remote station's clock
    args = demo_args(tmp_path, free_port(), 3.0)
    args.router = True
    code, summary = run_demo(args, extra_remote=["--clock-offset", str(shift)])
    assert code == 0, summary
    for side in ("local", "remote"):
        assert_carried(tmp_path, side)
    local_sees = summary["local"]["clock_offset_us"]
    remote_sees = summary["remote"]["clock_offset_us"]
    assert abs(local_sees["estimate"] - shift * 1e6) < 1000.0, local_sees
    assert abs(remote_sees["estimate"] + shift * 1e6) < 1000.0, remote_sees
    # offset-corrected one-way latency stays physical despite the skew (nothing is used, or timed,
    # before the first estimate: the age guard)
    for side in ("local", "remote"):
        s = json.loads((tmp_path / f"{side}.summary.json").read_text())
        assert 0 < s["transport_latency_us"]["p50"] < 5000, s["transport_latency_us"]


def test_bad_config_exits_2_naming_the_field(tmp_path):
    cfg = tmp_path / "station.toml"
    cfg.write_text("[station]\nrate_hz = -5\n")
    proc = subprocess.run([sys.executable, "-m", "local_station", "--station-config", str(cfg)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert "station.rate_hz" in proc.stderr


@pytest.mark.serial
@pytest.mark.netns
@pytest.mark.skipif(netns_unavailable_reason() is not None, reason=str(netns_unavailable_reason()))
@pytest.mark.parametrize(
    "router",
    # the router's own path is proven by test_router_carries_a_pair_..., two namespaces by veth: the
    # two together (a third namespace, ~10 s) is kept for make test-long
    [pytest.param(False, id="veth"), pytest.param(True, id="router-in-third-namespace", marks=pytest.mark.long)],
)
def test_two_hosts_in_network_namespaces(tmp_path, router, free_port):
    port = free_port()
    args = demo_args(tmp_path, port, 5.0)
    args.hosts = "two"
    args.router = router
    code, summary = run_demo(args)
    assert code == 0, summary
    for side in ("local", "remote"):
        s = summary[side]
        assert s["link"]["received"] > 3000, s["link"]
        assert abs(s["clock_offset_us"]["estimate"]) < 1000.0
    local = load_trace(tmp_path / "local.npz")
    assert max_error(local, "e_l", 3.5, 5.0) < 0.1
    assert subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.count(f"tl{port}"[:8]) == 0


# -- fail fast, never mix runs, never couple with a stray -------------------------------------


@pytest.mark.serial
def test_demo_fails_fast_when_a_daemon_cannot_start(tmp_path, free_port):
    """The local refuses its flags at start-up: the demo stops the remote at once, exits 1
    within seconds (not after the 20 s run), names the daemon and its error line, and its
    summary does not claim success."""
    import time

    t0 = time.perf_counter()
    code, summary = run_demo(demo_args(tmp_path, free_port(), 20.0), extra_local=["--rate", "0"])
    took = time.perf_counter() - t0
    assert code == 1 and took < 12.0, (code, took)
    assert summary["ok"] is False and summary["failed"]["daemon"] == "local"
    assert "--rate must be >= 10" in summary["failed"]["reason"], summary["failed"]
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["ok"] is False and on_disk["exit_codes"]["local"] == 2


@pytest.mark.serial
def test_demo_stops_the_other_daemon_when_one_dies(tmp_path, free_port):
    """SIGKILL the demo's remote daemon mid-run: the demo stops the local at once and exits 1."""
    import signal
    import time

    import psutil
    from teleop.tools.pair import station_progress

    proc = subprocess.Popen([sys.executable, "-m", "teleop.tools.demo", "--duration", "30", "--viewer", "none",
                             "--out", str(tmp_path), "--port", str(free_port())],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.perf_counter() + 30.0
        victim = None
        while victim is None and time.perf_counter() < deadline:
            time.sleep(0.2)
            for child in psutil.Process(proc.pid).children(recursive=True):
                if "remote_station" in " ".join(child.cmdline()):
                    victim = child
        assert victim is not None, "the demo started no remote daemon"
        # running and coupled: both daemons' latest status or mode line says so (polled, not a fixed sleep)
        while time.perf_counter() < deadline:
            modes = {side: st.get("mode") for side, st in station_progress(tmp_path).items()}
            if modes == {"local": "coupled", "remote": "coupled"}:
                break
            time.sleep(0.1)
        assert modes == {"local": "coupled", "remote": "coupled"}, modes
        victim.send_signal(signal.SIGKILL)
        t_kill = time.perf_counter()
        out, err = proc.communicate(timeout=30)
        took = time.perf_counter() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1 and took < 12.0, (proc.returncode, took, err)
    assert "FAILED" in err and "remote daemon exited with -9" in err, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ok"] is False and summary["failed"]["daemon"] == "remote"
    # stopped cleanly by the demo's SIGTERM (exit 0), also when it was still starting on a loaded
    # VM: during its imports or its wait for the agreed start it says so in one line (no summary
    # yet), later its summary says SIGTERM
    assert summary["exit_codes"]["local"] == 0, summary["exit_codes"]
    log = (tmp_path / "local.log").read_text()
    assert summary["local"].get("exit_reason") == "SIGTERM" or "teleop-local: stopped by SIGTERM while" in log, (
        summary["local"],
        log[-2000:],
    )


@dataclass(frozen=True)
class StrayRun:
    """One ``teleop-demo`` (paper-law1, 3 s, no --port, no --session) into a folder holding a copy of
    the session's Law 2 demo (and a stray chunk), while a stray teleop-remote holds the default port
    on the default session (``stray`` None when that port was busy before: no stray then)."""

    folder: Path
    proc: subprocess.CompletedProcess[str]
    summary: dict[str, Any]
    stray: dict[str, Any] | None


@pytest.fixture(scope="module")
def stray_rerun(tmp_path_factory: pytest.TempPathFactory, law2_demo_run: Any) -> StrayRun:
    """Two properties, one demo (each demo costs two daemon start-ups): the demo never couples with
    a stray daemon, and a second run in a used folder starts from an empty one."""
    import shutil
    import time

    from teleop.tools.pair import DEFAULT_PORT, port_is_free

    tmp = tmp_path_factory.mktemp("stray-rerun")
    first = tmp / "run"
    assert law2_demo_run.proc.returncode == 0, law2_demo_run.proc.stderr
    shutil.copytree(law2_demo_run.out, first)
    assert json.loads((first / "local.summary.json").read_text())["scenario"] == "paper-law2"
    (first / "local.chunks").mkdir(exist_ok=True)
    (first / "local.chunks" / "999999.npz").write_bytes(b"left over")
    stray = None
    if port_is_free(DEFAULT_PORT):
        stray = subprocess.Popen([sys.executable, "-m", "remote_station", "--duration", "25", "--session", "default",
                                  "--insecure", "--out", str(tmp / "stray")], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE)  # fmt: skip
    try:
        deadline = time.perf_counter() + 20.0
        while stray is not None and port_is_free(DEFAULT_PORT) and time.perf_counter() < deadline:
            time.sleep(0.2)
        proc = subprocess.run([sys.executable, "-m", "teleop.tools.demo", "--scenario", "paper-law1", "--duration", "3",
                               "--viewer", "none", "--out", str(first)], capture_output=True, text=True, timeout=90)  # fmt: skip
    finally:
        if stray is not None:
            stray.send_signal(15)
            stray.wait(timeout=30)
    path = first / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else {}
    stray_summary = None if stray is None else json.loads((tmp / "stray" / "remote.summary.json").read_text())
    return StrayRun(first, proc, summary, stray_summary)


@pytest.mark.serial
def test_demo_never_couples_with_a_stray_daemon(stray_rerun: StrayRun) -> None:
    """A stray teleop-remote holds the default port on the default session: the demo moves to
    a free port and a session of its own, says so, and the stray never hears from it."""
    from teleop.tools.pair import DEFAULT_PORT

    if stray_rerun.stray is None:
        pytest.skip(f"port {DEFAULT_PORT} is busy on this machine")
    proc, summary = stray_rerun.proc, stray_rerun.summary
    assert proc.returncode == 0, proc.stderr
    assert f"port {DEFAULT_PORT} is in use" in proc.stderr
    assert summary["ok"] and summary["port"] != DEFAULT_PORT and summary["session"].startswith("demo-")
    assert summary["local"]["link"]["received"] > 1000
    assert stray_rerun.stray["link"]["received"] == 0, stray_rerun.stray["link"]


@pytest.mark.serial
def test_demo_reruns_into_its_own_folder_without_mixing(stray_rerun: StrayRun) -> None:
    """A second run in the same folder starts from an empty one: nothing of the first is left.
    The first run is a copy of the session's Law 2 demo folder (a whole run's files, its marker too)."""
    first = stray_rerun.folder
    assert stray_rerun.proc.returncode == 0 and stray_rerun.summary["scenario"] == "paper-law1", stray_rerun.proc.stderr
    assert not (first / "local.chunks").exists()
    assert json.loads((first / "local.summary.json").read_text())["scenario"] == "paper-law1"


def test_demo_saves_the_merged_recording_where_save_says(
    tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``save=FILE.rrd`` is that file, ``save=DIR`` is ``DIR/recording.rrd``, none is
    ``OUT/recording.rrd``; a place that cannot be written stops the run before it starts."""
    from teleop.tools.demo import main, recording_target

    out = tmp_path / "out"
    assert recording_target(None, out) == out / "recording.rrd"
    assert recording_target(tmp_path / "r.rrd", out) == tmp_path / "r.rrd"
    assert recording_target(tmp_path / "dir", out) == tmp_path / "dir" / "recording.rrd"
    assert main(["--duration", "2", "--viewer", "save=/proc/nope", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "teleop-demo: --viewer save /proc/nope: cannot write there (No such file or directory); pick a writable directory"
    ]
