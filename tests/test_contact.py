"""Contact with the wall in the paper scenarios, and the operator feeling it on the local side.

The three ``paper-*`` scenarios run in full (35 s) with the remote arm in the pymunk world:
from 10 s the operator's set-point drives the remote end effector into the wall at x = 0.25 m,
after 25 s a second set-point takes it away. Each trace is computed once per module (a full
run takes 2-3 s); the variants without the wall stop at 25 s, the end of the contact phase.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.core.scenario import SCENARIO_DIR, Scenario, parse_scenario
from teleop.tools.plot import plot_trace
from teleop.tools.sim import main, phase_summary, simulate

PAPER = ("paper-law1", "paper-law2", "paper-pdd")
Trace = dict[str, np.ndarray]

CONTACT = (10.0, 25.0)  # s, the phase whose set-point presses into the wall
CLEAR_FROM = 28.0  # s, by then every law has left the wall (they all leave within 1 s of 25 s)
# Largest disturbance mismatch |w - w0| per joint (docs/PAPER.md: ~1.6 N m, the same on both
# joints), as a norm over the two joints: the torque level the laws reject as disturbance.
DISTURBANCE_MISMATCH = np.sqrt(2.0) * 1.6  # N m


def _doc(name: str) -> dict:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


def _scenario(name: str, edit: Callable[[dict], None] | None = None) -> Scenario:
    doc = _doc(name)
    if edit is not None:
        edit(doc)
    return parse_scenario(doc, path=str(SCENARIO_DIR / f"{name}.toml"))


def _drop_wall(doc: dict) -> None:
    del doc["wall"]


class _Runs:
    """Lazily computed, cached traces: ``runs.wall(name)`` (the session's shared full run,
    conftest's ``paper_trace``) and ``runs.free(name)``."""

    def __init__(self, paper_trace: Callable[[str], Trace]) -> None:
        self._paper_trace = paper_trace
        self._free: dict[str, Trace] = {}

    def wall(self, name: str) -> Trace:
        return self._paper_trace(name)

    def free(self, name: str) -> Trace:
        """The same scenario without the wall, up to the end of the contact phase."""
        if name not in self._free:
            self._free[name], _ = simulate(_scenario(name, _drop_wall), duration=CONTACT[1])
        return self._free[name]


@pytest.fixture(scope="module")
def runs(paper_trace: Callable[[str], Trace]) -> _Runs:
    return _Runs(paper_trace)


def _force(trace: Trace) -> np.ndarray:
    return np.hypot(trace["f_contact"][:, 0], trace["f_contact"][:, 1])


def _contact_mask(trace: Trace) -> np.ndarray:
    """Steps inside the contact phase where the wall pushes with more than 1 N."""
    t = trace["t"]
    return (t >= CONTACT[0]) & (t < CONTACT[1]) & (_force(trace) > 1.0)


@pytest.mark.parametrize("name", PAPER)
def test_scenario_has_wall_and_pymunk(name):
    sc = _scenario(name)
    assert sc.remote.physics == "pymunk"
    assert sc.wall is not None and sc.wall.x == 0.25
    assert sc.operator.stiffness == 50.0 and sc.operator.damping == 2.0  # paper values


@pytest.mark.parametrize("name", PAPER)
def test_real_contact_during_contact_phase_only(runs, name):
    trace = runs.wall(name)
    t, f = trace["t"], trace["f_contact"]
    assert len(t) == 35_000 and np.isfinite(f).all()
    dt = t[1] - t[0]
    mask = _contact_mask(trace)
    # more than 1 N for at least 1 s inside [10, 25)
    assert mask.sum() * dt >= 1.0
    # exactly zero in free motion and again after leaving the wall
    assert np.all(f[t < CONTACT[0]] == 0.0)
    assert np.all(f[t >= CLEAR_FROM] == 0.0)
    assert np.all(trace["tau_e"][t < CONTACT[0]] == 0.0) and np.all(trace["tau_e"][t >= CLEAR_FROM] == 0.0)
    # a wall normal to x, facing -x: it pushes the end effector toward -x, and the contact
    # loads the arm's joints (tau_e = -J^T F)
    assert np.all(f[mask, 0] < 0.0)
    mu = _scenario(name).wall.friction
    assert np.all(np.abs(f[mask, 1]) <= mu * np.abs(f[mask, 0]) * (1 + 1e-6))  # Coulomb cone
    assert np.linalg.norm(trace["tau_e"][mask], axis=1).min() > 0.0
    # the simulator's own summary agrees
    summary = phase_summary(trace)
    assert summary["contact_time_above_1N_s"] >= 1.0 and summary["finite"]


@pytest.mark.parametrize("name", PAPER)
def test_operator_feels_the_wall(runs, name):
    """The contact reaches the operator's side: tau_l and e_l differ from the run without wall.

    Both runs are deterministic and identical until the first contact, so any difference is the
    wall's. Material means: during the contact steps, the mean change of the local torque
    ``tau_l`` (norm over the two joints) exceeds the whole disturbance mismatch the laws reject
    (sqrt(2) * 1.6 N m) and 5 % of the torque the local law applies without the wall; the mean
    change of the coordination error ``e_l`` exceeds five times the largest |e_l| the same run
    holds in steady free motion (5-10 s), the law's coordination floor.
    """
    with_wall, without = runs.wall(name), runs.free(name)
    n = len(without["t"])
    np.testing.assert_array_equal(with_wall["t"][:n], without["t"])
    assert np.all(without["f_contact"] == 0.0)  # no wall, no contact
    t = without["t"]
    before = t < CONTACT[0]
    for key in ("q_l", "tau_l", "e_l"):  # identical in free motion: the wall is the only change
        np.testing.assert_array_equal(with_wall[key][:n][before], without[key][before])

    mask = _contact_mask(with_wall)[:n]
    d_tau = np.linalg.norm(with_wall["tau_l"][:n][mask] - without["tau_l"][mask], axis=1).mean()
    tau_free = np.linalg.norm(without["tau_l"][mask], axis=1).mean()
    assert d_tau > DISTURBANCE_MISMATCH, (d_tau, tau_free)
    assert d_tau > 0.05 * tau_free, (d_tau, tau_free)

    d_e = np.linalg.norm(with_wall["e_l"][:n][mask] - without["e_l"][mask], axis=1).mean()
    steady = (t >= 5.0) & (t < 10.0)
    floor = np.abs(without["e_l"][steady]).max()
    assert d_e > 5.0 * floor, (d_e, floor)
    # the remote arm is held back by the wall: the local side sees a larger error than in free space
    e_wall = np.linalg.norm(with_wall["e_l"][:n][mask], axis=1).mean()
    e_free = np.linalg.norm(without["e_l"][mask], axis=1).mean()
    assert e_wall > e_free


def test_model_physics_runs_without_contact(tmp_path):
    text = (SCENARIO_DIR / "paper-law2.toml").read_text()
    assert text.count('physics = "pymunk"') == 1
    path = tmp_path / "paper-law2-model.toml"
    path.write_text(text.replace('physics = "pymunk"', 'physics = "model"'))
    out = tmp_path / "out"
    # 15 s: into the contact phase, where the pymunk world would already be on the wall
    assert main(["--scenario", str(path), "--out", str(out), "--duration", "15", "--no-plots"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["remote_physics"] == "model"
    assert meta["summary"]["contact_time_above_1N_s"] == 0.0
    assert meta["summary"]["peak_contact_force_N"] == 0.0
    trace = np.load(out / "trace.npz")
    assert len(trace["t"]) == 15_000
    assert np.all(trace["f_contact"] == 0.0) and np.all(trace["tau_e"] == 0.0)
    assert np.isfinite(trace["q_r"]).all()
    # and the remote arm really moved toward the operator's set-point (no wall stops it)
    from teleop.shared.model.arm import REMOTE_ARM, forward_kinematics

    x = forward_kinematics(REMOTE_ARM, tuple(trace["q_r"][-1]))[1][0]
    assert x > 0.25


def test_contact_figure(runs, tmp_path):
    """contact.png shows the force: a real figure with the wall, left out without contact.

    Law 2 only (each call draws all the figures, ~2 s): its contact is the shortest.
    """
    flat = plot_trace(runs.free("paper-law2"), tmp_path / "free")
    assert "contact.png" not in {f.name for f in flat} and not (tmp_path / "free" / "contact.png").exists()
    assert "joints.png" in {f.name for f in flat}
    files = plot_trace(runs.wall("paper-law2"), tmp_path / "wall")
    png = tmp_path / "wall" / "contact.png"
    assert png in files
    assert png.stat().st_size > 10_000


def test_scenario_files_mark_choices():
    for name in PAPER:
        text = Path(SCENARIO_DIR / f"{name}.toml").read_text()
        setpoints = text.split("[[operator.setpoints]]")[1:]
        assert len(setpoints) == 2 and all("(choice" in s for s in setpoints), name
        assert "(choice" in text.split("[wall]")[1].split("\n\n")[0], name
