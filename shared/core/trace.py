"""Traces: one row per tick, column groups of fixed width (a :data:`Schema`), written in chunks.

On disk a trace is one ``name.npz``, or, while a daemon runs (and after it, for very long runs), a
chunk directory ``name.chunks/`` of ``000000.npz, ...``, each written to a temporary file and renamed,
so a station killed mid-run leaves every finished chunk readable. :func:`load_run` reads what a run
left: the simulator's ``trace.npz``, or the two daemons' traces, which :func:`merge_views` joins.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

Schema = tuple[tuple[str, int], ...]
Trace = dict[str, np.ndarray]


def flat_width(schema: Schema) -> int:
    """Number of floats in one row."""
    return sum(width for _, width in schema)


def rows_to_arrays(schema: Schema, rows: Sequence[Sequence[float]] | np.ndarray) -> dict[str, np.ndarray]:
    """Column arrays from rows: width-1 columns become (N,), wider ones (N, width)."""
    width = flat_width(schema)
    block = np.asarray(rows, dtype=np.float64).reshape(len(rows), width)
    out: dict[str, np.ndarray] = {}
    col = 0
    for name, w in schema:
        out[name] = block[:, col].copy() if w == 1 else block[:, col : col + w].copy()
        col += w
    return out


class TraceRecorder:
    """In-memory rows of one schema (the offline simulator's trace)."""

    __slots__ = ("schema", "_rows")

    def __init__(self, schema: Schema) -> None:
        self.schema = schema
        self._rows: list[tuple[float, ...]] = []

    def append(self, row: tuple[float, ...]) -> None:
        self._rows.append(row)

    def __len__(self) -> int:
        return len(self._rows)

    def arrays(self) -> dict[str, np.ndarray]:
        """All rows recorded so far (not consumed) as column arrays."""
        return rows_to_arrays(self.schema, self._rows)


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class ChunkedTraceWriter:
    """Writes a trace as numbered chunk files under ``<base>.chunks/``; finalise to ``<base>.npz``. Not
    thread-safe by itself: one writer thread (or the main loop) calls ``write_arrays``."""

    def __init__(self, base: str | os.PathLike[str], schema: Schema, meta: dict[str, Any] | None = None,
                 *, max_mb: float | None = None) -> None:  # fmt: skip
        """``max_mb``: disk budget of the chunks (MiB; None: none), beyond which the oldest are deleted."""
        self.base = Path(base)
        self.max_mb = max_mb
        self._sizes: list[tuple[Path, int, int]] = []  # chunk, rows, bytes (oldest first)
        self._bytes = 0
        self.dropped_chunks = 0
        self.dropped_rows = 0
        self.schema = schema
        self.dir = self.base.with_suffix(".chunks")
        self.dir.mkdir(parents=True, exist_ok=True)
        for old in self.dir.glob("*.npz"):
            old.unlink()
        (self.dir / "schema.json").write_text(json.dumps({"schema": schema, "meta": meta or {}}))
        self.index = 0
        self.rows = 0

    def write_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Write one chunk given as column arrays (a caller may add derived columns)."""
        path = self.dir / f"{self.index:06d}.npz"
        _atomic_savez(path, arrays)
        self.index += 1
        n = len(next(iter(arrays.values()))) if arrays else 0
        self.rows += n
        if self.max_mb is not None:
            size = path.stat().st_size
            self._sizes.append((path, n, size))
            self._bytes += size
            while len(self._sizes) > 1 and self._bytes > self.max_mb * 2**20:
                oldest, rows, nbytes = self._sizes.pop(0)
                oldest.unlink(missing_ok=True)
                self._bytes -= nbytes
                self.dropped_chunks += 1
                self.dropped_rows += rows
                self.rows -= rows

    def finalise(self, extra: dict[str, np.ndarray] | None = None, *, max_rows: int = 1_000_000) -> Path:
        """Join the chunks into ``<base>.npz`` (atomic), remove the chunk directory and return the path;
        a trace of more than ``max_rows`` rows (joining holds it in memory) stays as its chunk directory."""
        if self.rows > max_rows:
            return self.dir
        arrays = load_chunks(self.dir)
        if extra:
            arrays.update(extra)
        path = self.base.with_suffix(".npz")
        _atomic_savez(path, arrays)
        shutil.rmtree(self.dir, ignore_errors=True)
        return path


def load_chunks(directory: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Concatenate the chunks of a chunk directory, skipping a truncated or unreadable chunk."""
    parts: list[dict[str, np.ndarray]] = []
    for path in sorted(Path(directory).glob("[0-9]*.npz")):
        try:
            with np.load(path) as data:
                parts.append({k: data[k] for k in data.files})
        except (OSError, ValueError, zipfile.BadZipFile, EOFError):
            continue  # a chunk being written when the station died
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def load_trace(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A trace from ``x.npz``, or from its chunk directory ``x.chunks`` when no npz exists."""
    p = Path(path)
    if p.is_dir() and p.suffix != ".chunks":
        raise ValueError(f"{p} is a directory; pass a trace file (e.g. {p}/trace.npz)")
    if p.suffix == ".chunks" or (not p.exists() and p.with_suffix(".chunks").is_dir()):
        return load_chunks(p.with_suffix(".chunks"))
    with np.load(p) as data:
        return {k: data[k] for k in data.files}


def load_run(path: str | os.PathLike[str]) -> Trace | tuple[Trace, Trace]:
    """The traces of a run: ``teleop-sim``'s merged trace (``DIR/trace.npz``, or a trace file), else the
    ``(local, remote)`` pair the daemons left in ``DIR`` (``<side>.npz`` or ``<side>.chunks``). Raises
    FileNotFoundError (nothing to read) or ValueError (an empty daemon trace)."""
    p = Path(path)
    if p.is_file():
        return load_trace(p)
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such file or directory")
    if (p / "trace.npz").exists():
        return load_trace(p / "trace.npz")
    views = []
    for side in ("local", "remote"):
        npz, chunks = p / f"{side}.npz", p / f"{side}.chunks"
        if not npz.exists() and not chunks.is_dir():
            raise FileNotFoundError(f"{p}: neither trace.npz nor {side}.npz (or {side}.chunks) found")
        arrays = load_trace(npz)
        if "t" not in arrays or len(arrays["t"]) == 0:
            raise ValueError(f"{npz}: empty trace")
        views.append(arrays)
    return views[0], views[1]


def merge_views(local: Mapping[str, np.ndarray], remote: Mapping[str, np.ndarray]) -> Trace:
    """One trace from the two stations' views (same ``t``); remote values are resampled to
    local times by linear interpolation when the grids differ (real-time runs)."""
    out = dict(local)
    t_l, t_r = local["t"], remote["t"]
    same = len(t_l) == len(t_r) and np.array_equal(t_l, t_r)
    for key, value in remote.items():
        if key == "t" or (key in local and key.startswith("t_")):
            continue
        if same:
            out[key] = value
        elif len(t_r) == 0:
            out[key] = np.full((len(t_l),) + value.shape[1:], np.nan)
        elif value.ndim == 1:
            out[key] = np.interp(t_l, t_r, value)
        else:
            out[key] = np.stack([np.interp(t_l, t_r, value[:, j]) for j in range(value.shape[1])], axis=1)
    out["tau_h"] = out.get("tau_h", np.zeros((len(t_l), 2)))
    return out


def load_merged(path: str | os.PathLike[str]) -> Trace:
    """:func:`load_run` as one trace (a daemon pair joined by :func:`merge_views`)."""
    run = load_run(path)
    return run if isinstance(run, dict) else merge_views(*run)


def column_of(schema: Schema, name: str) -> int:
    """The first column of ``name`` in a row of ``schema``."""
    col = 0
    for key, width in schema:
        if key == name:
            return col
        col += width
    raise KeyError(name)


PASSIVITY_COLUMNS = ("W", "alpha_pc", "E_in", "E_out", "E_diss")
"""The passivity layer's columns at the end of each station's row (``<name>_l`` / ``<name>_r``, n wide:
per joint, or the arm's in the first with ``per_joint = false``; zeros with the layer off): the
observer W (J), the damping it adds (N m s/rad), the energy in, out and dissipated (J)."""


def passivity_schema(side: str, n: int) -> Schema:
    """The passivity layer's columns of ``side``'s ("l" or "r") row."""
    return tuple((f"{name}_{side}", n) for name in PASSIVITY_COLUMNS)


def local_schema(n: int) -> Schema:
    """The local trace row for an arm of n joints: joint-vector columns are n wide (names fixed)."""
    joints = ("q_l", "dq_l", "e_l", "tau_l", "tau_h", "w_l", "s_l", "q_r_seen")
    return (("t", 1), *((name, n) for name in joints), ("delay_l", 1), ("mode_l", 1), ("alpha_l", 1), ("setpoint", n),
            *passivity_schema("l", n))  # fmt: skip


LOCAL_SCHEMA: Schema = local_schema(2)
"""The local schema of the paper's 2-DoF arms (:func:`local_schema` for others)."""


def remote_schema(n: int) -> Schema:
    """The remote trace row for an arm of n joints: joint-vector columns are n wide, ``f_contact``
    (the wall's force, world frame) 2 wide (names fixed)."""
    head = tuple((name, n) for name in ("q_r", "dq_r", "e_r", "tau_r", "tau_e"))
    tail = tuple((name, n) for name in ("w_r", "s_r", "q_l_seen"))
    return (("t", 1), *head, ("f_contact", 2), *tail, ("delay_r", 1), ("mode_r", 1), ("alpha_r", 1),
            *passivity_schema("r", n))  # fmt: skip


REMOTE_SCHEMA: Schema = remote_schema(2)
"""The remote schema of the paper's 2-DoF arms (:func:`remote_schema` for others)."""
