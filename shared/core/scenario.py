"""Scenario files (``scenarios/*.toml``): what both stations and the simulator run.

A scenario fixes the arms, initial states, the law and its gains, disturbances, the
operator's script, the wall and the channel of each direction. :func:`load_scenario`
parses and validates it; every error is a :class:`teleop.shared.config.ConfigError` that names
the field. The parsed :class:`Scenario` is frozen; stations are built from it.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

from teleop.shared.config import (
    ConfigError,
    check_keys,
    get_float,
    get_int,
    get_str,
    get_table,
    get_vector,
    join,
)
from teleop.shared.core.safety import check_torque_limit
from teleop.shared.model.arm import ARM_PRESETS, THETA_NOMINAL_PRESETS, ArmParams, Theta, Vec2
from teleop.shared.model.laws import DelayedFiniteTimeLaw, FiniteTimeLaw, Law, PDdLaw
from teleop.shared.model.signals import Pulse, SetpointScript, Sinusoids
from teleop.shared.side import SIDES

SCENARIO_DIR = Path(str(files("teleop").joinpath("scenarios")))
"""The shipped scenario files (package data of ``teleop``; the repository's ``scenarios/`` in a checkout)."""
DEFAULT_TORQUE_LIMIT = (200.0, 200.0)
"""N m per joint when a side omits ``torque_limit`` (the paper scenarios' choice); a limit the
hold could not carry gravity with is refused (:func:`teleop.shared.core.safety.check_torque_limit`)."""
LAWS = ("law1", "law2", "pdd")


@dataclass(frozen=True, slots=True)
class OperatorParams:
    """The simulated human on the local arm (docs/PAPER.md; the paper's section 3.1 and eq. 3).

    tau_h = sat(K (q_set - q) - B q' + alpha - k_h s_l) once a set-point exists, else 0.

    Attributes:
        stiffness: K (N m/rad); paper 50.
        damping: B (N m s/rad); paper 2.
        alpha: bounded non-passive torque alpha_h of eq. 3 (N m), default zero.
        k_h: the -k_h s_l term of eq. 3 (N m s/rad), default zero.
        torque_limit: bound on |tau_h| per joint (N m): a human is not infinitely strong.
        script: the set-point script.
    """

    stiffness: float
    damping: float
    alpha: Vec2
    k_h: float
    torque_limit: Vec2
    script: SetpointScript


@dataclass(frozen=True, slots=True)
class DisturbanceParams:
    """w_i(t) on each joint, its nominal w_i0(t) known to Law 1, and extra pulses per side."""

    w: Sinusoids
    w0: Sinusoids
    sides: tuple[str, ...]
    pulses: tuple[tuple[str, Pulse], ...]

    def on(self, side: str, t: float) -> Vec2:
        """Disturbance torque on ``side`` at time t (N m)."""
        base = self.w(t) if side in self.sides else 0.0
        w = (base, base)
        for pulse_side, pulse in self.pulses:
            if pulse_side == side:
                p = pulse(t)
                w = (w[0] + p[0], w[1] + p[1])
        return w

    def nominal(self, side: str, t: float) -> Vec2:
        """Nominal w_i0(t) (N m) the controller of ``side`` believes."""
        v = self.w0(t) if side in self.sides else 0.0
        return (v, v)


@dataclass(frozen=True, slots=True)
class WallConfig:
    """A wall normal to x at ``x`` (m, remote base frame) with Coulomb ``friction``."""

    x: float
    friction: float
    elasticity: float


@dataclass(frozen=True, slots=True)
class SideParams:
    """One arm: its true physical parameters, the controller's Theta0, initial state, limits."""

    arm: ArmParams
    theta0: Theta
    q0: Vec2
    dq0: Vec2
    torque_limit: Vec2


@dataclass(frozen=True, slots=True)
class Scenario:
    """A parsed scenario file. ``raw`` keeps the TOML tables for the channel and the world."""

    name: str
    path: str
    duration: float
    dt: float
    seed: int
    law: str
    local: SideParams
    remote: SideParams
    remote_physics: str
    gains: Mapping[str, Any]
    disturbance: DisturbanceParams
    operator: OperatorParams
    wall: WallConfig | None
    channel: Mapping[str, Any]
    station: Mapping[str, Any] = field(default_factory=dict)

    def make_law(self, side: str) -> Law:
        """The control law of ``side`` with this scenario's gains (validated at load)."""
        return build_law(self.law, self.gains, self.local if side == "local" else self.remote)


def _theta(table: Mapping[str, Any], where: str, default: str) -> Theta:
    value = table.get("theta0", default)
    if isinstance(value, str):
        if value not in THETA_NOMINAL_PRESETS:
            raise ConfigError(
                join(where, "theta0"), f"unknown preset {value!r} (known: {', '.join(THETA_NOMINAL_PRESETS)})"
            )
        return THETA_NOMINAL_PRESETS[value]
    v = get_vector(table, "theta0", where, length=5)
    return (v[0], v[1], v[2], v[3], v[4])


def _arm(table: Mapping[str, Any], where: str, default: str) -> ArmParams:
    value = table.get("arm", default)
    if isinstance(value, str):
        if value not in ARM_PRESETS:
            raise ConfigError(join(where, "arm"), f"unknown preset {value!r} (known: {', '.join(ARM_PRESETS)})")
        return ARM_PRESETS[value]
    sub = get_table(table, "arm", where)
    path = join(where, "arm")
    check_keys(sub, {"m", "inertia", "length", "com", "gravity"}, path)
    m = get_vector(sub, "m", path, length=2, min_value=1e-6)
    inertia = get_vector(sub, "inertia", path, length=2, min_value=1e-9)
    length = get_vector(sub, "length", path, length=2, min_value=1e-3)
    com = get_vector(sub, "com", path, length=2, default=(length[0] / 2, length[1] / 2), min_value=0.0)
    for i in range(2):
        if com[i] > length[i]:
            raise ConfigError(join(join(path, "com"), i), "centre of mass beyond the link's end")
    gravity = get_float(sub, "gravity", path, default=9.8, min_value=0.0)
    return ArmParams(m[0], m[1], inertia[0], inertia[1], length[0], length[1], com[0], com[1], gravity)


def _side(doc: Mapping[str, Any], side: str) -> SideParams:
    table = get_table(doc, side, "", required=True)
    allowed = {"arm", "theta0", "q0", "dq0", "torque_limit", "physics"}
    check_keys(table, allowed, side)
    preset = f"paper_{side}"
    arm = _arm(table, side, preset)
    limit = get_vector(table, "torque_limit", side, length=2, default=DEFAULT_TORQUE_LIMIT, min_value=1e-6)
    check_torque_limit((limit[0], limit[1]), arm, side)
    q0 = get_vector(table, "q0", side, length=2)
    dq0 = get_vector(table, "dq0", side, length=2, default=(0.0, 0.0))
    return SideParams(arm, _theta(table, side, preset), (q0[0], q0[1]), (dq0[0], dq0[1]), (limit[0], limit[1]))


LAW_FIELDS: dict[str, set[str]] = {
    "law1": {"lam", "k_t", "k_s", "sigma", "rho", "gamma", "theta_threshold", "d", "eps", "e0", "s0"},
    "law2": {"lam", "k_t", "k_s", "k_d", "beta", "gamma", "theta_threshold", "s0"},
    "pdd": {"k_p", "b"},
}
EXPONENTS = {"sigma", "rho", "beta"}


def build_law(name: str, gains: Mapping[str, Any], side: SideParams) -> Law:
    """Law ``name`` with gains from ``[gains.<name>]`` (missing ones keep the paper's defaults)."""
    where = f"gains.{name}"
    table = get_table(gains, name, "gains")
    check_keys(table, LAW_FIELDS[name], where)
    kwargs: dict[str, float] = {}
    for key in table:
        if key in EXPONENTS:
            kwargs[key] = get_float(table, key, where, min_value=0.0, max_value=1.0, min_exclusive=True)
            if kwargs[key] >= 1.0:
                raise ConfigError(join(where, key), "exponent must be in (0, 1)")
        else:
            kwargs[key] = get_float(
                table, key, where, min_value=0.0, min_exclusive=key in ("e0", "eps", "theta_threshold")
            )
    common = {"theta0": side.theta0, "torque_limit": side.torque_limit, "gravity": side.arm.gravity}
    if name == "law1":
        return FiniteTimeLaw(**common, **kwargs)  # type: ignore[arg-type,unused-ignore]
    if name == "law2":
        return DelayedFiniteTimeLaw(**common, **kwargs)  # type: ignore[arg-type,unused-ignore]
    return PDdLaw(**common, **kwargs)  # type: ignore[arg-type,unused-ignore]


def _disturbance(doc: Mapping[str, Any]) -> DisturbanceParams:
    where = "disturbance"
    table = get_table(doc, where, "")
    check_keys(table, {"w", "w0", "sides", "pulses"}, where)
    w = Sinusoids.from_config(get_table(table, "w", where), join(where, "w"))
    w0 = Sinusoids.from_config(get_table(table, "w0", where), join(where, "w0"))
    sides = table.get("sides", list(SIDES))
    if not isinstance(sides, list) or any(s not in SIDES for s in sides):
        raise ConfigError(join(where, "sides"), f"expected a list drawn from {SIDES}")
    pulses = []
    raw = table.get("pulses", [])
    if not isinstance(raw, list):
        raise ConfigError(join(where, "pulses"), "expected an array of tables [[disturbance.pulses]]")
    for i, item in enumerate(raw):
        path = join(join(where, "pulses"), i)
        if not isinstance(item, Mapping):
            raise ConfigError(path, "expected a table")
        check_keys(item, {"side", "start", "stop", "torque"}, path)
        side = get_str(item, "side", path, choices=SIDES)
        start = get_float(item, "start", path, min_value=0.0)
        stop = get_float(item, "stop", path, min_value=start)
        torque = get_vector(item, "torque", path, length=2)
        pulses.append((side, Pulse(start, stop, (torque[0], torque[1]))))
    return DisturbanceParams(w, w0, tuple(sides), tuple(pulses))


def _operator(doc: Mapping[str, Any]) -> OperatorParams:
    where = "operator"
    table = get_table(doc, where, "")
    check_keys(table, {"stiffness", "damping", "alpha", "k_h", "torque_limit", "setpoints", "repeat_period"}, where)
    points = []
    raw = table.get("setpoints", [])
    if not isinstance(raw, list):
        raise ConfigError(join(where, "setpoints"), "expected an array of tables [[operator.setpoints]]")
    last = -1.0
    for i, item in enumerate(raw):
        path = join(join(where, "setpoints"), i)
        if not isinstance(item, Mapping):
            raise ConfigError(path, "expected a table with t and q")
        check_keys(item, {"t", "q"}, path)
        t = get_float(item, "t", path, min_value=0.0)
        if t <= last:
            raise ConfigError(join(path, "t"), f"set-point times must increase (previous {last})")
        last = t
        q = get_vector(item, "q", path, length=2)
        points.append((t, (q[0], q[1])))
    alpha = get_vector(table, "alpha", where, length=2, default=(0.0, 0.0))
    limit = get_vector(table, "torque_limit", where, length=2, default=(100.0, 100.0), min_value=1e-6)
    repeat = get_float(table, "repeat_period", where, default=0.0, min_value=0.0)
    if repeat and points and repeat <= points[-1][0] - points[0][0]:
        raise ConfigError(join(where, "repeat_period"), "must exceed the script's span (last t - first t)")
    return OperatorParams(
        stiffness=get_float(table, "stiffness", where, default=50.0, min_value=0.0),
        damping=get_float(table, "damping", where, default=2.0, min_value=0.0),
        alpha=(alpha[0], alpha[1]),
        k_h=get_float(table, "k_h", where, default=0.0, min_value=0.0),
        torque_limit=(limit[0], limit[1]),
        script=SetpointScript(tuple(points), repeat),
    )


def _wall(doc: Mapping[str, Any]) -> WallConfig | None:
    if "wall" not in doc:
        return None
    table = get_table(doc, "wall", "")
    check_keys(table, {"x", "friction", "elasticity"}, "wall")
    return WallConfig(
        x=get_float(table, "x", "wall"),
        friction=get_float(table, "friction", "wall", default=0.3, min_value=0.0),
        elasticity=get_float(table, "elasticity", "wall", default=0.0, min_value=0.0, max_value=1.0),
    )


TOP_LEVEL = {"scenario", "local", "remote", "gains", "disturbance", "operator", "wall", "channel", "station"}


def parse_scenario(doc: Mapping[str, Any], *, path: str = "<memory>") -> Scenario:
    """Validate a scenario document (the TOML as a dict) into a :class:`Scenario`."""
    check_keys(doc, TOP_LEVEL, "")
    head = get_table(doc, "scenario", "", required=True)
    check_keys(head, {"name", "duration", "dt", "seed", "law", "description"}, "scenario")
    law = get_str(head, "law", "scenario", choices=LAWS)
    local, remote = _side(doc, "local"), _side(doc, "remote")
    remote_physics = get_str(
        get_table(doc, "remote", ""), "physics", "remote", default="pymunk", choices=("pymunk", "model")
    )
    gains = get_table(doc, "gains", "")
    check_keys(gains, set(LAWS), "gains")
    channel = get_table(doc, "channel", "")
    check_keys(channel, {"local_to_remote", "remote_to_local"}, "channel")
    scenario = Scenario(
        name=get_str(head, "name", "scenario", default=Path(path).stem),
        path=path,
        duration=get_float(head, "duration", "scenario", min_value=0.0, min_exclusive=True),
        dt=get_float(head, "dt", "scenario", default=0.001, min_value=1e-5, max_value=0.05),
        seed=get_int(head, "seed", "scenario", default=0, min_value=0),
        law=law,
        local=local,
        remote=remote,
        remote_physics=remote_physics,
        gains=gains,
        disturbance=_disturbance(doc),
        operator=_operator(doc),
        wall=_wall(doc),
        channel=channel,
        station=get_table(doc, "station", ""),
    )
    for side in SIDES:  # build once so bad gains fail at load time, naming the field
        scenario.make_law(side)
    return scenario


def resolve_scenario_path(name_or_path: str) -> Path:
    """A path as given, or ``scenarios/<name>.toml`` for a bare name."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists():
        return candidate
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str) -> Scenario:
    """Read and validate a scenario by name (``paper-law2``) or path."""
    path = resolve_scenario_path(name_or_path)
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml") if "[scenario]" in p.read_text()))
        raise ConfigError("", f"scenario {name_or_path!r} not found (known: {known})")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{path}: not valid TOML: {exc}") from exc
    return parse_scenario(doc, path=str(path))
