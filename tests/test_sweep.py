"""teleop-sweep: the verdict classifier on synthetic traces, the grid's paths, the CLI end to end
(tiny grids, 1-2 s runs), resume, interrupt, determinism, the cross-check with teleop-sim, flag errors."""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.metrics import VERDICTS, classify, periodicity
from teleop.shared.core.scenario import SCENARIO_DIR, load_scenario, parse_scenario
from teleop.shared.runtime.cli import UsageError
from teleop.tools import sim
from teleop.tools import sweep as sweep_cli
from teleop.tools.sweep import runner as runner_mod
from teleop.tools.sweep.grid import get_value, normalise, parse_vary, point_doc
from teleop.tools.sweep.toml_out import dumps

DELAY = "channel.local_to_remote.delay.offset,channel.remote_to_local.delay.offset"
GRID = ["--scenario", "paper-law2", "--vary", "gains.law2.lam=1:10:2", "--vary", f"{DELAY}=0.1:1:2"]


# ---- the verdict classifier on synthetic traces -------------------------------------------------


@pytest.fixture(scope="module")
def paper() -> object:
    return load_scenario("paper-law2")  # operator from 10 s: the judged window is 5-10 s


def synthetic(gap: np.ndarray, *, e: np.ndarray | None = None, tau: float = 1.0, hold_at: int | None = None) -> dict:
    """A trace on 0-10 s (dt 0.01): q_l = +gap/2, q_r = -gap/2 on both joints, e as given (default: the gap)."""
    n = len(gap)
    t = np.arange(n) * 0.01
    half = np.stack([gap / 2, gap / 2], axis=1)
    e = gap if e is None else e
    mode = np.full(n, int(CouplingMode.COUPLED))
    mode_r = mode.copy()
    if hold_at is not None:
        mode_r[hold_at:] = int(CouplingMode.HOLDING)
    zeros = np.zeros((n, 2))
    return {"t": t, "q_l": half, "q_r": -half, "dq_l": zeros, "dq_r": zeros, "e_l": np.stack([e, e], 1),
            "e_r": np.stack([-e, -e], 1), "tau_l": np.full((n, 2), tau), "tau_r": np.full((n, 2), tau),
            "mode_l": mode, "mode_r": mode_r, "alpha_l": np.ones(n), "alpha_r": np.ones(n)}  # fmt: skip


T = np.arange(1000) * 0.01


def test_classify_converged(paper: object) -> None:
    c = classify(synthetic(0.3 * np.exp(-T)), paper)
    assert c["verdict"] == "converged" and c["window_s"] == [5.0, 10.0]
    assert c["gap_decay_rate_per_s"] == pytest.approx(1.0, rel=0.05)  # the envelope of exp(-t)


def test_classify_oscillating_swap_mode(paper: object) -> None:
    gap = 0.3 * np.abs(np.sin(np.pi * T / 1.5))  # the arms trade places every 1.5 s
    c = classify(synthetic(gap, e=np.full_like(T, 0.02)), paper)
    assert c["verdict"] == "oscillating"
    assert c["gap_period_s"] == pytest.approx(1.5, abs=0.02) and c["gap_periodicity"] > 0.9


def test_classify_unsettled_when_slow_and_not_periodic(paper: object) -> None:
    c = classify(synthetic(0.5 * np.exp(-0.1 * T)), paper)
    assert c["verdict"] == "unsettled" and 0.05 < c["gap_decay_rate_per_s"] < 0.15


def test_classify_bounded_gap_like_e_is_not_the_swap_mode(paper: object) -> None:
    gap = 0.3 * np.abs(np.sin(np.pi * T / 1.5))
    assert classify(synthetic(gap), paper)["verdict"] == "unsettled"  # periodic, but e follows the gap


def test_classify_saturated(paper: object) -> None:
    c = classify(synthetic(0.3 * np.exp(-T), tau=200.0), paper)  # the paper's limit: 200 N m
    assert c["verdict"] == "saturated" and c["saturated_share"] == 1.0


def test_classify_held(paper: object) -> None:
    assert classify(synthetic(0.3 * np.exp(-T), hold_at=700), paper)["verdict"] == "held"


def test_classify_a_hold_after_the_window_is_not_the_verdicts(paper: object) -> None:
    t = np.arange(2000) * 0.01  # 0-20 s; judged 5-10 s; a hold at 15 s (say, a pulse in contact)
    c = classify(synthetic(0.3 * np.exp(-t), hold_at=1500), paper)
    assert c["verdict"] == "converged" and c["window_s"] == [5.0, 10.0]


def test_classify_never_coupled_is_not_held(paper: object) -> None:
    trace = synthetic(0.3 * np.exp(-0.1 * T))
    trace["mode_l"][:] = trace["mode_r"][:] = int(CouplingMode.WAITING)  # a delay longer than the run
    assert classify(trace, paper)["verdict"] == "unsettled"


def test_classify_diverged(paper: object) -> None:
    assert classify(synthetic(0.01 * np.exp(T)), paper)["verdict"] == "diverged"
    nan = synthetic(0.3 * np.exp(-T))
    nan["q_r"][800, 0] = np.nan
    assert classify(nan, paper)["verdict"] == "diverged"


def test_periodicity_of_a_sine_and_of_noise() -> None:
    strength, period = periodicity(np.sin(2 * np.pi * T / 0.8), 0.01)
    assert strength > 0.95 and period == pytest.approx(0.8, abs=0.02)
    assert periodicity(np.random.default_rng(1).normal(size=1000), 0.01)[0] < 0.3
    assert periodicity(np.ones(100), 0.01) == (0.0, None)


# ---- the grid -----------------------------------------------------------------------------------


def test_vary_parsing() -> None:
    a = parse_vary("gains.law2.lam=1:100:3", log=True)
    assert a.values == pytest.approx((1.0, 10.0, 100.0))
    assert parse_vary("wall.x=0.2:0.3:3", log=False).values == pytest.approx((0.2, 0.25, 0.3))
    assert parse_vary("local.q0[1]=1:1:1", log=False).values == (1.0,)
    for bad in ("gains.law2.lam=1:2:0", "gains.law2.lam=1:2:-3", "gains.law2.lam", "a..b=1:2:2", "x=1:2",
                "x=a:2:2", "x=1:1:3"):  # fmt: skip
        with pytest.raises(UsageError):
            parse_vary(bad, log=False)
    with pytest.raises(UsageError, match="STOP >= START"):
        parse_vary("gains.law2.lam=10:1:3", log=True)
    with pytest.raises(UsageError, match="> 0"):
        parse_vary("gains.law2.lam=0:1:3", log=True)


def test_normalise_keeps_the_scenario_and_exposes_numeric_delays() -> None:
    path = SCENARIO_DIR / "paper-law2.toml"
    raw = tomllib.loads(path.read_text())
    doc = normalise(raw)
    assert get_value(doc, "channel.local_to_remote.delay.offset") == 0.5
    assert get_value(doc, "channel.remote_to_local.delay.offset") == 0.51
    assert get_value(doc, "gains.law1.sigma") == 0.5  # a default, filled in
    a, b = parse_scenario(raw, path=str(path)), parse_scenario(doc, path=str(path))
    assert a.make_law("local") == b.make_law("local")
    ta, _ = sim.simulate(a, duration=1.0)
    tb, _ = sim.simulate(b, duration=1.0)
    assert all(np.array_equal(ta[k], tb[k], equal_nan=True) for k in ta)  # the same run, bit for bit


def test_point_doc_moves_joined_paths_together_and_maps_gains_per_law() -> None:
    doc = normalise(tomllib.loads((SCENARIO_DIR / "paper-law2.toml").read_text()))
    axes = [parse_vary(f"{DELAY}=1:1:1", log=False), parse_vary("gains.law2.lam=7:7:1", log=False)]
    p = point_doc(doc, axes, [1.5, 7.0], law="law1", seed=4)
    assert (
        get_value(p, "channel.local_to_remote.delay.offset")
        == get_value(p, "channel.remote_to_local.delay.offset")
        == 1.5
    )
    assert get_value(p, "gains.law1.lam") == 7.0 and get_value(p, "gains.law2.lam") == 3.0
    assert p["scenario"]["law"] == "law1" and p["scenario"]["seed"] == 4
    q = point_doc(doc, axes, [1.5, 7.0], law="pdd", seed=1)  # PD+d has no lambda: that axis leaves it alone
    assert parse_scenario(q).law == "pdd"


def test_toml_writer_round_trips_every_scenario() -> None:
    for path in SCENARIO_DIR.glob("*.toml"):
        doc = tomllib.loads(path.read_text())
        assert tomllib.loads(dumps(doc)) == doc, path.name


# ---- the command ----------------------------------------------------------------------------------


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_grid_end_to_end_in_process(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert sweep_cli.main([*GRID, "--duration", "1.5", "--jobs", "1", "--out", str(out)]) == 0
    rows = read_csv(out / "results.csv")
    assert len(rows) == 4 and all(r["verdict"] in VERDICTS for r in rows)
    assert [r["id"] for r in rows] == sorted(r["id"] for r in rows)
    for name in ("meta.json", "report.md", "map-verdict.png", "map-max_gap_rad.png", "points/law2-0003-s1.toml"):
        assert (out / name).exists(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["status"] == "done" and meta["runner"]["name"] == "processes" and meta["version"]
    assert "teleop-sim --scenario" in (out / "report.md").read_text()
    lam = {r["id"]: float(r["gains.law2.lam"]) for r in rows}
    assert sorted(set(lam.values())) == [1.0, 10.0]


@pytest.mark.multiprocess
def test_grid_end_to_end_on_two_processes(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert (
        sweep_cli.main([*GRID, "--duration", "1", "--jobs", "2", "--seeds", "2", "--out", str(out), "--no-plots"]) == 0
    )
    rows = read_csv(out / "results.csv")
    assert len(rows) == 8 and {r["seed"] for r in rows} == {"1", "2"}
    assert all(r["verdict"] in VERDICTS for r in rows)
    assert (out / "results.parquet").exists()


@pytest.mark.parametrize(
    ("physics", "runner", "engine"),
    [([], "processes", "auto"), (["--physics", "fast-wall"], "kernel", "stations")],
    ids=["pymunk-stations-runner", "fast-wall-kernel-runner-vs-stations-engine"],
)
def test_rerun_through_teleop_sim_gives_the_same_metrics(tmp_path: Path, physics: list[str], runner: str,
                                                         engine: str) -> None:  # fmt: skip
    """Points re-run by teleop-sim (with the kernel runner: through the stations engine) give the rows."""
    out = tmp_path / "s"
    assert sweep_cli.main([*GRID, *physics, "--duration", "2", "--jobs", "1", "--out", str(out), "--no-plots"]) == 0
    assert json.loads((out / "meta.json").read_text())["runner"]["name"] == runner
    rows = {r["id"]: r for r in read_csv(out / "results.csv")}
    for pid in ("law2-0000-s1", "law2-0003-s1"):
        rerun = tmp_path / pid
        assert sim.main(["--scenario", str(out / "points" / f"{pid}.toml"), "--duration", "2", "--out", str(rerun),
                         "--no-plots", "--engine", engine]) == 0  # fmt: skip
        q = json.loads((rerun / "meta.json").read_text())
        quality, stability = q["summary"]["quality"], q["stability"]
        assert float(rows[pid]["law2_margin_local"]) == pytest.approx(stability["law2_conditions"]["local"]["margin"])
        conv = rows[pid]["converge_below_1e-2_s"]
        assert (float(conv) if conv else None) == quality["converge_below_1e-2_s"]
        trace = dict(np.load(rerun / "trace.npz"))
        c = classify(trace, load_scenario(str(out / "points" / f"{pid}.toml")))
        assert rows[pid]["verdict"] == c["verdict"]
        assert float(rows[pid]["max_gap_rad"]) == pytest.approx(c["max_gap_rad"], rel=1e-12)
        assert float(rows[pid]["peak_tau_r_Nm"]) == pytest.approx(c["peak_tau_r_Nm"], rel=1e-12)


def test_kernel_runner_rows_are_the_stations_rows(tmp_path: Path) -> None:
    """--physics fast-wall: the kernel runner's rows equal the stations engine's on the same points,
    metric for metric (the engines' traces are bit-identical); meta.json and report.md say which physics."""
    out = tmp_path / "s"
    assert sweep_cli.main([*GRID, "--physics", "fast-wall", "--duration", "1.5", "--jobs", "1", "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["runner"]["name"] == "kernel" and meta["definition"]["physics"] == "fast-wall"
    assert meta["physics"]["remote_physics"] == "fast-wall" and "test_fast_wall" in meta["physics"]["note"]
    assert "Remote physics: `fast-wall` (`--physics`" in (out / "report.md").read_text()
    rows = {r["id"]: r for r in read_csv(out / "results.csv")}
    for pid in sorted(rows):
        doc = tomllib.loads((out / "points" / f"{pid}.toml").read_text())
        assert doc["remote"]["physics"] == "fast-wall"
        task = runner_mod.PointTask(pid, doc, str(SCENARIO_DIR / "paper-law2.toml"), 1.5)
        stations = runner_mod.simulate_point(task)
        kernel = runner_mod.kernel_point(task)
        stations.pop("elapsed_s"), kernel.pop("elapsed_s")
        assert stations == kernel
        assert {k: v for k, v in rows[pid].items() if k in kernel} == {
            k: "" if v is None else repr(v) if isinstance(v, float) else str(v) for k, v in kernel.items()
        }


def test_a_pymunk_sweep_falls_back_to_the_stations_with_the_reason_and_an_estimate() -> None:
    runner = runner_mod.choose_runner(load_scenario("paper-law2"), runs=400, jobs=2, duration=35.0)
    assert runner.name == "processes" and runner.point is runner_mod.simulate_point
    assert "pymunk" in runner.why and "--physics fast-wall" in runner.why and "min for 400 run(s)" in runner.why
    assert runner_mod.choose_runner(parse_scenario({**_doc("paper-law2"), "remote": {
        **_doc("paper-law2")["remote"], "physics": "model"}})) is runner_mod.KERNEL  # fmt: skip


def _doc(name: str) -> dict:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.mark.multiprocess
def test_the_batched_kernel_runner_on_two_processes_gives_the_in_process_csv(tmp_path: Path) -> None:
    args = [*GRID, "--physics", "fast-wall", "--duration", "1", "--seeds", "2", "--no-plots"]
    assert sweep_cli.main([*args, "--jobs", "2", "--out", str(tmp_path / "a")]) == 0
    assert sweep_cli.main([*args, "--jobs", "1", "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "results.csv").read_bytes() == (tmp_path / "b" / "results.csv").read_bytes()


def test_same_seeds_same_csv(tmp_path: Path) -> None:
    args = [*GRID, "--duration", "1", "--jobs", "1", "--no-plots"]
    assert sweep_cli.main([*args, "--out", str(tmp_path / "a")]) == 0
    assert sweep_cli.main([*args, "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "results.csv").read_bytes() == (tmp_path / "b" / "results.csv").read_bytes()


def test_interrupt_keeps_finished_rows_and_resume_runs_only_the_rest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "s"
    args = [*GRID, "--duration", "1", "--jobs", "1", "--out", str(out), "--no-plots"]
    ran: list[str] = []

    def interrupted_after_two(task: runner_mod.PointTask) -> dict:
        if len(ran) == 2:
            raise KeyboardInterrupt
        ran.append(task.id)
        return runner_mod.simulate_point(task)

    monkeypatch.setattr(
        sweep_cli, "choose_runner", lambda s, **kw: runner_mod.Runner("test", "interrupts", interrupted_after_two)
    )
    assert sweep_cli.main(args) == 130
    assert "--resume" in capsys.readouterr().err
    assert [r["id"] for r in read_csv(out / "results.csv")] == ran
    assert json.loads((out / "meta.json").read_text())["status"] == "interrupted"

    resumed: list[str] = []

    def counting(task: runner_mod.PointTask) -> dict:
        resumed.append(task.id)
        return runner_mod.simulate_point(task)

    monkeypatch.setattr(sweep_cli, "choose_runner", lambda s, **kw: runner_mod.Runner("test", "counts", counting))
    assert sweep_cli.main([*args, "--resume"]) == 0
    assert not set(resumed) & set(ran) and len(resumed) == 2
    assert len(read_csv(out / "results.csv")) == 4
    # a different sweep in the same folder is refused
    assert sweep_cli.main([*GRID, "--duration", "2", "--jobs", "1", "--out", str(out), "--resume"]) == 2
    assert "different sweep" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--vary", "gains.law2.lam=1:2:0"], "N must be >= 1"),
        (["--vary", "gains.law2.lam=-1:2:3"], "gains.law2.lam"),  # the loader's error names the field
        (["--vary", "gains.law2.lam=10:1:3", "--log"], "STOP >= START"),
        (["--vary", "gains.law2.nope=1:2:2"], "no gain 'nope'"),
        (["--vary", "operator.setpoints[5].t=1:2:2"], "has 2 elements"),
        (["--vary", "wall.nope=1:2:2"], "no field 'nope' in wall"),
        (["--vary", "a=1:2:2", "--vary", "b=1:2:2", "--vary", "c=1:2:2", "--vary", "d=1:2:2"], "at most 3 axes"),
        (["--vary", "gains.law2.lam=1:2:2", "--jobs", "0"], "--jobs must be >= 1"),
        (["--vary", "gains.law2.lam=1:2:2", "--seeds", "0"], "--seeds must be >= 1"),
        (["--vary", "gains.law2.lam=1:2:2", "--duration", "-1"], "--duration must be > 0"),
        (["--vary", "gains.law2.lam=1:2:2", "--compare", "law1,lawX"], "unknown law"),
        (["--vary", "scenario.law=1:2:2"], "not a number"),
        (["--vary", "gains.law2.lam=1:2:2", "--resume"], "holds no sweep"),
        (["--vary", "gains.law2.lam=1:2:2", "--jobs", "two"], "invalid int"),
        (["--vary", "gains.law2.lam=1:2:2", "--physics", "pymunk"], "invalid choice"),
    ],
)
def test_flag_errors_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                             message: str) -> None:  # fmt: skip
    out = tmp_path / "s"
    assert sweep_cli.main(["--scenario", "paper-law2", *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-sweep: ") and message in err[0], err
    assert not (out / "results.csv").exists()


def test_unwritable_out_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert sweep_cli.main([*GRID, "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write there" in err[0]
