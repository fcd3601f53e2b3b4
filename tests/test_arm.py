"""Physics identities of the Euler-Lagrange arm, with explicit tolerances."""

import math
import random

import pytest
from teleop.shared.model.arm import (
    LOCAL_ARM,
    LOCAL_THETA_PRINTED,
    REMOTE_ARM,
    REMOTE_THETA_PRINTED,
    coriolis_matrix,
    energy,
    forward_dynamics,
    forward_kinematics,
    gravity_torque,
    integrate_rk4,
    jacobian,
    mass_matrix,
    regressor,
    regressor_times,
)

ARMS = [LOCAL_ARM, REMOTE_ARM]


def rand_vec(rng: random.Random, scale: float) -> tuple[float, float]:
    return (rng.uniform(-scale, scale), rng.uniform(-scale, scale))


@pytest.mark.parametrize(("arm", "printed"), [(LOCAL_ARM, LOCAL_THETA_PRINTED), (REMOTE_ARM, REMOTE_THETA_PRINTED)])
def test_theta_from_physical_matches_paper(arm, printed):
    for computed, value in zip(arm.theta, printed, strict=True):
        assert abs(computed - value) <= 0.01


@pytest.mark.parametrize("arm", ARMS)
def test_mass_matrix_symmetric_positive_definite(arm):
    rng = random.Random(1)
    for _ in range(500):
        (m11, m12), (m21, m22) = mass_matrix(arm.theta, rand_vec(rng, math.pi))
        assert m12 == m21
        assert m11 > 0 and m11 * m22 - m12 * m21 > 1e-6


@pytest.mark.parametrize("arm", ARMS)
def test_mdot_minus_2c_is_skew(arm):
    rng = random.Random(2)
    h = 1e-6
    for _ in range(200):
        q, dq = rand_vec(rng, math.pi), rand_vec(rng, 3.0)
        qp = (q[0] + h * dq[0], q[1] + h * dq[1])
        qm = (q[0] - h * dq[0], q[1] - h * dq[1])
        mp, mm = mass_matrix(arm.theta, qp), mass_matrix(arm.theta, qm)
        mdot = [[(mp[i][j] - mm[i][j]) / (2 * h) for j in range(2)] for i in range(2)]
        c = coriolis_matrix(arm.theta, q, dq)
        n = [[mdot[i][j] - 2 * c[i][j] for j in range(2)] for i in range(2)]
        assert abs(n[0][0]) < 1e-6 and abs(n[1][1]) < 1e-6
        assert abs(n[0][1] + n[1][0]) < 1e-6


@pytest.mark.parametrize("arm", ARMS)
def test_regressor_times_theta_equals_dynamics(arm):
    rng = random.Random(3)
    th = arm.theta
    for _ in range(500):
        q, dq, xi, dxi = (rand_vec(rng, s) for s in (math.pi, 3.0, 3.0, 10.0))
        m, c, g = mass_matrix(th, q), coriolis_matrix(th, q, dq), gravity_torque(th, q, arm.gravity)
        expected = [m[i][0] * dxi[0] + m[i][1] * dxi[1] + c[i][0] * xi[0] + c[i][1] * xi[1] + g[i] for i in range(2)]
        got = regressor_times(regressor(q, dq, xi, dxi, arm.gravity), th)
        assert got == pytest.approx(expected, abs=1e-10, rel=1e-12)


@pytest.mark.parametrize("arm", ARMS)
def test_energy_conserved_without_torque(arm):
    q, dq = (1.0, 1.2), (0.5, -0.3)
    e0 = energy(arm, q, dq)
    for _ in range(2000):  # 2 s, RK4 at 1 ms
        q, dq = integrate_rk4(arm, q, dq, (0.0, 0.0), 1e-3)
    swing = arm.theta[3] * arm.gravity  # scale of the potential energy (J)
    assert abs(energy(arm, q, dq) - e0) < 1e-6 * swing * 1e3


@pytest.mark.parametrize("arm", ARMS)
def test_gravity_compensation_holds_still(arm):
    q = (0.7, -0.4)
    a = forward_dynamics(arm, q, (0.0, 0.0), gravity_torque(arm.theta, q, arm.gravity))
    assert max(abs(a[0]), abs(a[1])) < 1e-12


@pytest.mark.parametrize("arm", ARMS)
def test_jacobian_matches_kinematics(arm):
    rng = random.Random(4)
    h = 1e-7
    for _ in range(100):
        q, dq = rand_vec(rng, math.pi), rand_vec(rng, 1.0)
        _, p0 = forward_kinematics(arm, (q[0] - h * dq[0], q[1] - h * dq[1]))
        _, p1 = forward_kinematics(arm, (q[0] + h * dq[0], q[1] + h * dq[1]))
        j = jacobian(arm, q)
        v = (j[0][0] * dq[0] + j[0][1] * dq[1], j[1][0] * dq[0] + j[1][1] * dq[1])
        assert v == pytest.approx(((p1[0] - p0[0]) / (2 * h), (p1[1] - p0[1]) / (2 * h)), abs=1e-6)


def test_bad_physical_values_refused():
    from teleop.shared.model.arm import ArmParams

    with pytest.raises(ValueError, match="m1"):
        ArmParams(m1=-1, m2=1, I1=1, I2=1, l1=1, l2=1, lc1=0.5, lc2=0.5)
    with pytest.raises(ValueError, match="lc2"):
        ArmParams(m1=1, m2=1, I1=1, I2=1, l1=1, l2=1, lc1=0.5, lc2=2.0)
