"""An operator from outside the process: set-points on ``teleop/<session>/operator/setpoint``.

Sans-I/O, like the stations. The daemon's operator receiver thread stamps arrivals and hands each
payload to :meth:`SetpointGate.offer`: its MAC (the operator key, :func:`~teleop.shared.protocol.wire.seal`),
its JSON (:func:`parse_setpoint`), its ``t`` within ``clock_window`` of the station's wall clock,
its order, the rate bound, its joints (inverse kinematics for an end-effector target) are checked
there, off the tick; the tick thread hands the ready joint set-points to
:meth:`ExternalOperator.receive` through the local station's ``step``, and the station's operator
spring pulls toward :meth:`ExternalOperator.target`. The payload and the staleness states: README
"An operator from outside"; a payload refused is counted by one of :data:`REJECT_REASONS` and dropped.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from teleop.shared.config import ConfigError, check, field_spec
from teleop.shared.model.arm import Vec2
from teleop.shared.model.chain import ChainModel, JointVec
from teleop.shared.protocol.handshake import TokenBucket
from teleop.shared.protocol.wire import Authenticator, unseal

MAX_SETPOINT_BYTES = 1024
SOURCES = ("scripted", "zenoh", "ros2")
FRAMES = ("remote", "local")
STATES = ("missing", "live", "holding", "released")
REJECT_REASONS = (
    "size",
    "mac",
    "json",
    "object",
    "field",
    "t",
    "t_window",
    "rate",
    "target",
    "q",
    "x",
    "frame",
    "unreachable",
    "cdr",
    "attachment",
    "names",
)
Q_LIMIT = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class OperatorInputParams:
    """Where the local station's operator comes from (``[station.operator]``, ``--operator``)."""

    source: str = field_spec("scripted", choices=SOURCES, help="the scenario's set-point script, set-points "
        "on teleop/<session>/operator/setpoint (zenoh), or ROS 2 JointState / PoseStamped messages on "
        "/teleop/<session>/operator/{joint,pose}_setpoint over mutual TLS to the ROS router (ros2; docs/ROS2.md)")  # fmt: skip
    stale_after: float = field_spec(0.2, unit="s", gt=0.0, help="no new set-point for this long: hold the last one")
    release_after: float = field_spec(1.0, unit="s", gt=0.0, help="no new set-point for this long: release the "
        "spring (> stale_after)")  # fmt: skip
    clock_window: float = field_spec(1.0, unit="s", gt=0.0, help="a set-point's t (the operator's wall clock) must "
        "be within this of the station's wall clock when it arrives (else refused: t_window)")  # fmt: skip
    max_rate: float = field_spec(1000.0, unit="Hz", gt=0.0, help="most set-points taken per second (burst 50); "
        "beyond it they are refused (rate) before any inverse kinematics")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)
        if self.release_after <= self.stale_after:
            reason = f"must be > stale_after ({self.stale_after:g} s), got {self.release_after:g}"
            raise ConfigError("release_after", reason)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A decoded set-point: sender time ``t`` (s) and either joints ``q`` (rad) or a target ``x`` (m)."""

    t: float
    q: JointVec | None
    x: Vec2 | None
    frame: str = "remote"
    seq: int | None = None


class SetpointError(ValueError):
    """A set-point payload refused; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


MAX_JOINTS = 32
"""The longest joint set-point a payload may carry (the station checks it against its arm's n)."""


def _finite(v: float) -> bool:
    """Whether ``v`` is a finite float (an int too large for a float, e.g. 10**400 in the JSON, is not:
    ``math.isfinite`` would raise OverflowError and stop the operator receiver)."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _numbers(value: Any, name: str, length: int | None) -> tuple[float, ...]:
    """A list of finite numbers: ``length`` of them, or 1..MAX_JOINTS when None."""
    if not isinstance(value, list) or (len(value) != length if length else not 1 <= len(value) <= MAX_JOINTS):
        want = f"{length}" if length else f"1 to {MAX_JOINTS}"
        raise SetpointError(name, f"{name} must be a list of {want} numbers")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not _finite(v):
            raise SetpointError(name, f"{name} must hold finite numbers, got {v!r}")
        out.append(float(v))
    return tuple(out)


def parse_setpoint(payload: bytes) -> Setpoint:
    """Decode and check one set-point message; raises :class:`SetpointError` with the reason."""
    if len(payload) > MAX_SETPOINT_BYTES:
        raise SetpointError("size", f"{len(payload)} bytes > {MAX_SETPOINT_BYTES}")
    try:
        doc = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise SetpointError("json", str(exc)) from None
    if not isinstance(doc, dict):
        raise SetpointError("object", "not a JSON object")
    unknown = set(doc) - {"t", "q", "x", "frame", "seq"}
    if unknown:
        raise SetpointError("field", f"unknown field(s) {', '.join(sorted(unknown))}")
    t = doc.get("t")
    if isinstance(t, bool) or not isinstance(t, int | float) or not _finite(t):
        raise SetpointError("t", f"t must be a finite number (s), got {t!r}")
    if ("q" in doc) == ("x" in doc):
        raise SetpointError("target", "give exactly one of q (rad) or x (m)")
    frame = doc.get("frame", "remote")
    if frame not in FRAMES:
        raise SetpointError("frame", f"frame must be remote or local, got {frame!r}")
    seq = doc.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int)):
        raise SetpointError("field", f"seq must be an integer, got {seq!r}")
    if "q" in doc:
        q = _numbers(doc["q"], "q", None)
        if any(abs(v) > Q_LIMIT for v in q):
            raise SetpointError("q", f"|q| must be <= 2 pi, got {list(q)}")
        return Setpoint(float(t), q, None, frame, seq)
    x, y = _numbers(doc["x"], "x", 2)
    return Setpoint(float(t), None, (x, y), frame, seq)


def encode_setpoint(t: float, *, q: JointVec | None = None, x: Vec2 | None = None, frame: str | None = None,
                    seq: int | None = None) -> bytes:  # fmt: skip
    """The JSON payload of a set-point (exactly one of ``q`` or ``x``)."""
    if (q is None) == (x is None):
        raise ValueError("give exactly one of q or x")
    key, vec = ("q", q) if q is not None else ("x", x)
    doc = {"t": t, key: [float(v) for v in vec or ()], "frame": frame, "seq": seq}
    return json.dumps({k: v for k, v in doc.items() if v is not None}, separators=(",", ":")).encode()


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


IK_ITERATIONS = 100  # damped least-squares steps from the current pose (n != 2)
IK_TOLERANCE_M = 1e-6  # m: how near the tip must come for a target to count as reached
IK_DAMPING = 1e-3  # mu as a share of the reach: keeps a step bounded near a singular pose
IK_MAX_STEP_RAD = 0.3  # the largest joint change of one step: a far target is walked to, not jumped at
IK_BEND_RAD = 0.3  # a retry from a bent pose when the walk from the current one stalls (a straight arm)


def inverse_kinematics(arm: ChainModel, x: Vec2, near: JointVec) -> JointVec | None:
    """Joint angles (rad) putting the end effector at ``x`` (m), or None when ``x`` is out of reach.

    Two links: the closed form, the elbow solution nearer ``near``. Any other number: damped least
    squares walked from ``near`` (``dq = J^T (J J^T + mu^2 I)^-1 (x - fk(q))``, at most
    :data:`IK_MAX_STEP_RAD` per joint a step, :data:`IK_ITERATIONS` steps; once more from a bent
    pose when a straight arm stalls), each joint then the representative nearest ``near``. None
    beyond :data:`IK_TOLERANCE_M` or outside |q_i| <= 2 pi. Plain floats (~0.1 ms on the tick).
    """
    if arm.n == 2:
        return _two_link(arm, x, near)
    if math.hypot(x[0], x[1]) > arm.reach + IK_TOLERANCE_M:
        return None
    bent = [float(v) + (IK_BEND_RAD if 0 < i < arm.n - 1 or arm.n == 1 else 0.0) for i, v in enumerate(near)]
    for start in ([float(v) for v in near], bent):
        q = _walk(arm.length, x, start)
        if q is not None:
            q = [n0 + _wrap(qi - n0) for qi, n0 in zip(q, near, strict=True)]
            return tuple(q) if all(abs(v) <= Q_LIMIT for v in q) else None
    return None


def _tip(lengths: tuple[float, ...], q: list[float]) -> tuple[list[float], list[float]]:
    """Each link's x and y extent (m) at joint angles ``q``: the tip is their sum."""
    phi, cx, cy = 0.0, [], []
    for qi, li in zip(q, lengths, strict=True):
        phi += qi
        cx.append(li * math.cos(phi))
        cy.append(li * math.sin(phi))
    return cx, cy


def _walk(lengths: tuple[float, ...], x: Vec2, q: list[float]) -> list[float] | None:
    """Damped least squares from ``q`` toward the tip at ``x``; the angles, or None if it stalls."""
    n = len(lengths)
    mu2 = (IK_DAMPING * sum(lengths)) ** 2
    best, since = math.inf, 0
    for _ in range(IK_ITERATIONS):
        cx, cy = _tip(lengths, q)
        rx, ry = x[0] - sum(cx), x[1] - sum(cy)
        r = math.hypot(rx, ry)
        if r <= 0.1 * IK_TOLERANCE_M:
            return q
        best, since = (r, 0) if r < 0.99 * best else (best, since + 1)
        if since >= 10:  # no progress in ten steps: stalled (a singular pose, or out of reach)
            break
        jx = [-sum(cy[j:]) for j in range(n)]  # d(tip x)/dq_j
        jy = [sum(cx[j:]) for j in range(n)]  # d(tip y)/dq_j
        a = sum(v * v for v in jx) + mu2
        b = sum(u * v for u, v in zip(jx, jy, strict=True))
        d = sum(v * v for v in jy) + mu2
        det = a * d - b * b
        wx, wy = (d * rx - b * ry) / det, (a * ry - b * rx) / det
        step = [ux * wx + uy * wy for ux, uy in zip(jx, jy, strict=True)]
        scale = min(1.0, IK_MAX_STEP_RAD / max(max(abs(v) for v in step), 1e-300))
        q = [qi + scale * v for qi, v in zip(q, step, strict=True)]
    cx, cy = _tip(lengths, q)
    return q if math.hypot(x[0] - sum(cx), x[1] - sum(cy)) <= IK_TOLERANCE_M else None


def _two_link(arm: ChainModel, x: Vec2, near: JointVec) -> JointVec | None:
    """The closed-form inverse of a 2-link arm: the elbow solution nearer ``near``; None out of reach."""
    l1, l2 = arm.length
    r2 = x[0] * x[0] + x[1] * x[1]
    c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if not -1.0 <= c2 <= 1.0:
        return None
    best: JointVec | None = None
    best_d = math.inf
    for sign in (1.0, -1.0):
        q2 = sign * math.acos(c2)
        q1 = math.atan2(x[1], x[0]) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
        # the representative of q1 nearest the current joint angle (no 2 pi jump)
        q1 = near[0] + _wrap(q1 - near[0])
        d = abs(q1 - near[0]) + abs(_wrap(q2 - near[1]))
        if d < best_d:
            best, best_d = (q1, q2), d
    return best


class SetpointGate:
    """The receiving side of the operator's set-points (sans-I/O; its receiver thread alone calls
    :meth:`offer`). In order, each cheaper than the next: size, MAC (``auth``, the operator key; the
    payload sealed for ``key_expr``), JSON, ``t`` within ``params.clock_window`` of the wall clock at
    arrival (a far-future ``t`` never becomes the order's reference, so it cannot lock the genuine
    operator out), order (``t`` above the last accepted), the rate bound (``params.max_rate``), the
    joints (inverse kinematics from the last set-point, at first from ``q0``, rad). ``arms`` as for
    :class:`ExternalOperator`. Counters: ints only this gate writes. A subclass takes another payload
    by its own :meth:`decode` (ROS 2 messages: :class:`~teleop.shared.core.ros2_operator.Ros2SetpointGate`);
    every check after it is this class's."""

    def __init__(self, params: OperatorInputParams, arms: Mapping[str, ChainModel], *, auth: Authenticator,
                 key_expr: str, q0: JointVec | None = None) -> None:  # fmt: skip
        self.auth = auth
        self.key_expr = key_expr
        self._setup(params, arms, q0)

    def _setup(self, params: OperatorInputParams, arms: Mapping[str, ChainModel], q0: JointVec | None) -> None:
        """The checks' state and counters (every gate's, whatever its payload)."""
        self.params = params
        self.arms = dict(arms)
        self.dof = self.arms["local"].n if "local" in self.arms else None
        self.near: JointVec | None = q0
        self.last_sender_t: float | None = None
        self.received = 0
        self.accepted = 0
        self.out_of_order = 0
        self.rejected = 0
        self.rejected_by_reason: dict[str, int] = {}
        self._bucket = TokenBucket(params.max_rate, 50.0)

    def _reject(self, reason: str) -> None:
        self.rejected += 1
        self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1

    def offer(self, data: bytes, t_arrival: float, wall: float) -> JointVec | None:
        """The joint set-point (rad) of ``data``, arrived at ``t_arrival`` (station time, s) and wall
        clock ``wall`` (s), or None (refused and counted)."""
        self.received += 1
        try:
            sp = self.decode(data)
        except SetpointError as exc:
            self._reject(exc.reason)
            return None
        if not abs(sp.t - wall) <= self.params.clock_window:
            self._reject("t_window")
            return None
        if self.last_sender_t is not None and sp.t <= self.last_sender_t:
            self.out_of_order += 1
            return None
        if not self._bucket.take(t_arrival):
            self._reject("rate")
            return None
        if sp.q is not None:
            if self.dof is not None and len(sp.q) != self.dof:
                self._reject("q")
                return None
            q = sp.q
        else:
            assert sp.x is not None
            near = self.near or (0.0,) * self.arms[sp.frame].n
            solved = inverse_kinematics(self.arms[sp.frame], sp.x, near)
            if solved is None:
                self._reject("unreachable")
                return None
            q = solved
        self.near = q
        self.last_sender_t = sp.t
        self.accepted += 1
        return q

    def decode(self, data: bytes) -> Setpoint:
        """The set-point in ``data``: its size, its MAC, its JSON; raises :class:`SetpointError`."""
        if len(data) > MAX_SETPOINT_BYTES + 16:
            raise SetpointError("size", f"{len(data)} bytes > {MAX_SETPOINT_BYTES + 16}")
        payload = unseal(data, self.auth, self.key_expr)
        if payload is None:
            raise SetpointError("mac", "not sealed under the operator key for this key")
        return parse_setpoint(payload)

    def stats(self) -> dict[str, Any]:
        return {"received": self.received, "accepted": self.accepted, "out_of_order": self.out_of_order,
                "rejected": self.rejected, "rejected_by_reason": dict(self.rejected_by_reason)}  # fmt: skip


class ExternalOperator:
    """The set-point an outside operator asks for, with its staleness (sans-I/O; see the module doc).

    Owned by whoever calls the station's ``step`` (the daemon's tick thread); times on the station's
    clock (s). It takes ready joint set-points (:class:`SetpointGate` checked them on the receiving
    side); ``gate``: that gate, for the counters in :meth:`stats` (None: none).
    """

    def __init__(self, params: OperatorInputParams, gate: SetpointGate | None = None) -> None:
        self.params = params
        self.gate = gate
        self.setpoint: JointVec | None = None
        self.last_arrival: float | None = None
        self.taken = 0
        self.state = "missing"
        self.transitions: dict[str, int] = dict.fromkeys(STATES, 0)

    def receive(self, items: Iterable[tuple[float, JointVec]]) -> int:
        """Book the ready set-points that arrived: ``(t_arrival, q)`` pairs (s, rad), oldest first;
        the newest is the set-point. Returns how many."""
        taken = 0
        for t_arrival, q in items:
            self.setpoint = q
            self.last_arrival = t_arrival
            taken += 1
        self.taken += taken
        return taken

    def target(self, t: float) -> JointVec | None:
        """The set-point the spring pulls toward at time t (s), or None (released)."""
        last, p = self.last_arrival, self.params
        if last is None:
            state = "missing"
        else:
            state = "live" if t - last < p.stale_after else "holding" if t - last < p.release_after else "released"
        if state != self.state:
            self.state = state
            self.transitions[state] += 1
        return self.setpoint if state in ("live", "holding") else None

    def stats(self) -> dict[str, Any]:
        gate = {"received": self.taken, "accepted": self.taken, "out_of_order": 0, "rejected": 0,
                "rejected_by_reason": {}} if self.gate is None else self.gate.stats()  # fmt: skip
        return {
            "source": self.params.source,
            "state": self.state,
            **gate,
            "transitions": dict(self.transitions),
            "setpoint": None if self.setpoint is None else list(self.setpoint),
            "stale_after_s": self.params.stale_after,
            "release_after_s": self.params.release_after,
            "clock_window_s": self.params.clock_window,
            "max_rate_hz": self.params.max_rate,
        }
