"""Running a soak: the daemons, the idle probe process, the samples, the progress line, and the
command line (``teleop-soak``; see :mod:`teleop.tools.soak`); what follows a run is :mod:`.finish`."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from teleop.shared.runtime.cli import (
    UsageError,
    check_number,
    command_parser,
    prepare_run_dir,
    run_command,
    wants_debug,
)
from teleop.shared.side import SIDES
from teleop.tools.pair import (
    PairWatch,
    add_live_args,
    check_live_args,
    placement_for,
    progress_line,
    resolve_network,
    start_pair,
    station_progress,
    stop_process,
    tidy_start,
)
from teleop.tools.soak.finish import assemble, finish, report_from
from teleop.tools.soak.report import MB
from teleop.tools.soak.thresholds import configured_loss, known_profiles, load_thresholds, profile_path

DEFAULT_SOAK_PORT = 7650
GRACE_S = 20.0  # s a daemon may overrun its duration before it is signalled


def git_commit() -> str | None:
    """``git describe --always --dirty`` of the code that runs (None outside a git checkout)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():  # an installed package: its version says what runs
        return None
    try:
        proc = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root,
                              capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout.strip() or None if proc.returncode == 0 else None


def probe_worker(seconds: float, start_at: float | None, out: Path, period_s: float = 0.001) -> int:
    """Child process: wait for ``start_at`` (monotonic), probe for ``seconds`` at the daemons' period
    ``period_s``, write probe.json / probe.npz."""
    from teleop.shared.runtime.pacing import DEFAULT_CAPACITY, ProbeThread

    if start_at is not None:
        delay = start_at - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    # the daemons' TickStats ring (600 000 ticks): the same RSS growth as the daemons' rings
    probe = ProbeThread(period_s, capacity=DEFAULT_CAPACITY)
    stop = {"now": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    probe.start()
    end = time.perf_counter() + seconds
    while not stop["now"] and time.perf_counter() < end:
        time.sleep(min(0.2, max(0.0, end - time.perf_counter())))
    summary = probe.stop()
    late = probe.stats.recent()[0] * 1e6  # the last ``capacity`` ticks, oldest first
    np.savez(out.with_suffix(".npz"), lateness_us=late.astype(np.float32))
    summary["duration_s"] = seconds
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return 0


def start_probe(
    seconds: float, start_at: float, out: Path, *, stderr: Any = subprocess.DEVNULL, rate_hz: float = 1000.0
) -> subprocess.Popen[bytes]:
    """The idle probe process (:func:`probe_worker`) over ``seconds`` from ``start_at`` (perf_counter s),
    ticking at ``rate_hz`` (the daemons' rate) beside a run: it writes ``out``.json (its
    :meth:`TickStats.summary`) and ``out``.npz."""
    cmd = [sys.executable, "-m", "teleop.tools.soak", "--probe-worker", str(seconds),
           "--probe-start-at", repr(start_at), "--probe-out", str(out), "--probe-period", repr(1.0 / rate_hz)]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=stderr)


def probe_result(proc: subprocess.Popen[bytes], out: Path, timeout: float) -> dict[str, Any]:
    """Wait for a :func:`start_probe` process (killed after ``timeout`` s); its summary, {} if it wrote none."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
    path = out.with_suffix(".json")
    return json.loads(path.read_text()) if path.exists() else {}


def _resources_text(sample: Mapping[str, float]) -> list[str]:
    """``local 55 MiB 31%`` for each process sampled."""
    names = [n for n in ("local", "remote", "probe") if math.isfinite(sample.get(f"{n}_rss_mb", math.nan))]
    return [f"{n} {sample[f'{n}_rss_mb']:.0f} MiB {sample.get(f'{n}_cpu', 0):.0f}%" for n in names]


class Progress:
    """A one-line progress display on a terminal; otherwise (``log_every`` > 0) one log line
    every ``log_every`` seconds with both stations' status (read from their logs in ``out``):
    ``teleop-soak [###...] 60/600 s | local coupled 1000 Hz late 95 us |e| 0.0041 | remote ... | RSS ...``."""

    def __init__(
        self, total: float, label: str, enabled: bool, *, log_every: float = 0.0, out: Path | None = None
    ) -> None:
        self.total = total
        self.label = label
        self.enabled = enabled
        self.log_every = log_every
        self.out = out
        self._next_log = log_every
        self._shown = False

    def update(self, elapsed: float, sample: Mapping[str, float]) -> None:
        if not self.enabled:
            if self.log_every > 0 and elapsed >= self._next_log:
                self._next_log += self.log_every * max(1, math.floor((elapsed - self._next_log) / self.log_every) + 1)
                stations = station_progress(self.out) if self.out is not None else {}
                rss = _resources_text(sample)
                line = progress_line("teleop-soak", elapsed, self.total, stations)
                print(line + (" | " + ", ".join(rss) if rss else ""), flush=True)
            return
        frac = min(1.0, max(0.0, elapsed / self.total)) if self.total > 0 else 1.0
        width = 28
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        when = f"{max(0.0, elapsed):6.0f}/{self.total:g} s" if elapsed <= self.total else "stopping"
        line = f"\r{self.label} [{bar}] {when}  " + "  ".join(_resources_text(sample))
        sys.stdout.write(line[:160].ljust(100))
        sys.stdout.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            sys.stdout.write("\n")
            sys.stdout.flush()


def _sample(procs: Mapping[str, Any], popens: Mapping[str, subprocess.Popen[bytes]], t: float) -> dict[str, float]:
    import psutil

    row: dict[str, float] = {"t": t}
    for name, p in procs.items():
        try:
            if popens[name].poll() is not None:  # exited (a zombie until waited for)
                raise psutil.NoSuchProcess(p.pid)
            row[f"{name}_rss_mb"] = p.memory_info().rss / MB
            row[f"{name}_cpu"] = p.cpu_percent(interval=None)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            row[f"{name}_rss_mb"] = math.nan
            row[f"{name}_cpu"] = math.nan
    return row


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # SIGTERM: stop and report as on Ctrl-C


def tick_rate(args: argparse.Namespace, scenario_path: Path) -> float:
    """The daemons' tick rate [Hz]: ``--rate`` (checked already), else the profile's ``[station]``, else 1000."""
    if getattr(args, "rate", None) is not None:
        return float(args.rate)
    from teleop.shared.core.scenario import load_scenario
    from teleop.shared.runtime.daemon_cli import StationSettings

    return StationSettings.from_config(load_scenario(str(scenario_path)).station, "station").rate_hz


def run_soak(args: argparse.Namespace) -> int:
    profile = args.profile
    path = profile_path(profile)
    if not path.exists():
        raise UsageError(f"unknown profile {profile!r} (known: {', '.join(known_profiles())})")
    th = load_thresholds(args.thresholds)
    conf = configured_loss(path)
    if args.hosts == "two":
        from teleop.tools.netns import netns_unavailable_reason

        if hasattr(os, "geteuid") and os.geteuid() != 0:
            raise UsageError("--hosts two needs root (it creates network namespaces with ip netns)")
        reason = netns_unavailable_reason()
        if reason:
            raise UsageError(f"--hosts two unavailable: {reason}")
    decimation = args.trace_decimation or (1 if args.duration <= 120 else 10)
    # the pair's arguments: the soak's own (duration, out, network, real-time), the profile's scenario, no viewer
    demo_args = argparse.Namespace(**{**vars(args), "scenario": str(path), "viewer": "none", "router": False})
    resolve_network(
        demo_args, lambda line: print(line, file=sys.stderr), default_port=DEFAULT_SOAK_PORT, prog="teleop-soak"
    )
    args.session, args.port = demo_args.session, demo_args.port
    out = prepare_run_dir(args.out, force=args.force)
    extra = ["--trace-decimation", str(decimation)]
    import psutil

    old_term = signal.signal(signal.SIGTERM, _interrupt)
    interrupted = False
    resources: list[dict[str, float]] = []
    codes: dict[str, int] = {}
    watch: PairWatch | None = None
    probe_proc = None
    started = time.time()
    start_at = None
    stopped_at = None
    try:
        with placement_for(demo_args) as placement:
            local, remote, start_at = start_pair(demo_args, extra_local=extra, extra_remote=extra, placement=placement)
            probe_proc = start_probe(args.duration, start_at, out / "probe", stderr=open(out / "probe.log", "wb"),
                                     rate_hz=tick_rate(args, path))  # fmt: skip
            procs = {}
            popens = {"local": local, "remote": remote, "probe": probe_proc}
            for name, p in popens.items():
                try:
                    procs[name] = psutil.Process(p.pid)
                    procs[name].cpu_percent(interval=None)
                except psutil.NoSuchProcess:
                    pass
            progress = Progress(args.duration, f"soak {profile}", sys.stdout.isatty(),
                                log_every=args.progress_every, out=out)  # fmt: skip
            deadline = start_at + args.duration + GRACE_S
            next_sample = time.perf_counter() + 1.0
            watch = PairWatch({"remote": remote, "local": local}, start_at + args.duration,
                              {side: out / f"{side}.log" for side in SIDES})  # fmt: skip
            try:
                while time.perf_counter() < deadline and watch.check():
                    time.sleep(max(0.0, min(0.25, next_sample - time.perf_counter())))
                    now = time.perf_counter()
                    if now >= next_sample:
                        next_sample += 1.0
                        if now >= start_at:
                            row = _sample(procs, popens, now - start_at)
                            resources.append(row)
                            progress.update(now - start_at, row)
            except KeyboardInterrupt:
                interrupted = True
                for p in (local, remote, probe_proc):
                    if p.poll() is None:
                        p.send_signal(signal.SIGINT)
            finally:
                progress.close()
            stopped_at = time.perf_counter()
            end = stopped_at + (10.0 if interrupted else 0.0)
            codes = {"local": stop_process(local, end), "remote": stop_process(remote, end)}
            tidy_start(out)
            if watch.failed is not None:  # fail fast: one daemon ended early, the other was stopped
                print(f"teleop-soak: FAILED: {watch.reason} (see {out}/{watch.failed}.log)", file=sys.stderr)
                if probe_proc.poll() is None:
                    probe_proc.send_signal(signal.SIGTERM)
            probe_code = stop_process(probe_proc, time.perf_counter() + (5.0 if interrupted else 30.0))
            if probe_code != 0:
                print(f"teleop-soak: probe process exited with {probe_code} (see {out}/probe.log)", file=sys.stderr)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, old_term)
    wall = time.time() - started
    if interrupted:  # judge what ran, not what was asked for
        ran = 0.0 if start_at is None else max(0.0, (stopped_at or time.perf_counter()) - start_at)
        args.requested_duration = args.duration
        args.duration = round(min(args.duration, ran), 3)
    failed = None if watch is None or watch.failed is None else {"daemon": watch.failed, "reason": watch.reason}
    run = {
        "args": {k: v for k, v in vars(args).items() if not k.startswith("probe")},
        "exit_codes": codes,
        "failed": failed,
        "decimation": decimation,
        "interrupted": interrupted,
        "started": started,
        "wall_s": wall,
        "commit": git_commit(),
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
    }
    (out / "run.json").write_text(json.dumps(run, indent=2))
    report = assemble(args, th, conf, out, run, resources)
    return finish(args, out, report, interrupted)


EXIT_STATUS = (
    "exit status: 0 every threshold held; 1 one broke (report.md names it); 2 a usage or configuration "
    "error; 130 interrupted (a partial report is still written)"
)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "teleop-soak",
        "Both daemons for a long run under a network profile, beside an idle probe; writes "
        "report.md / report.json, plots and traces into --out, and judges them against thresholds.",
        ["teleop-soak --duration 600 --profile jitter-loss --out out/soak", "teleop-soak --report-from out/soak"],
        epilog=EXIT_STATUS,
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--duration", type=float, metavar="S", help="run a soak of S seconds of station time (> 0)")
    what.add_argument("--report-from", metavar="DIR",
                      help="instead of running, rebuild the report of a finished soak in DIR (its run.json) with "
                           "the current thresholds")  # fmt: skip
    p.add_argument("--profile", default="jitter-loss", metavar="NAME",
                   help=f"network profile: scenarios/soak-NAME.toml ({', '.join(known_profiles())}) or a .toml path "
                        "(default jitter-loss)")  # fmt: skip
    p.add_argument("--hosts", choices=("one", "two"), default="one",
                   help="one: both daemons on loopback; two: two network namespaces joined by veth (root, ip netns) "
                        "(default one)")  # fmt: skip
    p.add_argument(
        "--out",
        default="out/soak",
        metavar="DIR",
        help="output directory, emptied first if an earlier run made it (default out/soak)",
    )
    p.add_argument("--force", action="store_true", help="empty --out even if it holds files no teleop run made")
    p.add_argument(
        "--thresholds",
        metavar="FILE",
        help="TOML file whose keys override scenarios/soak-thresholds.toml (default: that file alone)",
    )
    p.add_argument(
        "--port",
        type=int,
        metavar="P",
        help=f"TCP port the remote listens on (default {DEFAULT_SOAK_PORT}, or a free one when taken)",
    )
    p.add_argument("--session", metavar="NAME", help="Zenoh key prefix teleop/NAME/... (default: a fresh name per run)")
    p.add_argument(
        "--trace-decimation",
        type=int,
        metavar="N",
        help="keep every N-th tick in the traces (default 1 up to 120 s, else 10)",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks with errors")
    p.add_argument(
        "--progress-every",
        type=float,
        default=10.0,
        metavar="S",
        help="when stdout is not a terminal, log a progress line every S seconds (default 10; 0: none)",
    )
    add_live_args(p, operator=False)
    return p


def probe_parser() -> argparse.ArgumentParser:
    """The probe child's own command line (``run_soak`` starts it; not for users)."""
    p = argparse.ArgumentParser(prog="teleop-soak --probe-worker")
    p.add_argument("--probe-worker", type=float, required=True, metavar="S")
    p.add_argument("--probe-start-at", type=float, default=None)
    p.add_argument("--probe-out", required=True)
    p.add_argument("--probe-period", type=float, default=0.001)
    return p


def main(argv: list[str] | None = None) -> int:
    raw = list(sys.argv[1:] if argv is None else argv)
    if "--probe-worker" in raw:
        probe = probe_parser().parse_args(raw)
        return probe_worker(probe.probe_worker, probe.probe_start_at, Path(probe.probe_out), probe.probe_period)
    args = build_parser().parse_args(raw)
    args.argv = raw

    def body() -> int:
        if args.report_from:
            return report_from(Path(args.report_from), args.thresholds)
        check_number(args.duration, "--duration", low=0.0, low_open=True)
        if args.trace_decimation is not None:
            check_number(args.trace_decimation, "--trace-decimation", low=1)
        check_number(args.progress_every, "--progress-every", low=0.0)
        check_live_args(args)
        return run_soak(args)

    return run_command("teleop-soak", body, debug=wants_debug(raw))
