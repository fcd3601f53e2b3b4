"""Tests for shared/model/kernel.py: the compiled kernel against the paper's closed-form 2-DoF equations
(tests/reference_2dof.py, the tuple code the kernel replaced) and the numpy chain (n joints:
chain.py, tests/reference_chain.py).

States come from seeded generators; each law is checked in its boundary layers (|e| < e0,
|s| < s0, |Y^T s| < beta_i, |s| < eps) as well as outside them. The plain-Python fallback and the
cold-compile notice run in subprocesses (``TELEOP_NO_NUMBA=1``; an empty ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import reference_2dof as ref
import reference_chain as rc
from teleop.shared.model import arm, chain, kernel, laws
from teleop.shared.model.chain import ChainModel

TOL = 1e-12

_LAW_ARGS = {
    "law1": ("FiniteTimeLaw", {"theta0": arm.LOCAL_THETA_NOMINAL}),
    "law1 limited": ("FiniteTimeLaw", {"theta0": arm.LOCAL_THETA_NOMINAL, "torque_limit": (6.0, 3.0)}),
    "law1 paper term (s0 = 0)": (
        "FiniteTimeLaw", {"theta0": arm.REMOTE_THETA_NOMINAL, "s0": 0.0, "rho": 0.7, "sigma": 0.6},
    ),
    "law2": ("DelayedFiniteTimeLaw", {"theta0": arm.REMOTE_THETA_NOMINAL}),
    "law2 limited": ("DelayedFiniteTimeLaw", {"theta0": arm.REMOTE_THETA_NOMINAL, "torque_limit": (8.0, 2.0)}),
    "law2 paper term (s0 = 0)": ("DelayedFiniteTimeLaw", {"theta0": arm.LOCAL_THETA_NOMINAL, "s0": 0.0}),
    "pdd": ("PDdLaw", {"theta0": arm.REMOTE_THETA_NOMINAL}),
    "pdd limited": ("PDdLaw", {"theta0": arm.LOCAL_THETA_NOMINAL, "torque_limit": (5.0, 5.0)}),
}  # fmt: skip
PAPER_LAWS = {name: getattr(laws, cls)(**kwargs) for name, (cls, kwargs) in _LAW_ARGS.items()}
"""The product's laws (the kernel's gains)."""
REFERENCE_LAWS = {name: getattr(ref, cls)(**kwargs) for name, (cls, kwargs) in _LAW_ARGS.items()}
"""The same laws in the closed-form tuple code."""


def _states(n: int, seed: int, count: int = 40) -> np.ndarray:
    """Rows (q, dq, e, de, w0), each (n,), shape (count, 5, n); a third of them inside the boundary layers."""
    rng = np.random.default_rng(seed)
    out = rng.normal(size=(count, 5, n))
    out[:, 0] *= 1.5
    small = rng.random(count) < 1 / 3
    out[small, 2] *= 5e-4  # |e| < e0 = 1e-3 on most joints
    out[small, 1] = out[small, 3] * 1e-2  # s = dq - lambda e small: inside s0 and eps
    out[small, 2] *= rng.choice([0.0, 1.0], size=(int(small.sum()), n))  # e exactly 0 on some joints
    return out


def _kernel_law(gains: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    n = row.shape[1]
    out = np.zeros(2 * n + 1)
    kernel.law_torque(gains, kernel.pack_state(*row), out)
    return out[:n], out[n : 2 * n], bool(out[2 * n])


# -- 2 joints: the closed-form tuple code of the paper's equations --------------------------


@pytest.mark.parametrize("name", list(PAPER_LAWS))
def test_kernel_law_equals_the_closed_form_for_two_joints(name: str) -> None:
    law = REFERENCE_LAWS[name]
    gains = laws.law_gains(PAPER_LAWS[name])
    saturated_seen = False
    for row in _states(2, seed=len(name)):
        q, dq, e, de, w0 = (tuple(map(float, v)) for v in row)
        ref = law.step(q, dq, e, de, w0)
        tau, s, saturated = _kernel_law(gains, row)
        np.testing.assert_allclose(tau, ref.tau, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(s, ref.s, rtol=TOL, atol=TOL)
        assert saturated == ref.saturated
        saturated_seen |= saturated
    assert saturated_seen == (law.torque_limit is not None)  # the limited cases do clip


def test_kernel_hold_equals_hold_torque() -> None:
    gains = laws.HoldLaw(arm.REMOTE_THETA_NOMINAL, damping=3.0, gravity=9.8).packed.gains
    for row in _states(2, seed=5, count=10):
        q, dq = tuple(map(float, row[0])), tuple(map(float, row[1]))
        tau, s, saturated = _kernel_law(gains, row)
        np.testing.assert_allclose(
            tau, ref.hold_torque(arm.REMOTE_THETA_NOMINAL, q, dq, damping=3.0), rtol=TOL, atol=TOL
        )
        assert not s.any() and not saturated


@pytest.mark.parametrize("p", [ref.LOCAL_ARM, ref.REMOTE_ARM])
def test_kernel_step_equals_the_closed_form_integrate_for_two_joints(p: ref.ArmParams) -> None:
    plant = kernel.pack_plant(ref.chain_model(p))
    for row in _states(2, seed=11, count=20):
        q, dq, tau = (tuple(map(float, v)) for v in (row[0], row[1], 10.0 * row[2]))
        x = kernel.pack_state(q, dq)
        kernel.plant_step(plant, x, np.array(tau), 1e-3)
        q_ref, dq_ref = ref.integrate(p, q, dq, tau, 1e-3)
        np.testing.assert_allclose(x[:2], q_ref, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(x[2:4], dq_ref, rtol=TOL, atol=TOL)


def test_kernel_tick_is_law_then_step_with_the_extra_torque() -> None:
    law = REFERENCE_LAWS["law2"]
    plant = kernel.pack_plant(ref.chain_model(ref.REMOTE_ARM))
    gains = laws.law_gains(PAPER_LAWS["law2"])
    out = np.zeros(5)
    for row in _states(2, seed=3, count=10):
        q, dq, e, de, w0 = (tuple(map(float, v)) for v in row)
        extra = (0.7 * e[0], -1.3 * de[1])
        x = kernel.pack_state(q, dq, e, de, w0, extra)
        kernel.tick(plant, gains, x, 1e-3, out)
        tau = law.step(q, dq, e, de, w0).tau
        q_ref, dq_ref = ref.integrate(ref.REMOTE_ARM, q, dq, (tau[0] + extra[0], tau[1] + extra[1]), 1e-3)
        np.testing.assert_allclose(out[:2], tau, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(x[:4], q_ref + dq_ref, rtol=TOL, atol=TOL)
        np.testing.assert_array_equal(x[4:], [*e, *de, *w0, *extra])  # only q and dq change


TRAJECTORY_TOL = 1e-9  # rad over 3 s of a closed loop (measured <= 1.1e-16: rounding only, not bit-identity by design)


@pytest.mark.parametrize("name", ["law1", "law2", "pdd"])
def test_closed_loop_trajectory_follows_the_tuple_path(name: str) -> None:
    """Law + plant for 3000 ticks toward a fixed target; the kernel stays within TRAJECTORY_TOL of the tuple code."""
    law = REFERENCE_LAWS[name]
    p = ref.REMOTE_ARM
    plant, gains = kernel.pack_plant(ref.chain_model(p)), laws.law_gains(PAPER_LAWS[name])
    target = (0.6, 0.9)
    q, dq = (1.0, 1.2), (0.0, 0.0)
    x = kernel.pack_state(q, dq)
    out = np.zeros(5)
    worst = 0.0
    for _ in range(3000):
        e = (target[0] - q[0], target[1] - q[1])
        de = (-dq[0], -dq[1])
        tau = law.step(q, dq, e, de, (0.0, 0.0)).tau
        q, dq = ref.integrate(p, q, dq, tau, 1e-3)
        x[4:6] = (target[0] - x[0], target[1] - x[1])
        x[6:8] = -x[2:4]
        kernel.tick(plant, gains, x, 1e-3, out)
        worst = max(worst, abs(x[0] - q[0]), abs(x[1] - q[1]))
    assert abs(q[0] - target[0]) < 0.05  # the loop did converge: the comparison saw a real motion
    assert worst < TRAJECTORY_TOL, f"{name}: max |q_kernel - q_tuple| = {worst:.2e} rad"


# -- n joints: the numpy chain model ------------------------------------------------------


def _chain(n: int, seed: int, friction: bool = True) -> ChainModel:
    rng = np.random.default_rng(300 + n + seed)
    length = rng.uniform(0.2, 0.8, n)
    mass = rng.uniform(0.5, 2.0, n)
    fr = tuple(rng.uniform(0.0, 0.4, n)) if friction else ()
    return ChainModel(
        length=tuple(length),
        mass=tuple(mass),
        com=tuple(length * rng.uniform(0.2, 0.8, n)),
        inertia=tuple(mass * length**2 / 12.0 * rng.uniform(0.5, 2.0, n)),
        friction=fr,
    )


def _numpy_law(law: laws.FiniteTimeLaw | laws.DelayedFiniteTimeLaw, row: np.ndarray) -> np.ndarray:
    """The law for n joints written with reference_chain.regressor (dense Y) and laws.py's scalar helpers."""
    q, dq, e, de, w0 = row
    th0 = np.asarray(law.theta0)
    if isinstance(law, laws.FiniteTimeLaw):
        pairs = [laws.regularised_power(float(a), float(b), law.sigma, law.e0) for a, b in zip(e, de, strict=True)]
        xi = law.lam * np.array([v for v, _ in pairs])
        dxi = law.lam * np.array([d for _, d in pairs])
        exponent = law.rho
    else:
        xi, dxi, exponent = law.lam * e, law.lam * de, law.beta
    s = dq - xi
    y = rc.regressor(q, dq, xi, dxi, law.gravity)
    yts = y.T @ s
    norm = np.linalg.norm(yts)
    scale = law.gamma / norm if norm > law.theta_threshold else law.gamma / law.theta_threshold
    tau = y @ (th0 - scale * yts) - law.k_t * s
    tau -= law.k_s * np.array([laws.smooth_signed_power(float(v), exponent, law.s0) for v in s])
    if isinstance(law, laws.FiniteTimeLaw):
        ns = np.linalg.norm(s)
        tau -= w0 + (law.d / ns if ns > law.eps else law.d / law.eps) * s
    else:
        tau += law.k_d * de
    return tau


@pytest.mark.parametrize("n", [1, 3, 6])
def test_kernel_step_equals_the_numpy_chain(n: int) -> None:
    model = _chain(n, 0)
    plant = kernel.pack_plant(model)
    for row in _states(n, seed=20 + n, count=20):
        q, dq, tau = row[0], row[1], 5.0 * row[2]
        x = kernel.pack_state(q, dq)
        kernel.plant_step(plant, x, tau, 1e-3)
        q_ref, dq_ref = rc.integrate(model, q, dq, tau, 1e-3)
        np.testing.assert_allclose(x[:n], q_ref, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(x[n : 2 * n], dq_ref, rtol=TOL, atol=TOL)


@pytest.mark.parametrize("kind", ["law1", "law2", "pdd", "hold"])
@pytest.mark.parametrize("n", [1, 3, 6])
def test_kernel_law_equals_the_numpy_chain_law(n: int, kind: str) -> None:
    model = _chain(n, 1)
    theta0 = tuple(model.theta * np.random.default_rng(n).uniform(0.7, 1.3, chain.n_params(n)))  # a wrong belief
    limit = tuple(np.full(n, 4.0))
    law: laws.FiniteTimeLaw | laws.DelayedFiniteTimeLaw | laws.PDdLaw
    if kind == "law1":
        law = laws.FiniteTimeLaw(theta0=theta0, torque_limit=limit)  # type: ignore[arg-type]
    elif kind == "law2":
        law = laws.DelayedFiniteTimeLaw(theta0=theta0, torque_limit=limit)  # type: ignore[arg-type]
    else:
        law = laws.PDdLaw(theta0=theta0, torque_limit=limit)  # type: ignore[arg-type]
    gains = laws.law_gains(law) if kind != "hold" else laws.HoldLaw(theta0, 2.0, model.gravity).packed.gains
    th0 = np.array(theta0)
    for row in _states(n, seed=40 + n):
        q, dq, e = row[0], row[1], row[2]
        if kind == "pdd":
            ref = law.k_p * e - law.b * dq + chain.gravity_torque(th0, q, law.gravity)  # type: ignore[union-attr]
        elif kind == "hold":
            ref = chain.gravity_torque(th0, q, model.gravity) - 2.0 * dq
        else:
            ref = _numpy_law(law, row)  # type: ignore[arg-type]
        clipped = np.clip(ref, -4.0, 4.0) if kind != "hold" else ref
        tau, s, saturated = _kernel_law(gains, row)
        np.testing.assert_allclose(tau, clipped, rtol=TOL, atol=TOL)
        assert saturated == bool(np.any(clipped != ref))


# -- packing -------------------------------------------------------------------------------


def test_packed_layouts() -> None:
    model = _chain(3, 2)
    plant = kernel.pack_plant(model)
    assert plant.dtype == np.float64 and plant.shape == (2 + chain.n_params(3) + 3,)
    assert plant[kernel.P_N] == 3 and plant[kernel.P_GRAVITY] == model.gravity
    np.testing.assert_array_equal(plant[kernel.P_THETA : kernel.P_THETA + 9], model.theta)
    np.testing.assert_array_equal(plant[-3:], model.friction)
    gains = laws.law_gains(laws.DelayedFiniteTimeLaw(theta0=tuple(model.theta)))
    assert gains[kernel.G_KIND] == kernel.LAW2 and gains[kernel.G_N] == 3 and gains[kernel.G_HAS_LIMIT] == 0.0
    np.testing.assert_array_equal(gains[kernel.G_HEAD + 3 :], model.theta)
    x = kernel.pack_state((1.0, 2.0), (3.0, 4.0), tau_extra=(5.0, 6.0))
    np.testing.assert_array_equal(x, [1, 2, 3, 4, 0, 0, 0, 0, 0, 0, 5, 6])


def test_packing_refuses_what_does_not_fit() -> None:
    with pytest.raises(ValueError, match="Theta0 has 4 entries"):
        laws.PDdLaw(theta0=(1.0, 2.0, 3.0, 4.0))
    with pytest.raises(ValueError, match="torque_limit must have 2 entries"):
        laws.PDdLaw(theta0=arm.LOCAL_THETA_NOMINAL, torque_limit=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="every part must have 2 entries"):
        kernel.pack_state((1.0, 2.0), (3.0,))
    with pytest.raises(TypeError, match="no kernel form"):
        laws.law_gains(object())  # type: ignore[arg-type]


# -- the plain-Python fallback and the cold compile ------------------------------------------

_PROBE = """
import numpy as np
from teleop.shared.model import arm, kernel, laws
from teleop.shared.model.chain import ChainModel
out = np.zeros(5)
x = kernel.pack_state((1.0, 1.2), (0.3, -0.2), (0.05, -0.02), (0.1, 0.2), (0.3, 0.1))
plant = kernel.pack_plant(arm.REMOTE_ARM)
for _ in range(50):
    kernel.tick(plant, laws.law_gains(laws.FiniteTimeLaw(theta0=arm.REMOTE_THETA_NOMINAL)), x, 1e-3, out)
print(kernel.COMPILED, *(repr(float(v)) for v in np.concatenate((x, out))))
"""


def _run(env_extra: dict[str, str]) -> subprocess.CompletedProcess[str]:
    env = os.environ | env_extra
    return subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env, timeout=120)


def test_plain_python_fallback_gives_the_compiled_numbers() -> None:
    plain = _run({"TELEOP_NO_NUMBA": "1"})
    assert plain.returncode == 0, plain.stderr
    flag, *values = plain.stdout.split()
    assert flag == "False" and "compiling" not in plain.stderr
    here = np.zeros(5)
    x = kernel.pack_state((1.0, 1.2), (0.3, -0.2), (0.05, -0.02), (0.1, 0.2), (0.3, 0.1))
    plant = kernel.pack_plant(arm.REMOTE_ARM)
    for _ in range(50):
        kernel.tick(plant, laws.law_gains(laws.FiniteTimeLaw(theta0=arm.REMOTE_THETA_NOMINAL)), x, 1e-3, here)
    np.testing.assert_allclose([float(v) for v in values], np.concatenate((x, here)), rtol=1e-13, atol=1e-13)


@pytest.mark.slow
@pytest.mark.skipif(not kernel.COMPILED, reason="numba is not installed")
def test_a_cold_compile_says_so_and_a_warm_cache_is_silent(tmp_path: Path) -> None:
    cache = {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache"), "TELEOP_NO_AOT": "1"}  # the JIT, its cache empty
    cold = _run(cache)
    assert cold.returncode == 0, cold.stderr
    assert cold.stderr.startswith("compiling the numba kernel (first run, ~")
    assert len(cold.stderr.strip().splitlines()) == 1
    warm = _run(cache)
    assert warm.returncode == 0, warm.stderr
    assert warm.stderr == "" and warm.stdout == cold.stdout


def test_warm_is_once_per_process() -> None:
    kernel.warm()
    assert kernel.warm() == 0.0


def test_main_refuses_unknown_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert kernel.main(["--nope"]) == 2
    assert "usage:" in capsys.readouterr().err
    assert kernel.main([]) == 0
    assert math.isfinite(float(capsys.readouterr().out.split("warm ")[1].split(" s")[0]))


def test_a_clamp_keeps_a_nan_visible_to_the_finiteness_checks() -> None:
    """NaN compares false: written as ``v if v < lim else lim`` it would become +lim and pass the
    station's non-finite check (fault and hold) as a full positive torque."""
    import math

    from teleop.shared.model import kernel

    assert math.isnan(kernel._clamp(math.nan, 2.0))
    assert kernel._clamp(math.inf, 2.0) == 2.0 and kernel._clamp(-math.inf, 2.0) == -2.0
    assert [kernel._clamp(v, 2.0) for v in (-3.0, -2.0, 0.5, 2.0, 3.0)] == [-2.0, -2.0, 0.5, 2.0, 2.0]


# -- the ahead-of-time build -----------------------------------------------------------------


def test_an_aot_build_from_another_source_is_ignored(monkeypatch: pytest.MonkeyPatch) -> None:
    """A build whose tag is not this source's hash (a kernel module edited since) is never loaded; the
    environment switches keep it out too."""
    import types

    from teleop.shared.model.kernel import _build

    stale = types.SimpleNamespace(source_tag=lambda: kernel._source_tag() ^ 1)
    fresh = types.SimpleNamespace(source_tag=kernel._source_tag)
    for module, expected in ((stale, None), (fresh, fresh)):
        monkeypatch.setattr(_build.importlib, "import_module", lambda name, m=module: m)
        assert _build._load_aot() is expected
        for flag in ("TELEOP_NO_AOT", "TELEOP_NO_NUMBA"):
            monkeypatch.setenv(flag, "1")
            assert _build._load_aot() is None
            monkeypatch.delenv(flag)
    assert kernel._source_tag() == kernel._source_tag() < 2**60


def test_every_entry_point_is_exported_with_its_signature() -> None:
    entry_points = {"law_torque", "plant_step", "tick", "coupled", "wall_step", "run_scenario", "station_step"}
    assert entry_points <= set(kernel._AOT_EXPORTS) <= set(kernel.__all__) | {"_probe"}
    for name, (signature, func) in kernel._AOT_EXPORTS.items():
        assert signature.startswith(("void(", "i8(")) and func.__name__ == name


@pytest.mark.slow
@pytest.mark.skipif(kernel.MODE != "aot", reason="no up-to-date AOT build (python -m teleop.shared.model.kernel --aot)")
def test_the_aot_build_gives_the_jit_numbers_without_importing_numba() -> None:
    aot = _run({})
    jit = _run({"TELEOP_NO_AOT": "1"})
    assert aot.returncode == 0 and jit.returncode == 0, aot.stderr + jit.stderr
    assert aot.stdout == jit.stdout and aot.stdout.startswith("True ")
    probe = "import sys; from teleop.shared.model import kernel; print(kernel.MODE, 'numba' in sys.modules)"
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert run.stdout.split() == ["aot", "False"], run.stderr


def _checking(name: str, signature: str, func: Any, calls: dict[str, int]) -> Any:
    """``func`` behind a check of its arguments against its AOT signature (the build checks none)."""
    import re

    kinds = re.findall(r"[fi]8(?:\[[:, ]*\])?", signature[signature.index("(") :])

    def checked(*args: Any) -> Any:
        assert len(args) == len(kinds), (name, len(args), signature)
        for i, (arg, kind) in enumerate(zip(args, kinds, strict=True)):
            dtype = np.float64 if kind.startswith("f8") else np.int64
            ndim = kind.count(":")
            if ndim == 0:
                ok = isinstance(arg, int | float | np.integer | np.floating) and not isinstance(arg, bool)
                ok = ok and (kind == "f8" or isinstance(arg, int | np.integer))
                assert ok, (name, i, type(arg), kind)
            else:
                assert isinstance(arg, np.ndarray) and arg.dtype == dtype and arg.ndim == ndim, (name, i, kind, arg)
        calls[name] = calls.get(name, 0) + 1
        return func(*args)

    return checked


def test_every_caller_passes_what_the_aot_build_was_compiled_for(monkeypatch: pytest.MonkeyPatch) -> None:
    """The stations (model, fast-wall and pymunk plants), the laws, the kernel and hybrid engines
    call the entry points only with the types of their signatures: under the AOT build another
    type is not refused but misread (wrong numbers or a crash)."""
    import tomllib

    from teleop.shared.core.scenario import parse_scenario, resolve_scenario_path
    from teleop.tools.sim import simulate

    def scenario(name: str, physics: str) -> Any:
        path = resolve_scenario_path(name)
        doc = tomllib.loads(path.read_text())
        doc["remote"]["physics"] = physics
        return parse_scenario(doc, path=str(path))

    calls: dict[str, int] = {}
    for name, (signature, _) in kernel._AOT_EXPORTS.items():
        monkeypatch.setattr(kernel, name, _checking(name, signature, getattr(kernel, name), calls))
    for name, physics, engines in (("paper-law2", "pymunk", ("stations", "hybrid")),
                                   ("paper-3dof-law2", "fast-wall", ("stations", "kernel")),
                                   ("paper-law1", "model", ("stations", "kernel"))):  # fmt: skip
        for engine in engines:
            simulate(scenario(name, physics), duration=0.3, engine=engine)
    laws.FiniteTimeLaw(theta0=arm.REMOTE_THETA_NOMINAL).step(
        (1.0, 0.5), (0.1, 0.0), (0.1, -0.1), (0.0, 0.1), (0.0, 0.0)
    )
    from teleop.local_station.station import LocalStation  # the Python reference stations (the tests' own)
    from teleop.remote_station.station import RemoteStation

    sc = scenario("paper-law1", "model")
    local, remote = LocalStation.from_scenario(sc, epoch=1), RemoteStation.from_scenario(sc, epoch=2)
    for k in range(3):
        local.step(k * sc.dt, ())
        remote.step(k * sc.dt, ())
    expected = {"coupled", "law_torque", "plant_step", "run_scenario", "hybrid_tick", "station_step"}
    assert expected <= set(calls), calls
