"""An operator from outside: set-points checked, inverse kinematics, staleness, the daemon driven into the wall."""

from __future__ import annotations

import io
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from reference_chain import end_effector
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import RemoteStation
from teleop.shared.config import ConfigError, load
from teleop.shared.core.operator_input import (
    ExternalOperator,
    OperatorInputParams,
    SetpointError,
    SetpointGate,
    encode_setpoint,
    inverse_kinematics,
    parse_setpoint,
)
from teleop.shared.core.scenario import load_scenario
from teleop.shared.core.trace import load_trace
from teleop.shared.model.arm import REMOTE_ARM, forward_kinematics
from teleop.shared.model.chain import JointVec
from teleop.shared.protocol.wire import Authenticator, seal
from teleop.shared.runtime.status import Console
from teleop.shared.runtime.transport.interface import operator_key

WALL_SCENARIO = """
[scenario]
name = "operator-wall"
description = "Law 2, 10 ms each way, no scripted operator: an external one drives the master (tests)"
law = "law2"
duration = 60.0
dt = 0.001
seed = 3

[local]
q0 = [1.1, 0.9]
torque_limit = [200.0, 200.0]

[remote]
q0 = [1.1, 0.9]
torque_limit = [200.0, 200.0]
physics = "pymunk"

[gains.law2]
lam = 3.0
k_t = 15.0
k_s = 45.0
k_d = 5.0
beta = 0.5
gamma = 0.6
theta_threshold = 0.1

[disturbance]
w = { offset = 0.0, terms = [] }
w0 = { offset = 0.0, terms = [] }
sides = ["local", "remote"]

[operator]
stiffness = 50.0
damping = 2.0
torque_limit = [100.0, 100.0]

[wall]
x = 0.25

[channel.local_to_remote]
delay = { kind = "constant", seconds = 0.01 }

[channel.remote_to_local]
delay = { kind = "constant", seconds = 0.01 }
"""


OP_AUTH = Authenticator(bytes(range(32)), "op").derived("operator")
SETPOINT_KEY = operator_key("op", "setpoint")


def sealed(payload: bytes, auth: Authenticator = OP_AUTH) -> bytes:
    """A set-point payload as teleop-operator sends it: sealed with the operator key for its key."""
    return seal(payload, auth, SETPOINT_KEY)


def gated(params: OperatorInputParams, arms: Any, q0: JointVec | None = None) -> ExternalOperator:
    """An operator with its receiving-side gate (under :data:`OP_AUTH`)."""
    return ExternalOperator(params, SetpointGate(params, arms, auth=OP_AUTH, key_expr=SETPOINT_KEY, q0=q0))


def feed(op: ExternalOperator, items: list[tuple[float, bytes]], wall: float) -> int:
    """What the daemon's receiver and tick do: each payload through the gate (at wall clock ``wall``), then the ready ones."""
    assert op.gate is not None
    return op.receive([(t, q) for t, data in items if (q := op.gate.offer(data, t, wall)) is not None])


def test_setpoints_are_checked_and_refused_with_a_reason() -> None:
    sp = parse_setpoint(encode_setpoint(12.5, q=(0.1, 1.0), seq=3))
    assert sp.t == 12.5 and sp.q == (0.1, 1.0) and sp.x is None and sp.seq == 3
    sp = parse_setpoint(b'{"t": 1, "x": [0.4, 0.6], "frame": "local"}')
    assert sp.x == (0.4, 0.6) and sp.frame == "local"
    for payload, reason in ((b"x" * 2000, "size"), (b"\xff", "json"), (b"[1, 2]", "object"), (b'{"t": 1, "q": [0, 0], "z": 1}', "field"),
                            (b'{"q": [0, 0]}', "t"), (b'{"t": NaN, "q": [0, 0]}', "t"), (b'{"t": 1}', "target"),
                            (b'{"t": 1, "q": [0, 0], "x": [0, 0]}', "target"), (b'{"t": 1, "q": []}', "q"),
                            (b'{"t": 1, "q": [0, "a"]}', "q"), (b'{"t": 1, "q": [0, 9]}', "q"), (b'{"t": 1, "x": [0, Infinity]}', "x"),
                            (b'{"t": 1, "x": [0, 0], "frame": "moon"}', "frame"), (b'{"t": true, "q": [0, 0]}', "t"),
                            (b'{"t": 1' + b"0" * 400 + b', "q": [0, 0]}', "t"), (b'{"t": 1, "q": [1' + b"0" * 400 + b', 0]}', "q")):  # fmt: skip
        with pytest.raises(SetpointError) as info:
            parse_setpoint(payload)
        assert info.value.reason == reason, (payload, info.value)


def test_inverse_kinematics_reaches_the_target_on_the_nearer_elbow() -> None:
    for q in ((1.0, 1.2), (0.3, -0.8), (-2.0, 2.5)):
        _, tip = forward_kinematics(REMOTE_ARM, q)
        back = inverse_kinematics(REMOTE_ARM, tip, near=q)
        assert back is not None and np.allclose(back, q, atol=1e-9)
        _, again = forward_kinematics(REMOTE_ARM, back)
        assert np.allclose(again, tip, atol=1e-12)
    assert inverse_kinematics(REMOTE_ARM, (1.5, 0.0), near=(0.0, 0.0)) is None  # beyond 0.8 + 0.6 m
    assert inverse_kinematics(REMOTE_ARM, (0.1, 0.0), near=(0.0, 0.0)) is None  # inside 0.8 - 0.6 m


@pytest.mark.parametrize("name", ["paper-3dof-law2", "chain-6dof-law2"])
def test_inverse_kinematics_of_a_redundant_chain_continues_the_pose(name: str) -> None:
    """n != 2: the damped least-squares walk reaches the target from the current pose, a small
    target step moves the joints a little (no jump to another branch), and out of reach is None."""
    side = load_scenario(name).remote
    arm, q0 = side.arm, np.asarray(side.q0)
    rng = np.random.default_rng(7)
    for _ in range(20):
        x = end_effector(arm, q0 + rng.normal(0.0, 0.3, arm.n))
        q = inverse_kinematics(arm, (x[0], x[1]), near=tuple(q0))
        assert q is not None and np.linalg.norm(end_effector(arm, np.asarray(q)) - x) <= 1e-6
    tip = end_effector(arm, q0)
    step = inverse_kinematics(arm, (tip[0] + 0.005, tip[1]), near=tuple(q0))  # a keyboard step, 5 mm
    assert step is not None and np.abs(np.asarray(step) - q0).max() < 0.05
    assert inverse_kinematics(arm, (arm.reach + 0.01, 0.0), near=tuple(q0)) is None
    # targets across the whole workspace from far-off poses, the straight arm included: reached,
    # and never a set-point wound by turns (each joint within 2 pi, the q check's own bound)
    for _ in range(40):
        near = rng.uniform(-2.0, 2.0, arm.n)
        x = end_effector(arm, rng.uniform(-3.0, 3.0, arm.n))
        q = inverse_kinematics(arm, (x[0], x[1]), near=tuple(near))
        assert q is not None and np.linalg.norm(end_effector(arm, np.asarray(q)) - x) <= 1e-6
        assert np.abs(q).max() <= 2.0 * np.pi
    straight = inverse_kinematics(arm, (0.5 * arm.reach, 0.0), near=(0.0,) * arm.n)  # singular at the start
    assert straight is not None and abs(end_effector(arm, np.asarray(straight))[0] - 0.5 * arm.reach) <= 1e-6


def test_staleness_holds_the_last_setpoint_then_releases() -> None:
    op = gated(OperatorInputParams("zenoh", stale_after=0.2, release_after=1.0), {"remote": REMOTE_ARM}, (1.1, 0.9))
    assert op.target(0.0) is None and op.state == "missing"
    assert feed(op, [(1.0, sealed(encode_setpoint(100.0, q=(0.5, 1.0)))), (1.0, sealed(b"junk")),
                     (1.0, sealed(encode_setpoint(99.0, q=(3.0, 3.0))))], 100.0) == 1  # fmt: skip
    stats = op.stats()
    assert stats["rejected_by_reason"] == {"json": 1} and stats["out_of_order"] == 1
    assert op.target(1.1) == (0.5, 1.0) and op.state == "live"
    assert op.target(1.25) == (0.5, 1.0) and op.state == "holding"
    assert op.target(2.05) is None and op.state == "released"
    feed(op, [(2.1, sealed(encode_setpoint(101.0, x=(1.2, 0.3))))], 101.0)
    assert op.state == "released" and op.target(2.1) is not None and op.state == "live"
    assert op.transitions == {"missing": 0, "live": 2, "holding": 1, "released": 1}
    with pytest.raises(ConfigError, match="release_after: must be > stale_after"):
        load(OperatorInputParams, {"stale_after": 1.0, "release_after": 0.5}, "station.operator")


def test_a_joint_setpoint_of_the_wrong_length_for_the_arm_is_refused() -> None:
    """The payload may carry any number of joints; the operator takes only the local arm's n."""
    from teleop.shared.model.chain import ChainModel

    arm3 = ChainModel.uniform_links(length=(0.3, 0.2, 0.1), mass=(0.3, 0.2, 0.1), inertia=(0.01, 0.01, 0.01))
    op = gated(OperatorInputParams("zenoh"), {"local": arm3, "remote": arm3}, (0.0, 0.0, 0.0))
    assert feed(op, [(1.0, sealed(encode_setpoint(1.0, q=(0.5, 1.0))))], 1.0) == 0
    assert op.stats()["rejected_by_reason"] == {"q": 1}
    assert feed(op, [(1.0, sealed(encode_setpoint(2.0, q=(0.5, 1.0, -0.2))))], 2.0) == 1
    assert op.target(1.0) == (0.5, 1.0, -0.2)
    assert feed(op, [(1.1, sealed(encode_setpoint(3.0, x=(0.3, 0.1))))], 3.0) == 1  # the walk from the last set-point
    q = op.target(1.1)
    assert q is not None and np.allclose(end_effector(arm3, np.asarray(q)), (0.3, 0.1), atol=1e-6)
    assert feed(op, [(1.2, sealed(encode_setpoint(4.0, x=(0.7, 0.0))))], 4.0) == 0  # beyond 0.6 m
    assert op.stats()["rejected_by_reason"] == {"q": 1, "unreachable": 1}
    with pytest.raises(ConfigError, match="must be one of scripted, zenoh"):
        load(OperatorInputParams, {"source": "mouse"}, "station.operator")


def test_the_station_takes_setpoints_as_an_input_of_its_step(tmp_path: Path) -> None:
    """Sans-I/O: the set-point arrives as ``operator_inbox`` of ``step``; the spring pulls the
    master toward it; 1 s without input the spring lets go (tau_h = 0, no set-point)."""
    sc_path = tmp_path / "wall.toml"
    sc_path.write_text(WALL_SCENARIO)
    sc = load_scenario(str(sc_path))
    station = LocalStation.from_scenario(sc, epoch=5)
    station.use_external_operator(ExternalOperator(OperatorInputParams("zenoh")))
    target_q = (0.5, 1.3)
    rows = []
    for k in range(1500):
        t = k * sc.dt
        inbox = [(t, target_q)] if k < 300 else []  # ready set-points (the receiving side's gate checked them)
        rows.append(station.step(t, [], operator_inbox=inbox).row)
    names = [n for n, w in station.schema for _ in range(w)]
    at = {name: names.index(name) for name in names}
    live, holding, released = rows[100], rows[400], rows[1400]
    assert (live[at["setpoint"]], live[at["setpoint"] + 1]) == target_q and live[at["tau_h"]] != 0.0
    assert (holding[at["setpoint"]], holding[at["setpoint"] + 1]) == target_q  # held after 0.2 s of silence
    assert math.isnan(released[at["setpoint"]]) and released[at["tau_h"]] == 0.0 and released[at["tau_h"] + 1] == 0.0
    assert station.operator_input is not None and station.operator_input.state == "released"


def wall_pair(stations: Any, tmp_path: Path, publish: Any, *, duration: float) -> dict[str, Any]:
    """Both daemons on ``stations`` (conftest's ``memory_stations``) in the wall scenario, the local's
    operator on the hub; ``publish(publisher, start_at)`` runs in a thread as the operator."""
    sc_path = tmp_path / "wall.toml"
    sc_path.write_text(WALL_SCENARIO)
    sc = load_scenario(str(sc_path))
    out_l = io.StringIO()
    local = stations.daemon(LocalStation, scenario=sc, console=Console(out_l, io.StringIO(), tty=False),
                            duration=duration, out=str(tmp_path), chunk_s=0.25, operator=OperatorInputParams("zenoh"))  # fmt: skip
    remote = stations.daemon(RemoteStation, scenario=sc, duration=duration, out=str(tmp_path), chunk_s=0.25)
    operator = stations.spy("operator")
    pub = operator.publisher(operator_key("op", "setpoint"))
    feedback = operator.subscribe(operator_key("op", "feedback"), capacity=1000)
    thread = threading.Thread(target=publish, args=(pub, stations.start_at), daemon=True)
    thread.start()
    s_local, s_remote = stations.run(local, remote)
    thread.join(timeout=5)
    fb = feedback.drain()
    operator.close()
    return {
        "local": s_local,
        "remote": s_remote,
        "lines": out_l.getvalue(),
        "feedback": fb,
        "scenario": sc,
        "local_trace": load_trace(tmp_path / "local.npz"),
        "remote_trace": load_trace(tmp_path / "remote.npz"),
    }


@pytest.mark.serial
def test_an_external_operator_drives_the_master_into_the_wall_then_lets_go(
    tmp_path: Path, memory_stations: Any
) -> None:
    """Two whole daemons on the memory hub; a third party publishes end-effector targets beyond
    the wall (x = 0.25 m) from 0.3 s to 2.3 s, with junk and stale messages mixed in, then
    goes silent: the remote presses on the wall (pymunk contact force), the local holds the
    last set-point for 0.2 s, then releases the spring."""
    target = (0.55, 0.9)  # m, remote base frame: 0.3 m beyond the wall, within reach (|x| = 1.05 m)

    stations = memory_stations(session="op")
    auth = stations.auth.derived("operator")  # the operator key of the pair's

    def publish(pub: Any, start_at: float) -> None:
        time.sleep(max(0.0, start_at + 0.3 - time.perf_counter()))
        k = 0
        while time.perf_counter() < start_at + 2.3:
            k += 1
            now = time.time()
            pub.put(sealed(encode_setpoint(now, x=target, seq=k), auth))
            if k % 10 == 0:
                pub.put(sealed(b"{not json", auth))
                pub.put(sealed(encode_setpoint(now - 0.5, q=(3.0, 3.0)), auth))  # older than the last: out of order
                pub.put(sealed(encode_setpoint(now + 1e-6, x=(3.0, 3.0)), auth))  # out of reach: refused
            time.sleep(0.02)

    r = wall_pair(stations, tmp_path, publish, duration=3.6)
    s_local, s_remote = r["local"], r["remote"]
    assert s_local["exit_code"] == 0 and s_remote["exit_code"] == 0, (s_local["failures"], s_remote["failures"])
    op = s_local["operator"]
    assert op["source"] == "zenoh" and op["accepted"] > 50 and op["state"] == "released"
    assert op["rejected_by_reason"].get("json", 0) >= 5 and op["rejected_by_reason"].get("unreachable", 0) >= 5
    assert op["out_of_order"] >= 5 and op["transitions"]["holding"] == 1 and op["transitions"]["released"] == 1
    lt, rt = r["local_trace"], r["remote_trace"]
    t_l, t_r = lt["t_scenario"], rt["t_scenario"]
    # the master was pulled toward the target's joints
    q_target = inverse_kinematics(r["scenario"].remote.arm, target, near=(1.1, 0.9))
    sp = lt["setpoint"][(t_l > 1.0) & (t_l < 2.2)]
    assert np.allclose(sp, q_target, atol=1e-9)
    # contact at the remote: the force appears there, from pymunk's arbiters
    force = np.linalg.norm(rt["f_contact"], axis=1)
    pressing = (t_r > 1.5) & (t_r < 2.3)
    assert force[pressing].max() > 5.0 and np.mean(force[pressing] > 0.5) > 0.5, force[pressing].max()
    assert force[t_r < 0.3].max() == 0.0  # no contact before the operator came
    # fallback: the last set-point is held for stale_after (0.2 s), then the spring is released
    silent = 2.3 + 0.05
    held = (t_l > silent) & (t_l < silent + 0.1)
    assert np.allclose(lt["setpoint"][held], q_target, atol=1e-9)
    released = t_l > silent + 1.2
    assert np.all(np.isnan(lt["setpoint"][released])) and np.all(lt["tau_h"][released] == 0.0)
    lines = r["lines"]
    assert "teleop-local: operator live (was missing)" in lines and "teleop-local: operator holding (was live)" in lines
    assert "teleop-local: operator released (was holding)" in lines and "spring released" in lines
    # the operator heard back: the felt torque (tau_l), the mode, its own state
    import json

    from teleop.shared.protocol.wire import unseal

    status_auth = auth.derived("status")  # feedback is sealed under the status key
    fb = [json.loads(unseal(p, status_auth, operator_key("op", "feedback")) or b"") for p in r["feedback"]]
    assert len(fb) > 30 and any(f["operator"] == "live" and f["tau"] is not None and f["mode"] == "coupled" for f in fb)
