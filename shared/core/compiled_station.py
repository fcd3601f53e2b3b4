"""The station the daemons run: its whole tick one compiled call (:func:`kernel.station_step`).

:class:`CompiledStation` keeps a station's packed arrays and state and, per tick, does only what the
compiled step cannot: it numbers the peer's epochs as sessions, packs the received states into the
inbox array, reads the external operator's set-point, steps a pymunk world between the two halves
of the step (``[remote] physics = "pymunk"``), and pushes its own state through the emulated egress
channel (:func:`~teleop.shared.core.coupling.send_through`, the Python stations' own). The result is
the Python stations' :class:`~teleop.shared.core.station.StepResult`; those stations
(:mod:`teleop.local_station.station`, :mod:`teleop.remote_station.station`) stay as the readable
reference the tests hold this one against, and the simulator's engines run the same compiled parts.

Threads: one (the daemon's tick thread) owns a station and every array in it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from teleop.shared.core.coupling import (
    HOLD_NAMES,
    HOLD_REASONS,
    CouplingMode,
    coupling_from_scenario,
    send_through,
)
from teleop.shared.core.kernel_engine import disturbance_array, operator_array, side_arrays, wall_array
from teleop.shared.core.operator_input import ExternalOperator
from teleop.shared.core.safety import REFLEXES
from teleop.shared.core.scenario import Scenario
from teleop.shared.core.station import StepResult
from teleop.shared.core.trace import Schema, column_of, local_schema, remote_schema
from teleop.shared.model import kernel
from teleop.shared.model.chain import JointVec
from teleop.shared.protocol.link import EPOCH_MEMORY
from teleop.shared.protocol.wire import MAX_ENERGY, StateMsg
from teleop.shared.side import Side

INBOX_ROWS = 64  # the inbox array's first size; a burst beyond it (a long stall) doubles it, nothing is dropped
MAX_EXACT_SEQ = 2**53  # sequence numbers the compiled link (float64) counts exactly; a larger one is refused


class CompiledStation:
    """One station (``side``: "local" or "remote") of ``scenario`` with ticks of ``dt`` s (the
    scenario's by default), this process's ``epoch`` in every state it sends. The remote station's
    pymunk world, when its physics is ``"pymunk"`` (and only then), is passed as ``plant``
    (:class:`~teleop.remote_station.world.ArmWorld`'s ``q``, ``dq``, ``contact_force``, ``tau_e``, ``step``):
    :func:`teleop.remote_station.station.compiled_station` builds it."""

    def __init__(self, scenario: Scenario, side: str, *, epoch: int, dt: float | None = None,
                 plant: Any = None) -> None:  # fmt: skip
        kernel.warm_step()  # loaded (or compiled) now: no tick loads code
        self.scenario = scenario
        self.side_name = side
        self.side = scenario.side(side)
        self.dt = scenario.dt if dt is None else float(dt)
        self.dof = n = scenario.dof
        self.epoch = epoch
        self.side_code = Side(side).code
        self.peer_code = 1 - self.side_code
        coupling = coupling_from_scenario(scenario, side, epoch=epoch, dt=self.dt)
        self.params_coupling, self.safety, self.egress = coupling.params, coupling.safety, coupling.egress
        self.schema: Schema = station_schema(side, n)
        arrays = side_arrays(scenario, side, dt=self.dt, coupling=coupling)  # packed from this same coupling
        rows = [arrays[k] for k in ("plant", "gains", "hold", "safety", "coupling")]
        rows += [wall_array(scenario), disturbance_array(scenario), operator_array(scenario)]
        width = max(len(r) + (n if i == kernel.K_OP else 0) for i, r in enumerate(rows))
        self._params = np.zeros((kernel.K_ROWS, width))
        for i, r in enumerate(rows):
            self._params[i, : len(r)] = r
        self._op = self._params[kernel.K_OP]
        self._target_at = kernel.O_HEAD + 2 * n  # an external operator's set-point, in the operator row
        self._st = np.zeros(kernel.state_width(n))
        self._work = np.zeros(kernel.station_work_width(n))
        cap = int(arrays["coupling"][kernel.E_MAX_SAMPLES]) + 2
        self._rings = np.zeros((cap, n + 3))
        self._inbox = np.zeros((INBOX_ROWS, kernel.I_HEAD + 3 * n))
        self.width = sum(width for _, width in self.schema)  # of a trace row
        self._rows = np.zeros((1, self.width))  # the scratch row
        self._energy_at = column_of(self.schema, "E_in_" + side[0]) if scenario.passivity.enabled else None
        self._pc = [0.0, 0.0, 0.0]  # the layer's ticks, active ticks, min W (J)
        self._io = np.zeros(kernel.IO_HEAD + 4 * n + 2)
        self.plant = plant
        if (plant is None) != (arrays["coupling"][kernel.E_WALL] != kernel.PLANT_EXTERNAL):
            raise ValueError(f"{side} station: a pymunk world is stepped outside the kernel: pass it as plant "
                             "(teleop.remote_station.station.compiled_station does), and only then")  # fmt: skip
        self._side = 0 if side == "local" else 1
        if self.plant is not None:
            self._plant_in()
        self._call(0.0, kernel.PHASE_START, 0)
        self.operator_input: ExternalOperator | None = None
        self.seq = 0
        self._sessions: dict[int, int] = {}  # the peer's epochs by session number (1, 2, ...), the newest last
        self._session_count = 0
        self.rejected_by_reason: dict[str, int] = {}

    # -- the tick --------------------------------------------------------------------------------
    def use_external_operator(self, operator: ExternalOperator) -> None:
        """Take the operator's set-points from ``operator`` instead of the scenario's script (the local
        station; its spring, damping and torque limit stay the scenario's ``[operator]``)."""
        if self.side_name != "local":
            raise ValueError("only the local station takes an operator")
        self.operator_input = operator
        self._op[kernel.O_EXTERNAL] = 1.0
        self._op[kernel.O_POINTS] = 0.0

    def step(self, t: float, inbox: Sequence[StateMsg], *, peer_alive: bool = True, rearm: bool = False,
             operator_inbox: Sequence[tuple[float, JointVec]] = (), rows: np.ndarray | None = None,
             r: int = 0) -> StepResult:  # fmt: skip
        """One tick at station time t (s) on the peer's states received since the last: their
        ``t_release`` says when each left the peer. ``peer_alive``: False once the peer's liveliness
        token vanished; ``rearm``: an operator's re-arm after a reflex; ``operator_inbox``: the external
        operator's set-points that arrived (``(t_arrival, q)``); ``rows``, ``r``: the trace row goes to
        ``rows[r]`` (a float64 array of the schema's width, the caller's chunk), else to a scratch row.
        After missed ticks the step first runs each of them (the compiled step's catch-up), so what is
        traced and sent is q(t)."""
        st, n = self._st, self.dof
        st[kernel.V_PEER_ALIVE] = 1.0 if peer_alive else 0.0
        if rearm:
            st[kernel.V_REARM] = 1.0
        operator = self.operator_input
        if operator is not None:
            if operator_inbox:
                operator.receive(operator_inbox)
            target = operator.target(t)
            self._op[self._target_at : self._target_at + n] = math.nan if target is None else target
        m, index = self._pack(inbox)
        if rows is None:
            rows, r = self._rows, 0
        if self.plant is None:
            accepted = self._call(t, kernel.PHASE_TICK, m, rows, r)
        else:
            accepted = self._step_external(t, m, rows, r)
        booked = self._inbox[:m, kernel.I_ACCEPTED].tolist() if accepted else ()
        accepted_at = tuple((index[i], inbox[index[i]].t_release) for i, ok in enumerate(booked) if ok)
        row = tuple(rows[r].tolist())
        io = self._io
        sample: tuple[Any, ...] = (self.seq + 1, t, row[1 : 1 + n], row[1 + n : 1 + 2 * n], int(io[kernel.IO_MODE]),
                                   int(io[kernel.IO_HOLD]))  # fmt: skip
        if self._energy_at is not None:  # the passivity layer's energy in, in every state sent
            self._watch_passivity(row)
            sample += (tuple(min(max(0.0, v), MAX_ENERGY) for v in row[self._energy_at : self._energy_at + n]),)
        self.seq += 1
        outbox, delays = send_through(self.egress, t, self.dt, self.side_code, self.epoch, sample)
        return StepResult(outbox, delays, row, accepted_at)

    def _watch_passivity(self, row: tuple[float, ...]) -> None:
        """The layer's run figures from this tick's row: ticks, ticks the controller was active, min W."""
        n, at = self.dof, self._energy_at
        assert at is not None
        w, alpha = row[at - 2 * n : at - n], row[at - n : at]  # W, alpha_pc, then E_in (trace.PASSIVITY_COLUMNS)
        self._pc[0] += 1
        self._pc[1] += any(a > 0.0 for a in alpha)
        self._pc[2] = min(self._pc[2], sum(min(v, 0.0) for v in w))

    def passivity_stats(self) -> dict[str, Any] | None:
        """The passivity layer's figures so far (None with it off): ticks, duty, the most negative W
        summed over the channels (J), the energy in, out, dissipated and received (J, summed)."""
        if self._energy_at is None:
            return None
        n, p0 = self.dof, kernel.passivity_state(self.dof)
        total = {name: float(self._st[p0 + k * n : p0 + (k + 1) * n].sum()) for name, k in (
            ("E_in_J", kernel.PV_E_IN), ("E_out_J", kernel.PV_E_OUT), ("E_diss_J", kernel.PV_E_DISS),
            ("E_peer_J", kernel.PV_E_PEER))}  # fmt: skip
        ticks, active, w_min = self._pc
        return {"ticks": int(ticks), "duty": active / ticks if ticks else 0.0, "W_min_J": w_min,
                "generated_max_J": max(0.0, -w_min), **total}  # fmt: skip

    def _call(self, t: float, phase: int, m: int, rows: np.ndarray | None = None, r: int = 0) -> int:
        return int(kernel.station_step(t, self.dt, self._side, phase, self._params, self._st, self._work, self._rings,
                                       self._inbox[:m], self._rows if rows is None else rows, r, self._io))  # fmt: skip

    def _pack(self, inbox: Sequence[StateMsg]) -> tuple[int, list[int]]:
        """The states of the peer's side and this arm's joints into the inbox array (others counted as
        rejected), their epochs as session numbers; ``(rows, index in inbox of each row)``."""
        rows, n, peer = self._inbox, self.dof, self.peer_code
        index: list[int] = []
        for i, msg in enumerate(inbox):
            if msg.side != peer or len(msg.q) != n or len(msg.dq) != n:
                reason = "side" if msg.side != peer else "dof"
                self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1
                continue
            if not 0 <= msg.seq <= MAX_EXACT_SEQ:  # beyond what the compiled link counts exactly
                self.rejected_by_reason["seq"] = self.rejected_by_reason.get("seq", 0) + 1
                continue
            if len(index) == len(rows):  # a burst beyond the array (a long stall): a larger one, all booked
                rows = self._inbox = np.concatenate((rows, np.zeros_like(rows)))
            rows[len(index), 1:] = (self._session_of(msg.epoch), msg.seq, msg.t_sample, msg.t_release, msg.mode,
                                    msg.hold, *msg.q, *msg.dq, *(msg.energy or (0.0,) * n))  # fmt: skip
            index.append(i)
        return len(index), index

    def _session_of(self, epoch: int) -> int:
        """The session number of the peer's ``epoch``: a new, higher one for an epoch not among the
        last ``EPOCH_MEMORY + 1`` (LinkReceiver's memory of epochs)."""
        number = self._sessions.get(epoch)
        if number is None:
            self._session_count += 1
            number = self._sessions[epoch] = self._session_count
            while len(self._sessions) > EPOCH_MEMORY + 1:
                del self._sessions[next(iter(self._sessions))]
        return number

    def _step_external(self, t: float, m: int, rows: np.ndarray, r: int) -> int:
        """A tick with the pymunk world stepped between the compiled halves, missed ticks first."""
        plant, dt = self.plant, self.dt
        steps = self._call(t, kernel.PHASE_STEPS, 0)
        for j in range(1, steps):
            self._plant_in()
            self._call(t - (steps - j) * dt, kernel.PHASE_CATCH_UP, 0)
            plant.step(self._torque(), dt)
            self._plant_in()
            self._call(t, kernel.PHASE_CATCH_UP_END, 0)
        self._plant_in()
        accepted = self._call(t, kernel.PHASE_BEGIN, m)
        plant.step(self._torque(), dt)
        self._plant_in()
        self._call(t, kernel.PHASE_END, 0, rows, r)
        return accepted

    def _plant_in(self) -> None:
        p, h = self.plant, kernel.IO_HEAD
        self._io[h : h + 3 * self.dof + 2] = (*p.q, *p.dq, *p.contact_force, *p.tau_e)

    def _torque(self) -> JointVec:
        at = kernel.IO_HEAD + 3 * self.dof + 2
        return tuple(self._io[at : at + self.dof].tolist())

    def fault(self) -> None:
        """A fault reported from outside the step (a driver, a test): counted, latched and held as one
        of the step's own, from the next tick on."""
        self._call(0.0, kernel.PHASE_FAULT, 0)

    # -- what the daemon reads ---------------------------------------------------------------------
    @property
    def mode(self) -> CouplingMode:
        return CouplingMode(int(self._st[kernel.V_MODE]))

    @property
    def holds(self) -> int:
        return int(self._st[kernel.V_HOLDS])

    @property
    def last_hold_reason(self) -> str:
        code = int(self._st[kernel.V_LAST_HOLD])
        return HOLD_NAMES.get(code, "") if code else ""

    @property
    def latched(self) -> bool:
        return bool(self._st[kernel.V_LATCHED] != 0.0)

    @property
    def peer_epoch(self) -> int | None:
        """The epoch of the peer's current session (None before its first state)."""
        current = int(self._st[kernel.V_SESSION])
        return next((e for e, s in self._sessions.items() if s == current), None)

    def link_stats(self) -> dict[str, Any]:
        """LinkReceiver.stats of the peer's stream."""
        st = self._st
        count: dict[str, Any] = {name: int(st[getattr(kernel, "V_" + name.upper())]) for name in (
            "received", "duplicates", "reordered", "too_old", "suspicious", "stale_epoch", "new_sessions", "sessions")}  # fmt: skip
        count["lost"] = int(st[kernel.V_LOST_CLOSED] + st[kernel.V_LOST])
        count["rejected"] = sum(self.rejected_by_reason.values())
        count["rejected_by_reason"] = dict(self.rejected_by_reason)
        return count

    def stats(self) -> dict[str, Any]:
        """PeerCoupling.stats: the link's counters, the mode, holds, reflexes, the egress channel's."""
        st = self._st
        reasons = {r: int(st[kernel.V_REASONS + i + 1]) for i, r in enumerate(HOLD_REASONS)}
        trips = {r: int(st[kernel.V_TRIPS + HOLD_REASONS.index(r) + 1]) for r in REFLEXES}
        last_trip = st[kernel.V_LAST_TRIP_T]
        cause = HOLD_NAMES.get(int(st[kernel.V_LAST_TRIP_CAUSE]), "")
        peer_mode = int(st[kernel.V_PEER_MODE])
        p = self.safety
        return {
            "link": self.link_stats(),
            "mode": self.mode.label,
            "holds": self.holds,
            "hold_reasons": reasons,
            "last_hold_reason": self.last_hold_reason,
            "faults": int(st[kernel.V_FAULTS]),
            "velocity_trips": int(st[kernel.V_VELOCITY_TRIPS]),
            "safety": {
                "latched": self.latched,
                "trips": trips,
                "last_trips": [] if last_trip != last_trip else [{"t": float(last_trip), "cause": cause}],
                "auto_rearms": int(st[kernel.V_AUTO_REARMS]),
                "explicit_rearms": int(st[kernel.V_EXPLICIT_REARMS]),
                "recovery": p.recovery,
            },
            "stalls": int(st[kernel.V_STALLS]),
            "peer_deaths": int(st[kernel.V_PEER_DEATHS]),
            "implausible": int(st[kernel.V_IMPLAUSIBLE]),
            "peer_mode": None if peer_mode < 0 else CouplingMode(peer_mode).label,
            "peer_hold_reason": HOLD_NAMES.get(int(st[kernel.V_PEER_HOLD]), str(int(st[kernel.V_PEER_HOLD]))),
            "egress": self.egress.stats.as_dict(),
            **({"passivity": pc} if (pc := self.passivity_stats()) is not None else {}),
        }


def station_schema(side: str, n: int) -> Schema:
    """The trace row's layout of the ``side``'s station for arms of n joints."""
    return local_schema(n) if side == "local" else remote_schema(n)
