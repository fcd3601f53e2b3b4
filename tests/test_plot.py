"""teleop-plot's figures: written where asked, titled with the scenario, legends clear of the data,
far-out peaks clipped and annotated, empty figures left out.

One short teleop-sim run (paper-law1, 12 s: through the impact on the wall at ~10.5 s, whose
-550 N m spike in tau_e would squash the rest of torques.png) serves every test.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.transforms import Bbox
from teleop.shared.core.scenario import SCENARIO_DIR
from teleop.tools.plot import build_figures, bulk_limits, hold_spans, main, plot_run, run_title
from teleop.tools.sim import main as sim_main

SECONDS = 12.0


@pytest.fixture(scope="module")
def law1_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("law1")
    assert sim_main(["--scenario", "paper-law1", "--duration", str(SECONDS), "--out", str(out), "--no-plots"]) == 0
    return out


@pytest.fixture(scope="module")
def figures(law1_run):
    from teleop.shared.core.trace import load_merged

    figs = dict(build_figures(load_merged(law1_run), title=run_title(law1_run)))
    for fig in figs.values():
        fig.canvas.draw()
    yield figs
    for fig in figs.values():
        plt.close(fig)


def test_pngs_are_written_beside_the_trace_and_stale_ones_removed(law1_run):
    (law1_run / "delays.png").write_bytes(b"stale")  # as if from an earlier Law 2 run in the same directory
    files = plot_run(law1_run)
    assert [f.name for f in files] == ["joints.png", "errors.png", "torques.png", "contact.png"]
    for f in files:
        assert f.parent == law1_run and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 20_000
    assert not (law1_run / "delays.png").exists()  # Law 1 has no delay: no flat-zero figure


def test_legends_do_not_overlap_the_plotted_data(figures):
    assert set(figures) == {"joints.png", "errors.png", "torques.png", "contact.png"}
    for name, fig in figures.items():
        renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
        legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
        assert legends, name
        for ax in fig.axes:
            lines = [line for line in ax.get_lines() if len(line.get_xdata()) > 1]
            assert lines, name
            # the data as drawn: each line's extent, within the axes it is clipped to
            drawn = [Bbox.intersection(line.get_window_extent(renderer), ax.bbox) for line in lines]
            data = Bbox.union([b for b in drawn if b is not None])
            for legend in legends:
                box = legend.get_window_extent(renderer)
                assert not box.overlaps(data), (name, ax.get_ylabel(), box, data)


def test_labels_titles_and_the_clipped_impact_peak(figures):
    joints = figures["joints.png"]
    assert [ax.get_ylabel() for ax in joints.axes] == ["q1 (rad)", "q2 (rad)"]
    assert [ax.get_ylabel() for ax in figures["errors.png"].axes] == ["e1 (rad)", "e2 (rad)"]
    for fig in figures.values():
        assert fig.get_suptitle().startswith("paper-law1 (law1): ")
    torques = figures["torques.png"]
    assert [ax.get_ylabel() for ax in torques.axes] == [
        "\N{GREEK SMALL LETTER TAU}1 (N m)",
        "\N{GREEK SMALL LETTER TAU}2 (N m)",
    ]
    top = torques.axes[0]
    lo, hi = top.get_ylim()
    tau_e = next(line for line in top.get_lines() if line.get_label().startswith("tau_e"))
    peak = float(np.min(tau_e.get_ydata()))
    assert peak < -400.0 and lo > -120.0  # the spike is clipped, the contact plateau (~-40 N m) stays readable
    notes = [t.get_text() for t in top.texts]
    assert any(n.startswith(f"tau_e1 peak {peak:.0f} N m at 10.") and "off scale" in n for n in notes), notes


def test_bulk_limits_leave_a_well_spread_panel_alone():
    t = np.linspace(0.0, 10.0, 1000)
    assert bulk_limits([np.sin(t), np.cos(t)]) is None
    spiky = np.sin(t)
    spiky[500] = -50.0
    lo, hi = bulk_limits([spiky])
    assert -1.2 < lo < -1.0 and 1.0 < hi < 1.2


def test_hold_spans_join_a_flickering_hold():
    t = np.arange(0.0, 1.0, 0.001)
    holding = np.zeros(len(t), dtype=bool)
    holding[100:110] = holding[130:140] = True  # 20 ms apart: one span
    holding[500:600] = True
    assert hold_spans(t, holding) == [(0.1, pytest.approx(0.139)), (0.5, pytest.approx(0.599))]
    assert hold_spans(t, np.zeros(len(t), dtype=bool)) == []


def test_titles_name_the_scenario_of_a_demo_or_soak_directory(tmp_path):
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "summary.json").write_text(json.dumps({"scenario": "paper-pdd"}))
    assert run_title(demo) == "paper-pdd (pdd)"
    soak = tmp_path / "soak"
    soak.mkdir()
    (soak / "report.json").write_text(json.dumps({"meta": {"scenario": str(SCENARIO_DIR / "soak-jitter-loss.toml")}}))
    assert run_title(soak) == "soak-jitter-loss (law2)"
    assert run_title(tmp_path / "plain") == "plain"


def test_teleop_plot_on_a_directory_without_traces_is_one_clear_line(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-plot: ") and "missing" in err[0]


def test_one_loader_reads_a_sim_trace_and_a_daemon_pair_with_chunks(law1_run, tmp_path):
    """load_run: the simulator's trace.npz as it is; the daemons' local.npz + remote.chunks as a
    pair (load_merged joins it; the sim trace's columns come back from the pair unchanged)."""
    from teleop.local_station.station import LOCAL_SCHEMA
    from teleop.shared.core.trace import ChunkedTraceWriter, load_merged, load_run

    sim = load_run(law1_run)
    assert isinstance(sim, dict) and len(sim["t"]) > 1000
    local = {name: sim[name] for name, _ in LOCAL_SCHEMA if name in sim}
    remote = {k: v for k, v in sim.items() if k not in local or k == "t"}
    np.savez(tmp_path / "local.npz", **local)
    writer = ChunkedTraceWriter(tmp_path / "remote", (("t", 1),))
    half = len(sim["t"]) // 2
    writer.write_arrays({k: v[:half] for k, v in remote.items()})
    writer.write_arrays({k: v[half:] for k, v in remote.items()})
    pair = load_run(tmp_path)
    assert isinstance(pair, tuple) and np.array_equal(pair[1]["t"], sim["t"])
    merged = load_merged(tmp_path)
    assert all(np.array_equal(merged[k], sim[k], equal_nan=True) for k in sim)
    (tmp_path / "local.npz").unlink()
    with pytest.raises(FileNotFoundError, match="local.npz"):
        load_run(tmp_path)


@pytest.mark.serial
@pytest.mark.multiprocess
@pytest.mark.timeout(120)
def test_demo_leaves_the_figures_beside_its_traces_and_names_every_file(law2_demo_run):
    """teleop-demo as a user runs it (the session's Law 2 demo process, conftest): the PNGs beside
    the traces, every file it wrote named in what it prints, and the viewer commands it prints
    runnable as printed."""
    import shlex
    import subprocess

    out, proc = law2_demo_run.out, law2_demo_run.proc
    root = Path(__file__).resolve().parents[1]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    wrote = next(line for line in proc.stdout.splitlines() if line.startswith("wrote "))
    written = set(wrote.split(": ", 1)[1].split(", "))
    assert {"joints.png", "errors.png", "torques.png", "delays.png", "recording.rrd", "summary.json",
            "local.npz", "remote.npz"} <= written, wrote  # fmt: skip
    # every file it left, and only those (but the hidden marker that lets the next run empty the folder)
    assert written == {p.name for p in out.iterdir() if p.name != ".teleop-run"}, wrote
    assert "paper-law2 (law2)" in json.dumps(run_title(out))
    opener = next(line for line in proc.stdout.splitlines() if line.startswith("open it with: "))
    command = shlex.split(opener.removeprefix("open it with: "))
    assert command[-1] == str(out / "recording.rrd")
    version = subprocess.run([*command[:-1], "--version"], cwd=root, capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and "rerun" in version.stdout, opener


@pytest.mark.parametrize("n", [3, 6])
def test_a_trace_of_n_joints_has_a_row_per_joint_in_every_per_joint_figure(n, tmp_path):
    """A synthetic n-joint trace (q_l, ..., tau_e (N, n); f_contact (N, 2)): joints, errors and
    torques have n rows, q1 ... qn; the written PNG is as tall as its rows need."""
    from PIL import Image
    from teleop.tools.plot import DPI, joint_figure_height, plot_trace

    t = np.arange(0.0, 4.0, 1e-3)
    k = np.arange(1, n + 1)
    wave = np.sin(2 * np.pi * 0.25 * k * t[:, None])
    trace = {"t": t, "f_contact": np.where(t[:, None] > 2.0, [[-15.0, 3.0]], 0.0), "delay_l": np.full(len(t), 0.2),
             "mode_l": np.full(len(t), 2.0), "mode_r": np.full(len(t), 2.0)}  # fmt: skip
    for i, key in enumerate(("q_l", "q_r", "e_l", "e_r", "tau_l", "tau_r", "tau_h", "tau_e")):
        trace[key] = (0.5 + 0.1 * i) * wave + 0.01 * i
    figs = dict(build_figures(trace, title="chain"))
    try:
        assert set(figs) == {"joints.png", "errors.png", "torques.png", "delays.png", "contact.png"}
        assert [ax.get_ylabel() for ax in figs["joints.png"].axes] == [f"q{j} (rad)" for j in k]
        assert [ax.get_ylabel() for ax in figs["errors.png"].axes] == [f"e{j} (rad)" for j in k]
        assert len(figs["torques.png"].axes) == n
        for j, ax in enumerate(figs["torques.png"].axes):  # each row plots its own joint of each series
            lines = {line.get_label(): line.get_ydata() for line in ax.get_lines()}
            np.testing.assert_array_equal(lines["tau_e environment (wall) on the remote"], trace["tau_e"][:, j])
        assert len(figs["contact.png"].axes) == 1
    finally:
        for fig in figs.values():
            plt.close(fig)
    files = plot_trace(trace, tmp_path, title="chain")
    joints = next(f for f in files if f.name == "joints.png")
    with Image.open(joints) as im:
        assert im.size[1] == pytest.approx(joint_figure_height(n) * DPI, abs=2)
