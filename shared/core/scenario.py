"""Scenario files (``scenarios/*.toml``): what both stations and the simulator run.

A scenario fixes the arms, initial states, the law and its gains, disturbances, the
operator's script, the wall and the channel of each direction. :func:`load_scenario`
parses and validates it; every error is a :class:`teleop.shared.config.ConfigError` that names
the field. The parsed :class:`Scenario` is frozen; stations are built from it.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from importlib.resources import files
from operator import add
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError, Spec, check, check_keys, convert, field_spec, join, load
from teleop.shared.core.safety import check_torque_limit, fit_joints
from teleop.shared.model.arm import ARM_PRESETS, THETA_NOMINAL_PRESETS, Theta
from teleop.shared.model.chain import GRAVITY, ChainModel, JointVec, n_params
from teleop.shared.model.laws import DelayedFiniteTimeLaw, FiniteTimeLaw, Law, PDdLaw
from teleop.shared.model.signals import Pulse, SetpointScript, Sinusoids
from teleop.shared.side import SIDES

SCENARIO_DIR = Path(str(files("teleop").joinpath("scenarios")))
"""The shipped scenario files (package data of ``teleop``; the repository's ``scenarios/`` in a checkout)."""
DEFAULT_TORQUE_LIMIT = 200.0
"""N m on every joint when a side omits ``torque_limit`` (the paper scenarios' choice); a limit the
hold could not carry gravity with is refused (:func:`teleop.shared.core.safety.check_torque_limit`)."""
LAW_CLASSES: dict[str, type] = {"law1": FiniteTimeLaw, "law2": DelayedFiniteTimeLaw, "pdd": PDdLaw}
LAWS = tuple(LAW_CLASSES)
DIRECTIONS = ("local_to_remote", "remote_to_local")


def _table(raw: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(raw, Mapping):
        raise ConfigError(path, f"expected a table, got {type(raw).__name__}")
    return raw


def _tables(raw: Any, path: str, what: str) -> list[tuple[str, Mapping[str, Any]]]:
    """An array of tables ``[[what]]``: (path, table) of each."""
    if not isinstance(raw, list):
        raise ConfigError(path, f"expected an array of tables [[{what}]]")
    return [(join(path, i), _table(item, join(path, i))) for i, item in enumerate(raw)]


@dataclass(frozen=True, slots=True)
class _Setpoint:
    """One ``[[operator.setpoints]]``: the set-point q holds from t on."""

    t: float = field_spec(unit="s", ge=0.0, help="from when")
    q: JointVec = field_spec(unit="rad", help="joint set-point, one per joint of the local arm")


def _setpoints(raw: Any, path: str, current: Any) -> tuple[tuple[float, JointVec], ...]:
    points: list[tuple[float, JointVec]] = []
    for where, table in _tables(raw, path, "operator.setpoints"):
        point = load(_Setpoint, table, where)
        if points and point.t <= points[-1][0]:
            raise ConfigError(join(where, "t"), f"set-point times must increase (previous {points[-1][0]})")
        points.append((point.t, point.q))
    return tuple(points)


@dataclass(frozen=True, slots=True)
class OperatorParams:
    """The simulated human on the local arm (docs/PAPER.md; the paper's section 3.1 and eq. 3).

    tau_h = sat(K (q_set - q) - B q' + alpha - k_h s_l) once a set-point exists, else 0.
    """

    stiffness: float = field_spec(50.0, unit="N m/rad", ge=0.0, help="K (paper 50)")
    damping: float = field_spec(2.0, unit="N m s/rad", ge=0.0, help="B (paper 2)")
    alpha: JointVec = field_spec((0.0,), unit="N m", broadcast=True, help="bounded non-passive torque alpha_h of "
        "eq. 3 (one number for every joint, or one per joint)")  # fmt: skip
    k_h: float = field_spec(0.0, unit="N m s/rad", ge=0.0, help="the -k_h s_l term of eq. 3")
    torque_limit: JointVec = field_spec((100.0,), unit="N m", ge=1e-6, broadcast=True, help="bound on |tau_h| per "
        "joint: a human is not infinitely strong (one number for every joint, or one per joint)")  # fmt: skip
    setpoints: tuple[tuple[float, JointVec], ...] = field_spec((), parse=_setpoints, help="[[operator.setpoints]] "
        "t (s), q (rad): the script")  # fmt: skip
    repeat_period: float = field_spec(0.0, unit="s", ge=0.0, help="repeat the script with this period (0: once; "
        "more than its span)")  # fmt: skip
    script: SetpointScript = field(init=False, metadata={"config": False})
    """The set-point script (from ``setpoints`` and ``repeat_period``)."""

    def __post_init__(self) -> None:
        check(self)
        points, repeat = self.setpoints, self.repeat_period
        if repeat and points and repeat <= points[-1][0] - points[0][0]:
            raise ConfigError("repeat_period", "must exceed the script's span (last t - first t)")
        object.__setattr__(self, "script", SetpointScript(points, repeat))

    def for_joints(self, n: int, where: str) -> OperatorParams:
        """This operator (the table at ``where``) on an arm of n joints: one-number vectors apply to
        every joint; a vector or set-point of another length is a :class:`ConfigError` naming the field."""
        for k, (_, q) in enumerate(self.setpoints):
            if len(q) != n:
                raise ConfigError(f"{where}.setpoints[{k}].q", f"expected {n} numbers (one per joint), got {len(q)}")
        alpha = fit_joints(self.alpha, n, f"{where}.alpha")
        return replace(self, alpha=alpha, torque_limit=fit_joints(self.torque_limit, n, f"{where}.torque_limit"))


@dataclass(frozen=True, slots=True)
class _Pulse:
    """One ``[[disturbance.pulses]]``: a constant torque on one side over [start, stop)."""

    side: str = field_spec(choices=SIDES, help="which arm")
    start: float = field_spec(unit="s", ge=0.0, help="from")
    stop: float = field_spec(unit="s", help="until (>= start)")
    torque: JointVec = field_spec(unit="N m", help="per joint of that arm")

    def __post_init__(self) -> None:
        check(self)
        if self.stop < self.start:
            raise ConfigError("stop", f"must be >= {self.start}, got {self.stop}")


def _pulses(raw: Any, path: str, current: Any) -> tuple[tuple[str, Pulse], ...]:
    pulses = [load(_Pulse, table, where) for where, table in _tables(raw, path, "disturbance.pulses")]
    return tuple((p.side, Pulse(p.start, p.stop, p.torque)) for p in pulses)


def _sinusoids(raw: Any, path: str, current: Any) -> Sinusoids:
    return Sinusoids.from_config(_table(raw, path), path)


@dataclass(frozen=True, slots=True)
class DisturbanceParams:
    """w_i(t) on each joint, its nominal w_i0(t) known to Law 1, and extra pulses per side."""

    w: Sinusoids = field_spec(Sinusoids(), unit="N m", parse=_sinusoids, help="offset, terms [[a, omega, phase]]")
    w0: Sinusoids = field_spec(Sinusoids(), unit="N m", parse=_sinusoids, help="the nominal w0 Law 1 knows")
    sides: tuple[str, ...] = field_spec(SIDES, choices=SIDES, help="the sides w acts on")
    pulses: tuple[tuple[str, Pulse], ...] = field_spec((), parse=_pulses, help="[[disturbance.pulses]] side, "
        "start, stop (s), torque (N m)")  # fmt: skip

    def on(self, side: str, t: float, n: int) -> JointVec:
        """Disturbance torque on the n joints of ``side`` at time t (N m)."""
        base = self.w(t) if side in self.sides else 0.0
        w = (base,) * n
        for pulse_side, pulse in self.pulses:
            if pulse_side == side and pulse.start <= t < pulse.stop:  # (outside its window a pulse adds 0)
                w = tuple(map(add, w, pulse.torque))
        return w

    def nominal(self, side: str, t: float, n: int) -> JointVec:
        """Nominal w_i0(t) (N m) the controller of ``side`` believes, on its n joints."""
        return ((self.w0(t) if side in self.sides else 0.0),) * n

    def check_joints(self, dofs: Mapping[str, int], where: str) -> None:
        """Every pulse's torque has one entry per joint of its side's arm (``dofs``: side -> n)."""
        for k, (side, pulse) in enumerate(self.pulses):
            n = dofs[side]
            if len(pulse.torque) != n:
                raise ConfigError(f"{where}.pulses[{k}].torque", f"expected {n} numbers (one per joint of the "
                                  f"{side} arm), got {len(pulse.torque)}")  # fmt: skip


@dataclass(frozen=True, slots=True)
class WallParams:
    """A wall normal to x in the remote arm's base frame (``[wall]``; the pymunk world's wall)."""

    x: float = field_spec(unit="m", help="the wall face; the wall occupies x >= x and faces -x")
    friction: float = field_spec(0.3, ge=0.0, help="Coulomb friction coefficient of the contact")
    elasticity: float = field_spec(0.0, ge=0.0, le=1.0, help="restitution coefficient (0: no bounce)")
    y_min: float = field_spec(-2.0, unit="m", help="extent of the face along y: from")
    y_max: float = field_spec(2.0, unit="m", help="to (> y_min)")

    def __post_init__(self) -> None:
        check(self)
        if not self.y_min < self.y_max:
            raise ConfigError("y_max", f"must be > y_min ({self.y_min}), got {self.y_max}")


@dataclass(frozen=True, slots=True)
class PassivityParams:
    """The time-domain passivity layer around the law (``[passivity]``; docs/PASSIVITY.md): per side an
    observer of the energy the coupling creates and a damping that dissipates it, the energy in carried
    in every state packet."""

    enabled: bool = field_spec(False, help="run the layer (off: the law alone, as before)")
    alpha_max: float = field_spec(5000.0, unit="N m s/rad", gt=0.0, help="the largest damping the controller adds")
    velocity_floor: float = field_spec(1e-3, unit="rad/s", gt=0.0, help="the speed below which alpha = -W / (dt "
                                       "v_floor^2): no inf at rest")  # fmt: skip
    per_joint: bool = field_spec(True, help="one observer per joint (false: one for the whole arm)")
    drift_compensation: float = field_spec(0.0, unit="N m/rad", ge=0.0, help="stiffness of the spring on e added "
                                           "while the observer has a surplus (0: off)")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True, slots=True)
class _Link:
    """One link of an inline arm (``links = [{length =, mass =, com =, inertia =}, ...]``, base to tip)."""

    length: float = field_spec(unit="m", ge=1e-3, help="link length")
    mass: float = field_spec(unit="kg", ge=1e-6, help="link mass")
    inertia: float = field_spec(unit="kg m^2", ge=1e-9, help="inertia about the centre of mass")
    com: float | None = field_spec(None, unit="m", ge=0.0, help="joint to centre of mass (default: mid-link)")
    friction: float = field_spec(0.0, unit="N m s/rad", ge=0.0, help="viscous friction of the joint")

    def __post_init__(self) -> None:
        check(self)
        if self.com is not None and self.com > self.length:
            raise ConfigError("com", "centre of mass beyond the link's end")


def _links(raw: Any, path: str, current: Any) -> tuple[_Link, ...]:
    links = tuple(load(_Link, table, where) for where, table in _tables(raw, path, "links"))
    if not links:
        raise ConfigError(path, "an arm needs at least one link")
    return links


@dataclass(frozen=True, slots=True)
class _ArmTable:
    """An arm given by its parameters instead of a preset (``[<side>.arm]``): a list of links, or the
    per-link vectors m, inertia, length (and com), one entry per link."""

    links: tuple[_Link, ...] = field_spec((), parse=_links, help="[{length, mass, inertia, com, friction}, ...] "
        "base to tip")  # fmt: skip
    m: JointVec = field_spec((), unit="kg", ge=1e-6, help="link masses (instead of links)")
    inertia: JointVec = field_spec((), unit="kg m^2", ge=1e-9, help="link inertias about their centres of mass")
    length: JointVec = field_spec((), unit="m", ge=1e-3, help="link lengths")
    com: JointVec | None = field_spec(None, unit="m", ge=0.0, help="joint to centre of mass (default: mid-link)")
    gravity: float = field_spec(GRAVITY, unit="m/s^2", ge=0.0, help="gravitational acceleration")

    def __post_init__(self) -> None:
        check(self)
        if self.links:
            for name in ("m", "inertia", "length", "com"):
                if getattr(self, name):
                    raise ConfigError(name, "give the arm as links or as vectors, not both")
            return
        if not self.length:
            raise ConfigError("links", "missing field (or give the vectors m, inertia, length)")
        n = len(self.length)
        for name in ("m", "inertia", "com"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ConfigError(name, f"expected {n} numbers (one per link, as length), got {len(value)}")
        for i in range(n):
            if self.com is not None and self.com[i] > self.length[i]:
                raise ConfigError(f"com[{i}]", "centre of mass beyond the link's end")

    def arm(self) -> ChainModel:
        links = self.links
        if not links:
            com = self.com if self.com is not None else tuple(v / 2 for v in self.length)
            return ChainModel(length=self.length, mass=self.m, com=com, inertia=self.inertia, gravity=self.gravity)
        columns = {
            name: tuple(getattr(link, name) for link in links) for name in ("length", "mass", "inertia", "friction")
        }
        com = tuple(link.length / 2 if link.com is None else link.com for link in links)
        return ChainModel(**columns, com=com, gravity=self.gravity)


def _preset(presets: Mapping[str, Any], raw: str, path: str) -> Any:
    if raw not in presets:
        raise ConfigError(path, f"unknown preset {raw!r} (known: {', '.join(presets)})")
    return presets[raw]


def _arm(raw: Any, path: str, current: Any) -> ChainModel:
    if isinstance(raw, str):
        return _preset(ARM_PRESETS, raw, path)
    return load(_ArmTable, _table(raw, path), path).arm()


THETA_MODEL = "model"
"""``theta0 = "model"``: the controller believes the arm's true Theta (a perfectly known model)."""


def _theta(raw: Any, path: str, current: Any) -> Theta:
    """A preset's name, ``"model"`` (resolved by :class:`SideParams`: the empty tuple) or the numbers."""
    if raw == THETA_MODEL:
        return ()
    if isinstance(raw, str):
        return _preset(THETA_NOMINAL_PRESETS, raw, path)
    return tuple(convert(_THETA, tuple, raw, path))


_THETA = Spec()


@dataclass(frozen=True, slots=True)
class SideParams:
    """One arm (``[local]`` / ``[remote]``): its true physical parameters, the controller's
    Theta0, initial state, limits. ``arm`` defaults to the side's paper preset, ``theta0`` to the
    preset of the same name when the arm is a named preset that has one, else ``"model"``.
    Every joint vector has one entry per link of the arm (n); a wrong length names the field."""

    arm: ChainModel = field_spec(parse=_arm, help="a preset (paper_local, paper_remote, ...) or a table: links = "
        "[{length, mass, inertia, com, friction}, ...], or the vectors m, inertia, length, com; gravity")  # fmt: skip
    theta0: Theta = field_spec(parse=_theta, help="the controller's nominal Theta0: a preset, \"model\" (the arm's "
        "own) or n (n + 3) / 2 numbers (K1, b12, ..., Kn, a1, ..., an; the paper's T1..T5 for n = 2)")  # fmt: skip
    q0: JointVec = field_spec(unit="rad", help="initial joint positions, one per joint")
    dq0: JointVec = field_spec((0.0,), unit="rad/s", broadcast=True, help="initial joint velocities (one number "
        "for every joint, or one per joint)")  # fmt: skip
    torque_limit: JointVec = field_spec((DEFAULT_TORQUE_LIMIT,), unit="N m", ge=1e-6, broadcast=True, help="per "
        "joint (one number for every joint, or one per joint); must carry gravity")  # fmt: skip
    physics: str = field_spec("pymunk", choices=("pymunk", "model", "fast-wall"), help="remote side: the pymunk "
        "world with the wall, the Euler-Lagrange model (no wall), or the model against a compiled penalty wall "
        "(fast-wall: the same wall, for speed)")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)
        n = self.arm.n
        if len(self.q0) != n:
            raise ConfigError("q0", f"expected {n} numbers (one per joint of the {n}-link arm), got {len(self.q0)}")
        object.__setattr__(self, "dq0", fit_joints(self.dq0, n, "dq0"))
        object.__setattr__(self, "torque_limit", fit_joints(self.torque_limit, n, "torque_limit"))
        if self.theta0 == ():
            object.__setattr__(self, "theta0", tuple(float(v) for v in self.arm.theta))
        if len(self.theta0) != n_params(n):
            raise ConfigError("theta0", f"expected {n_params(n)} numbers for the {n}-link arm (n (n + 3) / 2), "
                              f"got {len(self.theta0)}")  # fmt: skip
        check_torque_limit(self.torque_limit, self.arm, "")

    @property
    def dof(self) -> int:
        """Number of joints n of this side's arm."""
        return self.arm.n


def _side(side: str) -> Any:
    def parse(raw: Any, path: str, current: Any) -> SideParams:
        table = _table(raw, path)
        preset = f"paper_{side}"
        arm = table.get("arm", preset)
        theta = arm if isinstance(arm, str) and arm in THETA_NOMINAL_PRESETS else THETA_MODEL
        return load(SideParams, {"arm": preset, "theta0": theta, **table}, path)

    return parse


def _sub_tables(names: tuple[str, ...]) -> Any:
    """A table of named sub-tables (``[gains.law2]``, ``[channel.local_to_remote]``), read later."""

    def parse(raw: Any, path: str, current: Any) -> Mapping[str, Any]:
        table = _table(raw, path)
        check_keys(table, set(names), path)
        for name in table:
            _table(table[name], join(path, name))
        return table

    return parse


def _any_table(raw: Any, path: str, current: Any) -> Mapping[str, Any]:
    return _table(raw, path)


@dataclass(frozen=True, slots=True)
class Scenario:
    """A parsed scenario file (:func:`parse_scenario`; each field's key in the TOML below). ``gains``,
    ``channel`` and ``station`` keep their TOML tables: the laws and channels are built (and checked
    at load) from them, the station settings by the daemons and the simulator."""

    path: str = field(metadata={"config": False})
    duration: float = field_spec(key="scenario.duration", unit="s", gt=0.0, help="how long the run lasts")
    law: str = field_spec(key="scenario.law", choices=LAWS, help="the control law of both stations")
    local: SideParams = field_spec(key="local", parse=_side("local"), help="the master arm")
    remote: SideParams = field_spec(key="remote", parse=_side("remote"), help="the slave arm")
    name: str = field_spec("", key="scenario.name", help="default: the file's stem")
    description: str = field_spec("", key="scenario.description", help="one line on what it shows")
    dt: float = field_spec(0.001, key="scenario.dt", unit="s", ge=1e-5, le=0.05, help="plant and tick step")
    seed: int = field_spec(0, key="scenario.seed", ge=0, help="seeds the channels' randomness")
    gains: Mapping[str, Any] = field_spec(default_factory=dict, parse=_sub_tables(LAWS), help="[gains.<law>]: "
        "the law's gains (missing ones keep the paper's)")  # fmt: skip
    disturbance: DisturbanceParams = field_spec(DisturbanceParams(), help="w(t), w0(t), pulses")
    operator: OperatorParams = field_spec(OperatorParams(), help="the simulated human on the local arm")
    wall: WallParams | None = field_spec(None, help="the wall the remote end effector meets (none when absent)")
    passivity: PassivityParams = field_spec(PassivityParams(), help="the energy guard around the law (TDPA)")
    channel: Mapping[str, Any] = field_spec(default_factory=dict, parse=_sub_tables(DIRECTIONS), help="[channel."
        "<direction>]: delay, jitter, loss (teleop.shared.protocol.channel)")  # fmt: skip
    station: Mapping[str, Any] = field_spec(default_factory=dict, parse=_any_table, help="[station]: the "
        "daemons' settings (teleop.shared.runtime.daemon)")  # fmt: skip

    def __post_init__(self) -> None:
        check(self)
        if not self.name:
            object.__setattr__(self, "name", Path(self.path).stem)
        n_local, n_remote = self.local.dof, self.remote.dof
        if n_local != n_remote:
            raise ConfigError("remote.arm", f"has {n_remote} joints, the local arm {n_local}: both arms of a "
                              "bilateral pair need the same number of joints")  # fmt: skip
        object.__setattr__(self, "operator", self.operator.for_joints(n_local, "operator"))
        self.disturbance.check_joints({"local": n_local, "remote": n_remote}, "disturbance")
        for side in SIDES:  # build once so bad gains fail at load time, naming the field
            self.make_law(side)

    @property
    def dof(self) -> int:
        """Number of joints n of both arms (checked equal at load)."""
        return self.local.dof

    def side(self, side: str) -> SideParams:
        """``local`` or ``remote``."""
        return self.local if side == "local" else self.remote

    def make_law(self, side: str) -> Law:
        """The control law of ``side`` with this scenario's gains (validated at load)."""
        return build_law(self.law, self.gains, self.side(side))


SCENARIO_GIVEN = ("theta0", "torque_limit", "gravity", "name")
"""Fields of a law that come from the scenario's side, not from ``[gains.<law>]``."""
EXPONENTS = {"sigma", "rho", "beta"}
POSITIVE = {"e0", "eps", "theta_threshold"}
_EXPONENT = Spec(gt=0.0, lt=1.0)
_POSITIVE = Spec(gt=0.0)
_GAIN = Spec(ge=0.0)


def law_gains(name: str) -> tuple[str, ...]:
    """The gains of law ``name`` a scenario may set: its dataclass fields (the law's defaults apply)."""
    return tuple(f.name for f in fields(LAW_CLASSES[name]) if f.init and f.name not in SCENARIO_GIVEN)


def build_law(name: str, gains: Mapping[str, Any], side: SideParams) -> Law:
    """Law ``name`` with gains from ``[gains.<name>]`` (missing ones keep the paper's defaults):
    each >= 0, ``e0``, ``eps``, ``theta_threshold`` > 0, the exponents in (0, 1)."""
    where = f"gains.{name}"
    table = _table(gains.get(name, {}), where)
    check_keys(table, set(law_gains(name)), where)
    kwargs: dict[str, float] = {}
    for key, value in table.items():
        spec = _EXPONENT if key in EXPONENTS else _POSITIVE if key in POSITIVE else _GAIN
        kwargs[key] = convert(spec, float, value, join(where, key))
    common = {"theta0": side.theta0, "torque_limit": side.torque_limit, "gravity": side.arm.gravity}
    return LAW_CLASSES[name](**common, **kwargs)


def parse_scenario(doc: Mapping[str, Any], *, path: str = "<memory>") -> Scenario:
    """Validate a scenario document (the TOML as a dict) into a :class:`Scenario`."""
    return load(Scenario, doc, "", given={"path": path})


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
