"""The offline co-simulation reproduces the paper's claims; runs are deterministic."""

import json

import numpy as np
import pytest
from teleop.shared.core.scenario import load_scenario
from teleop.tools.sim import main, simulate


def window(trace, key, start, stop):
    t = trace["t"]
    return np.abs(trace[key][(t >= start) & (t < stop)])


@pytest.fixture(scope="module")
def law2_trace():
    trace, _ = simulate(load_scenario("paper-law2"))
    return trace


def test_law1_delay_free_coordinates(tmp_path):
    trace, _ = simulate(load_scenario("paper-law1"), duration=10.0)
    gap = np.abs(trace["q_l"] - trace["q_r"])[(trace["t"] >= 3.0) & (trace["t"] < 10.0)]
    assert gap.max() < 5e-3


def test_law2_with_paper_delays(law2_trace):
    assert window(law2_trace, "e_l", 5, 10).max() < 0.05
    assert window(law2_trace, "e_r", 5, 10).max() < 0.05
    for key, value in law2_trace.items():
        if key not in ("setpoint", "delay_l", "delay_r"):
            assert np.isfinite(value).all(), key
    assert np.abs(law2_trace["q_l"]).max() < 2 * np.pi and np.abs(law2_trace["tau_r"]).max() <= 200.0
    # the channel really applied the paper's delays (T_r seen by the local side, T_l by the remote)
    d = law2_trace["delay_l"][law2_trace["t"] > 2.0]
    assert 0.40 <= np.nanmin(d) and np.nanmax(d) <= 0.62


def test_pdd_coordinates_in_free_motion():
    trace, _ = simulate(load_scenario("paper-pdd"), duration=10.0)
    gap = np.abs(trace["q_l"] - trace["q_r"])[(trace["t"] >= 8.0) & (trace["t"] < 10.0)]
    assert gap.max() < 0.02


def test_same_seed_identical_trace():
    sc = load_scenario("paper-law2")
    a, _ = simulate(sc, duration=2.0)
    b, _ = simulate(sc, duration=2.0)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def test_cli_writes_trace_meta_and_figures(tmp_path, capsys):
    assert main(["--scenario", "paper-law2", "--out", str(tmp_path), "--duration", "1.0"]) == 0
    wrote = capsys.readouterr().out.strip().splitlines()[-1]
    assert wrote.endswith("trace.npz, meta.json, joints.png, errors.png, torques.png, delays.png"), wrote
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["remote_physics"] == "pymunk" and meta["seed"] == 1 and meta["realtime_factor"] > 0
    trace = np.load(tmp_path / "trace.npz")
    n = len(trace["t"])
    assert n == 1000
    for key in ("q_l", "q_r", "dq_l", "dq_r", "e_l", "e_r", "tau_l", "tau_r", "tau_h", "tau_e", "f_contact"):
        assert trace[key].shape == (n, 2), key
    for key in ("delay_l", "delay_r"):
        assert trace[key].shape == (n,)
    for png in ("joints.png", "errors.png", "torques.png", "delays.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    assert not (tmp_path / "contact.png").exists()  # the arm meets the wall at ~10.5 s: no contact in 1 s


def test_cli_bad_scenario_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\nlaw = "law2"\nduration = 1.0\n')
    assert main(["--scenario", str(bad), "--out", str(tmp_path)]) == 2
    assert "local: missing table" in capsys.readouterr().err


def test_a_misspelt_station_field_is_refused_as_the_daemons_refuse_it(tmp_path, capsys):
    """``[station]`` is checked by the simulator too: a typo is one line and exit 2, not ignored."""
    from teleop.shared.core.scenario import SCENARIO_DIR

    scenario = tmp_path / "typo.toml"
    scenario.write_text((SCENARIO_DIR / "paper-law1.toml").read_text() + "\n[station]\nrate_hzz = 1000\n")
    assert main(["--scenario", str(scenario), "--duration", "0.1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-sim: bad scenario: station.rate_hzz: unknown field"), err


def test_a_run_shorter_than_a_tick_or_too_big_for_memory_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["--scenario", "paper-law2", "--duration", "0.0004", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "teleop-sim: --duration 0.0004 is shorter than one tick (dt = 0.001 s)"
    assert main(["--scenario", "paper-law2", "--duration", "604800", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-sim: --duration 604800: the trace would need ")
    assert not (tmp_path / "trace.npz").exists()
