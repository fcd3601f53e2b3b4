"""Real-time scheduling of a station daemon: opt-in, applied where allowed, always reported.

``[station.realtime]`` (or ``--rt-priority N``, ``--cpu LIST``, ``--lock-memory``): ``priority``
(1-99; 0, the default, leaves scheduling alone) runs the tick thread under ``SCHED_FIFO`` and the
receiver thread one below it; ``cpus`` pins the tick thread alone (e.g. ``[0]`` or ``"0,2-3"``);
``lock_memory`` calls ``mlockall(MCL_CURRENT | MCL_FUTURE)`` once start-up is done (RSS grows once).
Where the system refuses (no root, ``CAP_SYS_NICE`` / ``CAP_IPC_LOCK``, ``RLIMIT_RTPRIO``, another
OS) each request gives one warning line and the run goes on; what took effect is read back from
the kernel (:func:`thread_scheduling`) for the summary.

Thread note: called by the daemon's lifecycle thread (the asyncio main loop) with the native id of
the thread to change (Linux applies ``sched_setscheduler`` / ``sched_setaffinity`` per thread).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import resource
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from teleop.shared.config import ConfigError, field_spec, join, load

MCL_CURRENT, MCL_FUTURE = 1, 2
CAP_SYS_NICE, CAP_IPC_LOCK = 23, 14
PRIORITY_RANGE = (1, 99)
DEFAULT_PRIORITY = 80
"""The tick's SCHED_FIFO priority under ``--realtime`` (teleop-demo, teleop-soak): above the
kernel's threaded IRQs (50) like a servo loop, below the watchdog / migration threads (99)."""

POLICY_NAMES = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
                if hasattr(os, n)}  # fmt: skip


def available_cpus() -> frozenset[int]:
    """The CPUs this process may run on (its affinity), or all of ``os.cpu_count()``."""
    getter = getattr(os, "sched_getaffinity", None)
    if getter is not None:
        return frozenset(getter(0))
    return frozenset(range(os.cpu_count() or 1))


def format_cpus(cpus: Iterable[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2,5"``."""
    runs: list[list[int]] = []
    for c in sorted(set(cpus)):
        if runs and c == runs[-1][-1] + 1:
            runs[-1].append(c)
        else:
            runs.append([c])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def parse_cpu_list(
    text: str | Iterable[int], where: str, *, available: frozenset[int] | None = None
) -> tuple[int, ...]:
    """A CPU list (``"0"``, ``"0,2-3"``, or a list of ints) checked against the CPUs available;
    :class:`ConfigError` naming ``where`` and the reason otherwise."""
    cpus: set[int] = set()
    if isinstance(text, str):
        if not text.strip():
            raise ConfigError(where, "empty CPU list (give e.g. 0 or 0,2-3)")
        for part in text.split(","):
            part = part.strip()
            lo_s, sep, hi_s = part.partition("-")
            try:
                lo = int(lo_s)
                hi = int(hi_s) if sep else lo
            except ValueError:
                raise ConfigError(where, f"{part!r} is not a CPU number or range (give e.g. 0 or 0,2-3)") from None
            if lo < 0 or hi < lo:
                raise ConfigError(where, f"{part!r} is not a valid CPU range (give e.g. 0 or 0,2-3)")
            cpus.update(range(lo, hi + 1))
    else:
        for i, c in enumerate(text):
            if isinstance(c, bool) or not isinstance(c, int) or c < 0:
                raise ConfigError(join(where, i), f"expected a CPU number >= 0, got {c!r}")
            cpus.add(c)
        if not cpus:
            raise ConfigError(where, "empty CPU list (give e.g. [0])")
    avail = available_cpus() if available is None else available
    missing = sorted(cpus - avail)
    if missing:
        raise ConfigError(
            where, f"CPU {format_cpus(missing)} not available here (this process may use CPUs {format_cpus(avail)})"
        )
    return tuple(sorted(cpus))


def _cpus(raw: Any, path: str, current: tuple[int, ...]) -> tuple[int, ...]:
    """``cpus`` of ``[station.realtime]``: a list, one number or ``"0,2-3"``; ``[]``: any CPU."""
    if isinstance(raw, int) and not isinstance(raw, bool):
        raw = [raw]
    if not isinstance(raw, str | list | tuple):
        raise ConfigError(path, f'expected a list of CPU numbers or a string like "0,2-3", got {raw!r}')
    return () if isinstance(raw, list | tuple) and not raw else parse_cpu_list(raw, path)


@dataclass(frozen=True, slots=True)
class RealtimeSettings:
    """What the daemon asks of the scheduler (``[station.realtime]``, see the module doc)."""

    priority: int = field_spec(
        0, ge=0, le=PRIORITY_RANGE[1], help="SCHED_FIFO priority of the tick thread (1-99); 0: normal scheduling"
    )
    cpus: tuple[int, ...] = field_spec((), parse=_cpus, help='the tick thread\'s CPUs, e.g. [0] or "0,2-3"; []: any')
    lock_memory: bool = field_spec(False, help="mlockall(MCL_CURRENT | MCL_FUTURE) after start-up")

    @property
    def requested(self) -> bool:
        return bool(self.priority or self.cpus or self.lock_memory)

    @classmethod
    def from_config(
        cls, table: Mapping[str, Any], where: str, base: RealtimeSettings | None = None
    ) -> RealtimeSettings:
        """Parse a ``[station.realtime]`` table over ``base`` (defaults when None)."""
        return load(cls, table, where, base=base)


# Applying and reading back (the daemon's lifecycle thread) --------------------------------


def _proc_status(field: str) -> str | None:
    """The first value of ``field`` (e.g. ``CapEff``) in /proc/self/status, None if unknown."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith(field + ":"):
                return line.split()[1]
    except OSError:
        pass
    return None


def _capable(cap: int) -> bool:
    """Whether this process holds capability ``cap`` (its effective set in /proc/self/status)."""
    try:
        return bool(int(_proc_status("CapEff") or "", 16) >> cap & 1)
    except ValueError:
        return hasattr(os, "geteuid") and os.geteuid() == 0


def _rtprio_hint(priority: int) -> str:
    if _capable(CAP_SYS_NICE):
        return "the kernel refused it (an RT cgroup without a real-time budget? see cpu.rt_runtime_us)"
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return (f"needs root or CAP_SYS_NICE, or RLIMIT_RTPRIO >= {priority} (now {soft}: "
            f"ulimit -r {priority}, or rtprio in /etc/security/limits.conf)")  # fmt: skip


def set_fifo(tid: int, priority: int, name: str) -> str | None:
    """Run thread ``tid`` under SCHED_FIFO at ``priority``; a warning line when refused, else None."""
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None or not hasattr(os, "SCHED_FIFO"):
        return f"cannot run the {name} thread at SCHED_FIFO {priority}: not supported on this platform; it runs at normal priority"
    try:
        setter(tid, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return (f"cannot run the {name} thread at SCHED_FIFO {priority}: {exc.strerror or exc} "
                f"({_rtprio_hint(priority)}); it runs at normal priority")  # fmt: skip
    return None


def set_affinity(tid: int, cpus: tuple[int, ...], name: str) -> str | None:
    """Pin thread ``tid`` to ``cpus``; a warning line when refused, else None."""
    setter = getattr(os, "sched_setaffinity", None)
    if setter is None:
        return f"cannot pin the {name} thread to CPU {format_cpus(cpus)}: not supported on this platform"
    try:
        setter(tid, set(cpus))
    except OSError as exc:
        return f"cannot pin the {name} thread to CPU {format_cpus(cpus)}: {exc.strerror or exc}; it runs on any CPU"
    return None


def _mlockall(flags: int) -> int:
    """``mlockall(flags)``: 0, or the errno of the failure."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(ctypes.c_int(flags)) != 0:
        return ctypes.get_errno() or 1
    return 0


def lock_memory() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``; a warning line when not allowed, else None.

    Without ``CAP_IPC_LOCK`` under a finite ``RLIMIT_MEMLOCK`` it is not tried: locking future
    pages under a bound would make later allocations fail.
    """
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if not _capable(CAP_IPC_LOCK) and soft != resource.RLIM_INFINITY:
        return (f"cannot lock memory: needs root or CAP_IPC_LOCK, or an unlimited RLIMIT_MEMLOCK "
                f"(now {soft // 1024} KiB: ulimit -l unlimited); memory stays pageable")  # fmt: skip
    try:
        err = _mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        return f"cannot lock memory: mlockall unavailable ({exc}); memory stays pageable"
    if err:
        return f"cannot lock memory: mlockall failed: {os.strerror(err)}; memory stays pageable"
    return None


def locked_kib() -> int | None:
    """Locked memory of this process (``VmLck``, KiB), None if unknown (libraries lock a page or two
    of their own: not zero proves nothing)."""
    value = _proc_status("VmLck")
    return int(value) if value is not None and value.isdigit() else None


def thread_scheduling(tid: int) -> dict[str, Any]:
    """What the kernel says of thread ``tid`` now: ``{policy, priority, cpus}`` (None where unknown)."""
    out: dict[str, Any] = {"policy": None, "priority": None, "cpus": None}
    try:
        policy = os.sched_getscheduler(tid)
        out["policy"] = POLICY_NAMES.get(policy, str(policy))
        out["priority"] = os.sched_getparam(tid).sched_priority
    except (AttributeError, OSError):
        pass
    try:
        out["cpus"] = format_cpus(os.sched_getaffinity(tid))
    except (AttributeError, OSError):
        pass
    return out


def apply(settings: RealtimeSettings, *, tick_tid: int | None, receiver_tids: Iterable[int]) -> dict[str, Any]:
    """Apply ``settings`` to the tick and receiver thread(s), then lock memory; the summary's report:
    ``requested``, ``tick`` and ``receiver`` (read back), ``memory_locked``, ``locked_kib``, ``warnings``."""
    warnings: list[str] = []
    receivers = list(receiver_tids)
    if settings.priority and tick_tid is not None:
        if (w := set_fifo(tick_tid, settings.priority, "tick")) is not None:
            warnings.append(w)
        else:
            for tid in receivers:
                if (w := set_fifo(tid, max(PRIORITY_RANGE[0], settings.priority - 1), "receiver")) is not None:
                    warnings.append(w)
                    break
    if settings.cpus and tick_tid is not None and (w := set_affinity(tick_tid, settings.cpus, "tick")) is not None:
        warnings.append(w)
    lock_warning = lock_memory() if settings.lock_memory else None
    if lock_warning is not None:
        warnings.append(lock_warning)
    return {
        "requested": {"priority": settings.priority, "cpus": format_cpus(settings.cpus) or None,
                      "lock_memory": settings.lock_memory},
        "tick": thread_scheduling(tick_tid) if tick_tid is not None else None,
        "receiver": thread_scheduling(receivers[0]) if receivers else None,
        "memory_locked": settings.lock_memory and lock_warning is None,
        "locked_kib": locked_kib(),
        "warnings": warnings,
    }  # fmt: skip


def describe(report: Mapping[str, Any]) -> str:
    """One line of what took effect: ``tick SCHED_FIFO 80 on CPU 0, receiver SCHED_FIFO 79, memory locked``."""
    tick = report.get("tick") or {}
    rx = report.get("receiver") or {}

    def policy(t: Mapping[str, Any]) -> str:
        p = t.get("policy") or "?"
        return f"{p} {t.get('priority')}" if p in ("SCHED_FIFO", "SCHED_RR") else p

    parts = [f"tick {policy(tick)} on CPU {tick.get('cpus')}"]
    if rx:
        parts.append(f"receiver {policy(rx)}")
    parts.append("memory locked" if report.get("memory_locked") else "memory not locked")
    return ", ".join(parts)
