"""Tests for shared/model/chain.py and its dense reference (tests/reference_chain.py): the n-link chain
checked by identities, against the paper's closed-form 2-DoF equations (tests/reference_2dof.py) and
against pymunk.

Random chains and states come from seeded generators (``_chain``, ``_state``): every run sees
the same numbers. The pymunk chain (n bodies, n pivot joints, gravity, no shapes) is built here
in :func:`pymunk_chain`, with the solver settings of ``remote_station/world.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest
import reference_2dof as arm
import reference_chain as rc
from teleop.remote_station.world import build_chain
from teleop.shared.model import chain
from teleop.shared.model.chain import ChainModel

NS = [1, 2, 3, 4, 5, 6]
SEEDS = [0, 1, 2]


def _chain(n: int, seed: int, *, friction: bool = False) -> ChainModel:
    """A random but plausible n-link chain: 0.2-0.8 m links, 0.5-2 kg, COM at 20-80 % of the link."""
    rng = np.random.default_rng(1000 * n + seed)
    length = rng.uniform(0.2, 0.8, n)
    mass = rng.uniform(0.5, 2.0, n)
    com = length * rng.uniform(0.2, 0.8, n)
    inertia = mass * length**2 / 12.0 * rng.uniform(0.5, 2.0, n)
    fr = tuple(rng.uniform(0.0, 0.5, n)) if friction else ()
    return ChainModel(length=tuple(length), mass=tuple(mass), com=tuple(com), inertia=tuple(inertia), friction=fr)


def _state(n: int, seed: int, count: int = 4) -> np.ndarray:
    """``count`` rows of (q, dq, xi, dxi), each (n,), shape (count, 4, n)."""
    rng = np.random.default_rng(7 + 100 * n + seed)
    out = rng.normal(size=(count, 4, n))
    out[:, 0] *= math.pi  # angles over a few turns' worth
    out[:, 1:] *= 2.0
    return out


# -- layout and validation ----------------------------------------------------------------


@pytest.mark.parametrize("n", NS)
def test_theta_layout_has_p_entries_in_the_documented_order(n: int) -> None:
    names = rc.theta_layout(n)
    assert len(names) == chain.n_params(n) == n * (n + 3) // 2 == len(_chain(n, 0).theta)
    assert names[0] == "K1" and names[-1] == f"a{n}"
    assert rc.theta_layout(2) == ["K1", "b12", "K2", "a1", "a2"]  # the paper's T1..T5


def test_theta_is_read_only_and_the_model_frozen() -> None:
    model = _chain(3, 0)
    with pytest.raises(ValueError):
        model.theta[0] = 1.0
    with pytest.raises(AttributeError):
        model.gravity = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"length": ()}, "at least one link"),
        ({"mass": (1.0,)}, "mass must have 2 entries"),
        ({"length": (0.5, -0.4)}, r"length\[1\]"),
        ({"mass": (1.0, math.nan)}, r"mass\[1\]"),
        ({"inertia": (0.0, 0.1)}, r"inertia\[0\]"),
        ({"com": (0.6, 0.1)}, r"com\[0\] must lie in \[0, length\[0\]\]"),
        ({"friction": (0.1, -1.0)}, r"friction\[1\]"),
        ({"friction": (0.1,)}, "friction must have 2 entries"),
        ({"gravity": -9.8}, "gravity"),
    ],
)
def test_bad_parameters_are_refused_naming_the_field(kwargs: dict, field: str) -> None:
    base = {"length": (0.5, 0.4), "mass": (1.0, 1.0), "com": (0.25, 0.2), "inertia": (0.1, 0.1)}
    with pytest.raises(ValueError, match=field):
        ChainModel(**(base | kwargs))


# -- the paper's 2-DoF arm in closed form, exactly ------------------------------------------------------

PRESETS = [arm.LOCAL_ARM, arm.REMOTE_ARM, arm.ArmParams(1.3, 0.7, 0.2, 0.05, 0.7, 0.5, 0.21, 0.4, gravity=9.81)]


@pytest.mark.parametrize("p", PRESETS, ids=["paper_local", "paper_remote", "off-centre"])
def test_two_link_chain_is_arm_py(p: arm.ArmParams) -> None:
    model = arm.chain_model(p)
    np.testing.assert_allclose(model.theta, p.theta, rtol=1e-15, atol=0)
    th = model.theta
    for q, dq, xi, dxi in _state(2, 0, count=20):
        tq, tdq, txi, tdxi = (tuple(v) for v in (q, dq, xi, dxi))
        np.testing.assert_allclose(chain.mass_matrix(th, q), arm.mass_matrix(p.theta, tq), rtol=0, atol=1e-14)
        np.testing.assert_allclose(
            rc.coriolis_matrix(th, q, dq), arm.coriolis_matrix(p.theta, tq, tdq), rtol=0, atol=1e-14
        )
        np.testing.assert_allclose(
            chain.gravity_torque(th, q, p.gravity), arm.gravity_torque(p.theta, tq, p.gravity), rtol=0, atol=1e-14
        )
        # the regressor column by column: the chain's Theta layout is the paper's (identity map)
        np.testing.assert_allclose(
            rc.regressor(q, dq, xi, dxi, p.gravity),
            arm.regressor(tq, tdq, txi, tdxi, p.gravity),
            rtol=0,
            atol=1e-13,
        )
        np.testing.assert_allclose(
            rc.forward_dynamics(model, q, dq, xi), arm.forward_dynamics(p, tq, tdq, txi), rtol=1e-13, atol=1e-13
        )
        qn, vn = rc.integrate(model, q, dq, xi, 1e-3)
        aq, av = arm.integrate(p, tq, tdq, txi, 1e-3)
        np.testing.assert_allclose(qn, aq, rtol=0, atol=1e-15)
        np.testing.assert_allclose(vn, av, rtol=0, atol=1e-15)
        assert rc.energy(model, q, dq) == pytest.approx(arm.energy(p, tq, tdq), rel=1e-14, abs=1e-13)
        elbow, tip = arm.forward_kinematics(p, tq)
        np.testing.assert_allclose(chain.forward_kinematics(model, q), [(0.0, 0.0), elbow, tip], rtol=0, atol=1e-15)
        np.testing.assert_allclose(chain.jacobian(model, q), arm.jacobian(p, tq), rtol=0, atol=1e-15)


def test_paper_nominal_theta_maps_by_identity() -> None:
    """The printed nominal vectors (not physically consistent) give the closed form's Y Theta through the chain's regressor."""
    for theta5 in (arm.LOCAL_THETA_NOMINAL, arm.REMOTE_THETA_NOMINAL):
        th = rc.theta_from_paper(theta5)
        np.testing.assert_array_equal(th, theta5)
        for q, dq, xi, dxi in _state(2, 1, count=10):
            y = arm.regressor(tuple(q), tuple(dq), tuple(xi), tuple(dxi))
            np.testing.assert_allclose(
                rc.regressor(q, dq, xi, dxi) @ th, arm.regressor_times(y, theta5), rtol=0, atol=1e-13
            )
            np.testing.assert_allclose(chain.mass_matrix(th, q), arm.mass_matrix(theta5, tuple(q)), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        rc.theta_from_paper((1.0, 2.0, 3.0))


# -- identities for n = 1..6 ---------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("n", NS)
def test_regressor_reproduces_the_dynamics(n: int, seed: int) -> None:
    """M xi' + C xi + g == Y(q, q', xi, xi') Theta, for the true Theta and for an arbitrary one."""
    model = _chain(n, seed)
    arbitrary = np.random.default_rng(seed).uniform(-1.0, 2.0, chain.n_params(n))
    for q, dq, xi, dxi in _state(n, seed):
        y = rc.regressor(q, dq, xi, dxi, model.gravity)
        assert y.shape == (n, chain.n_params(n))
        for th in (model.theta, arbitrary):
            lhs = (
                chain.mass_matrix(th, q) @ dxi
                + rc.coriolis_matrix(th, q, dq) @ xi
                + chain.gravity_torque(th, q, model.gravity)
            )
            np.testing.assert_allclose(y @ th, lhs, rtol=1e-12, atol=1e-12)
        # the dynamics' own form: xi = q', xi' = q''
        ddq = xi
        np.testing.assert_allclose(
            rc.regressor(q, dq, dq, ddq, model.gravity) @ model.theta,
            chain.mass_matrix(model.theta, q) @ ddq
            + rc.coriolis_matrix(model.theta, q, dq) @ dq
            + chain.gravity_torque(model.theta, q, model.gravity),
            rtol=1e-12,
            atol=1e-12,
        )


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("n", NS)
def test_mass_matrix_derivative_minus_twice_coriolis_is_skew(n: int, seed: int) -> None:
    model = _chain(n, seed)
    h = 1e-6
    for q, dq, _, _ in _state(n, seed):
        m_dot = (chain.mass_matrix(model.theta, q + h * dq) - chain.mass_matrix(model.theta, q - h * dq)) / (2 * h)
        skew = m_dot - 2.0 * rc.coriolis_matrix(model.theta, q, dq)
        scale = np.abs(m_dot).max() + 1.0
        assert np.abs(skew + skew.T).max() < 1e-7 * scale  # central differences: O(h^2) + rounding / h


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("n", NS)
def test_mass_matrix_is_symmetric_positive_definite_and_the_physical_one(n: int, seed: int) -> None:
    """M from Theta equals sum_i m_i Jc_i^T Jc_i + I_i Jw_i^T Jw_i built from the links' centres (independent)."""
    model = _chain(n, seed)
    length, com = np.array(model.length), np.array(model.com)
    for q, _, _, _ in _state(n, seed):
        m = chain.mass_matrix(model.theta, q)
        np.testing.assert_array_equal(m, m.T)
        assert np.linalg.eigvalsh(m).min() > 0.0
        phi = np.cumsum(q)
        physical = np.zeros((n, n))
        for i in range(n):
            jc = np.zeros((2, n))  # velocity of link i's centre per joint rate
            for k in range(i + 1):
                # centre of link i = sum_{j<i} l_j e(phi_j) + lc_i e(phi_i); joint k turns links k..i
                arms = [length[j] for j in range(k, i)] + [com[i]]
                angles = phi[k : i + 1]
                jc[0, k] = -sum(a * math.sin(t) for a, t in zip(arms, angles, strict=True))
                jc[1, k] = sum(a * math.cos(t) for a, t in zip(arms, angles, strict=True))
            jw = np.zeros(n)
            jw[: i + 1] = 1.0
            physical += model.mass[i] * jc.T @ jc + model.inertia[i] * np.outer(jw, jw)
        np.testing.assert_allclose(m, physical, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n", NS)
def test_gravity_torque_is_the_gradient_of_the_potential(n: int) -> None:
    """g(q) = dV/dq with V = gravity sum_i m_i y_ci, the centres computed from the geometry."""
    model = _chain(n, 0)
    length, com = np.array(model.length), np.array(model.com)

    def potential(q: np.ndarray) -> float:
        phi = np.cumsum(q)
        joints_y = np.concatenate([[0.0], np.cumsum(length * np.sin(phi))])
        return model.gravity * float(np.sum(np.array(model.mass) * (joints_y[:-1] + com * np.sin(phi))))

    h = 1e-6
    for q, dq, _, _ in _state(n, 3):
        grad = np.array([(potential(q + h * e) - potential(q - h * e)) / (2 * h) for e in np.eye(n)])
        np.testing.assert_allclose(chain.gravity_torque(model.theta, q, model.gravity), grad, rtol=1e-7, atol=1e-7)
        assert rc.energy(model, q, np.zeros(n)) == pytest.approx(potential(q), rel=1e-12, abs=1e-12)
        assert rc.energy(model, q, dq) - potential(q) == pytest.approx(
            0.5 * dq @ chain.mass_matrix(model.theta, q) @ dq, rel=1e-12
        )


ENERGY_DRIFT = (
    1e-6  # relative to the energy's scale, 1 s of RK4 at 1 ms (measured 4e-12 for n = 1, 6e-10 .. 2.3e-7 for n = 2..6)
)


@pytest.mark.parametrize("n", NS)
def test_energy_is_conserved_in_unforced_frictionless_motion(n: int) -> None:
    model = _chain(n, 0)
    q, dq = _state(n, 0, count=1)[0, :2]
    dt, steps = 1e-3, 1000
    e0 = rc.energy(model, q, dq)
    scale = abs(e0) + 0.5 * dq @ chain.mass_matrix(model.theta, q) @ dq + model.gravity * sum(model.mass) * model.reach
    worst = 0.0
    zero = np.zeros(n)
    for _ in range(steps):
        q, dq = rc.integrate_rk4(model, q, dq, zero, dt)
        worst = max(worst, abs(rc.energy(model, q, dq) - e0))
    assert worst < ENERGY_DRIFT * scale, f"n={n}: energy drift {worst:.3e} J of scale {scale:.3e} J"


@pytest.mark.parametrize("n", [1, 3, 6])
def test_friction_only_removes_energy(n: int) -> None:
    model = _chain(n, 1, friction=True)
    assert all(f > 0.0 for f in model.friction)
    q, dq = _state(n, 1, count=1)[0, :2]
    zero = np.zeros(n)
    e_prev = rc.energy(model, q, dq)
    for _ in range(300):
        q, dq = rc.integrate_rk4(model, q, dq, zero, 1e-3)
        e = rc.energy(model, q, dq)
        assert e <= e_prev + 1e-9
        e_prev = e


# -- kinematics ----------------------------------------------------------------------------


@pytest.mark.parametrize("n", NS)
def test_jacobian_is_the_derivative_of_forward_kinematics(n: int) -> None:
    model = _chain(n, 2)
    h = 1e-6
    forces = np.random.default_rng(n).normal(size=(4, 2))
    for (q, _, _, _), force in zip(_state(n, 2), forces, strict=True):
        joints = chain.forward_kinematics(model, q)
        assert joints.shape == (n + 1, 2)
        np.testing.assert_array_equal(joints[0], (0.0, 0.0))
        np.testing.assert_allclose(np.linalg.norm(np.diff(joints, axis=0), axis=1), model.length, rtol=1e-14)
        np.testing.assert_array_equal(rc.end_effector(model, q), joints[-1])
        fd = np.stack(
            [(rc.end_effector(model, q + h * e) - rc.end_effector(model, q - h * e)) / (2 * h) for e in np.eye(n)],
            axis=1,
        )
        jac = chain.jacobian(model, q)
        assert jac.shape == (2, n)
        np.testing.assert_allclose(jac, fd, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(chain.joint_torque_from_force(model, q, force), jac.T @ force, rtol=1e-15)


# -- the pymunk chain ----------------------------------------------------------------------

DT = 1e-3  # s, the stations' control period
SUBSTEPS = 2  # as remote_station/world.py's WorldParams defaults
JOINT_ERROR_RATE = 500.0  # 1/s, idem
ITERATIONS = 10


class PymunkChain:
    """The remote world's chain (remote_station/world.py build_chain: n bodies, n pivot joints), gravity,
    no shapes. Joint torque tau_i acts on link i and, reversed, on link i-1."""

    def __init__(self, model: ChainModel, q0: np.ndarray, dq0: np.ndarray) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, -model.gravity)
        space.iterations = ITERATIONS
        self.space = space
        self.bodies, _ = build_chain(space, model, tuple(q0), tuple(dq0), joint_error_rate=JOINT_ERROR_RATE)

    def step(self, tau: np.ndarray, dt: float) -> None:
        body_torque = np.asarray(tau, dtype=np.float64) - np.append(np.asarray(tau)[1:], 0.0)
        for _ in range(SUBSTEPS):
            for body, t in zip(self.bodies, body_torque, strict=True):
                body.torque = float(t)  # pymunk clears torques after every step
            self.space.step(dt / SUBSTEPS)

    @property
    def q(self) -> np.ndarray:
        return np.diff([0.0] + [b.angle for b in self.bodies])


def pymunk_chain(model: ChainModel, q0: np.ndarray, dq0: np.ndarray) -> PymunkChain:
    """The pymunk chain of ``model`` at (q0, dq0) (a function for the tests' readability)."""
    return PymunkChain(model, q0, dq0)


def _pymunk_starts(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(50 + n)
    rest = np.full(n, 0.3)
    rest[0] = 1.0  # a bent chain at rest, like the paper's q_r(0)
    return [(rest, np.zeros(n)), (rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n))]


@pytest.mark.parametrize("torque", ["gravity only", "constant"])
@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_pymunk_chain_follows_the_model(n: int, torque: str) -> None:
    """0.5 s at 1 kHz: the bound of the 2-DoF cross-validation in tests/test_world.py, 10 mrad (measured 0.3-3.6)."""
    model = ChainModel.uniform_links(
        length=tuple(np.linspace(0.6, 0.3, n)),
        mass=tuple(np.linspace(1.6, 0.6, n)),
        inertia=tuple(np.linspace(0.2, 0.05, n)),
    )
    tau = np.zeros(n) if torque == "gravity only" else np.linspace(3.0, -1.0, n)
    for q0, dq0 in _pymunk_starts(n):
        world = pymunk_chain(model, q0, dq0)
        np.testing.assert_allclose(world.q, q0, atol=1e-12)
        q, dq = q0.copy(), dq0.copy()
        worst = 0.0
        for _ in range(500):
            for _ in range(4):  # RK4 at DT / 4, torque held over DT (as the world does)
                q, dq = rc.integrate_rk4(model, q, dq, tau, DT / 4)
            world.step(tau, DT)
            worst = max(worst, float(np.abs(world.q - q).max()))
        assert worst < 0.01, f"n={n}, {torque}, from {q0}: max |q_pymunk - q_model| = {worst:.4f} rad"
