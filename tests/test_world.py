"""Tests for remote_station/world.py: the pymunk arm against the Euler-Lagrange arm, and contact.

The 2-DoF checks use the paper's closed-form equations (tests/reference_2dof.py) as the model;
the n-link chain (n = 3) is checked against the chain model (tests/reference_chain.py)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import reference_chain as rc
from reference_2dof import (
    REMOTE_ARM,
    ArmParams,
    Vec2,
    chain_model,
    energy,
    forward_kinematics,
    gravity_torque,
    integrate_rk4,
    jacobian,
    joint_torque_from_force,
)
from teleop.remote_station.world import _WALL_DEPTH, ArmWorld, WallParams, WorldParams
from teleop.shared.config import ConfigError
from teleop.shared.core.scenario import SCENARIO_DIR, parse_scenario
from teleop.shared.model import arm as presets
from teleop.shared.model import chain
from teleop.shared.model.chain import ChainModel

ARM = REMOTE_ARM  # the closed-form model's parameters (m1, l2, ...)
MODEL = presets.REMOTE_ARM  # the same arm as the chain the world is built from
DT = 1e-3  # s, the stations' control period
WALL_X = 0.25  # m, the scenarios' wall (docs/PAPER.md)

Policy = Callable[[Vec2, Vec2], Vec2]


def _gravity(q: Vec2) -> Vec2:
    return gravity_torque(ARM.theta, q, ARM.gravity)


def _reference(q: Vec2, dq: Vec2, policy: Policy, steps: int, sub: int = 4) -> list[Vec2]:
    """Euler-Lagrange arm by RK4 at DT / sub, torque held over each DT (as the world does)."""
    out = []
    h = DT / sub
    for _ in range(steps):
        tau = policy(q, dq)
        for _ in range(sub):
            q, dq = integrate_rk4(ARM, q, dq, tau, h)
        out.append(q)
    return out


def _simulate(world: ArmWorld, policy: Policy, steps: int) -> list[Vec2]:
    out = []
    for _ in range(steps):
        world.step(policy(world.q, world.dq), DT)
        out.append(world.q)
    return out


def ee_position(world: ArmWorld) -> Vec2:
    """Centre of the end-effector circle (m, world frame), from pymunk's pose of the last link."""
    body, tip = world.links[-1], world.arm.length[-1] - world.arm.com[-1]
    p, a = body.position, body.angle
    return (p.x + tip * math.cos(a), p.y + tip * math.sin(a))


def contact_geometry(world: ArmWorld) -> tuple[Vec2 | None, float]:
    """The point of the wall nearest the end-effector centre (m, world frame) and the circle's overlap
    with the wall (m, >= 0) at the end of the last step; (None, 0) when not in contact."""
    wall = world.params.wall
    if not world.in_contact or wall is None:
        return None, 0.0
    cx, cy = ee_position(world)
    r, x0 = world.params.ee_radius, wall.x
    py = min(max(cy, wall.y_min), wall.y_max)
    if cx >= x0 and py == cy:  # centre inside the slab: the face is the nearest exit
        return (x0, cy), r + (cx - x0)
    px = min(max(cx, x0), x0 + _WALL_DEPTH)
    return (px, py), max(0.0, r - math.hypot(cx - px, cy - py))


def _push(force: Vec2, damping: float) -> Policy:
    """Gravity compensation + J^T force at the end effector + joint damping (N m)."""

    def policy(q: Vec2, dq: Vec2) -> Vec2:
        g = _gravity(q)
        f = joint_torque_from_force(ARM, q, force)
        return (g[0] + f[0] - damping * dq[0], g[1] + f[1] - damping * dq[1])

    return policy


def _joint_gaps(world: ArmWorld) -> tuple[float, float]:
    """Distance (m) between the two anchors of the base joint and of the elbow joint."""
    b1, b2 = world.links
    base = b1.local_to_world((-ARM.lc1, 0.0)).length
    elbow = b1.local_to_world((ARM.l1 - ARM.lc1, 0.0)) - b2.local_to_world((-ARM.lc2, 0.0))
    return base, elbow.length


# -- construction and read-back ------------------------------------------------------------


def test_initial_state_reads_back_in_model_convention() -> None:
    q0, dq0 = (4.0, -2.5), (1.5, -0.7)  # q1 beyond pi: read back unwrapped
    world = ArmWorld(MODEL, q0, dq0, params=WorldParams())
    assert world.q == pytest.approx(q0, abs=1e-12)
    assert world.dq == pytest.approx(dq0, abs=1e-12)
    _, ee = forward_kinematics(ARM, q0)
    assert ee_position(world) == pytest.approx(ee, abs=1e-12)
    # centre-of-mass velocities consistent with dq0: the tip moves with J(q) dq
    (j11, j12), (j21, j22) = jacobian(ARM, q0)
    tip_v = world.links[1].velocity_at_local_point((ARM.l2 - ARM.lc2, 0.0))
    assert (tip_v.x, tip_v.y) == pytest.approx((j11 * dq0[0] + j12 * dq0[1], j21 * dq0[0] + j22 * dq0[1]), abs=1e-12)
    assert world.links[0].mass == ARM.m1 and world.links[1].moment == ARM.I2
    assert world.contact_force == (0.0, 0.0) and not world.in_contact


def test_angles_are_not_wrapped_over_full_turns() -> None:
    world = ArmWorld(MODEL, (0.0, 0.0), (0.0, 0.0), params=WorldParams(wall=None))
    for _ in range(1500):  # spin link 1 with a large torque: several turns
        world.step((60.0, 0.0), DT)
    q1, _ = world.q
    assert q1 > 2.0 * math.pi  # continuous, not folded back into [-pi, pi)


# -- cross-validation against the Euler-Lagrange model -------------------------------------

STARTS = [
    ((1.0, 1.2), (0.0, 0.0)),  # the paper's q_r(0)
    ((0.3, -0.5), (2.0, -1.0)),
    ((-1.2, 0.8), (-1.0, 3.0)),
]
POLICIES: dict[str, Policy] = {
    "gravity only": lambda q, dq: (0.0, 0.0),
    "constant (5, -2) N m": lambda q, dq: (5.0, -2.0),
    "95 % gravity compensation": lambda q, dq: (0.95 * _gravity(q)[0], 0.95 * _gravity(q)[1]),
}


@pytest.mark.parametrize("start", STARTS, ids=[str(s[0]) for s in STARTS])
@pytest.mark.parametrize("name", list(POLICIES))
@pytest.mark.parametrize("wall", [None, WallParams(x=5.0)], ids=["no wall", "wall out of reach"])
def test_pymunk_arm_follows_euler_lagrange_arm(start: tuple[Vec2, Vec2], name: str, wall: WallParams | None) -> None:
    q0, dq0 = start
    policy = POLICIES[name]
    steps = 500  # 0.5 s at 1 kHz
    world = ArmWorld(MODEL, q0, dq0, params=WorldParams(wall=wall))
    ref = _reference(q0, dq0, policy, steps)
    sim = []
    for _ in range(steps):
        world.step(policy(world.q, world.dq), DT)
        sim.append(world.q)
        assert world.contact_force == (0.0, 0.0)  # exactly zero in free motion
        assert world.tau_e == (0.0, 0.0)
        assert not world.in_contact and contact_geometry(world) == (None, 0.0)
    worst = max(max(abs(a[0] - b[0]), abs(a[1] - b[1])) for a, b in zip(ref, sim, strict=True))
    assert worst < 0.01, f"{name} from {q0}: max |q_pymunk - q_model| = {worst:.4f} rad"


def test_free_swing_conserves_energy_and_keeps_joints_together() -> None:
    world = ArmWorld(MODEL, (1.0, 1.2), (3.0, -4.0), params=WorldParams())
    e0 = energy(ARM, world.q, world.dq)
    worst_e = worst_gap = 0.0
    for _ in range(2000):  # 2 s, fast swings through q2 = 0
        world.step((0.0, 0.0), DT)
        worst_e = max(worst_e, abs(energy(ARM, world.q, world.dq) - e0))
        worst_gap = max(worst_gap, *_joint_gaps(world))
    assert worst_e < 0.01 * abs(e0)
    assert worst_gap < 2e-4  # m


def test_more_substeps_track_the_model_more_closely() -> None:
    q0, dq0 = (1.0, 1.2), (0.0, 0.0)
    policy = POLICIES["gravity only"]
    ref = _reference(q0, dq0, policy, 500)
    errors = []
    for n in (1, 2, 4):
        sim = _simulate(ArmWorld(MODEL, q0, dq0, params=WorldParams(substeps=n)), policy, 500)
        errors.append(max(abs(a[0] - b[0]) + abs(a[1] - b[1]) for a, b in zip(ref, sim, strict=True)))
    assert errors[0] > errors[1] > errors[2]


# -- contact ---------------------------------------------------------------------------------


def _pressed_world(
    force: Vec2, *, friction: float = 0.3, seconds: float = 2.0, substeps: int = 2
) -> tuple[ArmWorld, Vec2, float]:
    """Arm pushed into the wall at WALL_X; returns the world, the last torque, max penetration."""
    q0 = (0.9, 1.2)
    _, ee = forward_kinematics(ARM, q0)
    params = WorldParams(substeps=substeps, wall=WallParams(x=WALL_X, friction=friction))
    assert ee[0] + params.ee_radius < WALL_X  # starts clear of the wall
    world = ArmWorld(MODEL, q0, params=params)
    policy = _push(force, damping=3.0)
    tau: Vec2 = (0.0, 0.0)
    worst_pen = 0.0
    for _ in range(round(seconds / DT)):
        tau = policy(world.q, world.dq)
        world.step(tau, DT)
        worst_pen = max(worst_pen, contact_geometry(world)[1])
    return world, tau, worst_pen


@pytest.mark.parametrize("force", [(20.0, 0.0), (20.0, 3.0), (150.0, 0.0)])
def test_static_contact_balances_the_applied_torque(force: Vec2) -> None:
    world, tau, worst_pen = _pressed_world(force)
    assert world.in_contact
    assert max(abs(v) for v in world.dq) < 1e-6  # settled
    assert 0.0 <= contact_geometry(world)[1] < 5e-3 and worst_pen < 5e-3
    # At rest M q'' + C q' = 0, so eq. 1 gives tau_e = tau - g(q). (With a tangential push the
    # friction acts on the rim of the end-effector circle; its moment, left out of
    # tau_e = -J^T F, makes the (20, 3) N case agree to ~0.3 % rather than to rounding.)
    g = _gravity(world.q)
    net = (tau[0] - g[0], tau[1] - g[1])
    te = world.tau_e
    assert math.hypot(te[0] - net[0], te[1] - net[1]) <= 0.05 * math.hypot(*net)
    assert te == pytest.approx(joint_torque_from_force(ARM, world.q, force), rel=0.05)
    # the wall pushes back along -x with the normal load; friction holds the tangential part
    fx, fy = world.contact_force
    assert fx < 0.0
    assert (fx, fy) == pytest.approx((-force[0], -force[1]), rel=0.05, abs=0.05)
    assert te == pytest.approx(tuple(-v for v in joint_torque_from_force(ARM, world.q, world.contact_force)))
    # geometry: end effector resting on the face, contact point on the face
    assert ee_position(world)[0] == pytest.approx(WALL_X - world.params.ee_radius, abs=5e-3)
    point = contact_geometry(world)[0]
    assert point is not None
    assert point == pytest.approx((WALL_X, ee_position(world)[1]), abs=1e-9)


def test_contact_starts_and_ends_with_the_push() -> None:
    wall = WallParams(x=WALL_X)
    world = ArmWorld(MODEL, (0.9, 1.2), params=WorldParams(wall=wall))
    touched_at = None
    for k in range(1000):
        world.step(_push((20.0, 0.0), 3.0)(world.q, world.dq), DT)
        if touched_at is None:
            if world.in_contact:
                touched_at = k
            else:
                assert world.contact_force == (0.0, 0.0)  # exactly zero before the impact
    assert touched_at is not None and world.contact_force[0] < 0.0
    for _ in range(300):  # pull away: the contact must end and the force be exactly zero again
        world.step(_push((-20.0, 0.0), 3.0)(world.q, world.dq), DT)
    assert not world.in_contact
    assert world.contact_force == (0.0, 0.0) and world.tau_e == (0.0, 0.0)
    assert contact_geometry(world) == (None, 0.0)
    assert ee_position(world)[0] < WALL_X - world.params.ee_radius


def test_friction_too_small_lets_the_end_effector_slide() -> None:
    stuck, _, _ = _pressed_world((20.0, 8.0), friction=0.6, seconds=1.0)
    slid, _, _ = _pressed_world((20.0, 8.0), friction=0.2, seconds=1.0)
    assert max(abs(v) for v in stuck.dq) < 1e-6
    assert abs(slid.contact_force[1]) == pytest.approx(0.2 * abs(slid.contact_force[0]), rel=0.05)
    assert ee_position(slid)[1] > ee_position(stuck)[1] + 0.01  # moved up along the wall


def test_same_inputs_give_identical_trajectories() -> None:
    def run() -> list[tuple[Vec2, Vec2, Vec2]]:
        world = ArmWorld(MODEL, (0.9, 1.2), (0.5, -0.2), params=WorldParams(wall=WallParams(x=WALL_X)))
        out = []
        for k in range(800):
            force = (60.0, 5.0 * math.sin(0.02 * k))
            world.step(_push(force, 1.0)(world.q, world.dq), DT)
            out.append((world.q, world.dq, world.contact_force))
        return out

    first, second = run(), run()
    assert first == second
    assert any(f != (0.0, 0.0) for _, _, f in first)  # the run did include contact


# -- parameters and configuration ------------------------------------------------------------


def test_defaults_and_validation() -> None:
    p = WorldParams()
    assert p.substeps >= 1 and p.ee_radius == 0.02 and p.wall is None
    w = WallParams(x=0.25)
    assert (w.friction, w.elasticity, w.y_min, w.y_max) == (0.3, 0.0, -2.0, 2.0)
    for bad in (
        {"substeps": 0},
        {"ee_radius": 0.0},
        {"iterations": 0},
        {"collision_slop": -1.0},
        {"joint_error_rate": 0.0},
        {"collision_error_rate": math.inf},
        {"joint_max_bias": 0.0},
    ):
        with pytest.raises(ValueError):
            WorldParams(**bad)  # type: ignore[arg-type]
    for bad_wall in ({"friction": -0.1}, {"elasticity": 1.5}, {"y_min": 1.0, "y_max": 1.0}, {"x": math.nan}):
        with pytest.raises(ValueError):
            WallParams(**{"x": 0.25, **bad_wall})  # type: ignore[arg-type]
    world = ArmWorld(MODEL, (1.0, 1.2), params=p)
    for dt in (0.0, -1e-3, math.nan, math.inf):
        with pytest.raises(ValueError):
            world.step((0.0, 0.0), dt)
    with pytest.raises(ValueError):
        ArmWorld(MODEL, (math.nan, 0.0), params=p)


def test_gravity_comes_from_the_arm_parameters() -> None:
    arm = ArmParams.uniform_links(m=(1.8, 1.6), inertia=(0.35, 0.33), length=(0.8, 0.6), gravity=0.0)
    world = ArmWorld(chain_model(arm), (1.0, 1.2), params=WorldParams())
    for _ in range(200):
        world.step((0.0, 0.0), DT)
    assert world.q == pytest.approx((1.0, 1.2), abs=1e-9)


def _paper_doc(**tables: Any) -> dict[str, Any]:
    import tomllib

    doc = tomllib.loads((SCENARIO_DIR / "paper-law2.toml").read_text())
    doc.update(tables)
    return doc


def test_the_scenario_wall_is_the_world_wall() -> None:
    """A scenario's ``[wall]`` is the world's wall: one class, defaults filled in."""
    sc = parse_scenario(_paper_doc(wall={"x": 0.3, "friction": 0.5, "y_max": 1.0}))
    assert sc.wall == WallParams(x=0.3, friction=0.5, y_max=1.0)
    assert parse_scenario(_paper_doc(wall={"x": 0.1})).wall == WallParams(x=0.1)
    world = ArmWorld(MODEL, (1.0, 1.2), params=WorldParams(wall=sc.wall))
    assert world.params.wall is sc.wall and len(world.space.shapes) == 2  # the end effector and the wall
    assert WorldParams(joint_max_bias=math.inf).joint_max_bias == math.inf


def test_remote_refuses_a_world_table() -> None:
    """The world's settings are not configurable from a scenario: ``[remote]`` refuses ``world``."""
    doc = _paper_doc()
    doc["remote"]["world"] = {"substeps": 3}
    with pytest.raises(ConfigError) as info:
        parse_scenario(doc)
    assert info.value.field == "remote.world" and "unknown field" in info.value.reason


@pytest.mark.parametrize(
    ("wall", "field", "reason"),
    [
        ({"friction": 0.3}, "wall.x", "missing"),
        ({"x": "far"}, "wall.x", "expected a number, got str 'far'"),
        ({"x": 0.25, "friction": -1.0}, "wall.friction", "must be >= 0.0"),
        ({"x": 0.25, "elasticity": 2.0}, "wall.elasticity", "must be <= 1.0"),
        ({"x": 0.25, "y_min": 1.0, "y_max": 0.0}, "wall.y_max", "must be > y_min"),
        ({"x": 0.25, "height": 1.0}, "wall.height", "unknown field"),
        (0.25, "wall", "expected a table"),
    ],
)
def test_wall_config_errors_name_the_field(wall: Any, field: str, reason: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(_paper_doc(wall=wall))
    assert info.value.field == field and reason in info.value.reason


# -- n links: the world's chain against the chain model ------------------------------------------------

CHAIN3 = ChainModel.uniform_links(length=(0.6, 0.45, 0.3), mass=(1.6, 1.1, 0.6), inertia=(0.2, 0.125, 0.05))
OMNI3 = ChainModel.uniform_links(length=(0.135, 0.135, 0.06), mass=(0.045, 0.04, 0.02), inertia=(8e-5, 7e-5, 1e-5))
"""A desktop device's size (scenarios/paper-3dof-*.toml): its fast swings need more substeps for 10 mrad
(2 substeps: 28 mrad over 0.5 s of free fall, 4: 14, 8: 7; first order in the step, as pymunk is)."""


@pytest.mark.parametrize("torque", ["gravity only", "constant"])
def test_three_link_world_follows_the_chain_model(torque: str) -> None:
    """0.5 s at 1 kHz of the world's 3-link chain (no wall) against reference_chain by RK4: within 10 mrad,
    the bound of the 2-DoF cross-validation above."""
    n = 3
    tau = np.zeros(n) if torque == "gravity only" else np.array([0.02, -0.01, 0.004])
    for q0, dq0 in (((1.0, 0.3, 0.3), (0.0, 0.0, 0.0)), ((0.4, -1.1, 0.8), (0.5, -0.7, 1.0))):
        world = ArmWorld(CHAIN3, q0, dq0, params=WorldParams())
        assert world.q == pytest.approx(q0, abs=1e-12) and world.dq == pytest.approx(dq0, abs=1e-12)
        q, dq = np.array(q0), np.array(dq0)
        worst = 0.0
        for _ in range(500):
            for _ in range(4):
                q, dq = rc.integrate_rk4(CHAIN3, q, dq, tau, DT / 4)
            world.step(tuple(tau), DT)
            worst = max(worst, float(np.abs(np.array(world.q) - q).max()))
        assert worst < 0.01, f"{torque}, from {q0}: max |q_pymunk - q_model| = {worst:.4f} rad"


def test_three_link_end_effector_meets_the_wall_and_tau_e_is_minus_jt_f() -> None:
    """The desktop-sized 3-link arm pushed into a wall: contact, a force pushing back along -x, tau_e = -J^T F."""
    q0 = (0.9, -0.9, -0.4)
    tip = rc.end_effector(OMNI3, np.array(q0))
    wall = WallParams(x=float(tip[0]) + 0.03)
    world = ArmWorld(OMNI3, q0, params=WorldParams(wall=wall))
    push = np.array([0.5, 0.0])  # N toward the wall
    touched = 0
    for _ in range(1500):
        q = np.array(world.q)
        tau = chain.gravity_torque(OMNI3.theta, q, OMNI3.gravity) + chain.joint_torque_from_force(OMNI3, q, push)
        tau -= 0.01 * np.array(world.dq)
        world.step(tuple(tau), DT)
        touched += world.in_contact
    assert touched > 500 and world.in_contact
    fx, _ = world.contact_force
    assert fx < -0.3  # the wall holds the push
    expected = -chain.joint_torque_from_force(OMNI3, np.array(world.q), np.array(world.contact_force))
    np.testing.assert_allclose(world.tau_e, expected, rtol=1e-9, atol=1e-12)
    assert ee_position(world)[0] == pytest.approx(wall.x - world.params.ee_radius, abs=2e-3)


def test_the_world_refuses_a_joint_vector_of_the_wrong_length() -> None:
    with pytest.raises(ValueError, match="3 finite numbers"):
        ArmWorld(CHAIN3, (0.1, 0.2))
