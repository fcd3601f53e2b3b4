"""``teleop-operator``: drive the local station from outside (``teleop-local --operator zenoh``).

Publishes set-points (:mod:`teleop.shared.core.operator_input`) on ``teleop/<session>/operator/setpoint``
at ``--rate`` and shows ``.../operator/feedback``; the sources and keys: ``--help``. Networking as
``teleop-status`` (:func:`teleop.tools.status.watcher_config`); ``--tls-dir``: the pair's
``teleop-SESSION-operator`` certificate. Every set-point is sealed with the operator key
(``--key-file``, ``teleop-keys --derive operator``); feedback that fails the status key derived
from it is dropped and counted. Exit status: 0 done, 2 bad usage, a bad file or device.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import select
import struct
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from teleop.shared.core.operator_input import encode_setpoint, inverse_kinematics
from teleop.shared.model.arm import Vec2, forward_kinematics
from teleop.shared.model.chain import ChainModel
from teleop.shared.protocol.wire import Authenticator, insecure, seal, unseal
from teleop.shared.runtime.cli import EXIT_OK, UsageError, command_parser, float_flag, run_command, wants_debug
from teleop.shared.runtime.transport.interface import operator_key
from teleop.shared.runtime.transport.zenoh_transport import Transport
from teleop.tools.pair import Display
from teleop.tools.status import add_watcher_args, watcher_config, watching

PROG = "teleop-operator"

# -- Keyboard: keys to set-points (pure) --

KEYS = {b"\x1b[A": "up", b"\x1b[B": "down", b"\x1b[C": "right", b"\x1b[D": "left",
        b"\x1bOA": "up", b"\x1bOB": "down", b"\x1bOC": "right", b"\x1bOD": "left",
        b"q": "quit", b"Q": "quit", b"\x03": "quit", b" ": "pause", b"r": "reset",
        b"+": "faster", b"=": "faster", b"-": "slower"}  # fmt: skip
MOVES = {"up": (0.0, 1.0), "down": (0.0, -1.0), "right": (1.0, 0.0), "left": (-1.0, 0.0)}


def decode_keys(buf: bytes) -> tuple[list[str], bytes]:
    """The keys in ``buf`` (terminal bytes, unknown ones skipped) and an incomplete escape sequence left."""
    keys: list[str] = []
    i = 0
    while i < len(buf):
        if buf[i : i + 1] == b"\x1b":
            seq = buf[i : i + 3]
            if len(seq) < 3:
                if seq in (b"\x1b", b"\x1b[", b"\x1bO"):
                    return keys, buf[i:]  # wait for the rest
                i += 1
                continue
            if seq in KEYS:
                keys.append(KEYS[seq])
            i += 3
            continue
        key = KEYS.get(buf[i : i + 1])
        if key is not None:
            keys.append(key)
        i += 1
    return keys, b""


def clamp_to_reach(arm: ChainModel, x: Vec2, margin: float = 0.02) -> Vec2:
    """``x`` moved radially into the arm's workspace annulus [|l1 - l2| + margin, l1 + l2 - margin] (m)."""
    r = math.hypot(x[0], x[1])
    l1, l2 = arm.length[0], arm.length[1]
    lo, hi = abs(l1 - l2) + margin, l1 + l2 - margin
    if r < 1e-9:
        return (lo, 0.0)
    k = min(max(r, lo), hi) / r
    return (x[0] * k, x[1] * k)


@dataclass(frozen=True)
class KeyboardState:
    """The keyboard operator: target (m), step (m), paused, quit; changed only by :func:`apply_key`."""

    target: Vec2
    start: Vec2
    step: float = 0.02
    paused: bool = False
    quit: bool = False


def apply_key(state: KeyboardState, key: str, arm: ChainModel) -> KeyboardState:
    """One key press: arrows move the target by ``step`` (kept within reach), ``faster`` /
    ``slower`` double / halve the step (1 mm to 0.2 m), ``reset`` returns to the start,
    ``pause`` toggles publishing, ``quit`` ends."""
    if key in MOVES:
        dx, dy = MOVES[key]
        moved = (state.target[0] + dx * state.step, state.target[1] + dy * state.step)
        return replace(state, target=clamp_to_reach(arm, moved))
    if key == "faster":
        return replace(state, step=min(0.2, state.step * 2.0))
    if key == "slower":
        return replace(state, step=max(0.001, state.step / 2.0))
    if key == "reset":
        return replace(state, target=state.start)
    if key == "pause":
        return replace(state, paused=not state.paused)
    if key == "quit":
        return replace(state, quit=True)
    return state


def feedback_line(target: Vec2 | None, fb: dict[str, Any] | None, *, note: str = "") -> str:
    """``target x 0.550 y 0.900 m | felt torque 12.3 -4.5 N m | coupled, input live``."""
    parts = ["target -" if target is None else f"target x {target[0]:.3f} y {target[1]:.3f} m"]
    if fb is None:
        parts.append("no feedback yet (is teleop-local --operator zenoh running?)")
    else:
        tau = fb.get("tau")
        parts.append("felt torque -" if tau is None else f"felt torque {tau[0]:7.2f} {tau[1]:7.2f} N m")
        parts.append(f"{fb.get('mode', '?')}, input {fb.get('operator') or '?'}")
    if note:
        parts.append(note)
    return " | ".join(parts)


# -- Replay files (pure parsing) --


@dataclass(frozen=True)
class TrackPoint:
    t: float
    q: Vec2 | None
    x: Vec2 | None


def load_track(path: str | os.PathLike[str]) -> list[TrackPoint]:
    """A set-point track: CSV with a header ``t,q1,q2`` (rad) or ``t,x,y`` (m), or JSON lines
    ``{"t": 0.5, "q": [..]}`` / ``"x"``; ``t`` in s from the start. :class:`UsageError` names the line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise UsageError(f"--replay {path}: {exc.strerror or exc}") from exc
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise UsageError(f"--replay {path}: empty track")
    points: list[TrackPoint] = []
    if lines[0].lstrip().startswith("{"):
        for n, line in enumerate(lines, 1):
            try:
                doc = json.loads(line)
                t = float(doc["t"])
                q = tuple(float(v) for v in doc["q"]) if "q" in doc else None
                x = tuple(float(v) for v in doc["x"]) if "x" in doc else None
            except (ValueError, KeyError, TypeError) as exc:
                raise UsageError(f'--replay {path} line {n}: {exc} (expected {{"t": s, "q": [a, b]}} or "x")') from None
            points.append(_point(path, n, t, q, x))
    else:
        reader = csv.reader(lines)
        header = [h.strip() for h in next(reader)]
        if header not in (["t", "q1", "q2"], ["t", "x", "y"]):
            raise UsageError(f"--replay {path}: header must be t,q1,q2 or t,x,y, got {','.join(header)}")
        for n, row in enumerate(reader, 2):
            try:
                t, a, b = (float(v) for v in row)
            except ValueError:
                raise UsageError(f"--replay {path} line {n}: expected 3 numbers, got {','.join(row)}") from None
            pair = (a, b)
            points.append(_point(path, n, t, pair if header[1] == "q1" else None, pair if header[1] == "x" else None))
    for i in range(1, len(points)):
        if points[i].t <= points[i - 1].t:
            raise UsageError(
                f"--replay {path}: times must increase (row {i + 1}: {points[i].t:g} after {points[i - 1].t:g})"
            )
    return points


def _point(path: Any, n: int, t: float, q: Any, x: Any) -> TrackPoint:
    pair = q if q is not None else x
    if (q is None) == (x is None) or pair is None or len(pair) != 2:
        raise UsageError(f"--replay {path} line {n}: give exactly one of q (2 numbers) or x (2 numbers)")
    if not all(math.isfinite(v) for v in (t, *pair)) or t < 0:
        raise UsageError(f"--replay {path} line {n}: t must be >= 0 and every value finite")
    return TrackPoint(t, tuple(q) if q is not None else None, tuple(x) if x is not None else None)


def track_at(points: Sequence[TrackPoint], t: float) -> TrackPoint | None:
    """The last point at or before ``t`` (s from the start), None before the first."""
    current = None
    for p in points:
        if p.t > t:
            break
        current = p
    return current


# -- evdev (Linux input events), no dependency --

EV_ABS = 0x03
ABS_X, ABS_Y = 0x00, 0x01
EVENT = struct.Struct("llHHi")  # struct input_event on 64-bit Linux: timeval, type, code, value
ABSINFO = struct.Struct("iiiiii")  # value, minimum, maximum, fuzz, flat, resolution


def axis_ranges(fd: int, fallback: tuple[int, int]) -> dict[int, tuple[int, int]]:
    """(min, max) of ABS_X and ABS_Y from the device, else ``fallback`` (a pipe, a file)."""
    import fcntl

    out = {}
    for axis in (ABS_X, ABS_Y):
        request = (2 << 30) | (ABSINFO.size << 16) | (ord("E") << 8) | (0x40 + axis)  # EVIOCGABS(axis): _IOR('E', ...)
        try:
            buf = fcntl.ioctl(fd, request, bytes(ABSINFO.size))
            _, lo, hi, *_ = ABSINFO.unpack(buf)
            out[axis] = (lo, hi) if hi > lo else fallback
        except OSError:
            out[axis] = fallback
    return out


def normalise(value: int, rng: tuple[int, int], deadzone: float) -> float:
    """An axis reading to [-1, 1] (centre 0), with a dead zone (fraction of full scale) rescaled away."""
    lo, hi = rng
    v = (2.0 * (value - lo) / (hi - lo)) - 1.0
    v = max(-1.0, min(1.0, v))
    if abs(v) <= deadzone:
        return 0.0
    return math.copysign((abs(v) - deadzone) / (1.0 - deadzone), v)


def stick_velocity(axes: dict[int, int], ranges: dict[int, tuple[int, int]], speed: float, deadzone: float) -> Vec2:
    """Target velocity (m/s) from the stick: right = +x, up (negative ABS_Y) = +y."""
    vx = normalise(axes.get(ABS_X, (ranges[ABS_X][0] + ranges[ABS_X][1]) // 2), ranges[ABS_X], deadzone)
    vy = -normalise(axes.get(ABS_Y, (ranges[ABS_Y][0] + ranges[ABS_Y][1]) // 2), ranges[ABS_Y], deadzone)
    return (speed * vx, speed * vy)


def read_events(fd: int, pending: bytes) -> tuple[list[tuple[int, int, int]], bytes]:
    """Whatever input events can be read now: ``(type, code, value)`` list and the partial rest."""
    try:
        chunk = os.read(fd, EVENT.size * 64)
    except BlockingIOError:
        return [], pending
    data = pending + chunk
    n = len(data) // EVENT.size
    events = [EVENT.unpack_from(data, i * EVENT.size)[2:] for i in range(n)]
    return events, data[n * EVENT.size :]


# -- The session: publisher, feedback, pacing --


class OperatorLink:
    """The Zenoh side: the set-point publisher and the feedback subscriber (one thread uses it);
    ``auth``: the operator key's (set-points are sealed with it; feedback is checked with the status
    key derived from it, what fails is dropped and counted in ``feedback_rejected``)."""

    def __init__(self, transport: Transport, session: str, frame: str, auth: Authenticator) -> None:
        self.frame = frame
        self.auth = auth
        self.status_auth = auth.derived("status")
        self.setpoint_key = operator_key(session, "setpoint")
        self.feedback_key = operator_key(session, "feedback")
        self.pub = transport.publisher(self.setpoint_key, priority="interactive_high")
        self.feedback_inbox = transport.subscribe(self.feedback_key, capacity=64)
        self.feedback: dict[str, Any] | None = None
        self.feedback_rejected = 0
        self.seq = 0  # set-points sent

    def poll_feedback(self) -> dict[str, Any] | None:
        for data in self.feedback_inbox.drain():
            payload = unseal(data, self.status_auth, self.feedback_key)
            if payload is None:
                self.feedback_rejected += 1
                continue
            try:
                self.feedback = json.loads(payload)
            except ValueError:
                self.feedback_rejected += 1
        return self.feedback

    def send(self, *, q: Vec2 | None = None, x: Vec2 | None = None) -> None:
        """One set-point now (``t``: this host's wall clock, s; the station takes it within its clock window)."""
        self.seq += 1
        payload = encode_setpoint(time.time(), q=q, x=x, frame=self.frame if x is not None else None, seq=self.seq)
        self.pub.put(seal(payload, self.auth, self.setpoint_key))


def paced(rate: float, stop: threading.Event) -> Iterator[float]:
    """Yield the time (monotonic s) at each tick of ``rate`` Hz until ``stop`` is set."""
    period = 1.0 / rate
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        yield time.monotonic()
        k += 1
        delay = t0 + k * period - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        elif delay < -1.0:  # far behind (a stall): re-anchor
            t0, k = time.monotonic(), 0


def start_target(
    link: OperatorLink, arm: ChainModel, fallback_q: tuple[float, ...], wait_s: float, stop: threading.Event
) -> Vec2:
    """Where the master is (first feedback), else the scenario's start pose, as an end-effector target (m)."""
    end = time.monotonic() + wait_s
    while time.monotonic() < end and not stop.is_set():
        fb = link.poll_feedback()
        if fb and fb.get("q"):
            q = fb["q"]
            return forward_kinematics(arm, (q[0], q[1]))[1]
        stop.wait(0.05)
    return forward_kinematics(arm, fallback_q)[1]


def run_keyboard(
    link: OperatorLink, arm: ChainModel, q0: tuple[float, ...], rate: float, step: float, stop: threading.Event
) -> int:
    import termios
    import tty as tty_mod

    fd = sys.stdin.fileno()
    if not os.isatty(fd):
        raise UsageError("--keyboard needs a terminal on stdin (use --replay FILE for scripts)")
    display = Display(sys.stdout.isatty())
    saved = termios.tcgetattr(fd)
    try:
        tty_mod.setcbreak(fd)
        display.show("waiting for the station's feedback ... (arrows move, q quits)", force=True)
        target = start_target(link, arm, q0, 1.5, stop)
        state = KeyboardState(target=target, start=target, step=step)
        pending = b""
        for _ in paced(rate, stop):
            while select.select([fd], [], [], 0)[0]:
                keys, pending = decode_keys(pending + os.read(fd, 64))
                for key in keys:
                    state = apply_key(state, key, arm)
            if state.quit:
                break
            if not state.paused:
                link.send(x=state.target)
            note = "PAUSED (space resumes)" if state.paused else f"step {state.step * 1000:.0f} mm"
            display.show(feedback_line(state.target, link.poll_feedback(), note=note))
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        display.close()
    return EXIT_OK


def run_replay(link: OperatorLink, points: list[TrackPoint], rate: float, loop: bool, stop: threading.Event) -> int:
    display = Display(sys.stdout.isatty())
    t0 = time.monotonic()
    end = points[-1].t
    try:
        for now in paced(rate, stop):
            t = now - t0
            if t > end + 1.0 / rate:
                if not loop:
                    break
                t0, t = now, 0.0
            p = track_at(points, t)
            if p is None:
                continue
            link.send(q=p.q, x=p.x)
            display.show(feedback_line(p.x, link.poll_feedback(), note=f"replay {t:6.2f}/{end:g} s"))
    finally:
        display.close()
    print(f"{PROG}: replay done, {link.seq} set-points sent", flush=True)
    return EXIT_OK


def run_device(link: OperatorLink, path: str, arm: ChainModel, q0: tuple[float, ...], rate: float, speed: float, deadzone: float,
               fallback: tuple[int, int], stop: threading.Event) -> int:  # fmt: skip
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise UsageError(f"--device {path}: {exc.strerror or exc} (an evdev node such as /dev/input/event5; "
                         "readable by this user?)") from exc  # fmt: skip
    display = Display(sys.stdout.isatty())
    try:
        ranges = axis_ranges(fd, fallback)
        target = start_target(link, arm, q0, 1.5, stop)
        axes: dict[int, int] = {}
        pending = b""
        last = time.monotonic()
        for now in paced(rate, stop):
            events, pending = read_events(fd, pending)
            for etype, code, value in events:
                if etype == EV_ABS and code in (ABS_X, ABS_Y):
                    axes[code] = value
            v = stick_velocity(axes, ranges, speed, deadzone)
            dt, last = now - last, now
            target = clamp_to_reach(arm, (target[0] + v[0] * dt, target[1] + v[1] * dt))
            link.send(x=target)
            display.show(feedback_line(target, link.poll_feedback(), note=f"stick {v[0]:+.2f} {v[1]:+.2f} m/s"))
    finally:
        os.close(fd)
        display.close()
    return EXIT_OK


# -- Command line --


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        PROG,
        "Drive the local station from outside (teleop-local --operator zenoh): publishes set-points on "
        "teleop/SESSION/operator/setpoint at --rate and shows the feedback (the torque the operator's hand "
        "would feel, the coupling mode). One source: --keyboard (arrows move the end-effector target, +/- the "
        "step, r back to the start, space pauses, q quits), --replay FILE (CSV t,q1,q2 or t,x,y, or JSON "
        "lines), or --device PATH (an evdev joystick's left stick sets the target's velocity).",
        [
            "teleop-operator --keyboard --session lab1",
            "teleop-operator --replay track.csv --loop --connect tcp/10.0.0.2:7447",
        ],
        epilog="Exit status: 0 done (q, end of the track, Ctrl-C), 2 bad usage, a bad file or device.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--keyboard", action="store_true", help="arrow keys move the end-effector target")
    src.add_argument(
        "--replay", metavar="FILE", help="publish a recorded set-point track (CSV or JSON lines; default: none)"
    )
    src.add_argument("--device", metavar="PATH", help="an evdev joystick, e.g. /dev/input/event5 (default: none)")
    p.add_argument("--scenario", default="paper-law2", help="for the arms' lengths and start pose (default paper-law2)")
    p.add_argument(
        "--frame", default="remote", help="end-effector targets in the remote (default) or local arm's base frame"
    )
    p.add_argument("--rate", default="50", metavar="HZ", help="set-points per second (default 50)")
    p.add_argument("--step", default="0.02", metavar="M", help="keyboard: metres per arrow press (default 0.02)")
    p.add_argument(
        "--speed", default="0.3", metavar="M/S", help="device: target speed at full deflection (default 0.3)"
    )
    p.add_argument(
        "--deadzone", default="0.1", metavar="F", help="device: dead zone, fraction of full scale (default 0.1)"
    )
    p.add_argument(
        "--axis-range",
        default="-32768:32767",
        metavar="MIN:MAX",
        help="device: axis range when the device does not say (default -32768:32767)",
    )
    p.add_argument("--loop", action="store_true", help="replay: start over at the end")
    p.add_argument("--key-file", metavar="FILE", help="the pair's operator key (mode 0600; teleop-keys FILE "
                   "--derive operator --from PAIRKEY): every set-point carries its MAC (default: none)")  # fmt: skip
    p.add_argument("--insecure", action="store_true", help="sign with the public key instead (a station in --insecure "
                   "mode behind mutual TLS takes only these)")  # fmt: skip
    add_watcher_args(p, "mutual TLS as teleop-SESSION-operator")
    return p


def operator_auth(args: argparse.Namespace, session: str) -> Authenticator:
    """The operator key's authenticator from ``--key-file`` / ``--insecure`` (one of them, :class:`UsageError`)."""
    from teleop.shared.runtime.keys import read_key_file

    if args.key_file is not None and args.insecure:
        raise UsageError("--key-file and --insecure exclude each other")
    if args.key_file is not None:
        return Authenticator(read_key_file(args.key_file), session)
    if args.insecure:
        print(f"{PROG}: WARNING: --insecure: set-points signed with the public key", file=sys.stderr, flush=True)
        return insecure(session).derived("operator")
    raise UsageError("no operator key: pass --key-file FILE (teleop-keys FILE --derive operator --from PAIRKEY), "
                     "or --insecure for a station run with --insecure behind mutual TLS")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from teleop.shared.core.scenario import load_scenario
    from teleop.shared.runtime.security import tls_files_from_args

    if not (args.keyboard or args.replay or args.device):
        raise UsageError("give one of --keyboard, --replay FILE or --device PATH")
    if args.frame not in ("remote", "local"):
        raise UsageError(f"--frame must be remote or local, got {args.frame!r}")
    rate = float_flag(args.rate, "--rate", low=0.0, low_open=True, high=1000.0)
    step = float_flag(args.step, "--step", low=0.0, low_open=True, high=0.5)
    speed = float_flag(args.speed, "--speed", low=0.0, low_open=True, high=10.0)
    deadzone = float_flag(args.deadzone, "--deadzone", low=0.0, high=0.9)
    try:
        lo_s, hi_s = args.axis_range.split(":")
        fallback = (int(lo_s), int(hi_s))
        if fallback[1] <= fallback[0]:
            raise ValueError
    except ValueError:
        raise UsageError(f"--axis-range must be MIN:MAX integers with MIN < MAX, got {args.axis_range!r}") from None
    points = load_track(args.replay) if args.replay else []
    scenario = load_scenario(args.scenario)
    side = scenario.remote if args.frame == "remote" else scenario.local
    bad = next((p for p in points if p.x is not None and inverse_kinematics(side.arm, p.x, side.q0) is None), None)
    if bad is not None:
        raise UsageError(
            f"--replay {args.replay}: target {list(bad.x or ())} at t = {bad.t:g} s is out of the arm's reach"
        )
    cfg = watcher_config(args)  # with --tls-dir: the pair's operator certificate
    cfg = replace(cfg, **tls_files_from_args(args, "operator", cfg.session))
    auth = operator_auth(args, cfg.session)
    with watching(cfg) as (transport, stop):
        link = OperatorLink(transport, cfg.session, args.frame, auth)
        print(f"{PROG}: publishing on {operator_key(cfg.session, 'setpoint')} at {rate:g} Hz", flush=True)
        if args.keyboard:
            return run_keyboard(link, side.arm, side.q0, rate, step, stop)
        if args.replay:
            return run_replay(link, points, rate, args.loop, stop)
        return run_device(link, args.device, side.arm, side.q0, rate, speed, deadzone, fallback, stop)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: run(args), debug=wants_debug(argv))


if __name__ == "__main__":
    raise SystemExit(main())
