"""Scenario files: the shipped ones load; bad ones fail naming the field and the reason."""

import tomllib

import pytest
from teleop.shared.config import ConfigError
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario, parse_scenario

PAPER = ["paper-law1", "paper-law2", "paper-pdd"]


SHIPPED = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml") if "[scenario]" in p.read_text())


def test_every_paper_scenario_is_shipped():
    assert set(PAPER) <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load(name):
    sc = load_scenario(name)
    assert sc.duration > 0 and sc.dt > 0
    sc.make_law("local")


def test_paper_law2_values():
    sc = load_scenario("paper-law2")
    assert sc.law == "law2" and sc.local.q0 == (1.1, 0.9) and sc.remote.q0 == (1.0, 1.2)
    assert sc.disturbance.on("remote", 18.0, 2)[0] == pytest.approx(60.0 + sc.disturbance.w(18.0))
    assert sc.disturbance.on("local", 18.0, 2)[0] == pytest.approx(sc.disturbance.w(18.0))
    assert sc.operator.script(5.0) is None and sc.operator.script(12.0) == (0.0, 1.0)


def doc(name="paper-law2"):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.mark.parametrize(
    ("edit", "field", "reason"),
    [
        (lambda d: d["scenario"].pop("law"), "scenario.law", "missing"),
        (lambda d: d["scenario"].update(law="law9"), "scenario.law", "must be one of"),
        (lambda d: d["scenario"].update(duration=-1.0), "scenario.duration", "must be >"),
        (lambda d: d["local"].update(q0=[1.0]), "local.q0", "expected 2 numbers"),
        (lambda d: d["local"].update(q0=[1.0, "x"]), "local.q0[1]", "expected a number"),
        (lambda d: d["remote"].update(arm="ur5"), "remote.arm", "unknown preset"),
        (lambda d: d["gains"]["law2"].update(beta=1.5), "gains.law2.beta", "must be < 1.0"),
        (lambda d: d["gains"]["law2"].update(kt=1.0), "gains.law2.kt", "unknown field"),
        (lambda d: d["gains"]["law2"].update(s0=-0.1), "gains.law2.s0", "must be >= 0.0"),
        (lambda d: d.update(station={"coupling": {"start": "later"}}), "station.coupling.start", "must be one of"),
        (
            lambda d: d.update(station={"coupling": {"history_horizon": -1.0}}),
            "station.coupling.history_horizon",
            ">= 0.0",
        ),
        (
            lambda d: d.update(station={"coupling": {"derivative_time": "peer"}}),
            "station.coupling.derivative_time",
            "must be one of",
        ),
        (lambda d: d["operator"]["setpoints"][1].update(t=5.0), "operator.setpoints[1].t", "must increase"),
        (
            lambda d: d["channel"]["local_to_remote"].update(loss={"kind": "bernoulli", "p": 2.0}),
            "channel.local_to_remote.loss.p",
            "",
        ),
        (lambda d: d.update(extra={}), "extra", "unknown field"),
        (lambda d: d["remote"].update(physics="bullet"), "remote.physics", "must be one of"),
    ],
)
def test_bad_scenarios_name_the_field(edit, field, reason):
    d = doc()
    edit(d)
    with pytest.raises(ConfigError) as info:
        sc = parse_scenario(d)
        # channel tables are parsed when the stations are built
        from teleop.shared.core.coupling import coupling_from_scenario

        coupling_from_scenario(sc, "local", epoch=1, dt=sc.dt)
    assert info.value.field == field
    assert reason in info.value.reason


def test_unknown_scenario_lists_known():
    with pytest.raises(ConfigError, match="paper-law2"):
        load_scenario("no-such-scenario")


def test_invalid_toml_is_a_config_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\nlaw = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(str(bad))
