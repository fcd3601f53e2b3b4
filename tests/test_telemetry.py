"""rerun telemetry: the --viewer option, the live sinks (in-process and worker process), merging
two stations' files into one recording, recordings of traces, and reading them back.

Tests that start a telemetry worker or a rerun server are marked ``multiprocess``; the others
run at most a one-shot ``rerun`` CLI command (``rrd verify``, ``rrd merge``, ``--version``)."""

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LOCAL_SCHEMA, LocalStation
from teleop.remote_station.station import REMOTE_SCHEMA, RemoteStation
from teleop.shared.core.scenario import load_scenario
from teleop.shared.runtime.telemetry.layout import (
    TIMELINE,
    default_blueprint,
    link_lengths,
    recording_id_for,
    series_paths,
)
from teleop.shared.runtime.telemetry.sinks import RerunSink
from teleop.shared.runtime.telemetry.viewer import (
    DEFAULT_CONNECT_URL,
    ViewerSpec,
    disable_analytics,
    parse_viewer,
    rerun_executable,
)
from teleop.shared.runtime.telemetry.worker import ProcessSink
from teleop.tools.recording import merge_recordings, record_trace, split_trace, summarize_recording

SCHEMAS = (LOCAL_SCHEMA, REMOTE_SCHEMA)


def verify_recording(path: str | os.PathLike[str]) -> None:
    """``rerun rrd verify``: raises RuntimeError when the file cannot be loaded."""
    disable_analytics()
    cli = rerun_executable()
    if cli is None:
        raise FileNotFoundError("the `rerun` executable (from rerun-sdk) is not installed")
    proc = subprocess.run([cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"rerun rrd verify {path} failed: {proc.stderr.strip()[-2000:]}")


def entity_values(path: str | os.PathLike[str], entity: str, component: str) -> list[tuple[float, Any]]:
    """The temporal values of one component of one entity in an ``.rrd``, in time order:
    ``[(station_time s, value as a Python list), ...]``, e.g. ``entity_values(p, "/local/scene/arm",
    "LineStrips2D:strips")`` gives each frame's strips (a list of strips of [x, y] points)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out: list[tuple[float, Any]] = []
    for store in reader.recordings():
        for chunk in reader.stream(store=store):
            if chunk.is_static or chunk.entity_path != entity or TIMELINE not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            if component not in batch.schema.names:
                continue
            times = batch.column(batch.schema.get_field_index(TIMELINE)).cast("int64").to_numpy() * 1e-9
            values = batch.column(batch.schema.get_field_index(component)).to_pylist()
            out.extend(zip((float(t) for t in times), values, strict=True))
    return sorted(out, key=lambda tv: tv[0])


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
    sink.append((0.0,) * sum(w for _, w in LOCAL_SCHEMA))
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


@pytest.mark.serial
@pytest.mark.multiprocess
def test_each_station_writes_its_own_file(live_run):
    out = live_run["out"]
    assert live_run["paths"] == (out / "local.rrd", out / "remote.rrd")
    assert live_run["flushes"] >= 2  # sent by the background thread during the run, not only at close
    assert live_run["rows"][0] == 2000
    for path in live_run["paths"]:
        verify_recording(path)
        assert summarize_recording(path)["recordings"] == [("teleop", recording_id_for("test-live"))]


@pytest.mark.serial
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
        sink.append((k * 1e-3,) + (0.0,) * (sum(w for _, w in LOCAL_SCHEMA) - 1))
    sink.flush()
    assert not sink.enabled
    sink.append((0.0,) * sum(w for _, w in LOCAL_SCHEMA))  # a no-op now
    sink.close()
    assert any("worker" in m for m in said), said


@pytest.mark.serial
@pytest.mark.multiprocess
def test_connect_streams_both_stations_into_one_recording(tmp_path):
    """--viewer connect=HOST:PORT, with `rerun --port P --save FILE` standing in for a viewer."""
    import os
    import signal
    import socket
    import subprocess
    import time
    import warnings

    from teleop.shared.runtime.telemetry.viewer import rerun_executable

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


@pytest.mark.serial
@pytest.mark.multiprocess
def test_inline_process_sink_and_its_backlog_limit(tmp_path):
    """ProcessSink(inline=True): no thread, append writes (non-blocking) once per flush interval;
    beyond max_backlog bytes rows are dropped and counted, never blocking the tick."""
    sc = load_scenario("paper-law2")
    row = (0.0,) * sum(w for _, w in LOCAL_SCHEMA)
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

    from teleop.shared.runtime.telemetry.viewer import rerun_command, viewer_hints

    cwd = Path(__file__).resolve().parents[1] if where == "project" else tmp_path
    monkeypatch.chdir(cwd)
    command = rerun_command("--version")
    proc = subprocess.run(shlex.split(command), cwd=cwd, capture_output=True, text=True, timeout=60,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})  # fmt: skip
    assert proc.returncode == 0 and "rerun" in proc.stdout, (command, proc.stderr)
    hints = viewer_hints("out/demo/recording.rrd")
    assert hints[0] == f"open it with: {rerun_command('out/demo/recording.rrd')}"
    assert f"{rerun_command('--serve-web', 'out/demo/recording.rrd')}," in hints[1]


# -- arms of n joints -------------------------------------------------------------------------
#
# Synthetic traces of 3- and 6-joint arms (every per-joint column n wide, f_contact a world-frame
# 2-vector), drawn through the real sinks and the real record path, read back from the .rrd.


@dataclass(frozen=True)
class ChainArm:
    lengths: tuple[float, ...]


@dataclass(frozen=True)
class ChainSide:
    arm: ChainArm


@dataclass(frozen=True)
class ChainWall:
    x: float


@dataclass(frozen=True)
class ChainScenario:
    """What the drawing reads of a scenario, for an n-link chain (the shape the n-joint model exposes)."""

    local: ChainSide
    remote: ChainSide
    wall: ChainWall | None


def chain_scenario(n: int) -> ChainScenario:
    local = tuple(round(0.5 - 0.05 * k, 3) for k in range(n))
    remote = tuple(round(0.6 - 0.05 * k, 3) for k in range(n))
    return ChainScenario(ChainSide(ChainArm(local)), ChainSide(ChainArm(remote)), ChainWall(x=0.7))


def widen(schema, n):
    """A station's schema with every per-joint column n wide (f_contact stays a 2-vector)."""
    return tuple((name, n if width == 2 and name != "f_contact" else width) for name, width in schema)


def chain_rows(schema, n, steps, dt=1e-3, contact_from=0.5):
    """Rows of ``schema``: joint k swings at its own frequency; contact (f_contact != 0) from ``contact_from`` s."""
    t = np.arange(steps) * dt
    cols = []
    for name, width in schema:
        if name == "t":
            cols.append(t[:, None])
        elif name == "f_contact":
            f = np.where(t[:, None] >= contact_from, [[-20.0, 5.0]], 0.0)
            cols.append(f)
        elif width == n:
            k = np.arange(1, n + 1)
            cols.append(0.3 * np.sin(2 * np.pi * 0.5 * k * t[:, None] + 0.1 * k) + 0.05 * len(cols))
        else:
            cols.append(np.full((steps, 1), 2.0))
    return np.hstack(cols)


def test_chain_points_are_the_models_forward_kinematics():
    from teleop.shared.model.arm import forward_kinematics
    from teleop.shared.runtime.telemetry.layout import chain_points

    arm = load_scenario("paper-law2").remote.arm
    assert link_lengths(arm) == tuple(arm.lengths) == (0.8, 0.6)
    q = np.random.default_rng(5).uniform(-3, 3, size=(50, 2))
    pts = chain_points(link_lengths(arm), q, (2.6, 0.0))
    for row, p in zip(q, pts, strict=True):
        (x1, y1), (x2, y2) = forward_kinematics(arm, tuple(row))
        np.testing.assert_allclose(p, [(2.6, 0.0), (2.6 + x1, -y1), (2.6 + x2, -y2)], atol=1e-12)
    straight = chain_points((0.5, 0.4, 0.3), np.array([[0.0, 0.0, 0.0], [np.pi / 2, 0.0, -np.pi / 2]]))
    np.testing.assert_allclose(straight[0], [(0, 0), (0.5, 0), (0.9, 0), (1.2, 0)], atol=1e-12)
    np.testing.assert_allclose(straight[1], [(0, 0), (0, -0.5), (0, -0.9), (0.3, -0.9)], atol=1e-12)
    assert link_lengths(ChainArm((0.1, 0.2, 0.3))) == (0.1, 0.2, 0.3)
    with pytest.raises(ValueError, match="link lengths"):
        link_lengths(ChainArm((0.1, -0.2)))


@pytest.mark.parametrize("n", [3, 6])
def test_blueprint_has_a_row_of_panels_per_joint(n):
    grid = default_blueprint(joints=n).root_container.contents[1]
    names = [view.name for view in grid.contents]
    assert len(names) == 3 * n
    assert names[-3:] == [f"joint angle {n} (rad)", f"coordination error {n} (rad)", f"torque {n} (N m)"]
    from teleop.shared.runtime.telemetry.layout import joint_count

    assert joint_count(widen(LOCAL_SCHEMA, n)) == n == joint_count(widen(REMOTE_SCHEMA, n))


@pytest.mark.parametrize("n", [3, 6])
def test_live_sinks_draw_an_arm_of_n_joints(n, tmp_path):
    """RerunSink (rr.save to a file) of both stations of an n-joint run: one series per joint, the
    scene's arm a strip of n links at 30 Hz, its joints n + 1 points, the contact at the tip."""
    from teleop.shared.runtime.telemetry.layout import chain_points, side_layout

    sc = chain_scenario(n)
    steps = 1000
    paths = []
    for side, base in (("local", LOCAL_SCHEMA), ("remote", REMOTE_SCHEMA)):
        schema = widen(base, n)
        sink = RerunSink.for_scenario(side, f"chain{n}", sc, schema=schema, viewer=parse_viewer(f"save={tmp_path}"),
                                      series=None, background=False)  # fmt: skip
        rows = chain_rows(schema, n, steps)
        for row in rows:
            sink.append(tuple(row))
        sink.close()
        assert sink.rows_sent == steps
        paths.append(sink.path)
    merged = merge_recordings(paths, tmp_path / "recording.rrd")
    verify_recording(merged)
    entities = summarize_recording(merged)["entities"]
    for side in ("local", "remote"):
        for series in ("q", "dq", "e", "tau", "s", "w", "q_peer"):
            assert [entities[f"/{side}/{series}/j{j}"].rows for j in range(1, n + 1)] == [steps] * n, series
            assert f"/{side}/{series}/j{n + 1}" not in entities
        assert entities[f"/{side}/scene/arm"].rows == 30  # 30 Hz of 1 s
    assert entities["/local/setpoint/j1"].rows == entities[f"/local/tau_h/j{n}"].rows == steps
    assert entities["/remote/f_contact/x"].rows == steps and "/remote/f_contact/j1" not in entities

    layout = side_layout("remote", sc)
    schema = widen(REMOTE_SCHEMA, n)
    q = chain_rows(schema, n, steps)[:, 1 : 1 + n]
    frames = entity_values(merged, "/remote/scene/arm", "LineStrips2D:strips")
    assert len(frames) == 30
    for t, strips in frames:
        (strip,) = strips
        assert len(strip) == n + 1  # base, n - 1 inner joints, tip: n links
        want = chain_points(layout["lengths"], q[int(round(t * 1000))][None, :], layout["origin"])[0]
        np.testing.assert_allclose(strip, want, atol=1e-5)  # float32 in the recording
    joints = entity_values(merged, "/remote/scene/joints", "Points2D:positions")
    assert {len(p) for _, p in joints} == {n + 1}
    contact = entity_values(merged, "/remote/scene/contact", "Points2D:positions")
    touching = [(t, p) for t, p in contact if p]
    assert len(touching) == 15 and all(t >= 0.5 for t, _ in touching)  # contact from 0.5 s
    for t, ((x, y),) in touching:
        tip = chain_points(layout["lengths"], q[int(round(t * 1000))][None, :], layout["origin"])[0, -1]
        assert x == pytest.approx(layout["origin"][0] + 0.7) and y == pytest.approx(tip[1], abs=1e-5)


def test_record_trace_of_a_3_joint_trace_and_a_mismatched_arm(tmp_path):
    """The offline record path takes the joints from the trace's column widths (q_l is (N, 3))."""
    n, steps = 3, 600
    sc = chain_scenario(n)
    views = []
    for base in SCHEMAS:
        schema = widen(base, n)
        rows = chain_rows(schema, n, steps)
        col, view = 0, {}
        for name, width in schema:
            view[name] = rows[:, col] if width == 1 else rows[:, col : col + width]
            col += width
        views.append(view)
    merged = {**views[1], **views[0]}  # one merged trace, as teleop-sim writes it
    path = record_trace(merged, tmp_path / "chain.rrd", session="chain3", scenario=sc, schemas=SCHEMAS)
    verify_recording(path)
    summary = summarize_recording(path)
    assert summary["blueprints"] >= 1
    entities = summary["entities"]
    for side in ("local", "remote"):
        assert [entities[f"/{side}/q/j{j}"].rows for j in (1, 2, 3)] == [steps] * 3
        assert entities[f"/{side}/scene/arm"].rows == 18  # 30 Hz of 0.6 s
    assert entities["/remote/q/j3"].t_last == pytest.approx((steps - 1) * 1e-3, abs=1e-6)
    with pytest.raises(ValueError, match="3 joints but its arm 2 links"):
        record_trace(merged, tmp_path / "bad.rrd", session="bad", scenario=load_scenario("paper-law2"), schemas=SCHEMAS)
    assert not (tmp_path / "bad.rrd").exists()  # refused before anything was written

    np.savez(tmp_path / "trace.npz", **merged)
    from teleop.tools.replay import main

    assert main([str(tmp_path), "--scenario", "paper-law2"]) == 2  # one line: the trace does not fit the scenario


def test_replay_refuses_a_bad_draw_rate(sim_trace, tmp_path, capsys):
    np.savez(tmp_path / "trace.npz", **sim_trace)
    from teleop.tools.replay import main

    assert main([str(tmp_path), "--draw-hz", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--draw-hz" in err[0]


@pytest.mark.multiprocess
def test_worker_process_draws_a_6_joint_arm(tmp_path):
    """ProcessSink: the worker gets the link lengths in its header and draws 6 links."""

    n, steps = 6, 500
    schema = widen(LOCAL_SCHEMA, n)
    sink = ProcessSink.for_scenario("local", "chain6", chain_scenario(n), schema=schema,
                                    viewer=parse_viewer(f"save={tmp_path}"))  # fmt: skip
    for row in chain_rows(schema, n, steps):
        sink.append(tuple(row))
    sink.close()
    entities = summarize_recording(sink.path)["entities"]
    assert [entities[f"/local/q/j{j}"].rows for j in range(1, n + 1)] == [steps] * n
    assert "/local/dq/j1" not in entities  # a live sink plots LIVE_SERIES only
    assert {len(strips[0]) for _, strips in entity_values(sink.path, "/local/scene/arm", "LineStrips2D:strips")} == {7}
    with pytest.raises(ValueError, match="6 joints but its arm 2 links"):
        ProcessSink.for_scenario("local", "bad", load_scenario("paper-law2"), schema=schema,
                                 viewer=parse_viewer(f"save={tmp_path}/bad"))  # fmt: skip


def test_a_live_sink_plots_the_passivity_layer_when_it_is_on(tmp_path):
    """With ``[passivity] enabled`` the live view plots W, the damping and the energy dissipated of
    each channel beside the default series; with it off, not (they would be zeros)."""
    import dataclasses

    from teleop.shared.runtime.telemetry.layout import LIVE_SERIES, PASSIVITY_SERIES, live_series

    off = load_scenario("paper-pdd")
    on = dataclasses.replace(off, passivity=dataclasses.replace(off.passivity, enabled=True))
    assert live_series(off) == LIVE_SERIES and live_series(on) == LIVE_SERIES | PASSIVITY_SERIES
    found = {}
    for name, sc in (("off", off), ("on", on)):
        sink = RerunSink.for_scenario("local", f"pc-{name}", sc, schema=LOCAL_SCHEMA,
                                      viewer=parse_viewer(f"save={tmp_path / name}"), background=False)  # fmt: skip
        width = sum(w for _, w in LOCAL_SCHEMA)
        for k in range(200):
            row = [0.0] * width
            row[0] = k * 1e-3
            sink.append(tuple(row))
        sink.close()
        found[name] = summarize_recording(sink.path)["entities"]
    for j in (1, 2):
        assert found["on"][f"/local/W_l/j{j}"].rows == found["on"][f"/local/alpha_pc_l/j{j}"].rows == 200
        assert f"/local/W_l/j{j}" not in found["off"]
    assert found["on"]["/local/q/j1"].rows == found["off"]["/local/q/j1"].rows == 200
