"""How a sweep's points are run: the ``Runner`` seam (a :class:`PointTask` -> its metrics row).

:data:`KERNEL` runs points in the kernel engine, in batches grouped by channel (a worker
computes each channel's schedule once); :data:`SIMULATOR`, the fallback for what the kernel
engine cannot run, uses teleop-sim's own engine choice, one point per call. Both map over a
``spawn`` process pool. Threads: none; the pool's workers ignore SIGINT (the parent handles
Ctrl-C and terminates them), so an interrupt never leaves a half-written row.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from teleop.shared.core.kernel_engine import kernel_engine_supports
from teleop.shared.core.metrics import VERDICTS, classify, convergence_time, quality, settling
from teleop.shared.core.scenario import Scenario, parse_scenario
from teleop.shared.core.stability import stability_report


@dataclass(frozen=True, slots=True)
class PointTask:
    """One run: ``id`` (``law-index-sSEED``), the point's scenario document, its path, the duration (s)."""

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
        **{k: q[k] for k in ("settled_max_abs_e_rad", "converge_below_1e-2_s")},
        "gap_converge_below_1e-2_s": convergence_time(t, gap, stop=c["window_s"][1]),
        **{k: c[k] for k in ("gap_decay_rate_per_s", "gap_period_s", "gap_periodicity")},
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
        **{k: c[k] for k in ("peak_tau_l_Nm", "peak_tau_r_Nm", "saturated_share")},
        "coupled_share": min(q.get("coupled_share_l", 0.0), q.get("coupled_share_r", 0.0)),
        "holds": q.get("holds_l", 0) + q.get("holds_r", 0),
        "window_start_s": c["window_s"][0],
        "window_stop_s": c["window_s"][1],
    }
    assert tuple(row) == METRICS and row["verdict"] in VERDICTS
    return row


def _run_point(task: PointTask, engine: str) -> dict[str, Any]:
    """Run ``task`` through ``engine`` of :func:`teleop.tools.sim.simulate`: its metrics row and ``elapsed_s``."""
    from teleop.tools.sim import simulate

    start = time.perf_counter()
    scenario = parse_scenario(task.doc, path=task.path)
    trace, _ = simulate(scenario, duration=task.duration, engine=engine)
    row = metrics_row(trace, scenario)
    row["elapsed_s"] = time.perf_counter() - start
    return row


def simulate_point(task: PointTask) -> dict[str, Any]:
    """Run ``task`` through teleop-sim's ``auto`` engine (:func:`_run_point`)."""
    return _run_point(task, "auto")


def kernel_point(task: PointTask) -> dict[str, Any]:
    """Run ``task`` through the kernel engine (:func:`_run_point`)."""
    return _run_point(task, "kernel")


def _start_worker(prepare: Callable[[], object] | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if prepare is not None:
        prepare()


def _warm_kernel() -> None:
    """Load the kernel engine (numba's cache, or a compile) before a worker's first point is timed."""
    from teleop.shared.model import kernel

    kernel.warm_engine()


def _call(args: tuple[Callable[[PointTask], dict[str, Any]], list[PointTask]]) -> list[tuple[str, dict[str, Any]]]:
    point, tasks = args
    return [(task.id, point(task)) for task in tasks]


def _channel_key(task: PointTask) -> str:
    """What a point's channel schedule depends on (points that share it run in one batch)."""
    doc = task.doc
    return json.dumps([doc.get("channel"), doc.get("scenario", {}).get("seed"), doc.get("scenario", {}).get("dt"),
                       task.duration], sort_keys=True, default=str)  # fmt: skip


@dataclass(frozen=True)
class Runner:
    """A way to run points: ``point`` (a module-level function, so it pickles), a name, why it was
    chosen (printed at the start) and the points a worker runs per call (``batch`` > 1: by channel)."""

    name: str
    why: str
    point: Callable[[PointTask], dict[str, Any]]
    batch: int = 1
    prepare: Callable[[], object] | None = None  # run once per worker (and in-process) before the first point

    def results(self, tasks: Sequence[PointTask], jobs: int) -> Iterator[tuple[PointTask, dict[str, Any]]]:
        """(task, row) as each batch finishes, over ``jobs`` processes (in this one for ``jobs == 1``);
        closing the iterator (an interrupt) terminates the workers."""
        by_id = {t.id: t for t in tasks}
        if jobs == 1:
            if self.prepare is not None:
                self.prepare()
            for task in tasks:
                yield task, self.point(task)
            return
        ordered = sorted(tasks, key=_channel_key) if self.batch > 1 else list(tasks)
        size = max(1, min(self.batch, -(-len(ordered) // (2 * jobs))))  # at least two batches per worker
        batches = [ordered[i : i + size] for i in range(0, len(ordered), size)]
        ctx = multiprocessing.get_context("spawn")
        # one BLAS thread per worker: OpenBLAS's idle threads spin after a call (~6 % of a core each,
        # perf), taken from the other worker; the workers inherit this environment
        before = os.environ.get("OPENBLAS_NUM_THREADS")
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        try:
            pool = ctx.Pool(min(jobs, len(batches)) or 1, initializer=_start_worker, initargs=(self.prepare,))
        finally:  # the workers have it; this process's later children do not
            if before is None:
                del os.environ["OPENBLAS_NUM_THREADS"]
        try:
            for done in pool.imap_unordered(_call, [(self.point, b) for b in batches]):
                for key, row in done:
                    yield by_id[key], row
            pool.close()
        finally:
            pool.terminate()
            pool.join()


KERNEL_BATCH = 10  # points per worker call (a 35 s point takes ~0.2 s)
HYBRID_REALTIME_FACTOR = 40.0  # x real time of the hybrid engine on the 2-core VM (measured 56-58x, rounded down)

KERNEL = Runner(
    "kernel",
    "the kernel engine (the whole run in one compiled call, the stations' trace), batches of points per process",
    kernel_point,
    KERNEL_BATCH,
    _warm_kernel,
)
SIMULATOR = Runner("processes", "teleop-sim's engine for the scenario (the hybrid engine: pymunk stepped around "
                   "compiled ticks) in a process pool", simulate_point)  # fmt: skip


def choose_runner(
    scenario: Scenario, *, runs: int | None = None, jobs: int = 1, duration: float | None = None
) -> Runner:
    """:data:`KERNEL` when the kernel engine runs ``scenario``, else :data:`SIMULATOR` with the reason
    and (given ``runs``) an estimate of the time it will take."""
    why = kernel_engine_supports(scenario)
    if why is None:
        return KERNEL
    seconds = (duration if duration is not None else scenario.duration) / HYBRID_REALTIME_FACTOR
    estimate = f"~{seconds:.1f} s a run" + (
        f", ~{seconds * runs / max(1, jobs) / 60:.1f} min for {runs} run(s) on {jobs} job(s)" if runs else ""
    )
    return Runner(SIMULATOR.name, f"{SIMULATOR.why}: the kernel engine cannot run this scenario ({why}; "
                  f"teleop-sweep --physics fast-wall can); {estimate}", SIMULATOR.point)  # fmt: skip
