"""The kernel and hybrid engines of ``teleop-sim --engine`` (docs/ARCHITECTURE.md): a scenario packed once.

:func:`run_kernel_engine` runs every tick of both stations in one compiled
:func:`teleop.shared.model.kernel.run_scenario` call; :func:`run_hybrid_engine` runs the pymunk
scenarios, one :func:`kernel.hybrid_tick` a tick with the :class:`~teleop.remote_station.world.ArmWorld`
stepped in Python between. The channel is not re-implemented: each egress
:class:`~teleop.shared.protocol.channel.DelayLine` (seeded as the stations seed it) gives its schedule
(:func:`channel_schedule`). Both traces equal the stations engine's bit for bit.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np
from teleop.shared.core.coupling import PeerCoupling, coupling_from_scenario
from teleop.shared.core.scenario import Scenario
from teleop.shared.core.station import pack_torque_path
from teleop.shared.core.trace import column_of, flat_width, local_schema, remote_schema
from teleop.shared.model import kernel
from teleop.shared.model.laws import law_gains
from teleop.shared.protocol.channel import DelayLine
from teleop.shared.protocol.delay import ConstantDelay, SinusoidDelay
from teleop.shared.protocol.loss import NoLoss
from teleop.shared.side import SIDES

ENGINES = ("stations", "kernel", "hybrid", "auto")
"""``teleop-sim --engine``: the daemons' stations (one compiled step each a tick), this module's
compiled engine, the compiled stations around a pymunk world stepped in Python, or the fastest of
those that runs the scenario."""

_SCHEDULES: OrderedDict[str, np.ndarray] = OrderedDict()
_SCHEDULES_KEPT = 32  # a sweep over gains reuses each channel; 35 s at 1 kHz is ~0.6 MB a direction


def kernel_engine_supports(scenario: Scenario) -> str | None:
    """None when the kernel engine runs ``scenario`` as the stations would, else why not (one line)."""
    if scenario.remote.physics == "pymunk":
        return ('the remote physics is "pymunk" (the pymunk world cannot run in compiled code; '
                'the hybrid engine steps it between compiled ticks, and [remote] physics = "fast-wall" or "model" '
                'run whole in the kernel)')  # fmt: skip
    return _laws_supported(scenario)


def hybrid_engine_supports(scenario: Scenario) -> str | None:
    """None when the hybrid engine runs ``scenario`` as the stations would, else why not (one line)."""
    if scenario.remote.physics != "pymunk":
        return (f'the remote physics is "{scenario.remote.physics}", not "pymunk" (the kernel engine runs it '
                "whole, faster)")  # fmt: skip
    return _laws_supported(scenario)


def _laws_supported(scenario: Scenario) -> str | None:
    for side in SIDES:
        law = scenario.make_law(side)
        try:
            law_gains(law)
        except TypeError as exc:
            return f"the {side} law has no kernel form ({exc})"
    return None


def _profile_schedule(profile: ConstantDelay | SinusoidDelay, steps: int, dt: float) -> np.ndarray:
    """:func:`channel_schedule` of a lossless line of a deterministic profile: ``profile.delay`` at
    every send time at once (the same operations in the same order)."""
    sent = np.arange(steps, dtype=np.int64)
    t = sent * dt  # k * dt, as PeerCoupling.send's t
    if isinstance(profile, ConstantDelay):
        d = np.full(t.shape, float(profile.seconds))
    else:
        d = np.full(t.shape, float(profile.offset))
        for a, w, p in profile.terms:
            d += a * np.sin(w * t + p)
        d = np.where(d > 0.0, d, 0.0)
    release = t + d
    order = np.argsort(release, kind="stable")  # ties in push order, as the heap's counter breaks them
    return _pairs(release[order], sent[order], steps, dt)


def _line_schedule(line: DelayLine, steps: int, dt: float) -> np.ndarray:
    """:func:`channel_schedule` by feeding ``line`` itself (its draws, in push order)."""
    for k in range(steps):
        line.push(k * dt, k)
    out = line.pop_ready(math.inf)
    release = np.array([r.release_time for r in out], dtype=np.float64)
    sent = np.array([r.message for r in out], dtype=np.int64)
    return _pairs(release, sent, steps, dt)


def _pairs(release: np.ndarray, sent: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """``(sender tick, release tick)`` of each copy leaving before the last tick: PeerCoupling.send pops
    ``release <= t + dt / 2`` at t = j dt."""
    threshold = np.arange(steps, dtype=np.int64) * dt + 0.5 * dt
    ticks = np.maximum(np.searchsorted(threshold, release, side="left"), sent)
    keep = ticks < steps
    return np.ascontiguousarray(np.stack((sent[keep], ticks[keep]), axis=1), dtype=np.int64)


def channel_schedule(line: DelayLine, steps: int, dt: float) -> np.ndarray:
    """What ``line`` releases when one message is pushed at each tick ``k dt`` (k < steps) and popped as
    PeerCoupling.send pops it: ``(sender tick, release tick)`` int64 (M, 2) in release order (ties: push
    order), without copies released after the last tick. A lossless line of a constant or sinusoid
    profile (no duplicates, no FIFO hold) is evaluated by the profile; any other is fed itself, in the
    stations' order, so its random draws are theirs. Consumes ``line``.
    """
    profile = line.profile
    if (
        isinstance(profile, ConstantDelay | SinusoidDelay)
        and isinstance(line.loss, NoLoss)
        and (line.duplicate == 0.0 and not line.fifo)
    ):
        return _profile_schedule(profile, steps, dt)
    return _line_schedule(line, steps, dt)


def _schedules(scenario: Scenario, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(what reaches the local station, what reaches the remote one): each peer's egress schedule,
    cached by the channel's description (a sweep over gains reuses it; trace files are not cached)."""
    out = []
    for sender in ("remote", "local"):
        line = coupling_from_scenario(scenario, sender, epoch=1, dt=scenario.dt).egress
        key = json.dumps([line.describe(), steps, scenario.dt], sort_keys=True, default=str)
        cached = _SCHEDULES.get(key) if "trace" not in key else None
        if cached is None:
            cached = channel_schedule(line, steps, scenario.dt)
            if "trace" not in key:
                _SCHEDULES[key] = cached
                while len(_SCHEDULES) > _SCHEDULES_KEPT:
                    _SCHEDULES.popitem(last=False)
        else:
            _SCHEDULES.move_to_end(key)
        out.append(cached)
    return out[0], out[1]


def _sinusoids(s: Any) -> list[float]:
    return [s.offset, float(len(s.terms)), *(v for term in s.terms for v in term)]


def disturbance_array(scenario: Scenario) -> np.ndarray:
    """The ``D_*`` array of :func:`kernel.run_scenario`: w, w0, the sides w acts on, the pulses."""
    d = scenario.disturbance
    w, w0 = _sinusoids(d.w), _sinusoids(d.w0)
    pulses: list[float] = [float(len(d.pulses))]
    for side, pulse in d.pulses:
        pulses += [float(SIDES.index(side)), pulse.start, pulse.stop, *pulse.torque]
    head = kernel.D_HEAD
    blocks = [float(head), float(head + len(w)), float(head + len(w) + len(w0))]
    on = [1.0 if side in d.sides else 0.0 for side in SIDES]
    return np.array([*blocks, *on, *w, *w0, *pulses], dtype=np.float64)


def operator_array(scenario: Scenario) -> np.ndarray:
    """The ``O_*`` array: K, B, k_h, repeat_period, the set-points (t, q) after alpha and the limit."""
    op = scenario.operator
    points = [v for t, q in op.setpoints for v in (t, *q)]
    head = [op.stiffness, op.damping, op.k_h, op.repeat_period, float(len(op.setpoints)), 0.0]
    return np.array([*head, *op.alpha, *op.torque_limit, *points], dtype=np.float64)


_PLANT_KIND = {"model": kernel.PLANT_MODEL, "fast-wall": kernel.PLANT_WALL, "pymunk": kernel.PLANT_EXTERNAL}
"""The remote plant's kind in the coupling row (``E_WALL``) by ``[remote] physics``."""


def side_arrays(scenario: Scenario, side: str, *, dt: float | None = None,
                coupling: PeerCoupling | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """One station's arrays as :class:`~teleop.shared.core.station.Station` packs them, for ticks of
    ``dt`` s (the scenario's by default): ``plant``, ``gains``, ``hold``, ``safety``, ``coupling``;
    the coupling's parameters from ``coupling`` when given (the caller's own, for those ticks)."""
    params = scenario.side(side)
    dt, n = (scenario.dt if dt is None else dt), scenario.dof
    if coupling is None:
        coupling = coupling_from_scenario(scenario, side, epoch=1, dt=dt)
    cpar, safety = coupling.params, coupling.safety
    hold_law, safety_arr, tau_prev = pack_torque_path(coupling, params, dt)
    peer = scenario.side("remote" if side == "local" else "local")
    derivative, rate = coupling.derivative, coupling.rate
    cp = np.zeros(kernel.E_HEAD + 8 * n + kernel.PS_WIDTH)
    cp[: kernel.E_HEAD] = [
        cpar.link_timeout, cpar.rearm_after, cpar.ramp_time, derivative._span, derivative.tau_s,
        1.0 if cpar.peer_velocity == "sent" else 0.0, cpar.startup_tolerance, cpar.max_ramp_stretch,
        1.0 if cpar.start == "history" else 0.0, cpar.history_horizon,
        1.0 if rate is not None else 0.0, rate._span if rate is not None else 0.0, safety.coordination_error,
        1.0 if safety.recovery == "auto" else 0.0, safety.backoff_s, safety.backoff_factor, safety.max_auto_rearms,
        float(derivative.max_samples if rate is None else max(derivative.max_samples, rate.max_samples)),
        _PLANT_KIND[scenario.remote.physics] if side == "remote" else kernel.PLANT_MODEL,
        (4.0 if side == "local" else 2.0) + 8 * n,
    ]  # fmt: skip
    cp[kernel.E_HEAD : kernel.E_HEAD + 8 * n] = [*cpar.velocity_limit, *safety.q_min, *safety.q_max, *peer.q0,
                                                 *peer.dq0, *tau_prev, *params.q0, *params.dq0]  # fmt: skip
    pc = scenario.passivity
    peer_schema = remote_schema(n) if side == "local" else local_schema(n)
    cp[kernel.passivity_at(n) :] = [1.0 if pc.enabled else 0.0, pc.alpha_max, pc.velocity_floor,
                                    1.0 if pc.per_joint else 0.0, pc.drift_compensation, dt,
                                    column_of(peer_schema, "E_in_" + ("r" if side == "local" else "l"))]  # fmt: skip
    return {
        "plant": kernel.pack_plant(params.arm),
        "gains": law_gains(scenario.make_law(side)),
        "hold": hold_law.packed.gains,
        "safety": safety_arr,
        "coupling": cp,
    }


def wall_array(scenario: Scenario) -> np.ndarray:
    """The fast wall's array as :class:`~teleop.shared.model.contact.WallPlant` packs it (a dummy without one)."""
    if scenario.remote.physics != "fast-wall":
        return np.zeros(kernel.W_HEAD + scenario.dof)
    from teleop.shared.model.contact import WallPlant

    side = scenario.remote
    return WallPlant(side.arm, side.q0, side.dq0, wall=scenario.wall)._wall.copy()


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    width = max(len(r) for r in rows)
    out = np.zeros((len(rows), width))
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


class EngineRun(NamedTuple):
    """What :func:`run_kernel_engine` produced: each station's trace rows (laid out as
    ``local_schema(n)`` / ``remote_schema(n)`` of the stations), counters per side, seconds taken."""

    rows_local: np.ndarray
    rows_remote: np.ndarray
    counters: dict[str, dict[str, int]]
    elapsed_s: float


class _Packed(NamedTuple):
    """What both engines start from: the number of ticks, each direction's channel schedule, each
    side's packed arrays (:func:`side_arrays`, local then remote) and the arrays the run fills."""

    steps: int
    to_local: np.ndarray
    to_remote: np.ndarray
    sides: list[dict[str, np.ndarray]]
    rows_l: np.ndarray
    rows_r: np.ndarray
    states: np.ndarray


def _packed(scenario: Scenario, duration: float | None) -> _Packed:
    steps, n = int(round((duration if duration is not None else scenario.duration) / scenario.dt)), scenario.dof
    to_local, to_remote = _schedules(scenario, steps)
    rows_l, rows_r = np.zeros((steps, flat_width(local_schema(n)))), np.zeros((steps, flat_width(remote_schema(n))))
    sides = [side_arrays(scenario, s) for s in SIDES]
    return _Packed(steps, to_local, to_remote, sides, rows_l, rows_r, np.zeros((2, kernel.state_width(n))))


def _finish(p: _Packed, start: float) -> EngineRun:
    """The run's result: the rows, each side's counters from the final states, the seconds since ``start``."""
    stats = tuple(enumerate(kernel.ENGINE_STATS))
    counters = {
        str(side): {name: int(p.states[i, kernel.V_FAULTS + j]) for j, name in stats} for i, side in enumerate(SIDES)
    }
    return EngineRun(p.rows_l, p.rows_r, counters, time.perf_counter() - start)


def run_kernel_engine(scenario: Scenario, *, duration: float | None = None) -> EngineRun:
    """Run ``scenario`` in the kernel engine (the caller splits the rows by the stations' schemas);
    ``elapsed_s`` counts packing, the channel schedules and the run, not loading the compiled code.
    Raises ``ValueError`` with :func:`kernel_engine_supports`'s reason when it cannot run the scenario.
    """
    why = kernel_engine_supports(scenario)
    if why is not None:
        raise ValueError(f"the kernel engine cannot run {scenario.name}: {why}")
    kernel.warm_engine()
    start = time.perf_counter()
    p = _packed(scenario, duration)
    packed = (_stack([s[key] for s in p.sides]) for key in ("plant", "gains", "hold", "safety", "coupling"))
    kernel.run_scenario(
        p.steps, scenario.dt, *packed, wall_array(scenario), disturbance_array(scenario), operator_array(scenario), p.to_local,
        p.to_remote, p.rows_l, p.rows_r, p.states,
    )  # fmt: skip
    return _finish(p, start)


class BodyPlant(Protocol):
    """What the hybrid engine steps: :class:`~teleop.remote_station.world.ArmWorld`'s ``body_state`` and
    ``body_stepper``."""

    def body_state(self) -> tuple[float, ...]: ...
    def body_stepper(self, dt: float) -> Callable[[Sequence[float]], tuple[float, ...]]: ...


def run_hybrid_engine(scenario: Scenario, plant: BodyPlant, *, duration: float | None = None) -> EngineRun:
    """Run ``scenario`` in the hybrid engine, ``plant`` its remote arm (an
    :class:`~teleop.remote_station.world.ArmWorld` at the scenario's q0, dq0); a result as
    :func:`run_kernel_engine`'s. Each tick is one :func:`kernel.hybrid_tick` call and one step of
    ``plant.body_stepper(dt)`` under the link torques it left, whose result (angles, rates, contact force,
    tau_e) is written back for the next call. Raises ``ValueError`` with :func:`hybrid_engine_supports`'s reason.
    """
    why = hybrid_engine_supports(scenario)
    if why is not None:
        raise ValueError(f"the hybrid engine cannot run {scenario.name}: {why}")
    kernel.warm_hybrid()
    start = time.perf_counter()
    dt, n = scenario.dt, scenario.dof
    p = _packed(scenario, duration)
    steps, to_local, to_remote, sides, rows_l, rows_r, states = p
    keys = ("plant", "gains", "hold", "safety", "coupling")
    params = _stack([s[key] for key in keys for s in sides] + [wall_array(scenario), disturbance_array(scenario),
                                                                operator_array(scenario)])  # fmt: skip
    assert params.shape[0] == kernel.H_ROWS
    head = np.array([(0, 0), (len(to_local), len(to_remote))], dtype=np.int64)
    sched = np.concatenate((head, to_local, to_remote))
    hold_hist = np.zeros((2, steps))
    work = np.zeros((2, kernel.hybrid_work_width(n)))
    cap = max(int(s["coupling"][kernel.E_MAX_SAMPLES]) + 2 for s in sides)
    rings = np.zeros((2, cap, n + 3))
    io = np.zeros(4 * n + 2)
    io[: 2 * n] = plant.body_state()
    tick, advance = kernel.hybrid_tick, plant.body_stepper(dt)
    write, read = struct.Struct(f"{3 * n + 2}d").pack_into, struct.Struct(f"{n}d").unpack_from  # ~0.3 us each
    buf, net_at = io.data, (3 * n + 2) * io.itemsize  # the memoryview of io
    for k in range(steps):
        tick(k, steps, dt, params, sched, rows_l, rows_r, states, hold_hist, work, rings, io)
        write(buf, 0, *advance(read(buf, net_at)))
    tick(steps, steps, dt, params, sched, rows_l, rows_r, states, hold_hist, work, rings, io)
    return _finish(p, start)
