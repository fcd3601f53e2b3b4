"""Recordings after the fact: a saved trace as a rerun recording (:func:`record_trace`, for
``teleop-replay``), the stations' files merged into one (:func:`merge_recordings`, for ``teleop-demo``)
and read back (:func:`summarize_recording`). The layout and encoding are the live sinks' own
(:mod:`teleop.shared.runtime.telemetry`), through rerun's public API only.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from teleop.local_station.station import LOCAL_SCHEMA
from teleop.remote_station.station import REMOTE_SCHEMA
from teleop.shared.core.trace import Schema, flat_width
from teleop.shared.runtime.telemetry.encoder import SideEncoder, send
from teleop.shared.runtime.telemetry.layout import (
    APPLICATION_ID,
    TIMELINE,
    Scenario,
    joint_count,
    recording_id_for,
    scenario_blueprint,
    side_layout,
)
from teleop.shared.runtime.telemetry.viewer import (
    DEFAULT_CONNECT_URL,
    SPAWN_SERVER_MEMORY_LIMIT,
    ViewerSpec,
    disable_analytics,
    has_display,
    rerun_executable,
)

TraceLike = Mapping[str, np.ndarray] | tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]


def split_trace(
    trace: TraceLike, schemas: tuple[Schema, Schema]
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The (local, remote) views of a merged trace, or of a (local, remote) pair, keyed by each
    station's schema; a daemon's ``t_scenario`` (time from the agreed start) replaces its ``t``."""
    local_schema, remote_schema = schemas
    local, remote = trace if isinstance(trace, tuple) else (trace, trace)
    views = []
    for view, schema in ((local, local_schema), (remote, remote_schema)):
        if "t" not in view:
            raise ValueError("trace has no 't' column")
        arrays = {name: np.asarray(view[name]) for name, _ in schema if name in view}
        if "t_scenario" in view:
            arrays["t"] = np.asarray(view["t_scenario"])
        views.append(arrays)
    return views[0], views[1]


def fit_schema(schema: Schema, arrays: Mapping[str, np.ndarray]) -> Schema:
    """``schema`` with each column's width read off ``arrays`` ((N, w): w, else 1), so an n-joint
    trace is recorded with n joints; columns absent from ``arrays`` keep their width."""
    out = []
    for name, width in schema:
        if name in arrays:
            a = np.asarray(arrays[name])
            width = int(a.shape[1]) if a.ndim == 2 else 1
        out.append((name, width))
    return tuple(out)


def _arrays_block(schema: Schema, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """Rows (N, width) of a schema from column arrays; absent columns are NaN."""
    n = len(arrays["t"])
    block = np.full((n, flat_width(schema)), np.nan)
    col = 0
    for name, width in schema:
        if name in arrays:
            block[:, col : col + width] = np.asarray(arrays[name], dtype=np.float64).reshape(n, width)
        col += width
    return block


def record_trace(
    trace: TraceLike,
    path: str | os.PathLike[str],
    *,
    session: str,
    scenario: Scenario,
    schemas: tuple[Schema, Schema] = (LOCAL_SCHEMA, REMOTE_SCHEMA),
    viewer: ViewerSpec | None = None,
    draw_hz: float = 30.0,
    chunk_rows: int = 5000,
) -> Path:
    """Write a trace as a rerun recording at ``path`` (the live sinks' entity layout); returns ``path``.

    ``trace``: merged arrays (:func:`teleop.tools.sim.simulate`) or a (local, remote) pair of station
    traces; ``schemas``: the (local, remote) stations' row schemas, widths read off the trace (:func:`fit_schema`);
    ``session`` fixes the recording id; ``viewer``: also stream to a ``spawn`` / ``connect`` viewer;
    ``draw_hz``: scene frames per second; ``chunk_rows``: rows per ``send_columns`` call. ValueError
    (before anything is written) when the trace's joints do not match the scenario's arms.
    """
    import rerun as r

    local, remote = split_trace(trace, schemas)
    local_schema, remote_schema = fit_schema(schemas[0], local), fit_schema(schemas[1], remote)
    encoders = []
    for side, schema in (("local", local_schema), ("remote", remote_schema)):
        layout = side_layout(side, scenario)
        encoders.append(SideEncoder(side, schema, lengths=layout["lengths"], wall_x=layout["wall_x"],
                                    origin=layout["origin"], draw_hz=draw_hz))  # fmt: skip
    disable_analytics()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    blueprint = scenario_blueprint(scenario, joints=joint_count(local_schema))
    rec = r.RecordingStream(APPLICATION_ID, recording_id=recording_id_for(session), send_properties=True)
    sinks: list[Any] = [r.FileSink(str(out))]
    if viewer is not None and viewer.kind == "spawn":
        if has_display():
            r.spawn(
                memory_limit=viewer.memory_limit,
                server_memory_limit=SPAWN_SERVER_MEMORY_LIMIT,
                connect=False,
                executable_path=rerun_executable(),
                recording=rec,
            )
            sinks.append(r.GrpcSink(DEFAULT_CONNECT_URL))
        else:
            print(f"teleop: --viewer spawn needs a display (DISPLAY/WAYLAND_DISPLAY unset); wrote {out} only",
                  file=sys.stderr)  # fmt: skip
    elif viewer is not None and viewer.kind == "connect":
        sinks.append(r.GrpcSink(viewer.url))
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.send_recording_name(session)
    for enc, view in zip(encoders, (local, remote), strict=True):
        enc.log_static(rec)
        block = _arrays_block(enc.schema, view)
        for start in range(0, len(block), chunk_rows):
            send(rec, enc.columns(block[start : start + chunk_rows]))
    rec.flush(timeout_sec=60.0)
    rec.disconnect()
    return out


def merge_recordings(paths: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str]) -> Path:
    """Join ``.rrd`` files into ``out`` (via a temporary file) with ``rerun rrd merge``: one recording
    per recording id; missing inputs skipped. FileNotFoundError: no input or no ``rerun``
    executable; RuntimeError: the merge failed (its stderr in the message)."""
    disable_analytics()
    inputs = [str(p) for p in paths if Path(p).is_file()]
    if not inputs:
        raise FileNotFoundError(f"no recording to merge among {[str(p) for p in paths]}")
    cli = rerun_executable()
    if cli is None:
        raise FileNotFoundError("the `rerun` executable (from rerun-sdk) is not installed")
    dst = Path(out)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    cmd = [cli, "rrd", "merge", "--continue-on-error", "-o", str(tmp), *inputs]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"rerun rrd merge failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    os.replace(tmp, dst)
    return dst


@dataclass(frozen=True, slots=True)
class EntitySummary:
    """Temporal rows of one entity on ``station_time``: count, first and last time (s)."""

    rows: int
    t_first: float
    t_last: float


def summarize_recording(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What an ``.rrd`` holds: ``{"recordings": [(application_id, recording_id)], "blueprints": n,
    "entities": {path: EntitySummary}}`` (temporal data on ``station_time``, read with
    ``rerun.chunk.RrdReader``)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    recordings = reader.recordings()
    entities: dict[str, list[float]] = {}
    for store in recordings:
        for chunk in reader.stream(store=store):
            if chunk.is_static or TIMELINE not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            times = batch.column(batch.schema.get_field_index(TIMELINE)).cast("int64").to_numpy()
            if len(times) == 0:
                continue
            acc = entities.setdefault(chunk.entity_path, [0, math.inf, -math.inf])
            acc[0] += len(times)
            acc[1] = min(acc[1], float(times.min()) * 1e-9)
            acc[2] = max(acc[2], float(times.max()) * 1e-9)
    return {
        "recordings": [(s.application_id, s.recording_id) for s in recordings],
        "blueprints": len(reader.blueprints()),
        "entities": {k: EntitySummary(int(v[0]), v[1], v[2]) for k, v in sorted(entities.items())},
    }
