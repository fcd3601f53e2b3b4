"""``teleop-sweep``'s run: the tasks of a grid, results.csv (rows appended as points finish, the
file rewritten sorted by id at the end), meta.json (the definition ``--resume`` compares), progress."""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from teleop.shared.config import ConfigError
from teleop.shared.core.scenario import Scenario, parse_scenario, resolve_scenario_path
from teleop.shared.runtime.cli import UsageError
from teleop.tools.sweep.grid import Axis, get_number, get_value, law_path, normalise, point_doc
from teleop.tools.sweep.runner import METRICS, PointTask, Runner
from teleop.tools.sweep.toml_out import dumps

FIXED = ("id", "law", "seed")
PHYSICS_OVERRIDES = ("fast-wall", "model")  # --physics: the remote physics the kernel engine runs


def physics_note(physics: str, override: str | None) -> dict[str, Any]:
    """The remote physics of a sweep for meta.json and report.md: what ran, whether ``--physics`` set it, a note."""
    note = {
        "pymunk": "the pymunk world (the stations engine)",
        "fast-wall": "the compiled fast wall, standing in for pymunk (cross-validated against it in "
        "tests/test_fast_wall.py: contact onset, mean force, positions over the contact phase)",
        "model": "the chain model without a wall (no contact)",
    }[physics]
    return {"remote_physics": physics, "override": override, "note": note}


@dataclass(frozen=True)
class Sweep:
    """A sweep's definition: the scenario (path, text hash, normalised document), axes, laws, seeds, duration."""

    scenario_path: Path
    scenario_sha256: str
    base: Mapping[str, Any]
    axes: tuple[Axis, ...]
    laws: tuple[str, ...]
    seeds: tuple[int, ...]
    duration: float
    physics: str | None = None  # --physics: [remote] physics overridden for every point

    @property
    def columns(self) -> list[str]:
        """results.csv's header."""
        return [*FIXED, *(a.label for a in self.axes), *METRICS]

    def definition(self) -> dict[str, Any]:
        """What makes two sweeps the same (meta.json; ``--resume`` compares it)."""
        return {
            "scenario": str(self.scenario_path),
            "scenario_sha256": self.scenario_sha256,
            "axes": [a.spec() for a in self.axes],
            "laws": list(self.laws),
            "seeds": list(self.seeds),
            "duration_s": self.duration,
            "columns": self.columns,
            **({"physics": self.physics} if self.physics is not None else {}),
        }

    def operating_point(self, law: str) -> list[float | None]:
        """The scenario's own value of each axis (its first path that applies to ``law``)."""
        out: list[float | None] = []
        for axis in self.axes:
            paths = [p for p in (law_path(q, law) for q in axis.paths) if p is not None]
            out.append(float(get_value(self.base, paths[0])) if paths else None)
        return out

    def points(self) -> list[tuple[str, str, int, tuple[float, ...]]]:
        """(id, law, seed, axis values) of every run, in id order."""
        grid = list(itertools.product(*(a.values for a in self.axes)))
        width = max(4, len(str(len(grid) - 1)))
        return [
            (f"{law}-{i:0{width}d}-s{seed}", law, seed, values)
            for law in self.laws
            for i, values in enumerate(grid)
            for seed in self.seeds
        ]


def load_sweep(scenario: str, axes: Sequence[Axis], *, laws: Sequence[str] | None, seeds: int,
               duration: float | None, physics: str | None = None) -> tuple[Sweep, Scenario]:  # fmt: skip
    """The sweep over ``scenario`` (a name or path) and the parsed base scenario; every path must
    name a number in the normalised document. ``physics`` replaces ``[remote] physics`` everywhere."""
    path = resolve_scenario_path(scenario)
    if not path.exists():
        from teleop.shared.core.scenario import load_scenario

        load_scenario(scenario)  # raises the loader's "not found (known: ...)"
    text = path.read_bytes()
    try:
        raw = tomllib.loads(text.decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"{path}: not valid TOML: {exc}") from exc
    if physics is not None and isinstance(raw.get("remote"), dict):
        raw["remote"]["physics"] = physics
    base_scenario = parse_scenario(raw, path=str(path))
    base = normalise(raw, base_dir=str(path.parent))
    laws = tuple(laws) if laws else (base_scenario.law,)
    for axis in axes:
        for p in axis.paths:
            if not any(law_path(p, law) is not None for law in laws):
                from teleop.shared.core.scenario import law_gains

                known = "; ".join(f"{law}: {', '.join(law_gains(law))}" for law in laws)
                raise UsageError(f"--vary {p}: no gain {p.split('.')[2]!r} in the law(s) run (gains of {known})")
            for q in (law_path(p, law) for law in laws):
                if q is not None:
                    get_number(base, q, shown=p)
    first_seed = base_scenario.seed
    sweep = Sweep(
        scenario_path=path,
        scenario_sha256=hashlib.sha256(text).hexdigest(),
        base=base,
        axes=tuple(axes),
        laws=laws,
        seeds=tuple(first_seed + k for k in range(seeds)),
        duration=float(duration if duration is not None else base_scenario.duration),
        physics=physics,
    )
    return sweep, base_scenario


def tasks_of(sweep: Sweep) -> list[PointTask]:
    """Every run's task, each point's document checked by the scenario loader (UsageError naming the point)."""
    tasks = []
    for pid, law, seed, values in sweep.points():
        doc = point_doc(sweep.base, sweep.axes, values, law=law, seed=seed)
        try:
            parse_scenario(doc, path=str(sweep.scenario_path))
        except ConfigError as exc:
            where = ", ".join(f"{a.label} = {v:g}" for a, v in zip(sweep.axes, values, strict=True))
            raise UsageError(f"point {pid} ({where}) is not a valid scenario: {exc}") from None
        tasks.append(PointTask(pid, doc, str(sweep.scenario_path), sweep.duration))
    return tasks


def write_point_files(tasks: Sequence[PointTask], out: Path) -> None:
    """Each point's scenario as ``out/points/<id>.toml`` (for ``teleop-sim --scenario``)."""
    folder = out / "points"
    folder.mkdir(exist_ok=True)
    for task in tasks:
        (folder / f"{task.id}.toml").write_text(dumps(task.doc))


def rerun_command(task_id: str, out: Path, duration: float) -> str:
    """The ``teleop-sim`` command that re-runs point ``task_id`` exactly."""
    return f"teleop-sim --scenario {out / 'points' / f'{task_id}.toml'} --duration {duration:g} --out {out / 'rerun' / task_id}"


def cell(v: Any) -> str:
    """A CSV cell: repr of floats (round-trips), empty for None."""
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def read_results(path: Path, columns: Sequence[str]) -> dict[str, dict[str, str]]:
    """Rows of an existing results.csv by id (its header must be ``columns``; partial last lines dropped)."""
    if not path.exists():
        return {}
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return {}
        if header != list(columns):
            raise UsageError(
                f"--resume: {path} has other columns than this sweep (a different sweep); use another --out"
            )
        return {row[0]: dict(zip(columns, row, strict=True)) for row in reader if len(row) == len(columns)}


def write_results(path: Path, columns: Sequence[str], rows: Mapping[str, Mapping[str, str]]) -> None:
    """results.csv with ``rows`` sorted by id (atomically: a temporary file renamed)."""
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for key in sorted(rows):
            w.writerow([rows[key][c] for c in columns])
    tmp.replace(path)


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


class Progress:
    """A progress bar on ``stream`` with the time left: redrawn in place on a terminal, else a
    line every 10 %. Owned by the main thread."""

    def __init__(self, total: int, stream: TextIO = sys.stderr) -> None:
        self.total, self.stream, self.start = total, stream, time.perf_counter()
        self.tty = stream.isatty()
        self._last_decile = -1

    def update(self, done: int) -> None:
        elapsed = time.perf_counter() - self.start
        left = elapsed / done * (self.total - done) if done else math.inf
        frac = done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        line = f"[{bar}] {done}/{self.total} {frac:4.0%} elapsed {_clock(elapsed)}, left ~{_clock(left)}"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done == self.total else ""))
            self.stream.flush()
        elif int(10 * frac) > self._last_decile:
            self._last_decile = int(10 * frac)
            print(line, file=self.stream, flush=True)


def execute(sweep: Sweep, tasks: Sequence[PointTask], runner: Runner, jobs: int, out: Path,
            done_rows: dict[str, dict[str, str]]) -> dict[str, Any]:  # fmt: skip
    """Run the tasks not in ``done_rows`` (updated in place), appending each row to results.csv; the
    timings (JSON-ready). KeyboardInterrupt propagates after the finished rows are on disk."""
    todo = [t for t in tasks if t.id not in done_rows]
    values = {pid: (law, seed, vals) for pid, law, seed, vals in sweep.points()}
    columns = sweep.columns
    path = out / "results.csv"
    if not path.exists() or not done_rows:
        write_results(path, columns, done_rows)
    print(f"teleop-sweep: runner {runner.name} ({runner.why}); {jobs} job(s); {len(tasks)} run(s), "
          f"{len(tasks) - len(todo)} already done, {len(todo)} to run", file=sys.stderr, flush=True)  # fmt: skip
    timings: dict[str, Any] = {"runs": len(todo), "point_elapsed_s": []}
    if not todo:
        timings["wall_s"] = 0.0
        return timings
    progress = Progress(len(todo))
    start = time.perf_counter()
    first = min(jobs, len(todo))
    with path.open("a", newline="") as f:
        writer = csv.writer(f)
        for n, (task, row) in enumerate(runner.results(todo, jobs), start=1):
            law, seed, vals = values[task.id]
            timings["point_elapsed_s"].append(row.pop("elapsed_s", None))
            full = {
                "id": task.id,
                "law": law,
                "seed": seed,
                **dict(zip((a.label for a in sweep.axes), vals, strict=True)),
                **row,
            }
            cells = {c: cell(full.get(c)) for c in columns}
            writer.writerow([cells[c] for c in columns])
            f.flush()
            done_rows[task.id] = cells
            if n == first:
                per = [e for e in timings["point_elapsed_s"] if e is not None]
                each = sum(per) / len(per) if per else 0.0
                eta = each * (len(todo) - n) / jobs
                print(f"teleop-sweep: first point(s) took {each:.2f} s each: estimated {_clock(eta)} more "
                      f"for {len(todo) - n} run(s) on {jobs} job(s)", file=sys.stderr, flush=True)  # fmt: skip
            progress.update(n)
    wall = time.perf_counter() - start
    per = sorted(e for e in timings["point_elapsed_s"] if e is not None)
    timings.update(wall_s=wall, points_per_s=len(todo) / wall if wall > 0 else None,
                   point_median_s=per[len(per) // 2] if per else None, point_max_s=per[-1] if per else None)  # fmt: skip
    return timings


def write_meta(out: Path, meta: Mapping[str, Any]) -> None:
    """meta.json (atomically)."""
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2, default=str))
    tmp.replace(out / "meta.json")
