"""The quality and transparency figures on cases with a known answer, and on the paper scenarios."""

import json
import tomllib

import numpy as np
import pytest
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.metrics import (
    chatter,
    contact_position_error,
    force_tracking,
    free_space_damping,
    max_error,
    merge_views,
    pulse_felt,
    quality,
    quality_of_views,
    setpoint_errors,
    verdict,
)
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario, parse_scenario
from teleop.shared.model.arm import LOCAL_ARM, REMOTE_ARM
from teleop.tools.sim import compare_table, main, simulate

DT = 0.001


def synthetic(n: int = 10_000, joints: int = 2) -> dict[str, np.ndarray]:
    """A quiet coupled trace: both arms (of ``joints`` joints) at rest together, nothing in contact."""
    t = np.arange(n) * DT
    z = np.zeros((n, joints))
    return {
        "t": t, "q_l": z + 1.0, "q_r": z + 1.0, "dq_l": z.copy(), "dq_r": z.copy(), "e_l": z.copy(), "e_r": z.copy(),
        "tau_l": z.copy(), "tau_r": z.copy(), "tau_h": z.copy(), "tau_e": z.copy(),
        "f_contact": np.zeros((n, 2)), "setpoint": np.full((n, joints), np.nan), "delay_l": np.zeros(n), "mode_l": np.full(n, float(CouplingMode.COUPLED)),
        "mode_r": np.full(n, float(CouplingMode.COUPLED)), "alpha_l": np.ones(n), "alpha_r": np.ones(n),
    }  # fmt: skip


def test_chatter_of_a_tick_rate_square_wave():
    tr = synthetic()
    t = tr["t"]
    slow = 5.0 * np.sin(2 * np.pi * t)  # 1 Hz: the 11-sample mean follows it
    buzz = 3.0 * np.where(np.arange(len(t)) % 2 == 0, 1.0, -1.0)  # +-3 N m at 500 Hz
    tr["tau_l"] = np.stack([slow, slow + buzz], axis=1)
    c = chatter(tr)
    assert c["smoothing_samples"] == 11 and c["window_s"] == [5.0, 10.0]
    assert c["tau_l_Nm"][0] < 1e-3  # a smooth torque has none
    # 11 samples centred on a +A one hold 5 x +A and 6 x -A: mean -A/11, residual +-12 A / 11
    assert c["tau_l_Nm"][1] == pytest.approx(3.0 * 12 / 11, rel=1e-3) and c["max_Nm"] == c["tau_l_Nm"][1]


def test_free_space_damping_of_a_known_impedance():
    """tau_h = M ddq + B dq over a rest-to-rest motion: the operator's work per |dq|^2 is B."""
    tr = synthetic()
    t = tr["t"]
    x = np.clip((t - 1.0) / 4.0, 0.0, 1.0)
    q = 0.5 * (1 - np.cos(np.pi * x))  # 0 -> 1 rad from rest to rest over 1-5 s
    dq, ddq = np.gradient(q, DT), np.gradient(np.gradient(q, DT), DT)
    tr["dq_l"] = np.stack([dq, -0.5 * dq], axis=1)
    tr["tau_h"] = np.stack([0.3 * ddq + 40.0 * dq, 0.2 * -0.5 * ddq + 40.0 * -0.5 * dq], axis=1)
    tr["setpoint"] = np.where(t[:, None] >= 1.0, 1.0, np.nan) * np.ones((1, 2))
    assert free_space_damping(tr) == pytest.approx(40.0, rel=1e-3)
    assert free_space_damping(synthetic()) is None  # nobody moves it


def test_rigid_coupling_and_a_wall_of_known_stiffness():
    """Remote blocked at the wall, the master pushed in by tau_h through a coupling of stiffness k."""
    tr = synthetic()
    t = tr["t"]
    k, delay = 250.0, 0.3
    push = np.where(t >= 2.0, 20.0 + 5.0 * np.sin(3 * t), 0.0)
    tr["f_contact"][:, 0] = np.where(t >= 2.0, -40.0, 0.0)
    tr["tau_e"] = np.stack([push, 0.5 * push], axis=1)
    tr["delay_l"] = np.full(len(t), delay)
    # rigid coupling: the operator feels exactly the remote's contact torque, a delay late
    when = t - delay
    tr["tau_h"] = np.stack([np.interp(when, t, tr["tau_e"][:, j]) for j in range(2)], axis=1)
    tr["q_l"] = tr["q_r"] + tr["tau_h"] / k  # the master sinks in by tau / k
    ft = force_tracking(tr)
    assert ft["rms_Nm"] == pytest.approx([0.0, 0.0], abs=1e-9)  # reflected tau_e = tau_h
    assert ft["rows"] == int((t - delay >= 2.0).sum())  # only rows whose remote sample was in contact
    cpe = contact_position_error(tr, window=(3.0, 10.0))
    expected = np.abs(tr["tau_h"][(t >= 3.0)] / k).max(axis=1)
    assert cpe["mean_rad"] == pytest.approx(expected.mean()) and cpe["max_rad"] == pytest.approx(25.0 / k, rel=1e-3)
    tr["tau_h"] = tr["tau_h"] + np.array([2.0, -1.0])  # a constant force error
    assert force_tracking(tr)["rms_Nm"] == pytest.approx([2.0, 1.0], rel=1e-9)
    assert contact_position_error(synthetic()) is None and force_tracking(synthetic()) is None


def test_pulse_set_point_errors_and_verdict():
    tr = synthetic(30_000)
    t = tr["t"]
    tr["tau_h"][:, 1] = np.where((t >= 17.5) & (t < 20.5), 7.0, 1.0)
    assert pulse_felt(tr, [(17.0, 20.0)]) == [{"window_s": [17.0, 20.0], "peak_change_Nm": [0.0, 6.0]}]
    tr["setpoint"] = np.where(t[:, None] >= 10.0, np.array([[0.0, 1.0]]), np.nan)
    tr["setpoint"][t >= 25.0] = [1.3, 1.3]
    errs = setpoint_errors(tr, [10.0, 25.0])
    assert [e["from_s"] for e in errs] == [10.0, 25.0] and errs[0]["at_s"] == pytest.approx(24.999)
    assert errs[0]["error_rad"] == pytest.approx([1.0, 0.0]) and errs[1]["error_rad"] == pytest.approx([0.3, 0.3])
    sc = load_scenario("paper-law2")
    q = quality(tr, sc)
    ok, line = verdict(q)
    assert (
        ok and line.startswith("verdict: control worked; coupled from 0.00 s 100.0% of ticks") and "0 hold(s)" in line
    )
    tr["mode_l"][:1000] = tr["mode_r"][:1000] = 0.0  # waiting for 1 s: not counted against the share
    tr["mode_r"][20_000:20_500] = CouplingMode.HOLDING  # a hold of 0.5 s
    q = quality(tr, sc)
    assert (
        q["coupled_from_s_l"] == 1.0 and q["coupled_share_r"] == pytest.approx(1 - 500 / 29_000) and q["holds_r"] == 1
    )
    assert verdict(q)[0] and "coupled from 1.00 s 98.3% of ticks" in verdict(q)[1]
    tr["mode_l"][15_000:30_000] = CouplingMode.HOLDING  # the local side holds for the second half
    q = quality(tr, sc)
    assert q["holds_l"] == 1 and q["coupled_share_l"] == pytest.approx(14_000 / 29_000)
    ok, line = verdict(q)
    assert not ok and "control did not work: coupled only 48%" in line and "2 hold(s)" in line
    ok, line = verdict(quality(synthetic(3000), sc))  # 3 s: nothing settled to judge
    assert not ok and line.startswith("verdict: not judged (no settled window")


def _exact_pdd(k_p: float, *, wall: bool) -> dict[str, np.ndarray]:
    """PD+d, no delay, no disturbance, the exact model: the cases whose answers are known."""
    doc = tomllib.loads((SCENARIO_DIR / "paper-pdd.toml").read_text())
    doc["local"]["theta0"], doc["remote"]["theta0"] = list(LOCAL_ARM.theta), list(REMOTE_ARM.theta)
    doc["remote"]["q0"] = doc["local"]["q0"]  # start together, at rest
    doc["disturbance"] = {"w": {"offset": 0.0}, "w0": {"offset": 0.0}}
    for name in ("local_to_remote", "remote_to_local"):
        doc["channel"][name]["delay"] = {"kind": "constant", "seconds": 0.0}
    doc["gains"]["pdd"]["k_p"] = k_p
    doc["scenario"]["duration"] = 8.0
    if wall:
        doc["operator"]["setpoints"] = [{"t": 0.5, "q": [0.0, 1.0]}]  # into the wall
    else:
        del doc["wall"]
        doc["remote"]["physics"] = "model"
        doc["operator"]["setpoints"] = [{"t": 0.5, "q": [1.3, 1.1]}, {"t": 4.0, "q": [0.9, 0.8]}]
    trace, _ = simulate(parse_scenario(doc, path=str(SCENARIO_DIR / "paper-pdd.toml")))
    return trace


@pytest.mark.parametrize("k_p", [40.0, 400.0])
def test_free_space_damping_of_pdd_is_the_two_dampers(k_p):
    """Energy balance: the operator's work goes into b dq_l^2 + b dq_r^2 (b = 20 on each side)."""
    tr = _exact_pdd(k_p, wall=False)
    ratio = (tr["dq_r"] ** 2).sum() / (tr["dq_l"] ** 2).sum()
    # k_p 40: 30.52 N m s/rad measured (the remote lags, ratio 0.53); rigid k_p 400: 40.8, ~2b
    assert free_space_damping(tr) == pytest.approx(20.0 * (1.0 + ratio), rel=0.01 if k_p == 40.0 else 0.025)
    if k_p == 400.0:
        assert free_space_damping(tr) == pytest.approx(40.0, rel=0.025)


def test_static_contact_force_and_position_error_through_the_coupling_spring():
    """In settled contact tau_h = tau_e (both arms balance), and the master sits tau_h / k_p behind."""
    k_p = 40.0
    tr = _exact_pdd(k_p, wall=True)
    settled = (5.0, 8.0)
    t = tr["t"]
    rows = (t >= settled[0]) & (np.hypot(*tr["f_contact"].T) > 1.0)
    tau_e = tr["tau_e"][rows].mean(axis=0)
    ft = force_tracking(tr, window=settled)
    assert ft["rms_Nm"][0] < 0.01 * abs(tau_e[0]) and ft["rms_Nm"][1] < 0.02 * abs(tau_e[1])  # 0.13 of 18 N m
    cpe = contact_position_error(tr, window=settled)
    assert cpe["mean_rad"] == pytest.approx(np.abs(tau_e).max() / k_p, rel=0.01)  # 0.458 rad
    assert force_tracking(tr)["rms_Nm"][0] > 5.0  # over the whole contact, the impact dominates


@pytest.fixture(scope="module")
def paper_runs(paper_trace):
    """The three paper runs (the session's shared traces: conftest's ``paper_trace``)."""
    return {name: (load_scenario(name), paper_trace(name)) for name in ("paper-law1", "paper-law2", "paper-pdd")}


def test_chatter_on_the_paper_scenarios(paper_runs):
    """Settled free motion (5-10 s): below 0.5 N m RMS on every joint under every law.

    Measured with s0 = 0.2 rad/s: 0.0007 (Law 1), 0.0017 (Law 2), 0.0006 N m (PD+d); the paper's
    unsmoothed psi(s)^beta (s0 = 0) gave 15.7 and 13.6 N m on local joint 2.
    """
    for name, (sc, tr) in paper_runs.items():
        c = quality(tr, sc)["chatter"]
        assert c["max_Nm"] < 0.5, (name, c)
        assert len(c["tau_l_Nm"]) == 2 and len(c["tau_r_Nm"]) == 2


def test_chatter_comes_back_without_the_smoothing():
    doc = tomllib.loads((SCENARIO_DIR / "paper-law2.toml").read_text())
    doc["gains"]["law2"]["s0"] = 0.0
    sc = parse_scenario(doc, path=str(SCENARIO_DIR / "paper-law2.toml"))
    tr, _ = simulate(sc, duration=10.0)
    assert chatter(tr)["tau_l_Nm"][1] > 5.0  # 13.6 N m measured


def test_quality_of_the_paper_scenarios(paper_runs):
    q = {name: quality(tr, sc) for name, (sc, tr) in paper_runs.items()}
    # settled coordination: Law 1 7.4e-6 rad (6e-5 unsmoothed), Law 2 3.1e-3, PD+d 1.2e-2
    assert q["paper-law1"]["settled_max_abs_e_rad"] < 1e-4 and q["paper-law2"]["settled_max_abs_e_rad"] < 4.7e-3
    # in contact Law 2 tracks position ~4x better than PD+d (0.11 vs 0.42 rad)...
    assert (
        3 * q["paper-law2"]["contact_position_error"]["mean_rad"] < q["paper-pdd"]["contact_position_error"]["mean_rad"]
    )
    # ...and its master feels far more viscous in free space (680 vs 73 N m s/rad)
    assert q["paper-law2"]["free_space_damping_Nms_per_rad"] > 5 * q["paper-pdd"]["free_space_damping_Nms_per_rad"]
    # the pulse reaches the operator under both laws that get it; Law 1's scenario has none
    assert q["paper-law1"]["pulse_felt"] == []
    for name in ("paper-law2", "paper-pdd"):
        assert max(q[name]["pulse_felt"][0]["peak_change_Nm"]) > 5.0
        assert len(q[name]["setpoint_errors"]) == 2
    # PD+d reaches the release set-point, Law 2 stays short of it (the sticky master)
    assert (
        max(q["paper-pdd"]["setpoint_errors"][1]["error_rad"])
        < 0.05
        < max(q["paper-law2"]["setpoint_errors"][1]["error_rad"])
    )
    for name in q:
        assert verdict(q[name])[0], name
    table = compare_table({name: {"quality": v} for name, v in q.items()})
    assert "free-space damping felt" in table and "paper-pdd" in table.splitlines()[0]


def test_pdd_gets_the_papers_pulse_like_law2():
    pdd, law2 = load_scenario("paper-pdd"), load_scenario("paper-law2")
    assert pdd.disturbance.pulses == law2.disturbance.pulses
    ((side, pulse),) = pdd.disturbance.pulses
    assert side == "remote" and (pulse.start, pulse.stop, pulse.torque) == (17.0, 20.0, (60.0, 60.0))  # eq. 51


def test_sim_meta_has_stability_and_quality_and_says_when_44_45_fail(tmp_path, capsys):
    assert main(["--scenario", "paper-law2", "--out", str(tmp_path), "--duration", "10.5", "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "violates conditions (44)-(45)" in out and "VIOLATED (3.6x)" in out and "chatter" in out
    assert out.strip().splitlines()[-2].startswith("  verdict: control worked")
    meta = json.loads((tmp_path / "meta.json").read_text())
    c = meta["stability"]["law2_conditions"]
    assert set(c["local"]) >= {"T_dil", "T_bar", "kappa", "bound", "margin", "holds"} and c["holds"] is False
    assert meta["summary"]["quality"]["chatter"]["max_Nm"] < 0.5
    assert main(["--scenario", "paper-law1", "--out", str(tmp_path), "--duration", "3", "--no-plots"]) == 0
    out = capsys.readouterr().out
    ft = json.loads((tmp_path / "meta.json").read_text())["stability"]["finite_time"]
    assert ft["bound_holds"] and "Lemma 3 bound 1.60 s" in out


def test_merge_views_keeps_the_local_scenario_time():
    local = {
        "t": np.array([10.0, 10.001, 10.002]),
        "t_scenario": np.array([0.0, 0.001, 0.002]),
        "q_l": np.zeros((3, 2)),
    }
    remote = {"t": np.array([10.0005, 10.0015, 10.0025]), "t_scenario": np.array([0.0005, 0.0015, 0.0025]),
              "q_r": np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])}  # fmt: skip
    m = merge_views(local, remote)
    np.testing.assert_array_equal(m["t_scenario"], local["t_scenario"])
    np.testing.assert_allclose(m["q_r"][1], [0.5, 0.5])


@pytest.mark.parametrize("joints", [3, 6])
def test_per_joint_figures_have_a_value_per_joint(joints):
    """Every per-joint figure of an n-joint trace is n long and each value is its own column's."""
    tr = synthetic(30_000, joints)
    t = tr["t"]
    j = np.arange(joints)
    buzz = np.where(np.arange(len(t)) % 2 == 0, 1.0, -1.0)[:, None]
    tr["tau_l"] = buzz * (j + 1.0)  # chatter 12/11 (j + 1) N m on joint j
    tr["tau_e"] = np.where(t[:, None] >= 12.0, 10.0 * (j + 1.0), 0.0)
    tr["f_contact"][:, 0] = np.where(t >= 12.0, -30.0, 0.0)
    tr["tau_h"] = tr["tau_e"] + 0.5 * (j + 1.0)  # a force error of 0.5 (j + 1) N m, no delay
    tr["tau_h"][(t >= 17.5) & (t < 20.5), -1] += 4.0  # the pulse is felt on the last joint only
    tr["setpoint"] = np.where(t[:, None] >= 10.0, 0.1 * j, np.nan) + tr["q_l"]
    tr["e_l"][:, -1] = np.where(t >= 2.0, 0.0, 0.2)
    q = quality(tr, load_scenario("paper-law2"))
    assert q["joints"] == joints
    assert (
        q["chatter"]["tau_l_Nm"] == pytest.approx(12 / 11 * (j + 1.0), rel=1e-3)
        and len(q["chatter"]["tau_r_Nm"]) == joints
    )
    assert force_tracking(tr, (12.0, 17.0))["rms_Nm"] == pytest.approx(0.5 * (j + 1.0), rel=1e-9)
    assert q["force_tracking"]["rms_Nm"][:-1] == pytest.approx(0.5 * (j[:-1] + 1.0), rel=1e-9)  # the pulse: last joint
    (pulse,) = pulse_felt(tr, [(17.0, 20.0)])
    assert pulse["peak_change_Nm"] == pytest.approx([0.0] * (joints - 1) + [4.0])
    errs = setpoint_errors(tr, [10.0])
    assert errs[0]["error_rad"] == pytest.approx(0.1 * j) and len(errs[0]["tau_h_Nm"]) == joints
    assert max_error(tr)[0] == pytest.approx(0.2) and q["converge_below_1e-2_s"] == pytest.approx(2.0)
    table = compare_table({"chain": {"quality": q}})
    assert f"force tracking RMS joint {joints} (N m)" in table and f"joint {joints + 1} " not in table
    assert f"pulse felt, peak joint {joints} (N m)" in table
    json.dumps(q)  # JSON-ready, as meta.json / summary.json need

    local = {k: v for k, v in tr.items() if not k.endswith("_r") and k not in ("tau_e", "f_contact")}
    remote = {k: v[::2] for k, v in tr.items() if k == "t" or k.endswith("_r") or k in ("tau_e", "f_contact")}
    judged = quality_of_views(local, remote, load_scenario("paper-law2"))  # teleop-demo's verdict on two daemons
    assert judged["joints"] == joints and len(judged["force_tracking"]["rms_Nm"]) == joints
    assert judged["verdict"].startswith("verdict: ")
