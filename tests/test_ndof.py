"""n joints end to end: the 3-DoF and 6-DoF scenarios in the simulator and the daemons, and the
scenario's joint vectors checked against the arm (a wrong length names the field)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from teleop.local_station.station import LocalStation, local_schema
from teleop.remote_station.station import RemoteStation, remote_schema
from teleop.shared.config import ConfigError
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario, parse_scenario
from teleop.shared.protocol.handshake import agreement_for
from teleop.tools.sim import simulate

N_JOINTS = {"paper-3dof-law1": 3, "paper-3dof-law2": 3, "chain-6dof-law2": 6}


@pytest.fixture(scope="module", params=sorted(N_JOINTS))
def run(request: pytest.FixtureRequest) -> tuple[Any, dict[str, np.ndarray]]:
    """Each scenario simulated over its whole duration (4-7 s of wall time each on the 2-core VM)."""
    scenario = load_scenario(request.param)
    trace, _ = simulate(scenario)
    return scenario, trace


def test_the_scenario_has_n_joints_everywhere(run: tuple[Any, dict[str, np.ndarray]]) -> None:
    scenario, trace = run
    n = N_JOINTS[scenario.name]
    assert scenario.dof == n and scenario.remote.arm.n == n and len(scenario.local.arm.lengths) == n
    assert agreement_for(scenario, rate_hz=1000.0, time_origin=None).dof == n
    for key in ("q_l", "dq_l", "e_l", "tau_l", "tau_h", "s_l", "q_r_seen", "setpoint", "q_r", "tau_r", "tau_e"):
        assert trace[key].shape == (len(trace["t"]), n), key
    assert trace["f_contact"].shape == (len(trace["t"]), 2)
    assert dict(local_schema(n))["q_l"] == n and dict(remote_schema(n))["f_contact"] == 2


def test_the_pair_converges_in_free_motion_makes_contact_and_never_holds(
    run: tuple[Any, dict[str, np.ndarray]],
) -> None:
    """Coupled from the start-up ramp to the end (no hold, no reflex); before the operator's first
    set-point the two arms agree within 10 mrad on every joint; the remote end effector then meets
    the wall (a contact force above 0.05 N for at least 0.5 s)."""
    scenario, trace = run
    t = trace["t"]
    for side in ("l", "r"):
        mode = trace[f"mode_{side}"]
        coupled = np.nonzero(mode == CouplingMode.COUPLED)[0]
        assert len(coupled) and t[coupled[0]] < 1.0, side
        assert (mode[coupled[0] :] == CouplingMode.COUPLED).all(), side
    first_setpoint = scenario.operator.script.points[0][0]
    free = (t >= 2.0) & (t < first_setpoint)
    gap = np.abs(trace["q_l"] - trace["q_r"]).max(axis=1)
    assert gap[free].max() < 0.01, f"{scenario.name}: free-motion |q_l - q_r| up to {gap[free].max():.4f} rad"
    force = np.hypot(*trace["f_contact"].T)
    touching = force > 0.05
    assert touching.sum() * scenario.dt >= 0.5, f"{scenario.name}: contact {touching.sum() * scenario.dt:.2f} s"
    assert t[np.argmax(touching)] >= first_setpoint  # the operator drove it there


def test_teleop_sim_runs_a_three_joint_scenario(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.sim", "--scenario", "paper-3dof-law1", "--duration", "2",
                           "--no-plots", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    trace = np.load(tmp_path / "trace.npz")
    assert trace["q_l"].shape == (2000, 3) and trace["q_r"].shape == (2000, 3)


# -- the scenario's joint vectors ----------------------------------------------------------------


def _doc(name: str = "paper-3dof-law2") -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.mark.parametrize(
    ("edit", "field", "reason"),
    [
        (lambda d: d["local"].update(q0=[0.1, 0.2]), "local.q0", "expected 3 numbers"),
        (lambda d: d["remote"].update(dq0=[0.0, 0.0]), "remote.dq0", "expected 3 numbers"),
        (lambda d: d["local"].update(torque_limit=[0.3, 0.3]), "local.torque_limit", "expected 3 numbers"),
        (lambda d: d["remote"].update(theta0=[0.1] * 5), "remote.theta0", "expected 9 numbers"),
        (lambda d: d["operator"]["setpoints"][1].update(q=[0.0, 0.0]), "operator.setpoints[1].q", "expected 3"),
        (lambda d: d["operator"].update(torque_limit=[0.3, 0.3]), "operator.torque_limit", "expected 3"),
        (
            lambda d: d.update(
                disturbance={"pulses": [{"side": "remote", "start": 1.0, "stop": 2.0, "torque": [0.1, 0.1]}]}
            ),
            "disturbance.pulses[0].torque",
            "expected 3 numbers",
        ),  # fmt: skip
        (
            lambda d: d["remote"].update(
                arm="paper_remote", theta0="paper_remote", q0=[1.0, 1.2], dq0=0.0, torque_limit=200.0
            ),
            "remote.arm",
            "same number of joints",
        ),  # fmt: skip
        (lambda d: d["local"]["arm"]["links"][1].update(com=0.5), "local.arm.links[1].com", "beyond the link's end"),
        (lambda d: d["local"].update(arm={"links": []}), "local.arm.links", "at least one link"),
    ],
)
def test_a_joint_vector_of_the_wrong_length_is_a_config_error_naming_the_field(edit: Any, field: str,
                                                                               reason: str) -> None:  # fmt: skip
    doc = _doc()
    edit(doc)
    with pytest.raises(ConfigError) as info:
        parse_scenario(doc)
    assert info.value.field == field and reason in info.value.reason, info.value


def test_station_limits_of_the_wrong_length_name_the_field() -> None:
    doc = _doc()
    doc["station"]["safety"] = {"q_min": [-3.0, -3.0], "q_max": [3.0, 3.0]}
    scenario = parse_scenario(doc)
    with pytest.raises(ConfigError, match=r"station.safety.q_min: expected 3 numbers"):
        LocalStation.from_scenario(scenario, epoch=1)


def test_an_inline_arm_is_a_chain_of_its_links() -> None:
    scenario = load_scenario("paper-3dof-law2")
    arm = scenario.local.arm
    assert arm.lengths == (0.135, 0.135, 0.1) and arm.mass == (0.05, 0.04, 0.04) and arm.com == (0.0675, 0.0675, 0.05)
    doc = _doc()
    doc["local"]["arm"] = {"length": [0.135, 0.135, 0.1], "m": [0.05, 0.04, 0.04], "inertia": [8e-5, 6e-5, 5e-5]}
    assert parse_scenario(doc).local.arm == arm  # the vector form, mid-link centres of mass
    six = load_scenario("chain-6dof-law2")
    assert six.dof == 6 and RemoteStation.from_scenario(six, epoch=2).plant.q == pytest.approx(six.remote.q0, abs=1e-15)


@pytest.mark.serial
@pytest.mark.multiprocess
def test_teleop_demo_runs_the_three_joint_pair(tmp_path: Path) -> None:
    """Both daemons as processes at 1 kHz over Zenoh on loopback, 4 s of paper-3dof-law2 (coupled from ~1 s)."""
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.demo", "--scenario", "paper-3dof-law2", "--duration", "4",
                           "--viewer", "none", "--out", str(out)], capture_output=True, text=True, timeout=180)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ok"] and summary["exit_codes"] == {"local": 0, "remote": 0}, summary
    local = np.load(out / "local.npz")
    remote = np.load(out / "remote.npz")
    for side, trace in (("local", local), ("remote", remote)):
        s = summary[side]
        # 1 kHz is the grid (+- 1 %, no drift) and every tick run is a trace row on it; how many
        # ran is the CPU the VM gave (the figure for a quiet machine is make bench's)
        assert s["link"]["rejected"] == 0 and abs(s["deadline_rate_hz"] - 1000.0) <= 10.0, s
        steps = np.diff(trace["t"]) * 1000.0
        assert len(trace["t"]) == s["ticks"] and np.allclose(steps, np.round(steps), atol=1e-3), s["ticks"]
    assert local["q_l"].shape[1] == 3 and remote["q_r"].shape[1] == 3
    coupled = local["mode_l"] == CouplingMode.COUPLED
    assert coupled[len(coupled) // 2 :].all()  # coupled through the second half of the run
    assert np.abs(local["e_l"][coupled]).max() < 0.02
