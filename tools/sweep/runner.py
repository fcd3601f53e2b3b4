"""How a sweep's points are run: the ``Runner`` seam (a point -> its metrics row).

A :class:`PointTask` is everything one run needs (the point's scenario document, its duration);
:func:`simulate_point` runs it through the normal simulator (:func:`teleop.tools.sim.simulate`)
and computes the row with the project's one implementation of the metrics
(:mod:`teleop.shared.core.metrics`, :mod:`teleop.shared.core.stability`). A :class:`Runner`
names such a function and maps it over the tasks; :data:`SIMULATOR` runs it in a process pool
(``spawn``: each worker imports the project once). A compiled batched runner (the n-joint
kernel) would be another :class:`Runner` with its own ``results``.

Threads: none. Processes: the pool's workers ignore SIGINT (the parent handles Ctrl-C and
terminates them), so an interrupt never leaves a half-written row.
"""

from __future__ import annotations

import multiprocessing
import signal
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from teleop.shared.core.metrics import VERDICTS, classify, convergence_time, quality, settling
from teleop.shared.core.scenario import Scenario, parse_scenario
from teleop.shared.core.stability import stability_report

__all__ = ["METRICS", "PointTask", "Runner", "SIMULATOR", "choose_runner", "metrics_row", "simulate_point"]


@dataclass(frozen=True, slots=True)
class PointTask:
    """One run of a sweep: ``id`` (``law-index-sSEED``), the point's scenario document, its path
    (relative trace files resolve against its folder), the duration (s)."""

    id: str
    doc: Mapping[str, Any]
    path: str
    duration: float


METRICS = (
    "verdict",
    "max_gap_rad",
    "rms_gap_rad",
    "max_e_rad",
    "rms_e_rad",
    "settled_max_abs_e_rad",
    "converge_below_1e-2_s",
    "gap_converge_below_1e-2_s",
    "gap_decay_rate_per_s",
    "gap_period_s",
    "gap_periodicity",
    "law2_margin_local",
    "law2_margin_remote",
    "law2_ratio",
    "law2_holds",
    "lambda_T_bar",
    "T_bar_s",
    "lemma3_bound_s",
    "lemma3_measured_s",
    "lemma3_holds",
    "pdd_holds",
    "free_space_damping_Nms_per_rad",
    "contact_position_error_mean_rad",
    "contact_time_s",
    "force_tracking_rms_j1_Nm",
    "force_tracking_rms_j2_Nm",
    "chatter_max_Nm",
    "peak_tau_l_Nm",
    "peak_tau_r_Nm",
    "saturated_share",
    "coupled_share",
    "holds",
    "window_start_s",
    "window_stop_s",
)
"""The metric columns of results.csv, in order (definitions: docs/SWEEP.md and docs/PAPER.md)."""


def metrics_row(trace: Mapping[str, np.ndarray], scenario: Scenario) -> dict[str, Any]:
    """The flat metrics of one run (keys: :data:`METRICS`; None where a figure does not apply)."""
    q = quality(trace, scenario)
    c = classify(trace, scenario)
    st = stability_report(scenario)
    law2 = st["law2_conditions"]
    ratios = [law2[s]["ratio"] for s in ("local", "remote")]
    ft = settling(trace, scenario) if scenario.law == "law1" else None
    t = trace["t"]
    gap = np.abs(trace["q_l"] - trace["q_r"]).max(axis=1)
    cpe = q.get("contact_position_error") or {}
    rms = (q.get("force_tracking") or {}).get("rms_Nm") or [None, None]
    lam = scenario.make_law("local").lam if scenario.law != "pdd" else None  # type: ignore[attr-defined]
    t_bar = law2["local"]["T_bar"]
    row = {
        "verdict": c["verdict"],
        **{k: c[k] for k in ("max_gap_rad", "rms_gap_rad", "max_e_rad", "rms_e_rad")},
        "settled_max_abs_e_rad": q["settled_max_abs_e_rad"],
        "converge_below_1e-2_s": q["converge_below_1e-2_s"],
        "gap_converge_below_1e-2_s": convergence_time(t, gap, stop=c["window_s"][1]),
        "gap_decay_rate_per_s": c["gap_decay_rate_per_s"],
        "gap_period_s": c["gap_period_s"],
        "gap_periodicity": c["gap_periodicity"],
        "law2_margin_local": law2["local"]["margin"],
        "law2_margin_remote": law2["remote"]["margin"],
        "law2_ratio": None if None in ratios else max(ratios),
        "law2_holds": bool(law2["holds"]),
        "lambda_T_bar": None if lam is None else lam * t_bar,
        "T_bar_s": t_bar,
        "lemma3_bound_s": ft["finite_time_bound_s"] if ft else None,
        "lemma3_measured_s": ft["measured_settling_s"] if ft else None,
        "lemma3_holds": ft["bound_holds"] if ft else None,
        "pdd_holds": st["pdd_condition"]["holds"] if "pdd_condition" in st else None,
        "free_space_damping_Nms_per_rad": q["free_space_damping_Nms_per_rad"],
        "contact_position_error_mean_rad": cpe.get("mean_rad"),
        "contact_time_s": q["contact_time_s"],
        "force_tracking_rms_j1_Nm": rms[0],
        "force_tracking_rms_j2_Nm": rms[1],
        "chatter_max_Nm": (q.get("chatter") or {}).get("max_Nm"),
        "peak_tau_l_Nm": c["peak_tau_l_Nm"],
        "peak_tau_r_Nm": c["peak_tau_r_Nm"],
        "saturated_share": c["saturated_share"],
        "coupled_share": min(q.get("coupled_share_l", 0.0), q.get("coupled_share_r", 0.0)),
        "holds": q.get("holds_l", 0) + q.get("holds_r", 0),
        "window_start_s": c["window_s"][0],
        "window_stop_s": c["window_s"][1],
    }
    assert tuple(row) == METRICS and row["verdict"] in VERDICTS
    return row


def simulate_point(task: PointTask) -> dict[str, Any]:
    """Run ``task`` through the normal simulator; its metrics row plus ``elapsed_s`` (wall time)."""
    from teleop.tools.sim import simulate

    start = time.perf_counter()
    scenario = parse_scenario(task.doc, path=task.path)
    trace, _ = simulate(scenario, duration=task.duration)
    row = metrics_row(trace, scenario)
    row["elapsed_s"] = time.perf_counter() - start
    return row


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _call(args: tuple[Callable[[PointTask], dict[str, Any]], PointTask]) -> tuple[str, dict[str, Any]]:
    point, task = args
    return task.id, point(task)


@dataclass(frozen=True)
class Runner:
    """A way to run points: ``point`` (a module-level function task -> row, so it pickles),
    its name and why it was chosen (printed at the start of a sweep)."""

    name: str
    why: str
    point: Callable[[PointTask], dict[str, Any]]

    def results(self, tasks: Sequence[PointTask], jobs: int) -> Iterator[tuple[PointTask, dict[str, Any]]]:
        """(task, row) as each finishes, over ``jobs`` processes (in this process for ``jobs == 1``).

        Closing the iterator (an interrupt) terminates the workers: what is running is lost.
        """
        by_id = {t.id: t for t in tasks}
        if jobs == 1:
            for task in tasks:
                yield task, self.point(task)
            return
        ctx = multiprocessing.get_context("spawn")
        pool = ctx.Pool(min(jobs, len(tasks)) or 1, initializer=_ignore_sigint)
        try:
            for key, row in pool.imap_unordered(_call, [(self.point, t) for t in tasks]):
                yield by_id[key], row
            pool.close()
        finally:
            pool.terminate()
            pool.join()


SIMULATOR = Runner(
    "processes",
    "the normal simulator (teleop.tools.sim.simulate) in a process pool; a compiled batched runner "
    "will come with a compiled whole-scenario simulator",
    simulate_point,
)


def choose_runner(scenario: Scenario) -> Runner:
    """The runner for ``scenario``: today always :data:`SIMULATOR` (the reason says why)."""
    if scenario.remote_physics == "pymunk":
        return Runner(SIMULATOR.name, SIMULATOR.why + "; this scenario needs pymunk physics (the wall) in any case",
                      SIMULATOR.point)  # fmt: skip
    return SIMULATOR
