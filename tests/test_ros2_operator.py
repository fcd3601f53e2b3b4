"""``--operator ros2``: the master's set-points as ROS 2 messages over rmw_zenoh, mutual TLS only
(docs/ROS2.md, "An operator from ROS 2").

The messages here are encoded by rosbags' typestore and read back by the station with the same
typestore's decoder; the wire framing (the key, the 33-byte attachment) is the one tests/test_ros2.py
holds against rmw_zenoh's own sources. A real ``teleop-local --operator ros2`` then runs against a real
``teleop-router`` with mutual TLS (``teleop-certs`` certificates), driven by a plain Zenoh client.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.shared.core.operator_input import OperatorInputParams
from teleop.shared.core.ros2_operator import (
    JOINT_STATE,
    KIND_JOINTS,
    KIND_POSE,
    POSE_STAMPED,
    Ros2SetpointGate,
)
from teleop.shared.model.arm import REMOTE_ARM, forward_kinematics
from teleop.shared.ros2 import rmw

ARM = REMOTE_ARM
GID = bytes(range(16))


def joint_state(stamp: float, position: list[float], names: list[str] | None = None) -> bytes:
    """A JointState's CDR (rosbags' encoder), stamped ``stamp`` (s, ROS time)."""
    from teleop.shared.ros2 import messages as m

    ts = m.typestore()
    sec, nsec = divmod(int(round(stamp * 1e9)), 1_000_000_000)
    msg = ts.types[JOINT_STATE](header=m._header((sec, nsec)), name=names or [], position=np.asarray(position, float),
                                velocity=np.zeros(0), effort=np.zeros(0))  # fmt: skip
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def pose_stamped(stamp: float, x: float, y: float, frame_id: str = "remote") -> bytes:
    from teleop.shared.ros2 import messages as m

    ts = m.typestore()
    t = ts.types
    sec, nsec = divmod(int(round(stamp * 1e9)), 1_000_000_000)
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))  # fmt: skip
    return bytes(ts.serialize_cdr(t[POSE_STAMPED](header=m._header((sec, nsec), frame_id), pose=pose), POSE_STAMPED))


def framed(payload: bytes, seq: int = 1, kind: int = KIND_JOINTS, attachment: bytes | None = b"") -> bytes:
    att = rmw.attachment(seq, time.time_ns(), GID) if attachment == b"" else attachment
    return rmw.frame_sample(kind, payload, att)


def test_the_gate_takes_joint_states_and_pose_targets_and_refuses_the_rest() -> None:
    gate = Ros2SetpointGate(OperatorInputParams("ros2"), {"local": ARM, "remote": ARM}, q0=(0.3, 0.4))
    now = time.time()
    t_arr = 1.0
    assert gate.offer(framed(joint_state(now, [0.5, 1.1])), t_arr, now) == (0.5, 1.1)
    named = joint_state(now + 0.01, [1.2, 0.7], ["local_joint_2", "local_joint_1"])
    assert gate.offer(framed(named), t_arr, now) == (0.7, 1.2)  # by name, in any order
    target = (0.6, 0.7)
    q = gate.offer(framed(pose_stamped(now + 0.02, *target), kind=KIND_POSE), t_arr, now)
    assert q is not None
    assert np.allclose(forward_kinematics(ARM, q)[-1], target, atol=1e-6)
    good = joint_state(now + 0.03, [0.1, 0.2])
    refused = {
        "cdr": [framed(good[:-5]), framed(b"\x00\x01\x00\x00" + b"\xff" * 40), framed(b"junk"), framed(b"")],
        "attachment": [framed(good, attachment=None), framed(good, attachment=b"\x01" * 12)],
        "names": [framed(joint_state(now + 0.03, [0.1, 0.2], ["a", "b"]))],
        "q": [framed(joint_state(now + 0.03, [0.1, 0.2, 0.3])), framed(joint_state(now + 0.03, [float("nan"), 0.0])),
              framed(joint_state(now + 0.03, [7.0, 0.0]))],
        "t": [framed(joint_state(0.0, [0.1, 0.2]))],
        "t_window": [framed(joint_state(now - 5.0, [0.1, 0.2]))],
        "frame": [framed(pose_stamped(now + 0.03, 0.5, 0.5, "map"), kind=KIND_POSE)],
        "unreachable": [framed(pose_stamped(now + 0.03, 3.0, 0.0), kind=KIND_POSE)],
        "size": [framed(b"\x00\x01\x00\x00" + bytes(5000))],
    }  # fmt: skip
    for reason, payloads in refused.items():
        for payload in payloads:
            assert gate.offer(payload, t_arr, now) is None, reason
        assert gate.rejected_by_reason.get(reason) == len(payloads), (reason, gate.rejected_by_reason)
    assert gate.offer(framed(joint_state(now + 0.005, [0.1, 0.2])), t_arr, now) is None  # older than the last taken
    assert gate.out_of_order == 1 and gate.accepted == 3
    assert gate.offer(framed(good), t_arr, now) == (0.1, 0.2)  # none of the refused moved the order's reference


def _local(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "teleop.local_station", "--insecure", "--duration", "1",
                           "--connect", "tcp/127.0.0.1:9", *argv], capture_output=True, text=True, timeout=60)  # fmt: skip


def test_operator_ros2_is_refused_without_mutual_tls(tmp_path: Path) -> None:
    for argv in (["--operator", "ros2"], ["--operator", "ros2", "--ros2", "0", "--ros2-router", "tcp/127.0.0.1:7451"]):
        proc = _local(*argv)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, lines
        assert "--operator ros2 needs --ros2-tls-dir: ROS 2 messages carry no MAC" in lines[0], lines
    proc = _local("--operator", "ros2", "--ros2", "0", "--ros2-router", "tcp/127.0.0.1:7451", "--ros2-tls-dir", "x")
    assert proc.returncode == 2 and "--ros2-tls-dir needs a tls/" in proc.stderr and len(proc.stderr.splitlines()) == 1
    proc = _local("--operator", "ros2", "--ros2", "0", "--ros2-router", "tls/127.0.0.1:7451",
                  "--ros2-tls-dir", str(tmp_path))  # fmt: skip
    assert proc.returncode == 2 and "ca.pem not found (make it with: teleop-certs" in proc.stderr, proc.stderr


# -- a real teleop-local driven from a plain Zenoh client through a real mutual-TLS router ----------

SESSION = "rosop"
DOMAIN = 7


def _tls_client(certs: Path, endpoint: str, name: str) -> Any:
    """A plain Zenoh client session of ``name``'s certificate (``teleop-certs``) to ``endpoint``, mutual TLS."""
    import zenoh

    config = zenoh.Config()
    for key, value in {"mode": "client", "connect/endpoints": [endpoint], "scouting/multicast/enabled": False,
                       "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
                       "transport/link/tls/enable_mtls": True,
                       "transport/link/tls/connect_certificate": str(certs / f"{name}.pem"),
                       "transport/link/tls/connect_private_key": str(certs / f"{name}.key")}.items():  # fmt: skip
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


@pytest.fixture(scope="module")
def ros_operator_run(tmp_path_factory: pytest.TempPathFactory, free_port: Any) -> dict[str, Any]:
    """teleop-router (mutual TLS, teleop-certs' router certificate) and teleop-local --operator ros2 alone
    (no peer: it waits) for 3 s; once its subscription's token shows, a plain Zenoh client with the pair's
    operator certificate publishes JointState set-points (a slow ramp, 100 Hz, 1.2 s) with rmw_zenoh's
    attachment on the exact key, a truncated CDR payload and one without attachment every tenth."""
    from teleop.shared.ros2.messages import type_hash
    from teleop.tools.certs import main as certs_main

    tmp = tmp_path_factory.mktemp("ros2op")
    certs, out = tmp / "certs", tmp / "out"
    assert certs_main([str(certs), SESSION, "--router"]) == 0
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "teleop.tools.router", "--listen", endpoint,
                               "--tls-root-ca", str(certs / "ca.pem"), "--tls-cert", str(certs / "teleop-router.pem"),
                               "--tls-key", str(certs / "teleop-router.key"), "--tls-mtls"],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    sent: list[tuple[float, float]] = []
    try:
        assert router.stdout is not None
        for line in router.stdout:
            if line.strip() == "ready":
                break
        client = _tls_client(certs, endpoint, f"teleop-{SESSION}-operator")
        subscribed = []
        watch = client.liveliness().declare_subscriber(f"@ros2_lv/{DOMAIN}/**/MS/**",
                                                       lambda s: subscribed.append(str(s.key_expr)), history=True)  # fmt: skip
        local = subprocess.Popen(
            [sys.executable, "-m", "teleop.local_station", "--insecure", "--duration", "3", "--out", str(out),
             "--session", SESSION, "--connect", f"tcp/127.0.0.1:{free_port()}", "--operator", "ros2",
             "--ros2", str(DOMAIN), "--ros2-router", endpoint, "--ros2-tls-dir", str(certs)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while not any("joint_setpoint" in k for k in subscribed) and time.monotonic() < deadline:
            time.sleep(0.02)
        key = f"{DOMAIN}/teleop/{SESSION}/operator/joint_setpoint/sensor_msgs::msg::dds_::JointState_/{type_hash(JOINT_STATE)}"
        pub = client.declare_publisher(key)
        time.sleep(0.2)
        for k in range(120):
            q = (0.6 + 0.002 * k, 0.5 - 0.001 * k)
            att = rmw.attachment(k + 1, time.time_ns(), GID)
            pub.put(joint_state(time.time(), list(q)), attachment=att)
            sent.append(q)
            if k % 10 == 5:
                pub.put(joint_state(time.time(), [3.0, 3.0])[:-6], attachment=att)  # truncated CDR
                pub.put(joint_state(time.time(), [3.0, 3.0]))  # no attachment: rmw_zenoh would drop it too
            time.sleep(0.01)
        stdout, stderr = local.communicate(timeout=60)
        watch.undeclare()
        client.close()
    finally:
        router.terminate()
        router.wait(timeout=10)
    return {"code": local.returncode, "stdout": stdout, "stderr": stderr, "out": out, "sent": sent, "key": key,
            "subscribed": subscribed}  # fmt: skip


@pytest.mark.serial
def test_a_ros2_operator_drives_the_master_over_mutual_tls(ros_operator_run: dict[str, Any]) -> None:
    from teleop.shared.core.trace import load_trace

    r = ros_operator_run
    assert r["code"] == 0, r["stderr"][-2000:]
    assert len({k for k in r["subscribed"] if f"/MS/%/%teleop%{SESSION}/local_station/" in k}) == 2  # joint and pose
    summary = json.loads((r["out"] / "local.summary.json").read_text())
    op = summary["operator"]
    assert op["source"] == "ros2" and op["accepted"] >= 100, op
    assert op["rejected_by_reason"] == {"cdr": 12, "attachment": 12}, op  # counted and dropped, never executed
    assert op["setpoint"] == list(r["sent"][-1]) and op["transitions"]["released"] == 1, op
    assert summary["telemetry"]["ros2"]["mtls"] and r["key"] in summary["telemetry"]["ros2"]["subscribed"].values()
    trace = load_trace(r["out"] / "local.npz")
    sp, q = np.asarray(trace["setpoint"]), np.asarray(trace["q_l"])
    live = ~np.isnan(sp[:, 0])
    assert live.sum() > 500  # ms of set-points (live and held)
    sent = {tuple(v) for v in r["sent"]}
    assert all(tuple(row) in sent for row in sp[live].tolist())  # the setpoint columns are what was sent, bit for bit
    assert tuple(sp[live][-1]) == r["sent"][-1]
    last = np.flatnonzero(live)[-1]
    start, target = q[np.flatnonzero(live)[0]], np.asarray(r["sent"][-1])
    assert np.linalg.norm(q[last] - target) < 0.5 * np.linalg.norm(start - target), (start, q[last], target)
