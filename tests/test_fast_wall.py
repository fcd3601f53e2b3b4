"""The compiled wall ("fast-wall", :mod:`teleop.shared.model.contact`) against the pymunk world.

Cross-validation on the three paper scenarios up to the end of their contact phase (10-25 s:
the operator's set-point presses the remote end effector into the wall at x = 0.25 m): the
same scenario with ``[remote] physics = "pymunk"`` and ``"fast-wall"`` must agree on the
contact onset (within 50 ms), the mean contact force (within 15 %) and both arms' joint
positions over the contact phase (within 0.01 rad). Measured when the defaults were chosen:
onsets within 1 ms, mean forces within 0.4-1.6 %, positions within 2.2 mrad.
Then the contact law itself on single steps (Coulomb slip, sticking at rest, the world's radius),
the scenario field, the simulator's meta.json, and a blown-up step.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np
import pytest
import reference_chain as rc
from teleop.remote_station.station import make_plant
from teleop.remote_station.world import _WALL_DEPTH, WorldParams
from teleop.shared.config import ConfigError
from teleop.shared.core.scenario import SCENARIO_DIR, Scenario, WallParams, load_scenario
from teleop.shared.model import chain, kernel
from teleop.shared.model.arm import REMOTE_ARM
from teleop.shared.model.contact import WALL_DEPTH, ContactParams, WallPlant
from teleop.tools.sim import main, simulate

PAPER = ("paper-law1", "paper-law2", "paper-pdd")
CONTACT = (10.0, 25.0)  # s, the phase whose set-point presses into the wall (tests/test_contact.py)


def _with_physics(scenario: Scenario, physics: str) -> Scenario:
    return dataclasses.replace(scenario, remote=dataclasses.replace(scenario.remote, physics=physics))


@pytest.fixture(scope="module", params=PAPER)
def pair(request: pytest.FixtureRequest, paper_trace: Any) -> tuple[str, dict, dict]:
    sc = load_scenario(request.param)
    assert sc.remote.physics == "pymunk" and sc.wall is not None
    fast, _ = simulate(_with_physics(sc, "fast-wall"), duration=CONTACT[1])
    # the reference: the session's full pymunk run (conftest's paper_trace) up to the same end,
    # the very rows a run of CONTACT[1] s gives (the simulator is causal and seeded)
    n = len(fast["t"])
    ref = {k: v[:n] if isinstance(v, np.ndarray) and v.shape[:1] == (len(paper_trace(request.param)["t"]),) else v
           for k, v in paper_trace(request.param).items()}  # fmt: skip
    assert np.array_equal(ref["t"], fast["t"])
    return request.param, ref, fast


def _in_contact(trace: dict) -> np.ndarray:
    return np.hypot(trace["f_contact"][:, 0], trace["f_contact"][:, 1]) > 0.0


def _onset(trace: dict) -> float:
    t = trace["t"]
    touching = _in_contact(trace) & (t >= CONTACT[0])
    assert touching.any(), "no contact in the contact phase"
    return float(t[np.argmax(touching)])


def test_contact_onset_within_50_ms(pair):
    name, ref, fast = pair
    assert abs(_onset(fast) - _onset(ref)) <= 0.05, name


def test_mean_contact_force_within_15_percent(pair):
    name, ref, fast = pair
    t = ref["t"]
    phase = (t >= CONTACT[0]) & (t < CONTACT[1])
    means = []
    for trace in (ref, fast):
        touching = phase & _in_contact(trace)
        means.append(float(np.hypot(*trace["f_contact"][touching].T).mean()))
    assert means[0] > 5.0, (name, means)  # a real press (15-35 N in these scenarios)
    assert abs(means[1] - means[0]) <= 0.15 * means[0], (name, means)


def test_positions_within_10_mrad_over_the_contact_phase(pair):
    name, ref, fast = pair
    t = ref["t"]
    phase = (t >= min(_onset(ref), _onset(fast))) & (t < CONTACT[1])
    for key in ("q_r", "q_l"):
        worst = float(np.abs(ref[key][phase] - fast[key][phase]).max())
        assert worst < 0.01, (name, key, worst)


def test_defaults_are_the_worlds_geometry():
    assert ContactParams().ee_radius == WorldParams().ee_radius
    assert WALL_DEPTH == _WALL_DEPTH


def _pressed_pose(overlap: float) -> tuple[np.ndarray, float]:
    """A pose of the paper's remote arm and a wall face ``overlap`` (m) inside its end-effector circle."""
    q = np.array([0.9, 1.1])
    tip = rc.end_effector(REMOTE_ARM, q)
    return q, float(tip[0] + 0.02 - overlap)


def test_sliding_contact_obeys_coulomb():
    q, x_face = _pressed_pose(1e-3)
    wall = WallParams(x=x_face, friction=0.3)
    plant = WallPlant(REMOTE_ARM, tuple(q), (0.0, 0.0), wall=wall, params=ContactParams(substeps=1))
    # joint speeds that move the end effector fast along the face (+y) and not into it
    jac = chain.jacobian(REMOTE_ARM, q)
    dq = np.linalg.solve(jac, np.array([0.0, 0.5]))
    plant._x[2:4] = dq
    plant.step(tuple(chain.gravity_torque(REMOTE_ARM.theta, q, REMOTE_ARM.gravity)), 1e-3)
    fx, fy = plant.contact_force
    assert plant.in_contact and fx < 0.0  # the wall pushes toward -x
    assert math.isclose(abs(fy), 0.3 * abs(fx), rel_tol=1e-12)
    assert fy < 0.0  # friction opposes the +y slide
    np.testing.assert_allclose(plant.tau_e, -(jac.T @ np.array([fx, fy])), rtol=1e-12, atol=1e-12)


def test_pressing_at_rest_sticks_and_balances_the_torque():
    q, x_face = _pressed_pose(0.0)  # the circle just touches the face
    wall = WallParams(x=x_face, friction=0.3)
    plant = WallPlant(REMOTE_ARM, tuple(q), (0.0, 0.0), wall=wall)
    push = np.array([20.0, 2.0])  # N: into the wall, with a tangential part under mu F_n
    jac = chain.jacobian(REMOTE_ARM, q)
    for _ in range(2000):  # 2 s at 1 ms
        qq = np.array(plant.q)
        tau = chain.gravity_torque(REMOTE_ARM.theta, qq, REMOTE_ARM.gravity) + chain.jacobian(REMOTE_ARM, qq).T @ push
        plant.step(tuple(tau), 1e-3)
    assert plant.in_contact
    assert np.abs(plant.dq).max() < 1e-6
    np.testing.assert_allclose(plant.contact_force, -push, rtol=1e-4)  # the wall carries the push, friction too
    moved = rc.end_effector(REMOTE_ARM, np.array(plant.q)) - rc.end_effector(REMOTE_ARM, q)
    assert 0.0 < moved[0] < 1e-4  # pressed in by F / (m_n omega^2), ~15 um
    assert abs(moved[1]) < 1e-5  # stuck where it met the wall: no creep along it
    assert 0.0 < plant.penetration < 1e-4
    np.testing.assert_allclose(plant.tau_e, jac.T @ push, rtol=1e-3)


def test_free_space_is_the_model_plant():
    sc = _with_physics(load_scenario("paper-law2"), "fast-wall")
    plant = make_plant(sc)
    assert isinstance(plant, WallPlant)
    free = WallPlant(REMOTE_ARM, (0.5, 0.5), (0.0, 0.0), wall=None, params=ContactParams(substeps=1))
    x = kernel.pack_state((0.5, 0.5), (0.0, 0.0))
    for _ in range(100):
        free.step((1.0, -0.5), 1e-3)
        kernel.plant_step(kernel.pack_plant(REMOTE_ARM), x, np.array([1.0, -0.5]), 1e-3)
    np.testing.assert_array_equal(free.q, x[:2])
    assert free.contact_force == (0.0, 0.0) and free.tau_e == (0.0, 0.0)


def test_a_blown_up_step_keeps_the_last_pose():
    plant = WallPlant(REMOTE_ARM, (0.5, 0.5), (0.0, 0.0), wall=None)
    plant.step((0.0, 0.0), 1e-3)
    q = plant.q
    plant.step((math.nan, 0.0), 1e-3)
    assert plant.diverged and plant.q == q and plant.dq == (0.0, 0.0)


def test_scenario_physics_field(tmp_path):
    text = (SCENARIO_DIR / "paper-law2.toml").read_text()
    assert 'physics = "pymunk"' in text
    path = tmp_path / "fast.toml"
    path.write_text(text.replace('physics = "pymunk"', 'physics = "fast-wall"', 1))
    assert load_scenario(str(path)).remote.physics == "fast-wall"
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('physics = "pymunk"', 'physics = "bullet"', 1))
    with pytest.raises(ConfigError, match="physics"):
        load_scenario(str(bad))


def test_sim_meta_says_fast_wall(tmp_path):
    path = tmp_path / "fast.toml"
    path.write_text((SCENARIO_DIR / "paper-law2.toml").read_text().replace('physics = "pymunk"',
                                                                          'physics = "fast-wall"', 1))  # fmt: skip
    out = tmp_path / "out"
    assert main(["--scenario", str(path), "--out", str(out), "--duration", "0.5", "--no-plots"]) == 0
    assert json.loads((out / "meta.json").read_text())["remote_physics"] == "fast-wall"
