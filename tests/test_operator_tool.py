"""``teleop-operator``: keys, tracks and stick to set-points (pure), and the command over real Zenoh
(replay, keyboard through tmux, an evdev stream through a FIFO, a uinput joystick where the kernel has it)."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from teleop.shared.core.operator_input import parse_setpoint
from teleop.shared.model.arm import REMOTE_ARM, forward_kinematics
from teleop.shared.protocol.wire import insecure, seal, unseal
from teleop.shared.runtime.cli import UsageError
from teleop.shared.runtime.transport.interface import operator_key
from teleop.shared.runtime.transport.settings import TransportConfig
from teleop.shared.runtime.transport.zenoh_transport import Transport
from teleop.tools.teleop_operator import (
    ABS_X,
    ABS_Y,
    EV_ABS,
    EVENT,
    KeyboardState,
    apply_key,
    clamp_to_reach,
    decode_keys,
    feedback_line,
    load_track,
    normalise,
    read_events,
    stick_velocity,
    track_at,
)

ROOT = Path(__file__).resolve().parents[1]
Q0 = (1.0, 1.2)  # paper-law2's remote start pose: the fallback start of the target


def test_terminal_bytes_to_keys_and_keys_to_targets() -> None:
    keys, rest = decode_keys(b"\x1b[A\x1b[C\x1bOBxq+\x1b[")
    assert keys == ["up", "right", "down", "quit", "faster"] and rest == b"\x1b["
    assert decode_keys(rest + b"D") == (["left"], b"")
    start = forward_kinematics(REMOTE_ARM, Q0)[1]
    s = KeyboardState(target=start, start=start, step=0.02)
    for key in ("right", "right", "up"):
        s = apply_key(s, key, REMOTE_ARM)
    assert s.target == pytest.approx((start[0] + 0.04, start[1] + 0.02))
    s = apply_key(apply_key(s, "faster", REMOTE_ARM), "slower", REMOTE_ARM)
    assert s.step == pytest.approx(0.02) and apply_key(s, "reset", REMOTE_ARM).target == start
    assert apply_key(s, "pause", REMOTE_ARM).paused and apply_key(s, "quit", REMOTE_ARM).quit
    far = KeyboardState(target=(1.37, 0.0), start=start, step=0.2)
    assert apply_key(far, "right", REMOTE_ARM).target == pytest.approx((1.38, 0.0))  # kept within reach - 2 cm
    assert clamp_to_reach(REMOTE_ARM, (0.0, 0.0)) == pytest.approx((0.22, 0.0))
    line = feedback_line((0.5, 0.9), {"tau": [12.34, -4.5], "mode": "coupled", "operator": "live"})
    assert line == "target x 0.500 y 0.900 m | felt torque   12.34   -4.50 N m | coupled, input live"
    assert "no feedback yet" in feedback_line(None, None)


def test_tracks_load_from_csv_or_json_lines_and_bad_ones_name_the_line(tmp_path: Path) -> None:
    csv_file = tmp_path / "t.csv"
    csv_file.write_text("t,x,y\n0,0.3,1.0\n# a comment\n0.5,0.5,0.9\n")
    pts = load_track(csv_file)
    assert [(p.t, p.x) for p in pts] == [(0.0, (0.3, 1.0)), (0.5, (0.5, 0.9))] and pts[0].q is None
    assert track_at(pts, -0.1) is None and track_at(pts, 0.49) == pts[0] and track_at(pts, 9.0) == pts[1]
    jl = tmp_path / "t.jsonl"
    jl.write_text('{"t": 0, "q": [0.1, 1.0]}\n{"t": 1.5, "q": [0.2, 1.1]}\n')
    assert [p.q for p in load_track(jl)] == [(0.1, 1.0), (0.2, 1.1)]
    for text, why in (("t,a,b\n0,1,2\n", "header must be t,q1,q2 or t,x,y"), ("t,q1,q2\n0,1\n", "line 2: expected 3 numbers"),
                      ("t,q1,q2\n1,0,0\n0.5,0,0\n", "times must increase"), ('{"t": 0}\n', "line 1: give exactly one"),
                      ("t,q1,q2\n-1,0,0\n", "t must be >= 0"), ("", "empty track")):  # fmt: skip
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        with pytest.raises(UsageError, match=why):
            load_track(bad)


def test_stick_axes_to_target_velocity_and_events_from_a_stream() -> None:
    rng = {ABS_X: (-32768, 32767), ABS_Y: (0, 255)}
    assert normalise(32767, rng[ABS_X], 0.1) == 1.0 and normalise(-32768, rng[ABS_X], 0.1) == -1.0
    assert normalise(1000, rng[ABS_X], 0.1) == 0.0  # inside the dead zone
    assert normalise(0, rng[ABS_Y], 0.0) == -1.0
    vx, vy = stick_velocity({ABS_X: 32767, ABS_Y: 0}, rng, 0.5, 0.1)
    assert vx == pytest.approx(0.5) and vy == pytest.approx(0.5)  # right and up (ABS_Y grows downward)
    assert stick_velocity({}, rng, 0.5, 0.1) == (0.0, 0.0)  # centred
    r, w = os.pipe()
    os.set_blocking(r, False)
    data = EVENT.pack(0, 0, EV_ABS, ABS_X, 123) + EVENT.pack(0, 0, EV_ABS, ABS_Y, -7)
    os.write(w, data[:30])
    events, rest = read_events(r, b"")
    assert events == [(EV_ABS, ABS_X, 123)] and len(rest) == 30 - EVENT.size
    os.write(w, data[30:])
    assert read_events(r, rest) == ([(EV_ABS, ABS_Y, -7)], b"")
    assert read_events(r, b"") == ([], b"")
    os.close(r)
    os.close(w)


class Listener:
    """A Zenoh session listening on ``port``: collects the set-points, can send feedback."""

    def __init__(self, port: int, session: str) -> None:
        self.t = Transport(TransportConfig(listen=(f"tcp/127.0.0.1:{port}",), session=session))
        self.t.open()
        self.inbox = self.t.subscribe(operator_key(session, "setpoint"), capacity=10_000)
        self.feedback = self.t.publisher(operator_key(session, "feedback"))
        self.got: list[tuple[float, Any]] = []
        self.auth = insecure(session).derived("operator")  # the tool runs with --insecure: the public operator key
        self.key = operator_key(session, "setpoint")

    def collect(self) -> list[tuple[float, Any]]:
        now = time.perf_counter()
        self.got += [(now, parse_setpoint(unseal(p, self.auth, self.key) or b"")) for p in self.inbox.drain()]
        return self.got

    def close(self) -> None:
        self.t.close()


def operator_cmd(port: int, session: str, *argv: str) -> list[str]:
    return [sys.executable, "-m", "teleop.tools.teleop_operator", "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
            "--session", session, "--insecure", *argv]  # fmt: skip


@pytest.mark.serial
@pytest.mark.multiprocess
def test_replay_publishes_the_track_then_stops(tmp_path: Path, free_port: Any) -> None:
    port, session = free_port(), "replay"
    track = tmp_path / "track.csv"
    track.write_text("t,q1,q2\n0.0,0.5,1.0\n0.6,0.7,1.1\n1.2,0.9,1.2\n")
    listener = Listener(port, session)
    try:
        proc = subprocess.run(operator_cmd(port, session, "--replay", str(track), "--rate", "50"), capture_output=True,
                              text=True, timeout=60, cwd=ROOT)  # fmt: skip
        time.sleep(0.2)
        got = [sp for _, sp in listener.collect()]
    finally:
        listener.close()
    assert proc.returncode == 0, proc.stderr
    assert "teleop-operator: replay done" in proc.stdout
    qs = [sp.q for sp in got]
    assert 40 <= len(got) <= 80, len(got)  # 1.2 s at 50 Hz (the first ones may go before the link is up)
    assert set(qs) == {(0.5, 1.0), (0.7, 1.1), (0.9, 1.2)} and qs[-1] == (0.9, 1.2)
    assert qs == sorted(qs)  # in order: each row held until the next
    assert all(b.t > a.t for a, b in zip(got, got[1:], strict=False)) and [sp.seq for sp in got] == sorted(
        sp.seq for sp in got
    )


@pytest.mark.serial
@pytest.mark.multiprocess
@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_keyboard_in_a_terminal_moves_the_target_and_shows_the_felt_torque(tmp_path: Path, free_port: Any) -> None:
    """The real command in a tmux pane: arrow keys sent with send-keys, the screen read with capture-pane."""
    port, session, name = free_port(), "keys", f"teleop-op-{os.getpid()}"
    listener = Listener(port, session)
    q_master = (1.1, 0.9)
    stop = threading.Event()

    def feedback() -> None:  # what a local station sends back: its joints and the felt torque
        while not stop.is_set():
            doc = {"t": 1.0, "mode": "coupled", "q": list(q_master), "tau": [12.5, -3.25], "operator": "live"}
            listener.feedback.put(seal(json.dumps(doc).encode(), listener.auth.derived("status"),
                                       operator_key(session, "feedback")))  # fmt: skip
            time.sleep(0.05)

    th = threading.Thread(target=feedback, daemon=True)
    th.start()
    cmd = shlex.join(operator_cmd(port, session, "--keyboard", "--rate", "20", "--step", "0.05"))
    env = f"cd {shlex.quote(str(ROOT))} && PYTHONPATH={shlex.quote(str(ROOT))} "  # a checkout's path may hold spaces
    try:
        subprocess.run(["tmux", "new-session", "-d", "-s", name, "-x", "220", "-y", "10", env + cmd], check=True)

        def screen() -> str:
            return subprocess.run(["tmux", "capture-pane", "-p", "-t", name], capture_output=True, text=True).stdout

        deadline = time.perf_counter() + 30
        while "felt torque" not in screen() and time.perf_counter() < deadline:
            time.sleep(0.2)
        start = forward_kinematics(REMOTE_ARM, q_master)[1]
        for key in ("Right", "Right", "Up"):
            subprocess.run(["tmux", "send-keys", "-t", name, key], check=True)
            time.sleep(0.15)
        time.sleep(0.5)
        shown = screen()
        subprocess.run(["tmux", "send-keys", "-t", name, "q"], check=True)
        deadline = time.perf_counter() + 10
        while (
            subprocess.run(["tmux", "has-session", "-t", name], capture_output=True).returncode == 0
            and time.perf_counter() < deadline
        ):
            time.sleep(0.2)
        got = [sp for _, sp in listener.collect()]
    finally:
        stop.set()
        subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)
        listener.close()
    assert "felt torque   12.50   -3.25 N m | coupled, input live" in shown, shown
    expected = (start[0] + 0.10, start[1] + 0.05)
    assert f"target x {expected[0]:.3f} y {expected[1]:.3f} m" in shown, shown
    xs = [sp.x for sp in got]
    assert xs[0] == pytest.approx(start) and xs[-1] == pytest.approx(expected), (xs[0], xs[-1])
    assert all(sp.frame == "remote" for sp in got)


def device_run(
    path: Path, port: int, session: str, write: Any
) -> tuple[list[Any], subprocess.CompletedProcess[str] | None]:
    listener = Listener(port, session)
    proc = subprocess.Popen(operator_cmd(port, session, "--device", str(path), "--rate", "50", "--speed", "0.4"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    try:
        write()
        time.sleep(0.3)
        proc.terminate()
        out, err = proc.communicate(timeout=20)
        got = [sp for _, sp in listener.collect()]
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    return got, subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.serial
@pytest.mark.multiprocess
def test_an_evdev_stream_pushes_the_target(tmp_path: Path, free_port: Any) -> None:
    """The --device path fed input_event structs through a FIFO (no ioctl there: --axis-range applies)."""
    fifo = tmp_path / "event0"
    os.mkfifo(fifo)
    port, session = free_port(), "stick"

    def write() -> None:
        fd = os.open(fifo, os.O_WRONLY)  # blocks until the operator opened it
        time.sleep(2.0)  # it waits 1.5 s for feedback before it starts at the scenario's pose
        os.write(fd, EVENT.pack(0, 0, EV_ABS, ABS_Y, 0) + EVENT.pack(0, 0, EV_ABS, ABS_X, 32767))  # full right
        time.sleep(0.5)
        os.write(fd, EVENT.pack(0, 0, EV_ABS, ABS_X, 0))  # centred
        time.sleep(0.5)
        os.close(fd)

    got, proc = device_run(fifo, port, session, write)
    assert proc is not None and proc.returncode == 0, proc.stderr
    start = forward_kinematics(REMOTE_ARM, Q0)[1]
    xs = [sp.x for sp in got]
    assert xs[0] == pytest.approx(start, abs=1e-9)
    moved = xs[-1][0] - start[0]
    assert 0.12 < moved < 0.3, moved  # ~0.4 m/s x 0.5 s (the event times are the publisher's ticks)
    assert xs[-1][1] == pytest.approx(start[1], abs=1e-9)  # y centred: no motion
    assert xs[-1] == xs[-5]  # stick centred again: the target stays


UI_DEV_CREATE, UI_DEV_DESTROY = 0x5501, 0x5502
UI_SET_EVBIT, UI_SET_ABSBIT, UI_SET_KEYBIT = 0x40045564, 0x40045567, 0x40045565


@pytest.mark.serial
@pytest.mark.multiprocess
@pytest.mark.skipif(not os.path.exists("/dev/uinput"), reason="no /dev/uinput (kernel without CONFIG_INPUT_UINPUT)")
def test_a_virtual_uinput_joystick_drives_the_target(free_port) -> None:  # pragma: no cover - needs uinput
    """A real evdev node: a virtual joystick made through uinput (legacy uinput_user_dev set-up)."""
    import fcntl
    import glob

    fd = os.open("/dev/uinput", os.O_WRONLY | os.O_NONBLOCK)
    try:
        fcntl.ioctl(fd, UI_SET_EVBIT, EV_ABS)
        fcntl.ioctl(fd, UI_SET_EVBIT, 0x01)
        fcntl.ioctl(fd, UI_SET_KEYBIT, 0x130)  # BTN_SOUTH: a joystick needs a button to be one
        for axis in (ABS_X, ABS_Y):
            fcntl.ioctl(fd, UI_SET_ABSBIT, axis)
        name = f"teleop-test-stick-{os.getpid()}".encode()
        absmax, absmin = [0] * 64, [0] * 64
        absmax[ABS_X] = absmax[ABS_Y] = 1023
        dev = struct.pack(
            "80sHHHHi" + "i" * 256, name, 0x03, 0x1234, 0x5678, 1, 0, *absmax, *absmin, *([0] * 64), *([0] * 64)
        )
        os.write(fd, dev)
        fcntl.ioctl(fd, UI_DEV_CREATE)
        time.sleep(0.5)
        node = None
        for sysname in glob.glob("/sys/class/input/event*/device/name"):
            if Path(sysname).read_text().strip() == name.decode():
                node = Path("/dev/input") / Path(sysname).parts[-3]
        assert node is not None and node.exists()

        def emit(code: int, value: int) -> None:
            os.write(fd, EVENT.pack(0, 0, EV_ABS, code, value) + EVENT.pack(0, 0, 0, 0, 0))  # + SYN_REPORT

        def write() -> None:
            time.sleep(2.0)
            emit(ABS_Y, 512)
            emit(ABS_X, 1023)
            time.sleep(0.5)
            emit(ABS_X, 512)
            time.sleep(0.5)

        got, proc = device_run(node, free_port(), "uinput", write)
        assert proc is not None and proc.returncode == 0, proc.stderr
        start = forward_kinematics(REMOTE_ARM, Q0)[1]
        assert 0.12 < got[-1].x[0] - start[0] < 0.3
    finally:
        fcntl.ioctl(fd, UI_DEV_DESTROY)
        os.close(fd)
