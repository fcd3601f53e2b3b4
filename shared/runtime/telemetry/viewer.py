"""Where a recording goes: the ``--viewer`` option, the rerun executable, rerun's usage analytics
(:func:`disable_analytics`, why: docs/TELEMETRY.md). No rerun import here (the station's process
parses ``--viewer`` too); the rerun CLI runs as a subprocess only in :func:`disable_analytics`.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, cast

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_MEMORY_LIMIT = "25%"

#: Buffer of a spawned viewer's embedded gRPC server (rerun's default is 1 GiB; the viewer's
#: own store is bounded by ``--viewer spawn=LIMIT``). tools/bench/viewer.py measures both.
SPAWN_SERVER_MEMORY_LIMIT = "200MB"

ViewerKind = Literal["spawn", "connect", "save", "none"]


def say(message: str) -> None:
    """The telemetry's default ``warn``: one line on stderr."""
    print(message, file=sys.stderr, flush=True)


_analytics_done = False


def _env_rerun() -> Path:
    return Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")


def rerun_executable() -> str | None:
    """The ``rerun`` executable of this interpreter's environment, else the one on PATH."""
    here = _env_rerun()
    return str(here) if here.exists() else shutil.which("rerun")


def rerun_command(*args: str | os.PathLike[str]) -> str:
    """The rerun CLI with ``args`` as a shell command that works as printed from this directory:
    this environment's ``rerun`` (relative when below the working directory, e.g. ``.venv/bin/rerun``:
    a venv's bin is often not on PATH), else ``rerun`` on PATH, else ``python -m rerun``."""
    here = _env_rerun()
    if here.exists():
        rel = os.path.relpath(here)
        exe = [rel if not rel.startswith("..") and os.sep in rel else str(here.absolute())]
    elif shutil.which("rerun"):
        exe = ["rerun"]
    else:
        exe = [sys.executable, "-m", "rerun"]
    return shlex.join([*exe, *(os.fspath(a) for a in args)])


def viewer_hints(path: str | os.PathLike[str]) -> list[str]:
    """How to look at the recording ``path``: in the native viewer, or, on a machine without a
    display, in a browser through the viewer's own web server (forward ports 9090 and 9876 over
    ssh to view it from another machine)."""
    return [
        f"open it with: {rerun_command(path)}",
        f"without a display: {rerun_command('--serve-web', path)}, then browse to the 'connect at' address it logs",
        "  (http://127.0.0.1:9090/?url=...; from another machine: ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST)",
    ]


def _analytics_config_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "rerun" / "analytics.json"


def disable_analytics() -> bool:
    """Turn rerun's usage reporting off (once per process, unless ``TELEOP_RERUN_ANALYTICS=keep``);
    True when it is off afterwards."""
    global _analytics_done
    if os.environ.get("TELEOP_RERUN_ANALYTICS", "").lower() == "keep":
        return False
    if _analytics_done:
        return True
    try:
        if json.loads(_analytics_config_path().read_text()).get("analytics_enabled") is False:
            _analytics_done = True
            return True
    except (OSError, ValueError, AttributeError):
        pass
    cli = rerun_executable()
    if cli is None:
        return False
    try:
        subprocess.run([cli, "analytics", "disable"], capture_output=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError):
        return False
    _analytics_done = True
    return True


_MEMORY_RE = re.compile(r"^\d+(\.\d+)?\s*(%|[kKMGT]i?B|B)?$")


@dataclass(frozen=True, slots=True)
class ViewerSpec:
    """Where a recording goes (the ``--viewer`` option): ``spawn`` the native viewer (with its
    ``memory_limit``, ``"25%"`` of RAM, ``"2GB"``...), ``connect`` to a viewer or ``rerun
    --serve-grpc`` at ``url``, ``save`` to ``path`` (an ``.rrd`` file, or a directory that receives
    ``<side>.rrd``; None: :meth:`resolve` chooses), or ``none``."""

    kind: ViewerKind
    url: str = DEFAULT_CONNECT_URL
    path: Path | None = None
    memory_limit: str = DEFAULT_MEMORY_LIMIT

    def __str__(self) -> str:
        if self.kind == "spawn":
            return "spawn" if self.memory_limit == DEFAULT_MEMORY_LIMIT else f"spawn={self.memory_limit}"
        if self.kind == "connect":
            return "connect" if self.url == DEFAULT_CONNECT_URL else f"connect={self.url}"
        if self.kind == "save":
            return "save" if self.path is None else f"save={self.path}"
        return "none"

    def save_path(self, side: str, out_dir: str | os.PathLike[str] | None = None) -> Path:
        """The ``.rrd`` file of ``side`` for a ``save`` spec: the given file, ``DIR/<side>.rrd``
        for a directory, else ``out_dir/<side>.rrd`` (current directory when None)."""
        if self.path is not None:
            return self.path if self.path.suffix == ".rrd" else self.path / f"{side}.rrd"
        return Path(out_dir if out_dir is not None else ".") / f"{side}.rrd"

    def resolve(
        self,
        *,
        side: str,
        out_dir: str | os.PathLike[str] | None = None,
        env: Mapping[str, str] | None = None,
        warn: Callable[[str], None] | None = None,
    ) -> ViewerSpec:
        """The spec to use now: ``save`` gets its file path; ``spawn`` without a display
        (Linux: neither ``DISPLAY`` nor ``WAYLAND_DISPLAY``) falls back, with a message, to
        ``save`` into ``out_dir`` when one is given, else to ``none``."""
        tell = warn if warn is not None else say
        if self.kind == "save":
            return replace(self, path=self.save_path(side, out_dir))
        if self.kind == "spawn" and not has_display(env):
            why = "teleop: --viewer spawn needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set; "
            if out_dir is not None:
                path = Path(out_dir) / f"{side}.rrd"
                tell(
                    f"{why}saving the {side} recording to {path} instead (open it with `{rerun_command(path)}`, "
                    f"or use --viewer connect=URL with a viewer elsewhere)"
                )
                return ViewerSpec("save", path=path)
            tell(f"{why}the {side} station's telemetry is off (use --viewer save=DIR or --viewer connect=URL)")
            return ViewerSpec("none")
        return self


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a native window can open: always off Linux, else DISPLAY or WAYLAND_DISPLAY set."""
    e = os.environ if env is None else env
    if not sys.platform.startswith("linux"):
        return True
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


_VIEWER_HELP = "expected spawn[=MEMORY_LIMIT], connect[=URL], save[=PATH] or none"


def parse_viewer(text: str) -> ViewerSpec:
    """A ``--viewer`` value: ``spawn[=25%|2GB]``, ``connect[=rerun+http://HOST:9876/proxy|HOST:PORT]``,
    ``save[=FILE.rrd|DIR]`` or ``none`` (also ``off``). ValueError names the option and the fault."""
    raw = text.strip()
    kind, sep, value = raw.partition("=")
    kind = kind.strip().lower()
    value = value.strip()
    if sep and not value:
        raise ValueError(f"--viewer {raw!r}: empty value after '='; {_VIEWER_HELP}")
    if kind in ("none", "off"):
        if sep:
            raise ValueError(f"--viewer {raw!r}: 'none' takes no value; {_VIEWER_HELP}")
        return ViewerSpec("none")
    if not sep and kind in ("spawn", "connect", "save"):
        return ViewerSpec(cast(ViewerKind, kind))
    if kind == "spawn":
        if not _MEMORY_RE.match(value):
            raise ValueError(
                f"--viewer {raw!r}: bad memory limit {value!r} for spawn (use e.g. spawn=25% or spawn=2GB)"
            )
        if value.endswith("%") and not 0.0 < float(value[:-1]) <= 100.0:
            raise ValueError(f"--viewer {raw!r}: memory limit {value!r} must be in (0, 100]%")
        return ViewerSpec("spawn", memory_limit=value.replace(" ", ""))
    if kind == "connect":
        return ViewerSpec("connect", url=_grpc_url(value, raw))
    if kind == "save":
        path = Path(value)
        if path.suffix not in ("", ".rrd"):
            raise ValueError(f"--viewer {raw!r}: save=PATH must be an .rrd file or a directory, got {value!r}")
        return ViewerSpec("save", path=path)
    raise ValueError(f"--viewer {raw!r}: unknown option {kind!r}; {_VIEWER_HELP}")


def _grpc_url(value: str, raw: str) -> str:
    if "://" not in value:  # HOST:PORT or HOST
        host, _, port = value.partition(":")
        if not host or (port and not port.isdigit()):
            raise ValueError(f"--viewer {raw!r}: connect=HOST:PORT needs a host and a numeric port")
        return f"rerun+http://{host}:{port or 9876}/proxy"
    scheme, _, rest = value.partition("://")
    if scheme not in ("rerun", "rerun+http", "rerun+https") or not rest or rest.startswith("/"):
        raise ValueError(f"--viewer {raw!r}: connect URL must look like rerun+http://HOST:9876/proxy, got {value!r}")
    return value
