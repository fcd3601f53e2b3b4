"""scenarios/station-example.toml: every station field, commented, and it loads through
``--station-config`` as the daemons parse it; its [station.coupling] and [station.safety]
reach the coupling."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from teleop.shared.config import ConfigError, load
from teleop.shared.core.coupling import CouplingParams, coupling_from_scenario
from teleop.shared.core.safety import SafetyParams
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario
from teleop.shared.runtime.daemon_cli import (
    StationSettings,
    build_parser,
    settings_from_args,
    station_config_doc,
    with_station_config,
)

EXAMPLE = SCENARIO_DIR / "station-example.toml"
ROOT = Path(__file__).resolve().parents[1]


def parse(side: str, scenario: str, *extra: str):  # noqa: ANN201
    """(settings, scenario) as ``teleop-<side> --scenario S --station-config ... EXTRA`` builds them."""
    args = build_parser(side).parse_args(["--scenario", scenario, *extra])
    sc = with_station_config(load_scenario(args.scenario), station_config_doc(args.station_config))
    return settings_from_args(args, sc), sc


def test_the_example_holds_every_station_field_each_with_a_comment():
    doc = tomllib.loads(EXAMPLE.read_text())
    station = doc["station"]
    assert set(doc) == {"station"}
    assert set(station) - {"coupling", "safety"} == {f.name for f in dataclasses.fields(StationSettings)}
    assert set(station["coupling"]) == {f.name for f in dataclasses.fields(CouplingParams)}
    assert set(station["safety"]) == {f.name for f in dataclasses.fields(SafetyParams)}
    for line in EXAMPLE.read_text().splitlines():
        if re.match(r"^\w+ *=", line):
            assert re.search(r"#\s*\S.{10,}", line), f"no comment: {line}"


@pytest.mark.parametrize("side", ["local", "remote"])
def test_the_example_loads_through_station_config_and_holds_the_defaults(side):
    settings, scenario = parse(side, "paper-law2", "--station-config", str(EXAMPLE))
    assert settings == StationSettings()
    coupling = coupling_from_scenario(scenario, side, epoch=1, dt=1e-3)
    assert coupling.params == CouplingParams().for_joints(2)
    assert load(SafetyParams, scenario.station["safety"], "station.safety") == SafetyParams()


def test_station_config_coupling_reaches_the_coupling_and_flags_win(tmp_path):
    edited = (
        EXAMPLE.read_text()
        .replace("rate_hz = 1000.0", "rate_hz = 500.0")
        .replace("link_timeout = 0.05", "link_timeout = 0.2")
        .replace("startup_tolerance = 0.35", "startup_tolerance = 0.2")
        .replace('recovery = "latch"', 'recovery = "auto"')
    )
    cfg = tmp_path / "station.toml"
    cfg.write_text(edited)
    settings, scenario = parse("local", "paper-law2", "--station-config", str(cfg), "--duration", "3")
    assert settings.rate_hz == 500.0 and settings.duration == 3.0  # the flag over the file
    params = coupling_from_scenario(scenario, "local", epoch=1, dt=2e-3).params
    assert params.link_timeout == 0.2 and params.startup_tolerance == 0.2
    assert load(SafetyParams, scenario.station["safety"], "station.safety").recovery == "auto"
    # only the keys a file sets go over the scenario's: soak profiles set link_timeout = 0.1
    cfg.write_text("[station.coupling]\nramp_time = 0.5\n")
    _, scenario = parse("remote", "soak-jitter-loss", "--station-config", str(cfg))
    params = coupling_from_scenario(scenario, "remote", epoch=1, dt=1e-3).params
    assert params.link_timeout == 0.1 and params.ramp_time == 0.5


@pytest.mark.parametrize(("text", "field"), [
    ("[station.coupling]\nlink_timeout = -1.0\n", "station.coupling.link_timeout"),
    ("[station.coupling]\nspeed = 1.0\n", "station.coupling"),
    ("[station]\nrate_hz = 5.0\n", "station.rate_hz"),
    ("[station.safety]\nrecovery = \"sometimes\"\n", "station.safety.recovery"),
    ("[stations]\n", ""),
])  # fmt: skip
def test_a_bad_station_config_names_the_field(tmp_path, text, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    with pytest.raises(ConfigError) as exc:
        parse("local", "paper-law2", "--station-config", str(cfg))
    assert exc.value.field.startswith(field), str(exc.value)


@pytest.mark.multiprocess
def test_a_daemon_runs_with_the_example(tmp_path, free_port):
    cfg = tmp_path / "station.toml"
    cfg.write_text(EXAMPLE.read_text().replace("rate_hz = 1000.0", "rate_hz = 500.0"))
    from teleop.shared.runtime.keys import write_key_file

    key = write_key_file(tmp_path / "pair.key")
    proc = subprocess.run([sys.executable, "-m", "local_station", "--station-config", str(cfg), "--duration", "0.5",
                           "--out", str(tmp_path), "--listen", f"tcp/127.0.0.1:{free_port()}", "--session", f"teststation{os.getpid()}",
                           "--key-file", str(key)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((tmp_path / "local.summary.json").read_text())
    assert summary["settings"]["rate_hz"] == 500.0 and summary["exit_reason"] == "duration"
