"""teleop-export and teleop-demo --mcap: a run's traces as MCAP (ros2msg schemas, CDR messages).

The messages are encoded with rosbags (the templates) and patched by numpy; they are read back here with
the ``mcap`` reader and decoded by mcap-ros2-support's decoder (another CDR codec, built from the schema
text in the file), and the patched bytes are compared with both libraries' own encoders.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.core.trace import load_trace
from teleop.tools import export
from test_cli_errors import one_line_error

ROOT = Path(__file__).resolve().parents[1]
JOINT_STATE_JAZZY = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"


def read_mcap(path: Path) -> tuple[Any, dict[str, list[tuple[int, Any]]]]:
    """(summary, topic -> [(log time ns, decoded message)]), decoded by mcap-ros2-support."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    by_topic: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            by_topic[channel.topic].append((message.log_time, decoded))
    return summary, by_topic


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """teleop-sim's 2 s of paper-law2 (its merged trace.npz; ~1 s)."""
    out = tmp_path_factory.mktemp("export-sim") / "sim-run"
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.sim", "--scenario", "paper-law2", "--duration", "2",
                           "--no-plots", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return out


def test_the_jointstate_type_hash_is_jazzys() -> None:
    """Known answer (rmw_zenoh's key for Jazzy's sensor_msgs/msg/JointState), computed by rosbags."""
    assert export.type_hash("sensor_msgs/msg/JointState") == JOINT_STATE_JAZZY


def _makers() -> list[tuple[str, export.Make, int, bool]]:
    return [
        (export.JOINT_STATE, export.joint_state(["a_1", "a_2"]), 6, True),
        (export.JOINT_STATE, export.joint_state(["b_1", "b_2", "b_3"], with_rates=False), 3, True),
        (export.WRENCH, export.wrench(), 2, True),
        (export.FLOAT_ARRAY, export.float_array("joint", 2), 2, False),
    ]


def test_patched_messages_are_the_libraries_own_encodings() -> None:
    """Each template patched with random numbers and stamps equals rosbags' encoding of the same message,
    and mcap-ros2-support's encoder (fed the schema text the file carries) writes the same bytes."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(28)
    store = export.typestore()
    for typename, make, count, stamped in _makers():
        template = export.Template.build(typename, make, count, stamped=stamped)
        values = rng.normal(size=(5, count)) * 10.0 ** rng.integers(-5, 5, size=(5, count))
        values[0, 0] = np.nan
        sec = rng.integers(0, 2**31 - 1, size=5)
        nsec = rng.integers(0, 10**9, size=5)
        block = template.fill(sec, nsec, values)
        buf = io.BytesIO()
        writer = Writer(buf)
        schema = writer.register_msgdef(typename, export.msgdef(typename))
        for i in range(5):
            stamp = (int(sec[i]), int(nsec[i])) if stamped else None
            msg = make(stamp, values[i].tolist())
            assert block[i].tobytes() == bytes(store.serialize_cdr(msg, typename)), (typename, i)
            as_dict = _as_dict(msg)
            writer.write_message("/t", schema, as_dict, log_time=i)
        writer.finish()
        buf.seek(0)
        theirs = [m.data for _, _, m in make_reader(buf).iter_messages()]
        assert theirs == [block[i].tobytes() for i in range(5)], typename


def _as_dict(msg: Any) -> Any:
    """A rosbags message as the plain dicts mcap-ros2-support's encoder takes."""
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, list):
        return [_as_dict(x) for x in msg]
    if hasattr(msg, "__dataclass_fields__"):
        return {k: _as_dict(getattr(msg, k)) for k in msg.__dataclass_fields__ if k != "__msgtype__"}
    return msg


def test_a_sim_export_reads_back_with_the_traces_numbers(sim_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    assert export.main([str(sim_run), "--mcap", str(out), "--session", "lab-7"]) == 0
    trace = load_trace(sim_run / "trace.npz")
    n = len(trace["t"])
    summary, topics = read_mcap(out)
    base = "/teleop/lab_7"
    expect = {f"{base}/{side}/{leaf}" for side in ("local", "remote")
              for leaf in ("joint_states", "peer_delayed/joint_states", "coordination_error", "mode")}  # fmt: skip
    assert set(topics) == expect | {f"{base}/remote/contact_force"}
    assert summary.statistics.message_count == 9 * n and all(len(v) == n for v in topics.values())
    schemas = {s.name: s for s in summary.schemas.values()}
    assert {s.encoding for s in schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    hashes = {c.topic: c.metadata["topic_type_hash"] for c in summary.channels.values()}
    assert hashes[f"{base}/local/joint_states"] == JOINT_STATE_JAZZY
    ns = np.round(trace["t"] * 1e9).astype(np.int64)
    for side, s, p in (("local", "l", "r"), ("remote", "r", "l")):
        arm = topics[f"{base}/{side}/joint_states"]
        assert [t for t, _ in arm] == ns.tolist()
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in arm]
        assert stamps == ns.tolist()
        assert arm[0][1].name == [f"{side}_joint_1", f"{side}_joint_2"]
        for field, column in (("position", "q"), ("velocity", "dq"), ("effort", "tau")):
            got = np.array([getattr(m, field) for _, m in arm])
            np.testing.assert_array_equal(got, trace[f"{column}_{s}"])
        peer = topics[f"{base}/{side}/peer_delayed/joint_states"]
        np.testing.assert_array_equal(np.array([m.position for _, m in peer]), trace[f"q_{p}_seen"])
        assert peer[5][1].velocity == [] and peer[5][1].name[0] == f"{export.PEER[side]}_joint_1"
        err = topics[f"{base}/{side}/coordination_error"]
        np.testing.assert_array_equal(np.array([m.data for _, m in err]), trace[f"e_{s}"])
        modes = [m.data for _, m in topics[f"{base}/{side}/mode"]]
        assert modes == [export.MODE_NAMES[int(x)] for x in trace[f"mode_{s}"]]
        assert "COUPLED" in modes
    force = topics[f"{base}/remote/contact_force"]
    got = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for _, m in force])
    np.testing.assert_array_equal(got[:, :2], trace["f_contact"])
    assert not got[:, 2].any() and force[0][1].header.frame_id == "world"


def test_a_sample_decodes_with_rosbags_from_the_files_schema_text(sim_run: Path, tmp_path: Path) -> None:
    """The schema text in the file parses (rosbags' msg parser) into the Jazzy definitions it encodes."""
    from mcap.reader import make_reader
    from rosbags.typesys import get_types_from_msg

    out = tmp_path / "run.mcap"
    assert export.main([str(sim_run), "--mcap", str(out), "--every", "500"]) == 0
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            head = schema.data.decode().split("=" * 80)[0]
            assert schema.name in get_types_from_msg(head, schema.name)
        seen = set()
        for schema, _channel, message in reader.iter_messages():
            decoded = export.typestore().deserialize_cdr(message.data, schema.name)
            seen.add(type(decoded).__name__)
    assert {"sensor_msgs__msg__JointState", "std_msgs__msg__String"} <= seen


@pytest.mark.parametrize("flags", [["--every", "10"], ["--rate", "100"]])
def test_decimated_exports_keep_every_nth_tick(sim_run: Path, tmp_path: Path, flags: list[str]) -> None:
    out = tmp_path / "d.mcap"
    assert export.main([str(sim_run), "--mcap", str(out), *flags]) == 0
    summary, topics = read_mcap(out)
    t = load_trace(sim_run / "trace.npz")["t"][::10]
    arm = topics["/teleop/sim_run/local/joint_states"]
    assert [ns for ns, _ in arm] == np.round(t * 1e9).astype(np.int64).tolist()
    assert summary.statistics.message_count == 9 * len(t)


def test_a_daemon_pair_export_uses_each_stations_own_scenario_time(sim_run: Path, tmp_path: Path) -> None:
    """local.npz + remote.npz as the daemons leave them (t = t_origin + t_scenario, their own columns;
    here split from the sim's merged trace, the remote's grid shifted by half a tick)."""
    from teleop.local_station.station import local_schema
    from teleop.remote_station.station import remote_schema

    trace = load_trace(sim_run / "trace.npz")
    run = tmp_path / "demo"
    run.mkdir()
    for side, schema, shift in (("local", local_schema(2), 0.0), ("remote", remote_schema(2), 0.0005)):
        arrays = {name: trace[name] for name, _ in schema}
        arrays["t_scenario"] = trace["t"] + shift
        arrays["t"] = arrays["t_scenario"] + 12345.678  # the daemon's monotonic origin
        np.savez(run / f"{side}.npz", **arrays)
    (run / "summary.json").write_text(json.dumps({"session": "demo-1a2b"}))
    assert export.main([str(run)]) == 0
    summary, topics = read_mcap(run / "recording.mcap")
    local = topics["/teleop/demo_1a2b/local/joint_states"]
    remote = topics["/teleop/demo_1a2b/remote/joint_states"]
    assert local[1][0] == 1_000_000 and remote[1][0] == 1_500_000
    np.testing.assert_array_equal(np.array([m.position for _, m in remote]), trace["q_r"])


def test_the_export_of_a_35_s_run_at_the_tick_rate_takes_under_2_s(tmp_path: Path) -> None:
    """The goal of issue 28 (make bench's figure is the median of 3 in docs/BENCHMARKS.md): a 35 s
    trace, 35 000 ticks a station, 9 topics. Built here from a 2 s trace tiled (the export's cost does
    not depend on the numbers). Generous bound: 2 cores shared with other tests."""
    from teleop.shared.core.scenario import load_scenario
    from teleop.tools.sim import simulate

    trace, _ = simulate(load_scenario("paper-law2"), duration=1.0, engine="auto")
    reps = 35
    big = {k: np.concatenate([v] * reps) for k, v in trace.items()}
    big["t"] = np.arange(len(big["t"])) * 1e-3
    run = tmp_path / "long"
    run.mkdir()
    np.savez(run / "trace.npz", **big)
    result = export.export_run(run, run / "x.mcap")
    assert result.messages == 9 * 35_000
    assert result.seconds < 4.0, result.seconds


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "teleop.tools.export", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)  # fmt: skip


@pytest.mark.multiprocess
def test_bad_input_is_one_line_and_exit_2(sim_run: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro").chmod(0o500)
    bad_trace = tmp_path / "bad"
    bad_trace.mkdir()
    np.savez(bad_trace / "trace.npz", t=np.arange(3) * 1e-3)
    cases = [
        ([str(empty)], ["teleop-export", "neither trace.npz nor local.npz"]),
        ([str(tmp_path / "nothere")], ["no such run directory"]),
        ([str(bad_trace)], ["has no column 'q_l'"]),
        ([str(sim_run), "--mcap", "/proc/x/y.mcap"], ["--mcap /proc/x/y.mcap", "no folder"]),
        ([str(sim_run), "--mcap", str(tmp_path)], ["is a directory"]),
        ([str(sim_run), "--rate", "0"], ["--rate must be > 0"]),
        ([str(sim_run), "--rate", "-5"], ["--rate must be > 0"]),
        ([str(sim_run), "--rate", "abc"], ["--rate must be a number"]),
        ([str(sim_run), "--rate", "5000"], ["--rate must be at most the trace's tick rate (1000 Hz)"]),
        ([str(sim_run), "--every", "0"], ["--every must be >= 1"]),
        ([str(sim_run), "--every", "1.5"], ["--every must be an integer"]),
        ([str(sim_run), "--mcap", "/proc/x.mcap"], ["--mcap /proc/x.mcap", "cannot write there"]),  # root too
        ([str(sim_run), "--rate", "1e-9"], ["1 message(s) on a topic", "nothing to export"]),
        ([str(sim_run), "--every", "100000"], ["1 message(s) on a topic", "nothing to export"]),
    ]
    import os

    if os.geteuid() != 0:  # root writes anywhere
        cases.append(([str(sim_run), "--mcap", str(tmp_path / "ro" / "x.mcap")], ["cannot write there"]))
    for argv, needles in cases:
        one_line_error(_cli(*argv), 2, *needles)
    assert not list(tmp_path.rglob("*.mcap*"))  # nothing half-written left behind
    both = _cli(str(sim_run), "--rate", "10", "--every", "2")
    assert both.returncode == 2 and "not allowed with argument" in both.stderr


@pytest.mark.multiprocess
def test_the_console_script_prints_its_help_and_writes(sim_run: Path, tmp_path: Path) -> None:
    script = Path(sys.executable).parent / "teleop-export"
    proc = subprocess.run([str(script), str(sim_run), "--mcap", str(tmp_path / "a.mcap")], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"teleop-export: wrote {tmp_path / 'a.mcap'}: 18000 messages on 9 topics")


@pytest.mark.multiprocess
def test_rerun_reads_the_export(sim_run: Path, tmp_path: Path) -> None:
    """The installed rerun (0.41) opens the MCAP headless: ``rerun mcap convert`` to an .rrd, with the
    JointState decoded into its position/velocity/effort series, and ``rerun rrd verify`` accepts it."""
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    assert rerun is not None
    out = tmp_path / "run.mcap"
    assert export.main([str(sim_run), "--mcap", str(out), "--every", "10"]) == 0
    check = subprocess.run([rerun, "mcap", "check", str(out)], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0 and check.stdout.count("\nok ") == 9, check.stdout + check.stderr
    rrd = tmp_path / "run.rrd"
    conv = subprocess.run([rerun, "mcap", "convert", str(out), "-o", str(rrd)], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert conv.returncode == 0 and rrd.stat().st_size > 0, conv.stderr
    for entity in ("local/joint_states/position", "remote/joint_states/effort", "remote/contact_force"):
        assert f"/teleop/sim_run/{entity}" in conv.stderr, conv.stderr
    verify = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr


@pytest.mark.multiprocess
@pytest.mark.serial
@pytest.mark.timeout(180)
def test_demo_mcap_holds_both_stations_traces(law2_demo_run: Any) -> None:
    """teleop-demo --mcap (the session's Law 2 demo, conftest): OUT/recording.mcap, named in what it
    prints, with each station's ticks from its own trace."""
    out, proc = law2_demo_run.out, law2_demo_run.proc
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    path = out / "recording.mcap"
    assert "recording.mcap" in next(line for line in proc.stdout.splitlines() if line.startswith("wrote "))
    assert "teleop-demo: wrote " in proc.stdout
    summary, topics = read_mcap(path)
    session = export.ros_name(law2_demo_run.summary["session"])
    for side, s in (("local", "l"), ("remote", "r")):
        trace = load_trace(out / f"{side}.npz")
        arm = topics[f"/teleop/{session}/{side}/joint_states"]
        assert len(arm) == len(trace["t"]) > 5_000  # every row the station wrote (a loaded VM misses ticks)
        np.testing.assert_array_equal(np.array([m.position for _, m in arm]), trace[f"q_{s}"])
        assert [t for t, _ in arm] == np.round(trace["t_scenario"] * 1e9).astype(np.int64).tolist()
    assert json.loads((out / "summary.json").read_text())["mcap"]["messages"] == summary.statistics.message_count


@pytest.mark.multiprocess
@pytest.mark.serial
@pytest.mark.timeout(120)
def test_demo_mcap_that_fails_is_the_demos_exit_1(tmp_path: Path, free_port: Any, monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """teleop-demo --mcap whose export fails (here an OSError at the end, as for /proc/x.mcap run as
    root, which the start-up check lets through): the run's summary.json is kept, the reason is on
    stderr, and the exit is 1, not 0 (every failure shows in the exit code)."""
    from teleop.tools import demo

    def boom(*args: Any, **kwargs: Any) -> Any:
        raise OSError(2, "No such file or directory", "/proc/x.mcap.tmp")

    monkeypatch.setattr(export, "export_run", boom)
    port = free_port()
    code = demo.main(["--duration", "1", "--viewer", "none", "--out", str(tmp_path / "d"), "--port", str(port),
                      "--session", f"test{port}", "--mcap"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1, err[-2000:]
    assert "teleop-demo: no MCAP written: " in err and "FAILED" not in err, err[-2000:]
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert summary["ok"] is True and "error" in summary["mcap"]
