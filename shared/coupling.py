"""What both stations share: the link to the peer, the coupling state machine, the egress line.

Sans-I/O. Per tick a station calls :meth:`PeerCoupling.receive` with what arrived,
:meth:`PeerCoupling.update` to advance the state machine, and :meth:`PeerCoupling.send`
with its own state; ``send`` returns the messages the egress delay line releases now.

Coupling modes (the trace stores the integer code):

* ``WAITING`` (0): no valid sample from the peer yet: safe hold.
* ``RAMPING`` (1): fresh samples for ``rearm_after``; the law's torque is blended in over
  ``ramp_time`` (blend weight ``alpha`` from 0 to 1) so nothing jumps.
* ``COUPLED`` (2): the law runs at full weight.
* ``HOLDING`` (3): no fresh valid sample for ``link_timeout``, a new peer session (restart),
  or a non-finite value in a step: safe hold (gravity compensation plus damping) until
  samples have been fresh again for ``rearm_after``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared.arm import Vec2
from shared.channel import ConstantDelay, DelayLine, channel_from_config
from shared.config import check_keys, get_float, get_str, get_table
from shared.link import LinkReceiver, StreamDerivative
from shared.wire import DecodeError, StateMsg, decode, make_state

WAITING, RAMPING, COUPLED, HOLDING = 0, 1, 2, 3
MODE_NAMES = {WAITING: "waiting", RAMPING: "ramping", COUPLED: "coupled", HOLDING: "holding"}
SIDE_CODES = {"local": 0, "remote": 1}


@dataclass(frozen=True, slots=True)
class CouplingParams:
    """Watchdog, re-arm and derivative settings of one station.

    Attributes:
        link_timeout: hold when the newest valid sample arrived longer ago than this (s).
            Default 0.05 s: fifty inter-arrival times at 1 kHz, beyond the emulated jitter
            of the shipped profiles; raise it for lossy profiles with long bursts.
        rearm_after: samples must have been fresh this long before the coupling returns (s).
        ramp_time: blend time from hold to full coupling (s).
        hold_damping: damping of the safe hold (N m s/rad).
        derivative_window: sender-time window of the peer-velocity estimate (s).
        derivative_tau: first-order low-pass of that estimate (s), 0 for none.
        peer_velocity: ``"estimated"`` (from received positions, the paper's setting) or
            ``"sent"`` (use the velocity carried in the message).
    """

    link_timeout: float = 0.05
    rearm_after: float = 0.05
    ramp_time: float = 0.3
    hold_damping: float = 5.0
    derivative_window: float = 0.005
    derivative_tau: float = 0.0
    peer_velocity: str = "estimated"

    @classmethod
    def from_config(cls, table: Mapping[str, Any], where: str) -> CouplingParams:
        """Parse a ``[station.coupling]`` table; every field optional (defaults above)."""
        names = {
            "link_timeout",
            "rearm_after",
            "ramp_time",
            "hold_damping",
            "derivative_window",
            "derivative_tau",
            "peer_velocity",
        }
        check_keys(table, names, where)
        d = cls()
        return cls(
            link_timeout=get_float(
                table, "link_timeout", where, default=d.link_timeout, min_value=0.0, min_exclusive=True
            ),
            rearm_after=get_float(table, "rearm_after", where, default=d.rearm_after, min_value=0.0),
            ramp_time=get_float(table, "ramp_time", where, default=d.ramp_time, min_value=0.0),
            hold_damping=get_float(table, "hold_damping", where, default=d.hold_damping, min_value=0.0),
            derivative_window=get_float(
                table, "derivative_window", where, default=d.derivative_window, min_value=0.0, min_exclusive=True
            ),
            derivative_tau=get_float(table, "derivative_tau", where, default=d.derivative_tau, min_value=0.0),
            peer_velocity=get_str(
                table, "peer_velocity", where, default=d.peer_velocity, choices=("estimated", "sent")
            ),
        )


class PeerCoupling:
    """Receive side (validation, bookkeeping, velocity estimate), state machine, egress.

    Args:
        side: ``"local"`` or ``"remote"`` (this station).
        params: watchdog and estimator settings.
        egress: the delay line of this station's outgoing direction.
        epoch: this process's random epoch (see :func:`shared.wire.new_epoch`).
        dt: the tick period (s); messages are released at the nearest tick.
    """

    def __init__(self, side: str, params: CouplingParams, egress: DelayLine, *, epoch: int, dt: float) -> None:
        self.side = side
        self.side_code = SIDE_CODES[side]
        self.peer_code = 1 - self.side_code
        self.params = params
        self.egress = egress
        self.epoch = epoch
        self.dt = dt
        self.link = LinkReceiver()
        self.derivative = StreamDerivative(params.derivative_window, params.derivative_tau)
        self.seq = 0
        self.mode = WAITING
        self.alpha = 0.0
        self._fresh_since: float | None = None
        self._ramp_start = 0.0
        self._sessions_seen = 0
        self.peer_q: Vec2 = (0.0, 0.0)
        self.peer_dq: Vec2 = (0.0, 0.0)
        self.peer_delay = math.nan  # emulated delay (t_release - t_sample) of the sample in use
        self.peer_t_sample = math.nan
        self.faults = 0
        self.holds = 0
        self.last_configured_delays: list[float] = []  # delays drawn for the last released batch (s)

    def receive(self, t: float, inbox: Iterable[bytes | StateMsg]) -> int:
        """Validate and book what arrived at time t (s); returns how many became newest.

        ``inbox`` holds wire payloads (bytes, from a transport) or already-decoded
        :class:`StateMsg` (the offline simulator's in-memory channel). A payload that fails
        to decode, or that is not a state of the peer's side, is counted and dropped.
        """
        link = self.link
        accepted = 0
        for item in inbox:
            if isinstance(item, StateMsg):
                msg = item
            else:
                try:
                    decoded = decode(item)
                except DecodeError as exc:
                    link.reject(exc.reason)
                    continue
                if not isinstance(decoded, StateMsg):
                    link.reject("kind")
                    continue
                msg = decoded
            if msg.side != self.peer_code or len(msg.q) != 2:
                link.reject("side" if msg.side != self.peer_code else "dof")
                continue
            if link.offer(msg, t):
                accepted += 1
                if self.params.peer_velocity == "sent":
                    self.peer_dq = (msg.dq[0], msg.dq[1])
                else:
                    dq = self.derivative.update(msg.t_sample, msg.q)
                    self.peer_dq = (dq[0], dq[1])
                self.peer_q = (msg.q[0], msg.q[1])
                self.peer_delay = msg.t_release - msg.t_sample
                self.peer_t_sample = msg.t_sample
        return accepted

    @property
    def has_peer(self) -> bool:
        return self.link.newest is not None

    def fault(self) -> None:
        """A non-finite value appeared in a step: drop to hold and count it."""
        self.faults += 1
        self._enter_hold()

    def _enter_hold(self) -> None:
        if self.mode in (RAMPING, COUPLED):
            self.holds += 1
        self.mode = HOLDING if self.mode != WAITING else WAITING
        self.alpha = 0.0
        self._fresh_since = None

    def update(self, t: float) -> float:
        """Advance the state machine to time t (s); returns the law's blend weight in [0, 1]."""
        link = self.link
        p = self.params
        sessions = link.new_sessions
        if sessions != self._sessions_seen:  # the peer restarted: re-arm from hold
            self._sessions_seen = sessions
            self.derivative = StreamDerivative(p.derivative_window, p.derivative_tau)
            if link.newest is not None:
                self.derivative.update(link.newest.t_sample, link.newest.q)
            self._enter_hold()
        fresh = link.age(t) <= p.link_timeout
        if not fresh:
            if self.mode != WAITING:
                self._enter_hold()
            self._fresh_since = None
            return 0.0
        if self._fresh_since is None:
            self._fresh_since = t
        if self.mode in (WAITING, HOLDING):
            if t - self._fresh_since >= p.rearm_after:
                self.mode = RAMPING
                self._ramp_start = t
            else:
                return 0.0
        if self.mode == RAMPING:
            ramp = (t - self._ramp_start) / p.ramp_time if p.ramp_time > 0.0 else 1.0
            if ramp >= 1.0:
                self.mode = COUPLED
                self.alpha = 1.0
            else:
                # smoothstep: zero slope at both ends, so the torque has no kink
                self.alpha = ramp * ramp * (3.0 - 2.0 * ramp)
        return self.alpha

    def send(self, t: float, q: Vec2, dq: Vec2) -> list[StateMsg]:
        """Push this tick's own state (sampled at t) into the egress line; return what leaves now.

        Messages leave at the tick nearest their scheduled release (half a period early at
        most), stamped with ``t_release = t``: emulated delays are quantised to the tick.
        """
        self.seq += 1
        self.egress.push(t, (self.seq, t, q, dq))
        released = self.egress.pop_ready(t + 0.5 * self.dt)
        if not released:
            return []
        self.last_configured_delays = [r.applied_delay for r in released]
        side, epoch = self.side_code, self.epoch
        return [
            make_state(side, epoch, seq, t_sample, max(t, t_sample), q_s, dq_s)
            for seq, t_sample, q_s, dq_s in (r.message for r in released)
        ]

    def stats(self) -> dict[str, Any]:
        """Link counters, coupling mode and the egress line's own counters (JSON-ready)."""
        return {
            "link": self.link.stats(),
            "mode": MODE_NAMES[self.mode],
            "holds": self.holds,
            "faults": self.faults,
            "egress": self.egress.stats.as_dict(),
        }


def coupling_from_scenario(scenario: Any, side: str, *, epoch: int, dt: float) -> PeerCoupling:
    """The coupling of ``side`` for a parsed :class:`shared.scenario.Scenario`.

    The egress line is the scenario's ``[channel.<side>_to_<peer>]`` (no delay, no loss when
    absent), seeded from the scenario seed and the side so both directions differ.
    """
    peer = "remote" if side == "local" else "local"
    name = f"{side}_to_{peer}"
    seed = 2 * scenario.seed + SIDE_CODES[side]
    base_dir = str(Path(scenario.path).parent)
    if name in scenario.channel:
        egress = channel_from_config(scenario.channel[name], f"channel.{name}", seed=seed, base_dir=base_dir)
    else:
        egress = DelayLine(ConstantDelay(0.0), seed=seed)
    params = CouplingParams.from_config(get_table(scenario.station, "coupling", "station"), "station.coupling")
    return PeerCoupling(side, params, egress, epoch=epoch, dt=dt)
