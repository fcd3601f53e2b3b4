"""Live status of a station daemon: mode-change lines, status lines, the status record.

Pure formatting and bookkeeping (no threads, no sockets) for the daemon's supervisor, ``teleop-demo``
/ ``teleop-soak`` (which read their daemons' logs) and ``teleop-status``: :class:`ModeChange` and
its line; the interval figures of two live snapshots (:func:`status_figures`), their line and its
parser; the JSON record each daemon publishes once a second on ``teleop/<session>/<side>/status``
(refused with the reason, :class:`StatusError`, when it does not decode); :class:`StatusBoard`
(what ``teleop-status`` knows); :class:`Console` (where a daemon's lines go).
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from teleop.shared.histogram import percentiles
from teleop.shared.protocol.wire import Authenticator, unseal
from teleop.shared.side import SIDES

STATUS_VERSION = 2  # 2: sealed under the status key (teleop.shared.protocol.wire.seal)
MAX_STATUS_BYTES = 4096

#: Fields every status record carries (``teleop-status --json`` prints them as they came).
STATUS_FIELDS: tuple[str, ...] = (
    "v", "side", "session", "epoch", "mode", "t", "uptime_s", "rate_hz", "lateness_p99_us", "missed_ticks",
    "latency_p50_us", "latency_p99_us", "loss", "holds", "error_rad", "scenario", "dof",
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class ModeChange:
    """The coupling changed mode from ``old`` (None for the first tick) to ``new`` at the tick of
    station time ``t`` (s), for ``reason`` (:func:`mode_reason`), with the peer's ``peer_epoch``
    in use (None before its first sample)."""

    t: float
    old: str | None
    new: str
    reason: str
    peer_epoch: int | None


HOLD_WHY = {
    "timeout": "no fresh sample within link_timeout",
    "peer_dead": "the peer's liveliness token vanished",
    "new_session": "the peer restarted (new epoch)",
    "stall": "this station did not run for longer than link_timeout",
    "velocity": "a joint speed beyond velocity_limit",
    "position": "a joint beyond its hard limit",
    "coordination": "the coordination error beyond its trip",
    "fault": "a non-finite value",
    "peer_hold": "the peer is holding",
}


def mode_reason(old: str | None, new: str, hold_reason: str) -> str:
    """The reason shown for a change from ``old`` to ``new`` (``hold_reason``: the coupling's last)."""
    if new == "waiting":
        return "no sample from the peer yet"
    if new == "ramping":
        return "fresh samples, blending the law in"
    if new == "coupled":
        return "ramp done"
    return hold_reason or "hold"


def epoch_text(epoch: int | None) -> str:
    return "-" if epoch is None else f"{epoch:016x}"


def mode_change_line(prog: str, ev: ModeChange, peer: str) -> str:
    """``teleop-local: mode holding (was coupled) at 12.345 s: timeout, no fresh sample ...; remote epoch 5c1e...``."""
    was = f" (was {ev.old})" if ev.old is not None else ""
    why = ev.reason
    head, _, rest = why.partition(" (")
    if ev.new == "holding" and head in HOLD_WHY:
        why = f"{head}, {HOLD_WHY[head]}" + (f" ({rest}" if rest else "")
    return f"{prog}: mode {ev.new}{was} at {ev.t:.3f} s: {why}; {peer} epoch {epoch_text(ev.peer_epoch)}"


_MODE_LINE = re.compile(r"^(?P<prog>teleop-\w+): mode (?P<new>\w+)(?: \(was (?P<old>\w+)\))? at (?P<t>-?[0-9.]+) s: "
                        r"(?P<reason>.*); (?P<peer>\w+) epoch (?P<epoch>[0-9a-f]+|-)$")  # fmt: skip


def parse_mode_change_line(line: str) -> dict[str, Any] | None:
    """The fields of a :func:`mode_change_line`, or None when ``line`` is not one."""
    m = _MODE_LINE.match(line.strip())
    if m is None:
        return None
    d = m.groupdict()
    return {"prog": d["prog"], "new": d["new"], "old": d["old"], "t": float(d["t"]), "reason": d["reason"],
            "peer": d["peer"], "peer_epoch": None if d["epoch"] == "-" else int(d["epoch"], 16)}  # fmt: skip


# Interval figures and the status line ------------------------------------------------------------


def status_figures(prev: Any, snap: Any) -> dict[str, Any]:
    """The figures of the interval between two live snapshots (``prev`` None: the whole run):
    ``mode``, ``t`` (s), ``rate_hz`` (ticks per second of station time), ``missed_ticks``,
    ``lateness_p99_us``, ``latency_p50_us`` / ``latency_p99_us`` (transport), ``loss`` (lost /
    (distinct received + lost)), ``error_rad`` (max |e| now), ``holds`` (whole run)."""
    ticks, late = snap.ticks.ticks, snap.ticks.lateness_hist
    missed = snap.ticks.missed_ticks
    lat = getattr(snap, "latency", None)
    link = snap.link
    rate = None
    if prev is not None:
        dt = snap.t - prev.t
        rate = (ticks - prev.ticks.ticks) / dt if dt > 0 else None
        late = late.since(prev.ticks.lateness_hist)
        missed -= prev.ticks.missed_ticks
        prev_lat = getattr(prev, "latency", None)
        if lat is not None and prev_lat is not None:
            lat = lat.since(prev_lat)
        d = {k: link.get(k, 0) - prev.link.get(k, 0) for k in ("received", "lost", "duplicates")}
    else:
        d = {k: link.get(k, 0) for k in ("received", "lost", "duplicates")}
    distinct = d["received"] - d["duplicates"]
    loss = d["lost"] / (distinct + d["lost"]) if distinct + d["lost"] > 0 else None
    err = getattr(snap, "error_rad", math.nan)
    late_p = percentiles(late, ("p99",))
    lat_p = percentiles(lat, ("p50", "p99")) if lat is not None else {}
    return {
        "mode": snap.mode,
        "t": snap.t,
        "rate_hz": rate,
        "missed_ticks": missed,
        "lateness_p99_us": late_p["p99"],
        "latency_p50_us": lat_p.get("p50"),
        "latency_p99_us": lat_p.get("p99"),
        "loss": loss,
        "error_rad": err if math.isfinite(err) else None,
        "holds": getattr(snap, "holds", 0),
    }


def _num(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def status_line(prog: str, f: Mapping[str, Any]) -> str:
    """``teleop-local: status 12.0 s coupled 1000 Hz late p99 95 us net 210/880 us loss 0.00% |e| 0.0040 rad holds 0``."""
    loss = "-" if f.get("loss") is None else f"{100.0 * f['loss']:.2f}%"
    return (f"{prog}: status {f['t']:.1f} s {f['mode']} {_num(f.get('rate_hz'), '.0f')} Hz "
            f"late p99 {_num(f.get('lateness_p99_us'), '.0f')} us "
            f"net {_num(f.get('latency_p50_us'), '.0f')}/{_num(f.get('latency_p99_us'), '.0f')} us "
            f"loss {loss} |e| {_num(f.get('error_rad'), '.4f')} rad holds {f.get('holds', 0)}")  # fmt: skip


_STATUS_LINE = re.compile(
    r"^(?P<prog>teleop-\w+): status (?P<t>-?[0-9.]+) s (?P<mode>\w+) (?P<rate>[0-9.]+|-) Hz late p99 (?P<late>[0-9.]+|-) us "
    r"net (?P<p50>[0-9.]+|-)/(?P<p99>[0-9.]+|-) us loss (?P<loss>[0-9.]+%|-) \|e\| (?P<e>[0-9.]+|-) rad holds (?P<holds>\d+)$"
)


def parse_status_line(line: str) -> dict[str, Any] | None:
    """The figures of a :func:`status_line` (None where shown as ``-``), or None when it is not one."""
    m = _STATUS_LINE.match(line.strip().split("\r")[-1])
    if m is None:
        return None
    d = m.groupdict()

    def num(s: str) -> float | None:
        return None if s == "-" else float(s)

    return {"prog": d["prog"], "t": float(d["t"]), "mode": d["mode"], "rate_hz": num(d["rate"]),
            "lateness_p99_us": num(d["late"]), "latency_p50_us": num(d["p50"]), "latency_p99_us": num(d["p99"]),
            "loss": None if d["loss"] == "-" else float(d["loss"][:-1]) / 100.0, "error_rad": num(d["e"]),
            "holds": int(d["holds"])}  # fmt: skip


def is_status_line(line: str) -> bool:
    """Whether a log line is one of the daemon's mode or status lines (not an error)."""
    text = line.strip().split("\r")[-1]
    return bool(re.match(r"^teleop-\w+: (mode|status|realtime) ", text))


# The status record (teleop/<session>/<side>/status) ----------------------------------------------


class StatusError(ValueError):
    """A status payload that cannot be used; ``reason`` names what is wrong."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def status_record(figures: Mapping[str, Any], *, side: str, session: str, epoch: int, scenario: str, dof: int,
                  uptime_s: float, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
    """The JSON-ready record a daemon publishes once a second: every :data:`STATUS_FIELDS` in that
    order (the interval's from ``figures``), then ``extra``."""
    own = {
        "v": STATUS_VERSION,
        "side": side,
        "session": session,
        "epoch": epoch_text(epoch),
        "t": round(float(figures["t"]), 3),
        "uptime_s": round(uptime_s, 3),
        "holds": figures.get("holds", 0),
        "scenario": scenario,
        "dof": dof,
    }
    rec = {k: own[k] if k in own else figures.get(k) for k in STATUS_FIELDS}
    return rec | {k: v for k, v in (extra or {}).items() if k not in rec}


def encode_status(record: Mapping[str, Any]) -> bytes:
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode()


def decode_status(payload: bytes) -> dict[str, Any]:
    """A status record from its payload; raises :class:`StatusError` (the reason) when unusable."""
    if len(payload) > MAX_STATUS_BYTES:
        raise StatusError(f"too long ({len(payload)} bytes > {MAX_STATUS_BYTES})")
    try:
        rec = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise StatusError(f"not JSON: {exc}") from None
    if not isinstance(rec, dict):
        raise StatusError("not a JSON object")
    missing = [k for k in STATUS_FIELDS if k not in rec]
    if missing:
        raise StatusError(f"missing {', '.join(missing)}")
    if rec["v"] != STATUS_VERSION:
        raise StatusError(f"version {rec['v']!r}, expected {STATUS_VERSION}")
    if rec["side"] not in SIDES:
        raise StatusError(f"side {rec['side']!r}")
    if not isinstance(rec["session"], str) or not isinstance(rec["mode"], str):
        raise StatusError("session and mode must be strings")
    return rec


def status_key_parts(key: str) -> tuple[str, str] | None:
    """``teleop/<session>/<side>/status`` (or ``.../alive``) -> (session, side), else None."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != "teleop" or parts[2] not in SIDES:
        return None
    return parts[1], parts[2]


MAX_SESSIONS = 256
"""Most sessions whose status key :class:`StatusBoard` keeps derived at once."""


@dataclass
class StatusBoard:
    """What ``teleop-status`` has seen (one thread owns it): the newest record per station, booked
    by ``offer`` at ``t`` (s, any monotonic clock) unless its key and content disagree or, given
    ``status_key`` (32 bytes, ``teleop-keys --derive status``), its seal fails it (dropped, counted in
    ``rejected["mac"]``); ``session_keys`` instead: each session's own status key (a session without one:
    ``rejected["unknown_session"]``); without either every record is taken unverified. A record that is not newer
    (``uptime_s``) than the last one taken of its station's epoch, or of an epoch that station has
    since replaced, is a replay: dropped, counted in ``rejected["replayed"]``. And the liveliness keys seen
    now (``set_alive``)."""

    records: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)
    received_at: dict[tuple[str, str], float] = field(default_factory=dict)
    alive: set[tuple[str, str]] = field(default_factory=set)
    rejected: dict[str, int] = field(default_factory=dict)
    status_key: bytes | None = None
    session_keys: Mapping[str, bytes] | None = None  # per session's status key (teleop-status --key-dir)
    _auth: dict[str, Authenticator] = field(default_factory=dict)  # per session, at most MAX_SESSIONS
    _last: dict[tuple[str, str], tuple[str, float]] = field(default_factory=dict)  # (epoch, t) taken last
    _replaced: dict[tuple[str, str], list[str]] = field(default_factory=dict)  # epochs since replaced

    @property
    def verified(self) -> bool:
        """Whether records are checked (a status key was given)."""
        return self.status_key is not None or self.session_keys is not None

    def offer(self, key: str, payload: bytes, t: float) -> bool:
        where = status_key_parts(key)
        try:
            if where is None:
                raise StatusError(f"unexpected key {key}")
            auth = None
            if self.session_keys is not None:
                own = self.session_keys.get(where[0])
                if own is None:
                    raise StatusError("unknown_session: no status key for this session in --key-dir")
                auth = self._auth.get(where[0]) or self._auth.setdefault(where[0], Authenticator(own, where[0]))
            elif self.status_key is not None:
                if where[0] not in self._auth and len(self._auth) >= MAX_SESSIONS:
                    self._auth.clear()  # a flood of session names costs key derivations, not memory
                auth = self._auth.get(where[0]) or self._auth.setdefault(
                    where[0], Authenticator(self.status_key, where[0])
                )
            body = unseal(payload, auth, key)
            if body is None:
                raise StatusError("mac: the seal fails the status key (forged, or another pair's)")
            rec = decode_status(body)
            if (rec["session"], rec["side"]) != where:
                raise StatusError(f"record for {rec['session']}/{rec['side']} on {key}")
            epoch, t_rec = str(rec["epoch"]), rec["uptime_s"]  # s since the daemon started: always grows
            if isinstance(t_rec, bool) or not isinstance(t_rec, int | float) or not math.isfinite(t_rec):
                raise StatusError(f"record: uptime_s {t_rec!r} is not a number")
            last = self._last.get(where)
            replaced = self._replaced.setdefault(where, [])
            if epoch in replaced or (last is not None and last[0] == epoch and not t_rec > last[1]):
                raise StatusError("replayed: not newer than the station's last record")
        except StatusError as exc:
            reason = exc.reason.split(":")[0].split(" ")[0]
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            return False
        if last is not None and last[0] != epoch:
            replaced[:] = [*replaced[-63:], last[0]]
        self._last[where] = (epoch, t_rec)
        self.records[where] = rec
        self.received_at[where] = t
        return True

    def set_alive(self, keys: Iterable[str]) -> None:
        self.alive = {p for p in (status_key_parts(k) for k in keys) if p is not None}

    def rows(self, now: float, *, session: str | None = None, stale_s: float = 3.0) -> list[dict[str, Any]]:
        """One row per station (alive, or with a record), sorted: the record (or only ``session`` /
        ``side``) plus ``alive``, ``age_s`` (since its last record, None if none) and ``stale``."""
        out = []
        for where in sorted(set(self.records) | self.alive):
            if session is not None and where[0] != session:
                continue
            rec = dict(self.records.get(where) or {"session": where[0], "side": where[1]})
            t = self.received_at.get(where)
            age = None if t is None else now - t
            rec |= {"alive": where in self.alive, "age_s": age, "stale": age is None or age > stale_s}
            out.append(rec)
        return out


def _cell(v: Any, fmt: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and fmt:
        return format(v, fmt)
    return str(v)


def status_table(rows: list[dict[str, Any]]) -> str:
    """The table ``teleop-status`` prints."""
    head = ("SESSION", "SIDE", "MODE", "EPOCH", "RATE", "LATE99", "NET50", "NET99", "LOSS", "HOLDS", "|E|",
            "SCENARIO", "DOF", "UPTIME", "SEEN")  # fmt: skip
    table = [head]
    for r in rows:
        loss = r.get("loss")
        state = "alive" if r.get("alive") else "gone"
        age = r.get("age_s")
        seen = f"{state} {age:.1f}s ago" if age is not None else f"{state}, no status"
        table.append((
            r["session"], r["side"], r.get("mode", "-") + ("?" if r.get("stale") and "mode" in r else ""),
            (r.get("epoch") or "-")[:8], _cell(r.get("rate_hz"), ".0f"), _cell(r.get("lateness_p99_us"), ".0f"),
            _cell(r.get("latency_p50_us"), ".0f"), _cell(r.get("latency_p99_us"), ".0f"),
            "-" if loss is None else f"{100 * loss:.2f}%", _cell(r.get("holds")), _cell(r.get("error_rad"), ".4f"),
            _cell(r.get("scenario")), _cell(r.get("dof")), _cell(r.get("uptime_s"), ".0f"), seen,
        ))  # fmt: skip
    return _aligned(table, "(no station found)")


def _aligned(table: list[tuple[Any, ...]], empty: str) -> str:
    """The rows of ``table`` (its head first) in left-aligned columns; ``empty`` under a head alone."""
    widths = [max(len(str(row[i])) for row in table) for i in range(len(table[0]))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in table]
    if len(table) == 1:
        lines.append(empty)
    return "\n".join(lines)


# The fleet view: one line per pair ------------------------------------------------------------------

DEFAULT_LATENCY_THRESHOLD_US = 2000.0
"""A pair whose transport p99 (either side, last interval) is beyond this is in trouble (us)."""

TROUBLE_HOLDING, TROUBLE_MISSED, TROUBLE_LATENCY, TROUBLE_STARTING, TROUBLE_NONE = range(5)


def via_text(rec: Mapping[str, Any]) -> str:
    """The router a station goes through, from its record's ``via``: ``127.0.0.1:7448 [1a2b3c4d]`` (the
    endpoint it connects to, the router's Zenoh id), ``no router`` when it is connected to none."""
    via = rec.get("via") if isinstance(rec.get("via"), Mapping) else None
    if via is None:
        return "-"
    endpoints = [str(e).split("/", 1)[-1] for e in via.get("connect") or []]
    routers = [str(z)[:8] for z in via.get("routers") or []]
    if not routers:
        return (",".join(endpoints) + " " if endpoints else "") + "[no router]"
    return (",".join(endpoints) + " " if endpoints else "") + "[" + ",".join(routers) + "]"


def pair_rows(rows: Iterable[Mapping[str, Any]], *, latency_threshold_us: float = DEFAULT_LATENCY_THRESHOLD_US
              ) -> list[dict[str, Any]]:  # fmt: skip
    """One row per session (a pair) from :meth:`StatusBoard.rows`, the pairs in trouble first: a side
    holding, gone or stale; then missed ticks in the last interval; then a transport p99 beyond
    ``latency_threshold_us``; then a pair still waiting or ramping; then the rest (by session). Each
    row: ``session``, ``modes`` (per side), ``severity`` (the order), ``trouble`` (what is wrong, per
    side), the worst of the two sides' figures, and ``via`` (each side's router)."""
    by_session: dict[str, dict[str, Mapping[str, Any]]] = {}
    for r in rows:
        by_session.setdefault(str(r["session"]), {})[str(r["side"])] = r
    out = []
    for session, sides in by_session.items():
        trouble: list[str] = []
        severity = TROUBLE_NONE
        modes: dict[str, str] = {}
        for side in SIDES:
            got = sides.get(side)
            if got is None or not got.get("alive"):
                modes[side] = "gone"
                trouble.append(f"{side} gone")
                severity = min(severity, TROUBLE_HOLDING)
                continue
            r = got
            mode = str(r.get("mode", "-"))
            modes[side] = mode
            if r.get("stale"):
                trouble.append(f"{side} stale")
                severity = min(severity, TROUBLE_HOLDING)
            if mode == "holding":
                trouble.append(f"{side} holding")
                severity = min(severity, TROUBLE_HOLDING)
            elif mode in ("waiting", "ramping", "-"):
                severity = min(severity, TROUBLE_STARTING)
            if missed := r.get("missed_ticks"):
                trouble.append(f"{side} missed {missed}")
                severity = min(severity, TROUBLE_MISSED)
            p99 = r.get("latency_p99_us")
            if p99 is not None and p99 > latency_threshold_us:
                trouble.append(f"{side} net p99 {p99:.0f} us")
                severity = min(severity, TROUBLE_LATENCY)
        present = [sides[s] for s in SIDES if s in sides]

        def worst(key: str, how: Any = max, present: list[Mapping[str, Any]] = present) -> Any:
            values = [r.get(key) for r in present if r.get(key) is not None]
            return how(values) if values else None

        via = {side: via_text(sides[side]) for side in SIDES if side in sides}
        out.append({
            "session": session, "modes": modes, "severity": severity, "trouble": trouble,
            "rate_hz": worst("rate_hz", min), "missed_ticks": worst("missed_ticks", sum),
            "latency_p50_us": worst("latency_p50_us"), "latency_p99_us": worst("latency_p99_us"),
            "loss": worst("loss"), "holds": worst("holds", sum), "via": via,
        })  # fmt: skip
    out.sort(key=lambda p: (p["severity"], p["session"]))
    return out


def fleet_table(pairs: list[dict[str, Any]]) -> str:
    """The table ``teleop-status --fleet`` prints: one line per pair, the ones in trouble first."""
    head = ("PAIR", "MODE", "RATE", "MISSED", "NET50", "NET99", "LOSS", "HOLDS", "VIA", "TROUBLE")
    table = [head]
    for p in pairs:
        modes = p["modes"]
        mode = modes.get("local", "-") if len(set(modes.values())) == 1 else "/".join(modes.get(s, "-") for s in SIDES)
        vias = list(dict.fromkeys(p["via"].values()))
        via = vias[0] if len(vias) == 1 else " | ".join(f"{s[0].upper()} {v}" for s, v in p["via"].items())
        loss = p.get("loss")
        table.append((
            p["session"], mode, _cell(p.get("rate_hz"), ".0f"), _cell(p.get("missed_ticks")),
            _cell(p.get("latency_p50_us"), ".0f"), _cell(p.get("latency_p99_us"), ".0f"),
            "-" if loss is None else f"{100 * loss:.2f}%", _cell(p.get("holds")), via or "-",
            "; ".join(p["trouble"]) or "ok",
        ))  # fmt: skip
    return _aligned(table, "(no pair found)")


# Console -----------------------------------------------------------------------------------------


class Writer(Protocol):
    def write(self, s: str, /) -> int: ...

    def flush(self) -> None: ...


class Console:
    """Where a daemon's lines go (one thread writes: the supervisor): events and status lines to
    ``out``, warnings to ``err``; on a terminal (``tty``) the status line is redrawn in place."""

    def __init__(self, out: Writer | None = None, err: Writer | None = None, *, tty: bool | None = None) -> None:
        self.out: Writer = out if out is not None else sys.stdout
        self.err: Writer = err if err is not None else sys.stderr
        self.tty = bool(tty if tty is not None else getattr(self.out, "isatty", lambda: False)())
        self._status_shown = False

    def _clear(self) -> None:
        if self._status_shown:
            self.out.write("\r\x1b[K")
            self._status_shown = False

    def event(self, line: str) -> None:
        self._clear()
        self.out.write(line + "\n")
        self.out.flush()

    def warning(self, line: str) -> None:
        self._clear()
        self.out.flush()
        self.err.write(line + "\n")
        self.err.flush()

    def status(self, line: str) -> None:
        if self.tty:
            self.out.write("\r\x1b[K" + line)
            self._status_shown = True
        else:
            self.out.write(line + "\n")
        self.out.flush()

    def close(self) -> None:
        if self._status_shown:
            self.out.write("\n")
            self.out.flush()
            self._status_shown = False


class NullWriter:
    """Takes every line and keeps none: ``Console(NullWriter(), NullWriter())`` says nothing."""

    def write(self, _s: str) -> int:
        return 0

    def flush(self) -> None:
        return None
