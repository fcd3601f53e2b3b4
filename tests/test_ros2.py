"""``--ros2``: the stations on ROS 2 over rmw_zenoh (docs/ROS2.md).

Known answers come from rmw_zenoh itself, not from our encoder: its ``docs/design.md`` (github.com/ros2/
rmw_zenoh, commit 2feea92b2e423b74ae2a4c0171c56ac851db45af: "Topic and Service name mapping to Zenoh key
expressions", "Graph Cache" and "Publishers") and ``rmw_zenoh_cpp/src/detail/attachment_helpers.cpp``
(commit 534747dca92adf15e1b1b975123037ca278db5ba: ``AttachmentData::serialize_to_zbytes``, zenoh-cpp's
``ext::Serializer`` of int64, int64, std::array<uint8_t, 16>). A real station then publishes through a
real Zenoh router to a plain Zenoh subscriber here, and mcap-ros2-support's decoder (built from the
definition text, not rosbags' code) reads the numbers of the station's own trace.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import pytest
from teleop.shared.ros2 import rmw
from teleop.shared.runtime.cli import UsageError
from teleop.shared.runtime.daemon_cli import build_parser
from teleop.shared.runtime.ros2_publisher import ros2_settings_from_args, router_conflict
from teleop.shared.runtime.security import transport_from_args

# docs/design.md, "Topic and Service name mapping" and "Graph Cache" (demo_nodes_cpp's talker/listener)
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
CHATTER_KEY = f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
ROBOT1_CHATTER_KEY = f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
LISTENER_NODE_TOKEN = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
TALKER_PUB_TOKEN = (f"@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")  # fmt: skip
LISTENER_SUB_QOS = "::,10:,:,:,,"  # the listener's subscription token ends so (depth 10, all else default)
JOINT_STATE_JAZZY = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"  # issue 28


def test_type_hashes_are_the_known_ones() -> None:
    from teleop.shared.ros2.messages import type_hash

    assert type_hash("sensor_msgs/msg/JointState") == JOINT_STATE_JAZZY
    assert type_hash("std_msgs/msg/String") == STRING_HASH  # rmw_zenoh's design.md examples


def test_key_expressions_are_rmw_zenohs() -> None:
    assert rmw.topic_keyexpr(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == CHATTER_KEY
    assert rmw.topic_keyexpr(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == ROBOT1_CHATTER_KEY
    assert rmw.dds_type_name("sensor_msgs/msg/JointState") == "sensor_msgs::msg::dds_::JointState_"


def test_liveliness_tokens_are_rmw_zenohs() -> None:
    assert rmw.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener") == LISTENER_NODE_TOKEN
    token = rmw.publisher_token(2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "/", "talker", "/chatter",
                                "std_msgs/msg/String", STRING_HASH, rmw.Qos(depth=7))  # fmt: skip
    assert token == TALKER_PUB_TOKEN
    assert rmw.qos_keyexpr(rmw.Qos(depth=10)) == LISTENER_SUB_QOS
    assert rmw.qos_keyexpr(rmw.DEFAULT_QOS) == "::,:,:,:,,"  # every part rmw_zenoh's default: empty
    assert rmw.qos_keyexpr(rmw.SENSOR_DATA) == "2::,5:,:,:,,"


def test_attachment_is_rmw_zenohs_33_bytes() -> None:
    import zenoh.ext as zx

    gid = bytes(range(16))
    # design.md "Publishers": int64 LE sequence, int64 LE source time, one byte 16, the 16-byte GID
    by_hand = bytes.fromhex("0100000000000000080706050403020110000102030405060708090a0b0c0d0e0f")
    ours = rmw.attachment(1, 0x0102030405060708, gid)
    assert ours == by_hand and len(ours) == rmw.ATTACHMENT_SIZE == 33
    # attachment_helpers.cpp writes it with zenoh-cpp's ext::Serializer; zenoh-python's is the same format
    theirs = zx.z_serialize((zx.Int64(1), zx.Int64(0x0102030405060708), [zx.UInt8(b) for b in gid])).to_bytes()
    assert bytes(theirs) == ours
    assert rmw.parse_attachment(ours) == (1, 0x0102030405060708, gid)
    with pytest.raises(ValueError):
        rmw.parse_attachment(ours[:-1])


def test_a_patched_message_is_rosbags_encoding() -> None:
    """The live publisher's one-row patch is the library's encoding of the same message."""
    from teleop.shared.ros2 import messages as m

    make = m.joint_state(["a_1", "a_2"])
    template = m.Template.build(m.JOINT_STATE, make, 6, stamped=True)
    values = [0.1, -2.5, np.nan, 1e-300, 7.0, -0.0]
    assert template.patch((12, 500_000_000), values) == bytes(
        m.typestore().serialize_cdr(make((12, 500_000_000), values), m.JOINT_STATE)
    )


def _settings(*argv: str, side: str = "remote") -> Any:
    args = build_parser(side).parse_args(["--insecure", *argv])
    return ros2_settings_from_args(args, 1000.0, transport_from_args(args, side))


def test_ros2_flags_checked() -> None:
    assert _settings() is None
    s = _settings("--ros2", "3", "--listen", "tcp/127.0.0.1:7450")
    assert (s.domain, s.router, s.rate_hz) == (3, "tcp/127.0.0.1:7447", 100.0)
    for argv, needle in [
        (["--ros2", "233"], "--ros2 must be <= 232"),
        (["--ros2", "x"], "--ros2 must be an integer"),
        (["--ros2", "0", "--ros2-rate", "0"], "--ros2-rate must be > 0"),
        (["--ros2", "0", "--ros2-rate", "1001"], "at most the tick rate (1000 Hz)"),
        (["--ros2-rate", "50"], "--ros2-rate needs --ros2"),
        (["--ros2", "0", "--ros2-router", "tcp/nohost"], "--ros2-router"),
        (["--ros2", "0"], "is the pair's own endpoint: this station listens there"),  # the remote's default
    ]:
        with pytest.raises(UsageError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            _settings(*argv)
    with pytest.raises(UsageError, match="this station reaches its peer there"):
        _settings("--ros2", "0", side="local")  # the local's default --connect is rmw_zenohd's port too


def test_router_conflicts() -> None:
    assert router_conflict("tcp/127.0.0.1:7447", listen=["tcp/0.0.0.0:7447"], connect=[])
    assert router_conflict("tcp/localhost:7447", listen=[], connect=["tcp/127.0.0.1:7447"])
    assert router_conflict("tcp/127.0.0.1:7447", listen=["tcp/127.0.0.1:7450"], connect=[]) is None
    assert router_conflict("tcp/10.0.0.5:7447", listen=[], connect=["tcp/10.0.0.2:7447"]) is None


# -- a real station through a real router ---------------------------------------------------------


class Collector:
    """A Zenoh router (router mode, listening) in this process, with plain subscribers on the data
    keys and on the liveliness tokens: what rmw_zenohd and a ROS 2 subscriber would see."""

    def __init__(self, port: int) -> None:
        from teleop.tools.bench.ros2 import router_session

        self.session = router_session(port)
        self.samples: dict[str, list[tuple[bytes, bytes | None, int]]] = {}
        self.tokens: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self.subs = [
            self.session.declare_subscriber("7/**", self._sample),
            self.session.liveliness().declare_subscriber("@ros2_lv/7/**", self._token, history=True),
        ]

    def _sample(self, sample: Any) -> None:
        att = sample.attachment
        with self._lock:
            self.samples.setdefault(str(sample.key_expr), []).append(
                (bytes(sample.payload.to_bytes()), None if att is None else bytes(att.to_bytes()), time.time_ns())
            )

    def _token(self, sample: Any) -> None:
        with self._lock:
            self.tokens.append((str(sample.kind), str(sample.key_expr)))

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def ros_run(tmp_path_factory: pytest.TempPathFactory, free_port: Any) -> dict[str, Any]:
    """teleop-remote alone (no peer: it waits, arm at rest under gravity) 2.5 s with --ros2 7 at 100 Hz."""
    port = free_port()
    out = tmp_path_factory.mktemp("ros2")
    collector = Collector(port)
    t0 = time.time_ns()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "teleop.remote_station", "--insecure", "--duration", "2.5", "--out", str(out),
             "--listen", f"tcp/127.0.0.1:{port + 1}", "--session", f"ros{port}", "--ros2", "7",
             "--ros2-router", f"tcp/127.0.0.1:{port}", "--ros2-rate", "100"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        time.sleep(0.3)  # the tokens' deletions
    finally:
        collector.close()
    return {"proc": proc, "out": out, "collector": collector, "t0": t0, "t1": time.time_ns(), "session": f"ros{port}"}


def _decoder(typename: str) -> Any:
    from mcap_ros2._dynamic import generate_dynamic
    from teleop.shared.ros2.messages import msgdef

    return generate_dynamic(typename, msgdef(typename))[typename]


@pytest.mark.serial
def test_station_publishes_joint_states_through_a_router(ros_run: dict[str, Any]) -> None:
    from teleop.shared.core.trace import load_trace
    from teleop.shared.ros2.messages import MODE_NAMES

    proc = ros_run["proc"]
    assert proc.returncode == 0, proc.stderr[-2000:]
    ns = f"teleop/{ros_run['session']}/remote"
    key = f"7/{ns}/joint_states/sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_JAZZY}"
    samples = ros_run["collector"].samples
    assert key in samples, sorted(samples)
    got = samples[key]
    assert 150 <= len(got) <= 260, len(got)  # 100 Hz for 2.5 s, on a shared machine
    trace = load_trace(ros_run["out"] / "remote.npz")
    t = np.asarray(trace["t_scenario"])
    decode = _decoder("sensor_msgs/msg/JointState")
    sequences, gids = [], set()
    for payload, att, arrived_ns in got:
        assert att is not None and len(att) == 33
        seq, stamp_ns, gid = rmw.parse_attachment(att)
        assert ros_run["t0"] <= stamp_ns <= arrived_ns <= ros_run["t1"]  # wall clock, sent before it arrived
        sequences.append(seq)
        gids.add(gid)
        assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little endian
        msg = decode(payload)
        row = int(np.argmin(np.abs(t - (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9))))
        assert abs(t[row] - (msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)) < 1e-9
        assert list(msg.name) == ["remote_joint_1", "remote_joint_2"]
        assert list(msg.position) == trace["q_r"][row].tolist()
        assert list(msg.velocity) == trace["dq_r"][row].tolist()
        assert list(msg.effort) == trace["tau_r"][row].tolist()
    assert sequences == list(range(sequences[0], sequences[0] + len(sequences))) and sequences[0] <= 3
    assert len(gids) == 1
    mode_key = next(k for k in samples if k.startswith(f"7/{ns}/mode/std_msgs::msg::dds_::String_/"))
    modes = {_decoder("std_msgs/msg/String")(p).data for p, _, _ in samples[mode_key]}
    assert modes <= set(MODE_NAMES) and modes, modes
    force_key = next(k for k in samples if k.startswith(f"7/{ns}/contact_force/"))
    assert len(samples[force_key]) == len(got)


@pytest.mark.serial
def test_station_declares_its_node_and_publishers(ros_run: dict[str, Any]) -> None:
    tokens = ros_run["collector"].tokens
    put = [k for kind, k in tokens if kind.endswith("PUT")]
    gone = {k for kind, k in tokens if kind.endswith("DELETE")}
    nodes = [k for k in put if "/NN/" in k]
    pubs = [k for k in put if "/MP/" in k]
    assert len(nodes) == 1 and nodes[0].endswith(f"/0/0/NN/%/%teleop%{ros_run['session']}/remote_station")
    assert len(pubs) == 5  # joint_states, peer_delayed/joint_states, coordination_error, contact_force, mode
    zid = nodes[0].split("/")[2]
    data_keys = set(ros_run["collector"].samples)
    for token in pubs:
        parts = token.split("/")
        assert parts[2] == zid and parts[5] == "MP" and parts[-1] == "2::,5:,:,:,,"
        topic = parts[9].replace("%", "/")
        assert f"7/{topic.lstrip('/')}/{parts[10]}/{parts[11]}" in data_keys
    assert set(put) <= gone  # all undeclared when the station stopped
    summary = __import__("json").loads((ros_run["out"] / "remote.summary.json").read_text())
    ros = summary["telemetry"]["ros2"]
    assert ros["domain"] == 7 and ros["rows_published"] >= 150 and ros["put_errors"] == 0


def test_demo_keeps_the_pair_off_the_ros_router() -> None:
    from teleop.shared.core.scenario import load_scenario
    from teleop.tools.demo import build_parser as demo_parser
    from teleop.tools.demo import demo_ros2

    scenario = load_scenario("paper-law2")
    said: list[str] = []
    args = demo_parser().parse_args(["--ros2", "0", "--ros2-rate", "50"])
    flags = demo_ros2(args, scenario, said.append)
    assert flags == ["--ros2", "0", "--ros2-router", "tcp/127.0.0.1:7447", "--ros2-rate", "50.0"]
    assert args.port is not None and args.port != 7447 and "the pair uses" in said[0]
    args = demo_parser().parse_args(["--ros2", "0", "--ros2-router", "tcp/127.0.0.1:7460"])
    assert demo_ros2(args, scenario, None) and args.port is None  # no conflict: the default port stays
    assert demo_ros2(demo_parser().parse_args([]), scenario, None) == []
    for argv, needle in [(["--ros2", "0", "--port", "7447"], "--port 7447: the pair would listen on"),
                         (["--ros2", "0", "--ros2-rate", "1e5"], "at most the tick rate (1000 Hz)"),
                         (["--ros2", "0", "--hosts", "two"], "--ros2 needs --hosts one")]:  # fmt: skip
        with pytest.raises(UsageError) as err:
            demo_ros2(demo_parser().parse_args(argv), scenario, None)
        assert needle in str(err.value)
