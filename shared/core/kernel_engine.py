"""The kernel engine: a whole two-station scenario in one compiled call (``teleop-sim --engine kernel``).

The stations engine (:func:`teleop.tools.sim.simulate`) steps :class:`~teleop.local_station.station.LocalStation`
and :class:`~teleop.remote_station.station.RemoteStation` in Python, each calling the kernel once a
tick. This module packs a :class:`~teleop.shared.core.scenario.Scenario` into flat arrays and runs
every tick of both stations inside :func:`teleop.shared.model.kernel.run_scenario`, which mirrors
the stations line for line with the kernel's own maths (``coupled``, ``_law_torque``,
``_plant_step`` / ``wall_step``: no second copy of the laws or the dynamics):

* the link (:class:`~teleop.shared.protocol.link.LinkReceiver`: the newest by sequence number,
  the jump guard) and the peer-velocity estimate (:class:`~teleop.shared.protocol.link.StreamDerivative`,
  its low-pass and the ``derivative_time = "receiver"`` rate), the plausibility guard;
* the coupling state machine (:class:`~teleop.shared.core.coupling.PeerCoupling`: waiting, ramp,
  coupled, hold on timeout, stall, velocity, position, coordination, fault, the peer's hold; the
  reflex latch with automatic recovery; Theorem 2's initial history);
* the operator (:func:`~teleop.local_station.station.spring_torque` on the script), the
  disturbances (w, w0, pulses), the remote physics ``"model"`` or ``"fast-wall"``.

The channel is not re-implemented: each direction's egress :class:`~teleop.shared.protocol.channel.DelayLine`
(the scenario's own, seeded as the stations seed it) is fed one message per tick in the same
order, so every draw (jitter, loss, Gilbert-Elliott, duplicates, trace files) is the stations'
draw; its schedule, ``(sender tick, release tick)`` per copy in release order, is all the kernel
replays (:func:`channel_schedule`). The result is the stations engine's trace bit for bit (every
glue operation is the same IEEE operation in the same order around the same compiled functions;
``tests/test_kernel_engine.py`` asserts equality), with the same keys and shapes.

What the engine does not run it refuses (:func:`kernel_engine_supports` says why): the pymunk
world (it cannot be called from compiled code). The numba cache of the engine lives with the
rest of the kernel in ``kernel.py`` (numba's cache is per file: a jitted function in another
file would keep stale code when the kernel changes).

The hybrid engine (:func:`run_hybrid_engine`, ``teleop-sim --engine hybrid``) runs the pymunk
scenarios: the same packed arrays and the same compiled station code, one call of
:func:`teleop.shared.model.kernel.hybrid_tick` a tick (the remote's end of the last tick, the
local's whole tick, the remote's tick up to its plant step), and between the calls the remote
plant (the caller's :class:`~teleop.remote_station.world.ArmWorld`) stepped in Python under the
link torques the kernel left, its bodies' angles and rates, contact force and tau_e written
back, read as the remote station reads them. Its trace too is the stations engine's bit for bit.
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
from teleop.shared.core.coupling import coupling_from_scenario
from teleop.shared.core.scenario import Scenario
from teleop.shared.model import kernel
from teleop.shared.model.laws import HoldLaw, law_gains, saturate
from teleop.shared.protocol.channel import DelayLine
from teleop.shared.protocol.delay import ConstantDelay, SinusoidDelay
from teleop.shared.protocol.loss import NoLoss
from teleop.shared.side import SIDES

__all__ = [
    "ENGINES",
    "BodyPlant",
    "EngineRun",
    "channel_schedule",
    "hybrid_engine_supports",
    "kernel_engine_supports",
    "run_hybrid_engine",
    "run_kernel_engine",
]

ENGINES = ("stations", "kernel", "hybrid", "auto")
"""``teleop-sim --engine``: the Python stations, this module's compiled engine, the compiled stations
around a pymunk world stepped in Python, or the fastest of those that runs the scenario."""

_SCHEDULES: OrderedDict[str, tuple[np.ndarray, ...]] = OrderedDict()
_SCHEDULES_KEPT = 32  # a sweep over gains reuses each channel; 35 s at 1 kHz is ~0.6 MB a direction


def kernel_engine_supports(scenario: Scenario) -> str | None:
    """None when the kernel engine runs ``scenario`` as the stations would, else why not (one line)."""
    if scenario.remote_physics == "pymunk":
        return ('the remote physics is "pymunk" (the pymunk world cannot run in compiled code; '
                'the hybrid engine steps it between compiled ticks, and [remote] physics = "fast-wall" or "model" '
                'run whole in the kernel)')  # fmt: skip
    return _laws_supported(scenario)


def hybrid_engine_supports(scenario: Scenario) -> str | None:
    """None when the hybrid engine runs ``scenario`` as the stations would, else why not (one line)."""
    if scenario.remote_physics != "pymunk":
        return (f'the remote physics is "{scenario.remote_physics}", not "pymunk" (the kernel engine runs it '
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


def _release_ticks(release: np.ndarray, sent: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """The tick each copy leaves at: PeerCoupling.send pops ``release <= t + dt / 2`` at t = j dt."""
    threshold = np.arange(steps, dtype=np.int64) * dt + 0.5 * dt
    return np.maximum(np.searchsorted(threshold, release, side="left"), sent)


def _profile_delays(profile: ConstantDelay | SinusoidDelay, t: np.ndarray) -> np.ndarray:
    """``profile.delay`` at every send time of ``t`` (s), the same operations in the same order."""
    if isinstance(profile, ConstantDelay):
        return np.full(t.shape, float(profile.seconds))
    d = np.full(t.shape, float(profile.offset))
    for a, w, p in profile.terms:
        d += a * np.sin(w * t + p)
    return np.where(d > 0.0, d, 0.0)


def _profile_schedule(profile: ConstantDelay | SinusoidDelay, steps: int, dt: float) -> np.ndarray:
    """:func:`channel_schedule` of a lossless line of a deterministic profile: the profile directly,
    over all ticks at once."""
    sent = np.arange(steps, dtype=np.int64)
    t = sent * dt  # k * dt, as PeerCoupling.send's t
    release = t + _profile_delays(profile, t)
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
    ticks = _release_ticks(release, sent, steps, dt)
    keep = ticks < steps
    return np.ascontiguousarray(np.stack((sent[keep], ticks[keep]), axis=1), dtype=np.int64)


def channel_schedule(line: DelayLine, steps: int, dt: float) -> np.ndarray:
    """What ``line`` releases when one message is pushed at each tick ``k dt`` (k < steps), as
    PeerCoupling.send pushes and pops it: ``(sender tick, release tick)`` int64 (M, 2) in release
    order (ties: push order); copies released after the last tick are left out.

    A lossless line of a deterministic profile (constant or sinusoid, no duplicates, no FIFO hold)
    is evaluated by the profile directly; any other line is fed itself (pushes in the stations'
    order, so its random draws are theirs). Consumes ``line``.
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
        desc = line.describe()
        key = json.dumps([desc, steps, scenario.dt], sort_keys=True, default=str)
        cached = _SCHEDULES.get(key) if "trace" not in key else None
        if cached is None:
            cached = (channel_schedule(line, steps, scenario.dt),)
            if "trace" not in key:
                _SCHEDULES[key] = cached
                while len(_SCHEDULES) > _SCHEDULES_KEPT:
                    _SCHEDULES.popitem(last=False)
        else:
            _SCHEDULES.move_to_end(key)
        out.append(cached[0])
    return out[0], out[1]


def _sinusoids(s: Any) -> list[float]:
    return [s.offset, float(len(s.terms)), *(v for term in s.terms for v in term)]


def _disturbance(scenario: Scenario) -> np.ndarray:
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


def _operator(scenario: Scenario) -> np.ndarray:
    """The ``O_*`` array: K, B, k_h, repeat_period, the set-points (t, q) after alpha and the limit."""
    op = scenario.operator
    points = [v for t, q in op.setpoints for v in (t, *q)]
    head = [op.stiffness, op.damping, op.k_h, op.repeat_period, float(len(op.setpoints))]
    return np.array([*head, *op.alpha, *op.torque_limit, *points], dtype=np.float64)


_PLANT_KIND = {"model": kernel.PLANT_MODEL, "fast-wall": kernel.PLANT_WALL, "pymunk": kernel.PLANT_EXTERNAL}
"""The remote plant's kind in the coupling row (``E_WALL``) by ``[remote] physics``."""


def _side_arrays(scenario: Scenario, side: str) -> dict[str, np.ndarray]:
    """One station's arrays as :class:`~teleop.shared.core.station.Station` packs them."""
    params = scenario.side(side)
    dt, n = scenario.dt, scenario.dof
    coupling = coupling_from_scenario(scenario, side, epoch=1, dt=dt)
    cpar, safety = coupling.params, coupling.safety
    hold_law = HoldLaw(params.theta0, cpar.hold_damping, params.arm.gravity)
    peer = scenario.side("remote" if side == "local" else "local")
    tau_prev = saturate(hold_law.torque(params.q0, params.dq0), params.torque_limit)
    derivative, rate = coupling.derivative, coupling.rate
    cp = np.zeros(kernel.E_HEAD + 8 * n)
    cp[: kernel.E_HEAD] = [
        cpar.link_timeout, cpar.rearm_after, cpar.ramp_time, derivative._span, derivative.tau_s,
        1.0 if cpar.peer_velocity == "sent" else 0.0, cpar.startup_tolerance, cpar.max_ramp_stretch,
        1.0 if cpar.start == "history" else 0.0, cpar.history_horizon,
        1.0 if rate is not None else 0.0, rate._span if rate is not None else 0.0, safety.coordination_error,
        1.0 if safety.recovery == "auto" else 0.0, safety.backoff_s, safety.backoff_factor, safety.max_auto_rearms,
        float(derivative.max_samples if rate is None else max(derivative.max_samples, rate.max_samples)),
        _PLANT_KIND[scenario.remote_physics] if side == "remote" else kernel.PLANT_MODEL,
        (4.0 if side == "local" else 2.0) + 8 * n,
    ]  # fmt: skip
    cp[kernel.E_HEAD :] = [*cpar.velocity_limit, *safety.q_min, *safety.q_max, *peer.q0, *peer.dq0, *tau_prev,
                           *params.q0, *params.dq0]  # fmt: skip
    safety_arr = kernel.pack_safety(
        safety.q_min, safety.q_max, params.torque_limit, soft_margin=safety.soft_margin,
        soft_stiffness=safety.soft_stiffness, soft_damping=safety.soft_damping, max_step=safety.torque_rate * dt,
    )  # fmt: skip
    return {
        "plant": kernel.pack_plant(params.arm),
        "gains": law_gains(scenario.make_law(side)),
        "hold": hold_law.packed.gains,
        "safety": safety_arr,
        "coupling": cp,
    }


def _wall(scenario: Scenario) -> np.ndarray:
    """The fast wall's array as :class:`~teleop.shared.model.contact.WallPlant` packs it (a dummy without one)."""
    if scenario.remote_physics != "fast-wall":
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


def _packed(
    scenario: Scenario, duration: float | None
) -> tuple[int, np.ndarray, np.ndarray, list[dict[str, np.ndarray]]]:
    """What both engines start from: the number of ticks, each direction's channel schedule and
    each side's packed arrays (:func:`_side_arrays`, local then remote)."""
    steps = int(round((duration if duration is not None else scenario.duration) / scenario.dt))
    to_local, to_remote = _schedules(scenario, steps)
    return steps, to_local, to_remote, [_side_arrays(scenario, s) for s in SIDES]


def run_kernel_engine(scenario: Scenario, *, duration: float | None = None) -> EngineRun:
    """Run ``scenario`` in the kernel engine (the caller splits the rows by the stations' schemas).

    ``elapsed_s`` counts everything after the compiled code is loaded: packing, the channel
    schedules and the run. Raises ``ValueError`` with :func:`kernel_engine_supports`'s reason
    when the engine cannot run the scenario.
    """
    why = kernel_engine_supports(scenario)
    if why is not None:
        raise ValueError(f"the kernel engine cannot run {scenario.name}: {why}")
    kernel.warm_engine()
    start = time.perf_counter()
    dt, n = scenario.dt, scenario.dof
    steps, to_local, to_remote, sides = _packed(scenario, duration)
    rows_l = np.zeros((steps, 9 * n + 4))
    rows_r = np.zeros((steps, 8 * n + 6))
    states = np.zeros((2, kernel.V_HEAD + 3 * n + 1))
    kernel.run_scenario(
        steps, dt, *(_stack([s[key] for s in sides]) for key in ("plant", "gains", "hold", "safety", "coupling")),
        _wall(scenario), _disturbance(scenario), _operator(scenario), to_local, to_remote, rows_l, rows_r, states,
    )  # fmt: skip
    counters = {
        str(side): {name: int(states[i, kernel.V_FAULTS + j]) for j, name in enumerate(kernel.ENGINE_STATS)}
        for i, side in enumerate(SIDES)
    }
    return EngineRun(rows_l, rows_r, counters, time.perf_counter() - start)


class BodyPlant(Protocol):
    """What the hybrid engine steps: :class:`~teleop.remote_station.world.ArmWorld`'s
    ``body_state`` and ``body_stepper`` (the bodies' absolute angles and rates; a step from the
    torque on each body)."""

    def body_state(self) -> tuple[float, ...]: ...
    def body_stepper(self, dt: float) -> Callable[[Sequence[float]], tuple[float, ...]]: ...


def run_hybrid_engine(scenario: Scenario, plant: BodyPlant, *, duration: float | None = None) -> EngineRun:
    """Run ``scenario`` in the hybrid engine, ``plant`` its remote arm (the caller's
    :class:`~teleop.remote_station.world.ArmWorld` at the scenario's q0, dq0, as the remote station
    makes it); a result laid out as :func:`run_kernel_engine`'s.

    Each tick is one :func:`kernel.hybrid_tick` call and one step of ``plant.body_stepper(dt)``
    under the link torques it left; what that returns (the bodies' angles and rates, the contact
    force, tau_e) is written back for the next call, which reads q and dq from it as the remote
    station reads ``ArmWorld.q`` and ``dq``. A non-finite plant state is counted as a fault, as
    ``station.plant_failed`` counts it. ``elapsed_s`` as :func:`run_kernel_engine`'s. Raises
    ``ValueError`` with :func:`hybrid_engine_supports`'s reason when the engine cannot run the scenario.
    """
    why = hybrid_engine_supports(scenario)
    if why is not None:
        raise ValueError(f"the hybrid engine cannot run {scenario.name}: {why}")
    kernel.warm_hybrid()
    start = time.perf_counter()
    dt, n = scenario.dt, scenario.dof
    steps, to_local, to_remote, sides = _packed(scenario, duration)
    keys = ("plant", "gains", "hold", "safety", "coupling")
    params = _stack([s[key] for key in keys for s in sides] + [_wall(scenario), _disturbance(scenario),
                                                                _operator(scenario)])  # fmt: skip
    assert params.shape[0] == kernel.H_ROWS
    sched = np.zeros((2 + len(to_local) + len(to_remote), 2), dtype=np.int64)
    sched[1] = (len(to_local), len(to_remote))
    sched[2 : 2 + len(to_local)] = to_local
    sched[2 + len(to_local) :] = to_remote
    rows_l = np.zeros((steps, 9 * n + 4))
    rows_r = np.zeros((steps, 8 * n + 6))
    states = np.zeros((2, kernel.V_HEAD + 3 * n + 1))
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
    counters = {
        str(side): {name: int(states[i, kernel.V_FAULTS + j]) for j, name in enumerate(kernel.ENGINE_STATS)}
        for i, side in enumerate(SIDES)
    }
    return EngineRun(rows_l, rows_r, counters, time.perf_counter() - start)
