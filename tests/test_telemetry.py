"""rerun telemetry: the --viewer option, the live sinks (in-process and worker process), merging
two stations' files into one recording, recordings of traces, and reading them back.

Tests that start a telemetry worker or a rerun server are marked ``multiprocess``; the others
run at most a one-shot ``rerun`` CLI command (``rrd verify``, ``rrd merge``, ``--version``)."""

import sys
from pathlib import Path

import numpy as np
import pytest
from teleop.local_station.station import LOCAL_SCHEMA, LocalStation
from teleop.remote_station.station import REMOTE_SCHEMA, RemoteStation
from teleop.shared.core.scenario import load_scenario
from teleop.shared.runtime.telemetry import (
    DEFAULT_CONNECT_URL,
    ProcessSink,
    RerunSink,
    ViewerSpec,
    default_blueprint,
    link_lengths,
    parse_viewer,
    recording_id_for,
    series_paths,
)
from teleop.tools.recording import merge_recordings, record_trace, split_trace, summarize_recording, verify_recording

SCHEMAS = (LOCAL_SCHEMA, REMOTE_SCHEMA)

FLUSH = 0.03


# -- the --viewer option -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("spawn", ViewerSpec("spawn")),
        ("spawn=50%", ViewerSpec("spawn", memory_limit="50%")),
        ("spawn=2GB", ViewerSpec("spawn", memory_limit="2GB")),
        ("connect", ViewerSpec("connect")),
        ("connect=rerun+http://10.0.0.2:9876/proxy", ViewerSpec("connect", url="rerun+http://10.0.0.2:9876/proxy")),
        ("connect=viewer.lan:9000", ViewerSpec("connect", url="rerun+http://viewer.lan:9000/proxy")),
        ("save", ViewerSpec("save")),
        ("save=out/run.rrd", ViewerSpec("save", path=Path("out/run.rrd"))),
        ("save=out/run", ViewerSpec("save", path=Path("out/run"))),
        ("none", ViewerSpec("none")),
        (" OFF ", ViewerSpec("none")),
    ],
)
def test_parse_viewer_good(text, expected):
    spec = parse_viewer(text)
    assert spec == expected
    assert parse_viewer(str(spec)) == spec  # str() gives the CLI form back


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "unknown option"),
        ("bogus", "unknown option 'bogus'"),
        ("spawn=lots", "bad memory limit 'lots'"),
        ("spawn=150%", "(0, 100]%"),
        ("connect=http://host:9876", "rerun+http://HOST:9876/proxy"),
        ("connect=host:port", "numeric port"),
        ("save=trace.npz", "an .rrd file or a directory"),
        ("save=", "empty value"),
        ("none=1", "takes no value"),
    ],
)
def test_parse_viewer_bad(text, fragment):
    with pytest.raises(ValueError, match="--viewer") as info:
        parse_viewer(text)
    assert fragment in str(info.value)


def test_save_paths_and_spawn_without_display(tmp_path):
    assert ViewerSpec("save").save_path("local", tmp_path) == tmp_path / "local.rrd"
    assert ViewerSpec("save", path=tmp_path / "d").save_path("remote") == tmp_path / "d" / "remote.rrd"
    assert ViewerSpec("save", path=tmp_path / "x.rrd").save_path("remote") == tmp_path / "x.rrd"
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check applies to Linux only")
    said = []
    spec = ViewerSpec("spawn").resolve(side="local", out_dir=tmp_path, env={}, warn=said.append)
    assert spec == ViewerSpec("save", path=tmp_path / "local.rrd")
    assert "DISPLAY" in said[0] and "WAYLAND_DISPLAY" in said[0] and str(tmp_path / "local.rrd") in said[0]
    spec = ViewerSpec("spawn").resolve(side="remote", env={}, warn=said.append)
    assert spec.kind == "none" and "telemetry is off" in said[1]
    assert ViewerSpec("spawn").resolve(side="local", env={"DISPLAY": ":0"}, warn=said.append).kind == "spawn"
    assert ViewerSpec("connect").resolve(side="local").url == DEFAULT_CONNECT_URL


def test_recording_ids_and_layout():
    assert recording_id_for("run-1") == recording_id_for("run-1") != recording_id_for("run-2")
    local = {p for p, *_ in series_paths("local", LOCAL_SCHEMA)}
    remote = {p for p, *_ in series_paths("remote", REMOTE_SCHEMA)}
    assert {"/local/q/j1", "/local/e/j2", "/local/tau/j1", "/local/tau_h/j2", "/local/delay", "/local/mode"} <= local
    assert {"/remote/q/j2", "/remote/tau_e/j1", "/remote/f_contact/x", "/remote/q_peer/j1"} <= remote
    assert default_blueprint() is not None


def test_none_viewer_is_a_no_op():
    arm = load_scenario("paper-law2").local.arm
    sink = RerunSink("local", "s", LOCAL_SCHEMA, viewer=parse_viewer("none"), lengths=link_lengths(arm), wall_x=None)
    assert not sink.enabled and sink.path is None
    sink.append((0.0,) * 22)
    sink.append_stats(0.0, {"x": 1.0})
    sink.close()
    sink.close()


# -- live sinks, two stations, merged ---------------------------------------------------------


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """Both stations stepped in lockstep for 2 s (as tools/sim.py), each row appended to its
    sink: the local one in-process, the remote one through the worker process."""
    out = tmp_path_factory.mktemp("live")
    sc = load_scenario("paper-law2")
    local = LocalStation.from_scenario(sc, epoch=1)
    remote = RemoteStation.from_scenario(sc, epoch=2)
    viewer = parse_viewer(f"save={out}")
    sink_l = RerunSink.for_scenario("local", "test-live", sc, schema=LOCAL_SCHEMA, viewer=viewer, flush_interval=FLUSH)
    sink_r = ProcessSink.for_scenario(
        "remote", "test-live", sc, schema=REMOTE_SCHEMA, viewer=viewer, flush_interval=FLUSH
    )
    to_local, to_remote = [], []
    steps = int(round(2.0 / sc.dt))
    for k in range(steps):
        t = k * sc.dt
        tick_l, tick_r = local.step(t, to_local), remote.step(t, to_remote)
        to_remote, to_local = tick_l.outbox, tick_r.outbox
        sink_l.append(tick_l.row)
        sink_r.append(tick_r.row)
        if k % 100 == 0:
            stats = {"lateness_p99_us": 12.0, "received": float(k), "link": local.coupling.stats()["link"]}
            sink_l.append_stats(t, stats)
            sink_r.append_stats(t, stats)
        if k == steps // 2:
            import time

            time.sleep(3 * FLUSH)  # the flusher runs while rows keep coming
    flushes_before_close = sink_l.flushes
    sink_l.close()
    sink_r.close()
    sink_l.close()  # idempotent
    sink_r.close()
    sink_l.append(tick_l.row)  # after close: dropped, no error
    merged = merge_recordings([sink_l.path, sink_r.path], out / "recording.rrd")
    return {
        "out": out,
        "t_end": (steps - 1) * sc.dt,
        "merged": merged,
        "paths": (sink_l.path, sink_r.path),
        "flushes": flushes_before_close,
        "rows": (sink_l.rows_sent, sink_r.rows_sent),
    }


@pytest.mark.multiprocess
def test_each_station_writes_its_own_file(live_run):
    out = live_run["out"]
    assert live_run["paths"] == (out / "local.rrd", out / "remote.rrd")
    assert live_run["flushes"] >= 2  # sent by the background thread during the run, not only at close
    assert live_run["rows"][0] == 2000
    for path in live_run["paths"]:
        verify_recording(path)
        assert summarize_recording(path)["recordings"] == [("teleop", recording_id_for("test-live"))]


@pytest.mark.multiprocess
def test_merged_recording_holds_both_stations_over_the_run(live_run):
    verify_recording(live_run["merged"])
    summary = summarize_recording(live_run["merged"])
    assert summary["recordings"] == [("teleop", recording_id_for("test-live"))]  # one recording, not two
    assert summary["blueprints"] >= 1
    entities = summary["entities"]
    for side in ("local", "remote"):
        mine = {k: v for k, v in entities.items() if k.startswith(f"/{side}/")}
        assert len(mine) >= 5, sorted(mine)
        for path in (f"/{side}/q/j1", f"/{side}/e/j2", f"/{side}/tau/j1", f"/{side}/delay", f"/{side}/mode"):
            e = mine[path]
            assert e.rows == 2000
            assert abs(e.t_first - 0.0) <= 2 * FLUSH and abs(e.t_last - live_run["t_end"]) <= 2 * FLUSH
        arm = mine[f"/{side}/scene/arm"]
        assert arm.rows == pytest.approx(60, abs=2)  # 30 Hz drawing of 2 s
        assert arm.t_first == 0.0 and live_run["t_end"] - arm.t_last <= 1 / 30 + 2 * FLUSH
        assert f"/{side}/stats/timing/lateness_p99_us" in mine and f"/{side}/stats/link/received" in mine
    assert "/remote/f_contact/x" in entities and "/remote/scene/force" in entities
    assert "/local/scene/setpoint" in entities and "/local/tau_h/j1" in entities


# -- recordings of traces ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_trace():
    from teleop.tools.sim import simulate

    trace, _ = simulate(load_scenario("paper-law2"), duration=2.0)
    return trace


def test_record_trace_of_a_sim_trace(sim_trace, tmp_path):
    sc = load_scenario("paper-law2")
    path = record_trace(sim_trace, tmp_path / "sim.rrd", session="sim", scenario=sc, schemas=SCHEMAS)
    verify_recording(path)
    summary = summarize_recording(path)
    assert summary["recordings"] == [("teleop", recording_id_for("sim"))]
    entities = summary["entities"]
    assert entities["/local/q/j1"].rows == len(sim_trace["t"]) == entities["/remote/q/j1"].rows
    assert entities["/remote/q/j2"].t_last == pytest.approx(sim_trace["t"][-1], abs=1e-6)
    assert "/local/dq/j1" in entities and "/remote/s/j2" in entities  # a recording of a trace has every column


def test_record_trace_of_station_pair_and_replay(sim_trace, tmp_path):
    local, remote = split_trace(sim_trace, SCHEMAS)
    remote = {k: v[::2] for k, v in remote.items()}  # another time grid, as two real-time stations
    for view in (local, remote):  # a daemon's trace: t on its monotonic clock, t_scenario from the start
        view["t_scenario"] = view["t"]
        view["t"] = view["t"] + 1000.0
    np.savez(tmp_path / "local.npz", **local)
    np.savez(tmp_path / "remote.npz", **remote)
    from teleop.tools.replay import main

    assert main([str(tmp_path), "--scenario", "paper-law2", "--session", "pair"]) == 0
    out = tmp_path / "replay.rrd"
    verify_recording(out)
    entities = summarize_recording(out)["entities"]
    assert entities["/remote/q/j1"].rows == len(remote["t"]) and entities["/local/q/j1"].rows == len(local["t"])
    assert entities["/local/q/j1"].t_last == pytest.approx(local["t_scenario"][-1], abs=1e-6)
    assert main([str(tmp_path / "nothing-here")]) == 2
    assert main([str(tmp_path), "--viewer", "bogus"]) == 2


@pytest.mark.multiprocess
@pytest.mark.skipif(not Path("/bin/false").exists(), reason="needs /bin/false")
def test_a_dead_worker_never_reaches_the_tick(tmp_path):
    said = []
    sc = load_scenario("paper-law2")
    viewer = parse_viewer(f"save={tmp_path}")
    sink = ProcessSink.for_scenario(
        "local", "dead", sc, schema=LOCAL_SCHEMA, viewer=viewer, python="/bin/false", warn=said.append
    )
    import time

    time.sleep(0.2)  # the "worker" has exited
    for k in range(100):
        sink.append((k * 1e-3,) + (0.0,) * 21)
    sink.flush()
    assert not sink.enabled
    sink.append((0.0,) * 22)  # a no-op now
    sink.close()
    assert any("worker" in m for m in said), said


@pytest.mark.multiprocess
def test_connect_streams_both_stations_into_one_recording(tmp_path):
    """--viewer connect=HOST:PORT, with `rerun --port P --save FILE` standing in for a viewer."""
    import os
    import signal
    import socket
    import subprocess
    import time
    import warnings

    from teleop.shared.runtime.telemetry import rerun_executable

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "served.rrd"
    server = subprocess.Popen(
        [rerun_executable(), "--port", str(port), "--save", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the venv's `rerun` is a wrapper around the binary: signal the group
    )
    try:
        for _ in range(200):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.1).close()
                break
            except OSError:
                time.sleep(0.05)
        sc = load_scenario("paper-law2")
        viewer = parse_viewer(f"connect=127.0.0.1:{port}")
        sinks = [RerunSink.for_scenario("local", "served", sc, schema=LOCAL_SCHEMA, viewer=viewer)]
        sinks.append(ProcessSink.for_scenario("remote", "served", sc, schema=REMOTE_SCHEMA, viewer=viewer))
        local = LocalStation.from_scenario(sc, epoch=1)
        remote = RemoteStation.from_scenario(sc, epoch=2)
        to_local, to_remote = [], []
        for k in range(500):
            t = k * sc.dt
            tick_l, tick_r = local.step(t, to_local), remote.step(t, to_remote)
            to_remote, to_local = tick_l.outbox, tick_r.outbox
            sinks[0].append(tick_l.row)
            sinks[1].append(tick_r.row)
        for sink in sinks:
            sink.close()
        time.sleep(0.5)
    finally:
        os.killpg(server.pid, signal.SIGINT)
        server.wait(timeout=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a streamed file has no footer
        summary = summarize_recording(out)
    assert summary["recordings"] == [("teleop", recording_id_for("served"))]
    assert summary["entities"]["/local/q/j1"].rows == 500 == summary["entities"]["/remote/q/j1"].rows


@pytest.mark.multiprocess
def test_inline_process_sink_and_its_backlog_limit(tmp_path):
    """ProcessSink(inline=True): no thread, append writes (non-blocking) once per flush interval;
    beyond max_backlog bytes rows are dropped and counted, never blocking the tick."""
    sc = load_scenario("paper-law2")
    row = (0.0,) * 22
    ok = ProcessSink.for_scenario(
        "local", "inline", sc, schema=LOCAL_SCHEMA, viewer=parse_viewer(f"save={tmp_path}/a"), inline=True
    )
    full = ProcessSink.for_scenario(
        "local",
        "inline",
        sc,
        schema=LOCAL_SCHEMA,
        viewer=parse_viewer(f"save={tmp_path}/b"),
        inline=True,
        max_backlog=1,
    )
    assert ok._thread is None and full._thread is None
    for k in range(1000):
        r = (k * 1e-3,) + row[1:]
        ok.append(r)
        full.append(r)
    ok.close()
    full.close()
    assert ok.dropped_rows == 0 and ok.flushes >= 30
    assert full.dropped_rows > 900
    assert summarize_recording(ok.path)["entities"]["/local/q/j1"].rows == 1000


@pytest.mark.parametrize("where", ["project", "elsewhere"])
def test_the_printed_rerun_command_runs_as_printed(where, tmp_path, monkeypatch):
    """The next step teleop-replay / teleop-demo print runs from the directory they ran in
    (the venv's bin is not on PATH here: `rerun` alone would not be found)."""
    import shlex
    import subprocess

    from teleop.shared.runtime.telemetry import rerun_command, viewer_hints

    cwd = Path(__file__).resolve().parents[1] if where == "project" else tmp_path
    monkeypatch.chdir(cwd)
    command = rerun_command("--version")
    proc = subprocess.run(shlex.split(command), cwd=cwd, capture_output=True, text=True, timeout=60,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})  # fmt: skip
    assert proc.returncode == 0 and "rerun" in proc.stdout, (command, proc.stderr)
    hints = viewer_hints("out/demo/recording.rrd")
    assert hints[0] == f"open it with: {rerun_command('out/demo/recording.rrd')}"
    assert f"{rerun_command('--serve-web', 'out/demo/recording.rrd')}," in hints[1]
