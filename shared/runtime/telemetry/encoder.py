"""One station's rows as rerun columns, through rerun's public columnar API only.

:class:`SideEncoder` turns a block of rows (N, row width) into :class:`Columns` (an entity path,
its ``station_time`` index, its component columns); :func:`send` hands each to
``rr.send_columns``. Which rerun names it relies on, and what it costs: docs/TELEMETRY.md.
rerun is imported only when a method that needs it runs (a station's process never does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from teleop.shared.core.trace import Schema
from teleop.shared.runtime.telemetry.layout import (
    COLORS,
    DEFAULT_REMOTE_ORIGIN,
    FORCE_SCALE,
    TIMELINE,
    VECTOR_COLUMNS,
    block_arrays,
    chain_points,
    check_lengths,
    check_side,
    flatten_stats,
    joint_count,
    reach,
    series_color,
    series_paths,
    stats_key,
)

if TYPE_CHECKING:
    import rerun as rr


def rerun_module() -> Any:
    """``rerun``, imported on first use (a station's process never gets here)."""
    import rerun

    return rerun


@dataclass(frozen=True, slots=True)
class Columns:
    """What one ``rr.send_columns`` call sends: an entity, its index, its component columns."""

    path: str
    index: Any  # rr.TimeColumn on TIMELINE
    components: Sequence[Any]  # rr.ComponentColumn (or archetype .columns() items)


def time_column(t: np.ndarray) -> Any:
    """``station_time`` (a duration timeline) of times ``t`` (s), rounded to the nanosecond."""
    ns = np.round(np.asarray(t, dtype=np.float64) * 1e9).astype("timedelta64[ns]")
    return rerun_module().TimeColumn(TIMELINE, duration=ns)


def scalar_column(values: np.ndarray) -> Any:
    """A ``Scalars:scalars`` column of one value a row (N,), through ``rr.ComponentColumn``
    (the archetype's ``rr.Scalars.columns`` does the same with ~2x the argument checking);
    a row whose value is not finite gets an empty batch: no value at that time."""
    r = rerun_module()
    values = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(values)
    if finite.all():
        return r.ComponentColumn(r.Scalars.descriptor_scalars(), r.components.ScalarBatch(values))
    batch = r.components.ScalarBatch(values[finite])
    return r.ComponentColumn(r.Scalars.descriptor_scalars(), batch, lengths=finite.astype(np.int32))


def send(rec: rr.RecordingStream, columns: Iterable[Columns], pause: Callable[[float], None] | None = None) -> None:
    """``rr.send_columns`` each of ``columns`` into ``rec``; ``pause(0)`` before each (an
    in-process sink hands the GIL to a waking tick thread between native calls). ``strict=True``:
    a bad column raises (the sink counts and reports it) instead of rerun's logged warning."""
    r = rerun_module()
    for c in columns:
        if pause is not None:
            pause(0)
        r.send_columns(c.path, indexes=[c.index], columns=c.components, recording=rec, strict=True)


class SideEncoder:
    """Turns one station's rows into rerun columns (the layout of :mod:`.layout`), pure apart from
    ``_last_frame`` (the draw decimation state), so the live sinks and a recording of a trace draw
    the same. ``lengths``: the arm's n link lengths (m, base to tip); the joint columns are n wide."""

    def __init__(
        self,
        side: str,
        schema: Schema,
        *,
        lengths: Sequence[float],
        wall_x: float | None,
        origin: tuple[float, float] | None = None,
        draw_hz: float = 30.0,
        force_scale: float = FORCE_SCALE,
        series: Collection[str] | None = None,
    ) -> None:
        check_side(side)
        if not (draw_hz > 0.0 and math.isfinite(draw_hz)):
            raise ValueError(f"draw_hz must be finite and > 0, got {draw_hz}")
        self.side = side
        self.schema = schema
        self.lengths = check_lengths(lengths)
        self.joints = joint_count(schema)
        if self.joints != len(self.lengths):
            raise ValueError(
                f"the {side} schema has {self.joints} joints but its arm {len(self.lengths)} links "
                f"(lengths {list(self.lengths)} m)"
            )
        self.wall_x = wall_x
        self.origin = origin if origin is not None else ((0.0, 0.0) if side == "local" else DEFAULT_REMOTE_ORIGIN)
        self.draw_hz = draw_hz
        self.force_scale = force_scale
        self.series = series_paths(side, schema, series)
        self._cols = np.array([col for _, _, col, _ in self.series], dtype=np.int64)
        self.q_col = "q_l" if side == "local" else "q_r"
        self.ghost_col, self.ghost_name = ("setpoint", "setpoint") if side == "local" else ("q_l_seen", "target")
        self._last_frame: float | None = None

    def log_static(self, rec: rr.RecordingStream) -> None:
        """Series names and colours, scene styles, the base marker and the wall (static)."""
        r = rerun_module()
        for path, name, _, j in self.series:
            label = f"{name} {'xy'[j]}" if name in VECTOR_COLUMNS else name
            color = series_color(self.side, name)
            if name in VECTOR_COLUMNS and j == 1:
                color = (int(0.55 * color[0]), int(0.55 * color[1]), int(0.55 * color[2]))
            rec.log(path, r.SeriesLines(names=label, colors=[color], widths=1.5), static=True)
        c = COLORS[self.side]
        pre = f"/{self.side}/scene"
        ox, oy = self.origin
        rec.log(f"{pre}/arm", r.LineStrips2D.from_fields(colors=[c], radii=[0.015], draw_order=[20.0]), static=True)
        rec.log(f"{pre}/joints", r.Points2D.from_fields(colors=[c], radii=[0.03], draw_order=[30.0]), static=True)
        label = "local (master)" if self.side == "local" else "remote"
        base = [[(ox - 0.15, oy), (ox + 0.15, oy)]]
        marker = r.LineStrips2D(base, colors=[COLORS["wall"]], radii=[0.01], labels=[label], show_labels=True)
        rec.log(f"{pre}/base", marker, static=True)
        ghost = (*c, 90) if self.side == "remote" else (*COLORS["setpoint"], 110)
        ghost_style = r.LineStrips2D.from_fields(colors=[ghost], radii=[0.012], draw_order=[10.0])
        rec.log(f"{pre}/{self.ghost_name}", ghost_style, static=True)
        if self.side == "remote":
            if self.wall_x is not None:
                x = ox + self.wall_x
                top = oy - reach(self.lengths) - 0.1
                wall = r.LineStrips2D([[(x, oy + 0.3), (x, top)]], colors=[(*COLORS["wall"], 160)], radii=[0.02])
                note = r.Points2D(
                    [(x, top)], radii=[0.001], labels=["wall (collides with the end effector)"], show_labels=True
                )
                rec.log(f"{pre}/wall", wall, note, static=True)
            rec.log(f"{pre}/contact", r.Points2D.from_fields(colors=[COLORS["force"]], radii=[0.035]), static=True)
            rec.log(f"{pre}/force", r.Arrows2D.from_fields(colors=[COLORS["force"]], radii=[0.012]), static=True)

    def columns(self, block: np.ndarray) -> list[Columns]:
        """Everything of a block of rows (N, row width): the scalar series every row, the scene at ``draw_hz``."""
        if len(block) == 0:
            return []
        return self.scalar_columns(block) + self.scene_columns(block_arrays(self.schema, block))

    def scalar_columns(self, block: np.ndarray) -> list[Columns]:
        """One :class:`Columns` per scalar series of rows ``block`` (N, row width), all on one
        index; a row where a series is not finite holds no value for it (an empty batch)."""
        index = time_column(block[:, 0])
        sub = np.ascontiguousarray(block[:, self._cols].T)  # (series, N): each row contiguous
        paths = [path for path, *_ in self.series]
        return [Columns(path, index, [scalar_column(values)]) for path, values in zip(paths, sub, strict=True)]

    def frames(self, t: np.ndarray) -> np.ndarray:
        """Indices of the rows drawn at ``draw_hz``: the first row of each new 1/draw_hz slot."""
        if len(t) == 0:
            return np.zeros(0, dtype=np.int64)
        slot = np.floor(np.asarray(t) * self.draw_hz)
        prev = np.empty_like(slot)
        prev[0] = self._last_frame if self._last_frame is not None else -np.inf
        prev[1:] = slot[:-1]
        self._last_frame = float(slot[-1])
        return np.nonzero(slot != prev)[0]

    def scene_columns(self, arrays: Mapping[str, np.ndarray]) -> list[Columns]:
        """The 2-D scene of the rows picked by :meth:`frames` (none when no frame is due).
        A row without a drawing (non-finite angles, no contact) is an empty list: it clears
        the entity at that time."""
        if self.q_col not in arrays:
            return []
        t = arrays["t"]
        idx = self.frames(t)
        if len(idx) == 0:
            return []
        r = rerun_module()
        pre = f"/{self.side}/scene"
        index = time_column(t[idx])
        q = np.asarray(arrays[self.q_col][idx], dtype=np.float64)
        good = np.isfinite(q).all(axis=1)
        arm = chain_points(self.lengths, q[good], self.origin)
        ones = good.astype(np.int32)
        joints = r.Points2D.columns(positions=arm.reshape(-1, 2)).partition((self.joints + 1) * ones)
        out = [Columns(f"{pre}/arm", index, r.LineStrips2D.columns(strips=arm).partition(ones))]
        out.append(Columns(f"{pre}/joints", index, joints))
        if self.ghost_col in arrays:
            g = np.asarray(arrays[self.ghost_col][idx], dtype=np.float64)
            ok = np.isfinite(g).all(axis=1)
            ghost = chain_points(self.lengths, g[ok], self.origin)
            strips = r.LineStrips2D.columns(strips=ghost).partition(ok.astype(np.int32))
            out.append(Columns(f"{pre}/{self.ghost_name}", index, strips))
        if self.side == "remote" and "f_contact" in arrays:
            f = np.asarray(arrays["f_contact"][idx], dtype=np.float64)
            touch = good & np.isfinite(f).all(axis=1) & ((f[:, 0] != 0.0) | (f[:, 1] != 0.0))
            where = chain_points(self.lengths, q[touch], self.origin)[:, -1, :] if touch.any() else np.zeros((0, 2))
            if self.wall_x is not None:
                where[:, 0] = self.origin[0] + self.wall_x
            vectors = f[touch] * np.array([self.force_scale, -self.force_scale])
            n_touch = touch.astype(np.int32)
            out.append(Columns(f"{pre}/contact", index, r.Points2D.columns(positions=where).partition(n_touch)))
            arrows = r.Arrows2D.columns(vectors=vectors, origins=where).partition(n_touch)
            out.append(Columns(f"{pre}/force", index, arrows))
        return out

    def stats_columns(self, stats: Sequence[tuple[float, Mapping[str, Any]]]) -> list[Columns]:
        """``/S/stats/...`` series from (t, nested mapping) samples; a key absent from a sample
        (or not finite) has no value at that time."""
        if not stats:
            return []
        flat = [(t, {stats_key(k): v for k, v in flatten_stats(d).items()}) for t, d in stats]
        keys: dict[str, None] = {}
        for _, d in flat:
            keys.update(dict.fromkeys(d))
        if not keys:
            return []
        t = np.array([s[0] for s in flat], dtype=np.float64)
        index = time_column(t)
        out = []
        for key in keys:
            values = np.array([d.get(key, math.nan) for _, d in flat], dtype=np.float64)
            out.append(Columns(f"/{self.side}/stats/{key}", index, [scalar_column(values)]))
        return out
