"""What both stations share: the link to the peer, the coupling state machine, the egress line.

Sans-I/O. Per tick a station calls :meth:`PeerCoupling.receive` with what arrived,
:meth:`PeerCoupling.update` to advance the state machine, and :meth:`PeerCoupling.send`
with its own state, which returns what the egress delay line releases now. The modes
(:class:`CouplingMode`), hold reasons (:data:`HOLD_REASONS`), reflexes and re-arm: docs/SAFETY.md;
the plausibility guard: docs/SECURITY.md; ``start = "history"`` and ``derivative_time``: docs/PAPER.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace
from enum import IntEnum
from operator import gt, sub
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError, check, field_spec, get_table, join, load
from teleop.shared.core.safety import MAX_JOINT_SPEED, ReflexLatch, SafetyParams, fit_joints, position_violation
from teleop.shared.model.chain import JointVec
from teleop.shared.protocol.channel import DelayLine, channel_from_config
from teleop.shared.protocol.delay import ConstantDelay
from teleop.shared.protocol.link import LinkReceiver, StreamDerivative
from teleop.shared.protocol.wire import DecodeError, StateMsg, decode, make_state
from teleop.shared.side import Side


class CouplingMode(IntEnum):
    """The coupling state machine's modes (see the module docstring). An int on the wire (a u8) and
    in the trace's mode columns: the values are part of both formats."""

    WAITING = 0
    RAMPING = 1
    COUPLED = 2
    HOLDING = 3

    @property
    def label(self) -> str:
        """The lowercase name reports and status lines use ("coupled", ...)."""
        return self.name.lower()


HOLD_REASONS = (
    "timeout",
    "peer_dead",
    "new_session",
    "stall",
    "velocity",
    "position",
    "coordination",
    "fault",
    "peer_hold",
)
HOLD_CODES = {"": 0, **{reason: i + 1 for i, reason in enumerate(HOLD_REASONS)}}
"""The hold reason a station sends its peer in every state message (0: not holding, or ready)."""
HOLD_NAMES = {code: reason for reason, code in HOLD_CODES.items()}

PLAUSIBLE_SPEED_FACTOR = 2.0  # the peer's position may move this many times velocity_limit * dt
PLAUSIBLE_MARGIN_RAD = 0.05  # plus this much (rad), for quantisation and a tick of jitter
PLAUSIBLE_SLACK_S = 0.1  # dt is capped by the receiver's own elapsed time plus this (s)


@dataclass(frozen=True, slots=True)
class CouplingParams:
    """Watchdog, re-arm and derivative settings of one station (``[station.coupling]``; every
    field has a default)."""

    link_timeout: float = field_spec(0.05, unit="s", ge=0.001, le=1.0, help="hold when the newest valid sample "
        "arrived longer ago than this; 50 inter-arrival times at 1 kHz, beyond the shipped profiles' "
        "jitter")  # fmt: skip
    rearm_after: float = field_spec(0.05, unit="s", ge=0.0, help="samples must have been fresh this long before "
        "the coupling returns")  # fmt: skip
    ramp_time: float = field_spec(0.3, unit="s", ge=0.0, help="blend time from hold to full coupling")
    hold_damping: float = field_spec(5.0, unit="N m s/rad", ge=0.0, help="damping of the safe hold")
    derivative_window: float = field_spec(0.005, unit="s", gt=0.0, help="sender-time window of the "
        "peer-velocity estimate")  # fmt: skip
    derivative_tau: float = field_spec(0.0, unit="s", ge=0.0, help="first-order low-pass of that estimate, 0 for none")
    peer_velocity: str = field_spec("estimated", choices=("estimated", "sent"), help="from received positions "
        "(the paper's setting) or the velocity carried in the message")  # fmt: skip
    velocity_limit: JointVec = field_spec((10.0,), unit="rad/s", gt=0.0, le=MAX_JOINT_SPEED, broadcast=True,
        help="per-joint speed limit on this arm and on the peer velocity the law uses (a latching reflex); "
        "about 4x the fastest joint of the paper scenarios; one number for every joint, or one per joint")  # fmt: skip
    startup_tolerance: float = field_spec(0.35, unit="rad", gt=0.0, le=math.pi, help="ramp-slowing threshold on "
        "max |e_i|: the paper's start ramps at the normal rate, a pair 1.2 rad apart over ~1 s")  # fmt: skip
    max_ramp_stretch: float = field_spec(10.0, ge=1.0, help="the slowest ramp is this many times ramp_time")
    start: str = field_spec("ramp", choices=("ramp", "history"), help="wait and ramp in, or Theorem 2's initial "
        "history (no ramp)")  # fmt: skip
    history_horizon: float = field_spec(1.0, unit="s", ge=0.0, help="with start = history, how long the initial "
        "history may stand in for a first sample (beyond the paper's longest delay, 0.61 s)")  # fmt: skip
    derivative_time: str = field_spec("sender", choices=("sender", "receiver"), help="d/dt_s, or d/dt keeping "
        "1 - T'")  # fmt: skip
    rate_window: float = field_spec(0.05, unit="s", gt=0.0, help="receiver-time window of the dt_s/dt estimate")

    def __post_init__(self) -> None:
        check(self)
        if not self.velocity_limit:
            raise ConfigError("velocity_limit", "expected one number, or one per joint; got none")

    def for_joints(self, n: int) -> CouplingParams:
        """These settings for an arm of n joints (a one-number ``velocity_limit`` applies to every joint)."""
        limit = fit_joints(self.velocity_limit, n, "velocity_limit")
        return self if limit == self.velocity_limit else replace(self, velocity_limit=limit)


class PeerCoupling:
    """Receive side (validation, bookkeeping, velocity estimate), state machine, egress of one station.

    ``side``: this station's; ``egress``: the delay line of its outgoing direction; ``epoch``: this
    process's random epoch (:func:`teleop.shared.protocol.wire.new_epoch`); ``dt``: the tick period (s);
    ``safety``: defaults when None; ``history``: the peer's initial (q, dq) for ``start = "history"``;
    ``dof``: the joints n of both arms (a state of another n is rejected as ``"dof"``).
    """

    def __init__(self, side: str, params: CouplingParams, egress: DelayLine, *, epoch: int, dt: float,
                 safety: SafetyParams | None = None, history: tuple[JointVec, JointVec] | None = None,
                 dof: int = 2) -> None:  # fmt: skip
        params = params.for_joints(dof)
        self.dof = dof
        self.side = side
        self.side_code = Side(side).code
        self.peer_code = 1 - self.side_code
        self.params = params
        self.egress = egress
        self.epoch = epoch
        self.dt = dt
        self.safety = (safety if safety is not None else SafetyParams()).for_joints(dof)
        # quick tests before the per-joint ones (the usual case is well inside every limit):
        # every q_i within [max q_min, min q_max] is within its own limits; every |v_i| <= min limit
        self._q_inner = (max(self.safety.q_min), min(self.safety.q_max))
        self._v_inner = min(params.velocity_limit)
        self.latch = ReflexLatch(self.safety)
        self.link = LinkReceiver()
        self.derivative = StreamDerivative(params.derivative_window, params.derivative_tau)
        self.seq = 0
        self.mode = CouplingMode.WAITING
        self.alpha = 0.0
        self._fresh_since: float | None = None
        self._sessions_seen = 0
        self.peer_q: JointVec = (0.0,) * dof
        self.peer_dq: JointVec = (0.0,) * dof
        self.peer_delay = math.nan  # emulated delay (t_release - t_sample) of the sample in use
        self.implausible = 0  # samples refused: a position jump no arm within velocity_limit makes
        self.last_implausible: dict[str, Any] | None = None
        self._refusing = False  # the stream jumped while the law ran: refuse it until the coupling holds
        self.faults = 0
        self.holds = 0
        self.velocity_trips = 0
        self.stalls = 0
        self.peer_deaths = 0
        self.hold_reasons: dict[str, int] = dict.fromkeys(HOLD_REASONS, 0)
        self.last_hold_reason = ""
        self._peer_was_alive = True
        self._over_speed = False
        self._latched_cause = ""
        self.blocking = ""  # what of this station's own keeps it from coupling now
        self.peer_mode: int | None = None  # the peer's coupling mode, from its last accepted sample
        self.peer_hold_code = 0  # the peer's hold reason code (HOLD_CODES)
        self.last_velocity_trip: dict[str, Any] | None = None  # own and peer velocity at the last trip (rad/s)
        self._t_prev: float | None = None
        self._ramp = 0.0  # ramp progress in [0, 1]
        self.rate = StreamDerivative(params.rate_window) if params.derivative_time == "receiver" else None
        self._history = params.start == "history" and history is not None
        if self._history and history is not None:  # Theorem 2's x(phi) = eta(phi): coupled from t = 0
            self.peer_q, self.peer_dq = history
            self.mode, self.alpha = CouplingMode.COUPLED, 1.0

    def admit(self, item: bytes | StateMsg) -> StateMsg | None:
        """A payload decoded (if bytes) and checked: a state, of the peer's side, ``dof`` joints; else
        counted in the link's ``rejected`` (by reason) and None."""
        try:
            msg = item if isinstance(item, StateMsg) else decode(item)
        except DecodeError as exc:
            self.link.reject(exc.reason)
            return None
        if not isinstance(msg, StateMsg):
            self.link.reject("kind")
            return None
        if msg.side != self.peer_code or len(msg.q) != self.dof:
            self.link.reject("side" if msg.side != self.peer_code else "dof")
            return None
        return msg

    def receive(self, t: float, inbox: Iterable[bytes | StateMsg]) -> list[tuple[int, float]]:
        """Validate and book what arrived at time t (s): wire payloads or decoded states (the offline
        simulator's). What fails to decode, is not the peer's state, is a replay, duplicate or stale, is
        counted and dropped. Returns ``(index in inbox, t_release)`` of each message the link accepted
        as newest, in order: only these may be timed."""
        link = self.link
        accepted: list[tuple[int, float]] = []
        for index, item in enumerate(inbox):
            msg = self.admit(item)
            if msg is None or not self._plausible(msg, t):
                continue
            if link.offer(msg, t):
                accepted.append((index, msg.t_release))
                if link.session_changed:  # a new peer session: no velocity estimate across it
                    self._reset_estimate()
                if self.params.peer_velocity == "sent":
                    self.peer_dq = tuple(msg.dq)
                else:
                    dq = self.derivative.update(msg.t_sample, msg.q)
                    if self.rate is not None:  # d/dt = d/dt_s * dt_s/dt = d/dt_s * (1 - T')
                        f = self.rate.update(t, (msg.t_sample,))[0]
                        f = f if f > 0.0 else 1.0  # 0 until two arrival times differ (1 - T' > 0 always)
                        dq = tuple(v * f for v in dq)
                    self.peer_dq = tuple(dq)
                self.peer_q = tuple(msg.q)
                self.peer_delay = msg.t_release - msg.t_sample
                self.peer_mode = getattr(msg, "mode", None)
                self.peer_hold_code = getattr(msg, "hold", 0)
        return accepted

    def _reset_estimate(self) -> None:
        self.derivative.reset()
        if self.rate is not None:
            self.rate.reset()

    def _plausible(self, msg: StateMsg, t: float) -> bool:
        """Whether ``msg`` could follow the newest sample of its session: while the law runs, a position
        further from it than ``PLAUSIBLE_SPEED_FACTOR * velocity_limit * dt + PLAUSIBLE_MARGIN_RAD``
        (dt: the sender-time step, capped by the receiver's elapsed time plus ``PLAUSIBLE_SLACK_S``) is
        refused and counted, and so is the rest of that stream until the coupling holds. The first
        sample of a session, and what the link refuses anyway, pass through to be booked there.
        """
        limit = self.params.velocity_limit
        if self.mode != CouplingMode.RAMPING and self.mode != CouplingMode.COUPLED:
            if self._refusing:  # the stream is taken again after a hold: no slope across the refused gap
                self._refusing = False
                self._reset_estimate()
            return True
        newest = self.link.newest
        if newest is None or msg.epoch != newest.epoch or msg.seq <= newest.seq:
            return True
        if not self._refusing:
            dt = min(msg.t_sample - newest.t_sample, t - self.link.newest_recv_time + PLAUSIBLE_SLACK_S)
            dt = dt if dt > 0.0 else 0.0
            jump = [abs(a - b) for a, b in zip(msg.q, newest.q, strict=True)]
            if all(
                d <= PLAUSIBLE_SPEED_FACTOR * lim * dt + PLAUSIBLE_MARGIN_RAD
                for d, lim in zip(jump, limit, strict=True)
            ):
                return True
            self._refusing = True
            self.last_implausible = {"t": t, "seq": msg.seq, "jump_rad": jump, "dt_s": dt}
        self.implausible += 1
        return False

    def fault(self) -> None:
        """A non-finite value appeared in a step: a reflex (hold, latched), counted."""
        self.faults += 1
        self._reflex(self._t_prev if self._t_prev is not None else 0.0, "fault")

    def _reflex(self, t: float, cause: str, **values: Any) -> None:
        """A limit broke at time t (s): latch and hold (the trip is recorded with its values)."""
        self.latch.trip(t, cause, **values)
        self._latched_cause = cause
        self._enter_hold(cause)

    def rearm(self) -> bool:
        """Explicit re-arm after a reflex (an operator's decision); True if a latch was released. The
        coupling then re-arms as after any hold: fresh samples for ``rearm_after``, the ramp."""
        return self.latch.rearm()

    def _enter_hold(self, reason: str) -> None:
        if self.mode in (CouplingMode.RAMPING, CouplingMode.COUPLED):
            self.holds += 1
            self.hold_reasons[reason] += 1
            self.last_hold_reason = reason
        self.mode = CouplingMode.HOLDING if self.mode != CouplingMode.WAITING else CouplingMode.WAITING
        self.alpha = 0.0
        self._fresh_since = None
        self._history = False

    def _velocity_ok(self, dq: JointVec | None) -> bool:
        """Own (``dq``) and peer speeds within ``velocity_limit``; counts a trip on its rising edge."""
        limit = self.params.velocity_limit
        pdq = self.peer_dq
        v = self._v_inner
        over = not (-v <= min(pdq) and max(pdq) <= v) and any(map(gt, map(abs, pdq), limit))
        if dq is not None and not over:
            over = not (-v <= min(dq) and max(dq) <= v) and any(map(gt, map(abs, dq), limit))
        if over and not self._over_speed:
            self.velocity_trips += 1
            self.last_velocity_trip = {"own": list(dq) if dq is not None else None, "peer": list(pdq)}
        self._over_speed = over
        return not over

    def _coordination_ok(self, q: JointVec | None) -> bool:
        """While coupled, ``max_i |q_peer,i - q_i|`` within the safety layer's bound."""
        if q is None or self.mode != CouplingMode.COUPLED:
            return True
        err = max(map(abs, map(sub, self.peer_q, q)))
        return not err > self.safety.coordination_error

    def _ramp_rate(self, q: JointVec | None) -> float:
        """Ramp speed factor in [1 / max_ramp_stretch, 1] from the coordination error."""
        tol = self.params.startup_tolerance
        if tol is None or q is None:
            return 1.0
        err = max(map(abs, map(sub, self.peer_q, q)))
        if not err > tol:  # also when err is NaN: the fault path handles non-finite values
            return 1.0
        return max(1.0 / self.params.max_ramp_stretch, tol / err)

    def update(
        self, t: float, q: JointVec | None = None, dq: JointVec | None = None, *, peer_alive: bool = True
    ) -> float:
        """Advance the state machine to time t (s); returns the law's blend weight in [0, 1]. ``q`` /
        ``dq``: this arm's joints (rad, rad/s) for the limits and the start-up tolerance (skipped when
        None); ``peer_alive``: False when the peer's liveliness token vanished (hold at once)."""
        link = self.link
        p = self.params
        t_prev, self._t_prev = self._t_prev, t
        if t_prev is not None and t - t_prev > p.link_timeout:  # we did not run: the inbox may be old
            self.stalls += 1
            self._enter_hold("stall")
        sessions = link.new_sessions
        if sessions != self._sessions_seen:  # the peer restarted (receive reset the estimate): re-arm
            self._sessions_seen = sessions
            self._enter_hold("new_session")
        # on the initial history until the first sample (or the horizon): no watchdog yet
        self._history = self._history and link.newest is None and t <= p.history_horizon
        self.blocking = blocking = self._blocking(t, q, dq, peer_alive)
        if blocking:
            return 0.0
        if self._history:
            return self.alpha
        if self._fresh_since is None:
            self._fresh_since = t
        if self.peer_holds():  # both sides hold together: the peer holds for a reason of its own
            if self.mode in (CouplingMode.RAMPING, CouplingMode.COUPLED):
                self._enter_hold("peer_hold")
                self._fresh_since = t  # this side is ready: it re-arms once the peer is
            return 0.0
        if self.mode in (CouplingMode.WAITING, CouplingMode.HOLDING):
            if t - self._fresh_since >= p.rearm_after:
                self.mode = CouplingMode.RAMPING
                self._ramp = 0.0
            else:
                return 0.0
        elif self.mode == CouplingMode.RAMPING and t_prev is not None:
            step = (t - t_prev) / p.ramp_time if p.ramp_time > 0.0 else 1.0
            self._ramp += step * self._ramp_rate(q)
        if self.mode == CouplingMode.RAMPING:
            ramp = self._ramp if p.ramp_time > 0.0 else 1.0
            if ramp >= 1.0:
                self.mode = CouplingMode.COUPLED
                self.alpha = 1.0
            else:
                # smoothstep: zero slope at both ends, so the torque has no kink
                self.alpha = ramp * ramp * (3.0 - 2.0 * ramp)
        return self.alpha

    def _blocking(self, t: float, q: JointVec | None, dq: JointVec | None, peer_alive: bool) -> str:
        """What of this station's own keeps it from coupling now ("" when nothing): a latched
        reflex, a limit broken now (which trips), a dead peer, a stale link."""
        p = self.params
        latch = self.latch
        if latch.latched and not latch.auto_rearm_due(t):  # a reflex holds until re-armed
            self._enter_hold(self._latched_cause)
            return self._latched_cause
        if q is not None and not (self._q_inner[0] <= min(q) and max(q) <= self._q_inner[1]):
            bad = position_violation(q, self.safety)
            if bad is not None:
                self._reflex(t, "position", joint=bad[0] + 1, q=bad[1], limit=bad[2])
                return "position"
        if not peer_alive:
            if self._peer_was_alive:
                self.peer_deaths += 1
            self._peer_was_alive = False
            self._enter_hold("peer_dead")
            return "peer_dead"
        self._peer_was_alive = True
        if not self._history and self.link.age(t) > p.link_timeout:
            if self.mode != CouplingMode.WAITING:
                self._enter_hold("timeout")
            self._fresh_since = None
            return "timeout"
        if not self._velocity_ok(dq):
            self._reflex(t, "velocity", own=None if dq is None else list(dq), peer=list(self.peer_dq),
                         limit=list(p.velocity_limit))  # fmt: skip
            return "velocity"
        if not self._coordination_ok(q):
            assert q is not None
            self._reflex(t, "coordination", e=[a - b for a, b in zip(self.peer_q, q, strict=True)],
                         limit=self.safety.coordination_error)  # fmt: skip
            return "coordination"
        return ""

    def peer_holds(self) -> bool:
        """The peer's last sample says it holds for a reason of its own (not only ready); a peer that
        sends no mode never counts as holding."""
        return self.peer_mode == CouplingMode.HOLDING and self.peer_hold_code != 0

    @property
    def hold_code(self) -> int:
        """What this station tells its peer about its hold (:data:`HOLD_CODES`): 0 when it is not
        holding, or holds only for the peer or for the re-arm wait (ready); else its reason."""
        return HOLD_CODES.get(self.blocking, 0) if self.mode == CouplingMode.HOLDING else 0

    def send(self, t: float, q: JointVec, dq: JointVec) -> tuple[tuple[StateMsg, ...], tuple[float, ...]]:
        """Push this tick's own state (sampled at t) into the egress line; return ``(released states, the
        delay (s) the channel drew for each)``. A message leaves at the tick nearest its release (half a
        period early at most), stamped ``t_release = t``: emulated delays are quantised to the tick."""
        self.seq += 1
        sample = (self.seq, t, q, dq, int(self.mode), self.hold_code)  # both as when sampled
        return send_through(self.egress, t, self.dt, self.side_code, self.epoch, sample)

    def stats(self) -> dict[str, Any]:
        """Link counters, coupling mode and the egress line's own counters (JSON-ready)."""
        return {
            "link": self.link.stats(),
            "mode": self.mode.label,
            "holds": self.holds,
            "hold_reasons": dict(self.hold_reasons),
            "last_hold_reason": self.last_hold_reason,
            "faults": self.faults,
            "velocity_trips": self.velocity_trips,
            "safety": self.latch.stats(),
            "last_velocity_trip": self.last_velocity_trip,
            "stalls": self.stalls,
            "peer_deaths": self.peer_deaths,
            "implausible": self.implausible,
            "last_implausible": self.last_implausible,
            "peer_mode": None if self.peer_mode is None else CouplingMode(self.peer_mode).label,
            "peer_hold_reason": HOLD_NAMES.get(self.peer_hold_code, str(self.peer_hold_code)),
            "egress": self.egress.stats.as_dict(),
        }


def send_through(egress: DelayLine, t: float, dt: float, side: int, epoch: int,
                 sample: tuple[Any, ...]) -> tuple[tuple[StateMsg, ...], tuple[float, ...]]:  # fmt: skip
    """Push a station's ``sample`` ``(seq, t_sample, q, dq, mode, hold)`` taken at t (s), or with the
    passivity layer's energy in as a seventh, into its egress line; return ``(the states released now,
    the delay (s) the channel drew for each)``. A state leaves at the tick (of dt s) nearest its
    release, half a period early at most, stamped ``t_release = t``: emulated delays are quantised to
    the tick."""
    egress.push(t, sample)
    released = egress.pop_ready(t + 0.5 * dt)
    if not released:
        return (), ()
    msgs = tuple(
        make_state(side, epoch, seq, t_sample, max(t, t_sample), q_s, dq_s, mode, hold_s, *energy)
        for seq, t_sample, q_s, dq_s, mode, hold_s, *energy in (r.message for r in released)
    )
    return msgs, tuple(r.applied_delay for r in released)


def effective_limits(scenario: Any) -> dict[str, Any]:
    """Every limit in force for a scenario (defaults filled in), for ``meta.json`` and summaries."""
    params, safety = _station_limits(scenario)
    return {
        "torque_limit_Nm": {"local": list(scenario.local.torque_limit), "remote": list(scenario.remote.torque_limit)},
        "velocity_limit_rad_s": list(params.velocity_limit),
        "link_timeout_s": params.link_timeout,
        "startup_tolerance_rad": params.startup_tolerance,
        **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(safety).items()},
    }


def coupling_from_scenario(scenario: Any, side: str, *, epoch: int, dt: float) -> PeerCoupling:
    """The coupling of ``side`` for a parsed :class:`teleop.shared.core.scenario.Scenario`; its egress
    line the scenario's ``[channel.<side>_to_<peer>]`` (none: no delay, no loss), seeded by seed and side."""
    peer = "remote" if side == "local" else "local"
    name = f"{side}_to_{peer}"
    seed = 2 * scenario.seed + Side(side).code
    base_dir = str(Path(scenario.path).parent)
    if name in scenario.channel:
        egress = channel_from_config(scenario.channel[name], f"channel.{name}", seed=seed, base_dir=base_dir)
    else:
        egress = DelayLine(ConstantDelay(0.0), seed=seed)
    params, safety = _station_limits(scenario)
    peer_side = scenario.remote if side == "local" else scenario.local
    return PeerCoupling(side, params, egress, epoch=epoch, dt=dt, safety=safety, history=(peer_side.q0, peer_side.dq0),
                        dof=scenario.dof)  # fmt: skip


def _station_limits(scenario: Any) -> tuple[CouplingParams, SafetyParams]:
    """``[station.coupling]`` and ``[station.safety]`` of a scenario, sized to its arms' n joints."""
    tables = {name: get_table(scenario.station, name, "station") for name in ("coupling", "safety")}
    params = load(CouplingParams, tables["coupling"], "station.coupling")
    safety = load(SafetyParams, tables["safety"], "station.safety")
    try:
        return params.for_joints(scenario.dof), safety.for_joints(scenario.dof)
    except ConfigError as exc:
        where = "station.coupling" if exc.field == "velocity_limit" else "station.safety"
        raise ConfigError(join(where, exc.field), exc.reason) from None
