"""What every command line of the project shares: one-line errors, exit codes, output folders.

Exit codes (every ``teleop-*`` command): 0 done; 1 started and then failed (a daemon's tick thread
died, a trace could not be written, a soak threshold broke); 2 bad configuration or usage, or an
error at start-up (a port in use, an unwritable folder): nothing was started; 130 interrupted.
Errors are one line on stderr, ``PROG: what is wrong (what to do)``; ``--debug`` adds the
traceback. Every parser comes from :func:`command_parser` (plain-text help, defaults, an example).
"""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import math
import os
import shutil
import signal
import sys
import textwrap
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from teleop.shared.config import ConfigError

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

RUN_MARKER = ".teleop-run"
"""A file in every output folder a run prepared: the folder is the project's to clear."""


class HelpFormatter(argparse.HelpFormatter):
    """Plain-text help: paragraphs wrapped one by one, indented lines (examples) kept as written,
    and ``(default: X)`` after every option whose help does not already name its default."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        paragraphs = []
        for para in text.strip("\n").split("\n\n"):
            lines = para.splitlines()
            if all(line.startswith("  ") for line in lines):  # an example: as written
                paragraphs.append("\n".join(indent + line for line in lines))
            else:
                paragraphs.append(textwrap.fill(" ".join(para.split()), width, initial_indent=indent,
                                                subsequent_indent=indent))  # fmt: skip
        return "\n\n".join(paragraphs)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.required and action.option_strings:
            return f"{text} (required)".lstrip()
        if (
            not no_default_to_show(action)
            and "default" not in text.lower()
            and (action.option_strings or action.nargs in ("?", "*"))
        ):
            value = action.default
            shown = " ".join(map(str, value)) if isinstance(value, list | tuple) else str(value)
            text = f"{text} (default: {shown.replace('%', '%%')})".lstrip()
        return text


def no_default_to_show(action: argparse.Action) -> bool:
    """Whether an option has no default worth printing: a switch, a help or version action, an
    empty or unset default."""
    return (
        action.nargs == 0
        or action.help == argparse.SUPPRESS
        or action.default in (None, argparse.SUPPRESS)
        or (isinstance(action.default, list | tuple) and not action.default)
    )


def command_parser(prog: str, summary: str, example: str | Sequence[str], *, epilog: str | None = None,
                   parser_class: type[argparse.ArgumentParser] = argparse.ArgumentParser,
                   **kwargs: Any) -> argparse.ArgumentParser:  # fmt: skip
    """The parser of a command: ``summary`` above the options (each default shown), ``epilog`` and
    ``example`` (one command line or several) at the end, and ``--version``; ``kwargs`` go to
    ``parser_class``."""
    examples = [example] if isinstance(example, str) else list(example)
    tail = ("Example:" if len(examples) == 1 else "Examples:") + "\n\n" + "\n".join(f"  {e}" for e in examples)
    parser = parser_class(prog=prog, description=summary, formatter_class=HelpFormatter,
                                     epilog=f"{epilog}\n\n{tail}" if epilog else tail, **kwargs)  # fmt: skip
    parser.add_argument("--version", action=_VersionAction, help="print the version and exit")
    return parser


class _VersionAction(argparse.Action):
    """``--version``: prints ``PROG VERSION`` (``python -m`` left out) and exits 0, reading the version
    only then (importlib.metadata costs ~50 ms, which every other run of a command would pay)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:  # fmt: skip
        from teleop import __version__

        print(f"{parser.prog.removeprefix('python -m ')} {__version__}")
        parser.exit()


class UsageError(Exception):
    """A bad flag, a missing input or an operational start-up error: exit 2, one line."""


def fail_line(prog: str, message: str) -> None:
    """Print ``PROG: message`` on stderr (one line)."""
    print(f"{prog}: {' '.join(str(message).split())}", file=sys.stderr, flush=True)


def run_command(prog: str, body: Callable[[], int], *, debug: bool = False) -> int:
    """Run a command's body, turning what it raises into one line and an exit code: a config,
    usage, start-up or OS error 2, ``KeyboardInterrupt`` 130, anything else 1 (a hint to ``--debug``)."""
    from teleop.shared.runtime.station_transport import StartupError

    try:
        return body()
    except KeyboardInterrupt:
        fail_line(prog, "interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return closed_stdout()
    except Exception as exc:
        if isinstance(exc, ConfigError):
            message, code = f"bad configuration: {exc}", EXIT_USAGE
        elif isinstance(exc, UsageError | StartupError):
            message, code = str(exc), EXIT_USAGE
        elif isinstance(exc, OSError):
            where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
            message, code = f"{exc.strerror or exc}{where}", EXIT_USAGE
        else:
            message = f"failed: {type(exc).__name__}: {exc}" + ("" if debug else " (--debug shows the traceback)")
            code = EXIT_FAILED
        if debug:
            traceback.print_exc()
    fail_line(prog, message)
    return code


def closed_stdout() -> int:
    """What a command does when the reader of its stdout went away (``teleop-sim ... | head``): no
    traceback, nothing more written there (stdout goes to /dev/null, also for the interpreter's last
    flush), exit 0: the run itself is done and its files are written."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    with contextlib.suppress(OSError, ValueError):
        os.dup2(devnull, sys.stdout.fileno())
    return EXIT_OK


def stop_on_sigterm() -> None:
    """From now on SIGTERM raises ``KeyboardInterrupt`` in the main thread (call it there): an
    orchestrator (``teleop-demo``; ``teleop-soak`` has its own) then stops its daemons and writes its
    summary as on Ctrl-C, instead of dying and leaving them waiting for a start that never comes."""

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)


def wants_debug(argv: list[str] | None) -> bool:
    """Whether ``--debug`` is among the arguments (read before parsing, for parse-time errors)."""
    return "--debug" in (sys.argv[1:] if argv is None else argv)


def check_number(value: float | int, flag: str, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False) -> float | int:  # fmt: skip
    """``value`` if finite and within [low, high] (``low_open``: strictly above low), else :class:`UsageError`."""
    if not math.isfinite(value):
        raise UsageError(f"{flag} must be a finite number, got {value}")
    if low is not None and (value <= low if low_open else value < low):
        raise UsageError(f"{flag} must be {'>' if low_open else '>='} {low:g}, got {value:g}")
    if high is not None and value > high:
        raise UsageError(f"{flag} must be <= {high:g}, got {value:g}")
    return value


def float_flag(text: Any, flag: str, *, low: float | None = None, high: float | None = None,
               low_open: bool = False) -> float:  # fmt: skip
    """A flag's text as a number within the bounds of :func:`check_number`, else :class:`UsageError`."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"{flag} must be a number, got {text!r}") from None
    return float(check_number(value, flag, low=low, high=high, low_open=low_open))


def int_flag(text: Any, flag: str, *, low: int | None = None, high: int | None = None) -> int:
    """A flag's text as an integer within [low, high], else :class:`UsageError`."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise UsageError(f"{flag} must be an integer, got {text!r}") from None
    return int(check_number(value, flag, low=low, high=high))


def writable_dir(path: str | os.PathLike[str], flag: str = "--out") -> Path:
    """Create ``path`` (and parents) and check a file can be written there, else :class:`UsageError`."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(
            f"{flag} {path}: cannot write there ({exc.strerror or exc}); pick a writable directory"
        ) from exc
    return p


#: What a run writes in its output folder (top-level names): only these are ever deleted.
RUN_FILES = (
    "local.*",
    "remote.*",
    "summary.json",
    "recording*.rrd",
    "recording*.mcap",
    "recording*.mcap.tmp",  # an export killed before its rename
    "*.png",
    "*.log",
    "report.*",
    "probe.*",
    "pair-start*",
    "run.json",
    "resources.csv",
    "trace.npz",
    "meta.json",
    "compare.json",
    "*.key",
    "pairs-*",  # teleop-fleet: one folder per size
)


def prepare_run_dir(path: str | os.PathLike[str], *, force: bool = False, flag: str = "--out") -> Path:
    """An output folder for a new run, holding nothing of an earlier one: created if missing; in a
    folder an earlier run prepared (:data:`RUN_MARKER`), or any with ``force``, what a run writes
    (:data:`RUN_FILES`) is deleted, nothing else; any other non-empty folder, the root, the home
    folder and the working directory or its parents are refused."""
    p = Path(path)
    resolved = p.resolve()
    cwd = Path.cwd().resolve()
    if resolved == Path(resolved.anchor) or resolved == Path.home().resolve() or resolved in (cwd, *cwd.parents):
        raise UsageError(f"{flag} {path}: refusing to use this folder for a run's output (pick a folder of its own)")
    p = writable_dir(path, flag)
    entries = list(p.iterdir())
    if entries and not force and not (p / RUN_MARKER).exists():
        raise UsageError(
            f"{flag} {path} is not empty and no earlier run made it; pick another folder, or pass --force to clear a run's files from it"
        )
    for e in entries:
        if e.name == RUN_MARKER or not any(fnmatch.fnmatch(e.name, pattern) for pattern in RUN_FILES):
            continue
        if e.is_dir() and not e.is_symlink():
            shutil.rmtree(e)
        else:
            e.unlink()
    (p / RUN_MARKER).write_text("made by a teleop run; the next run in this folder deletes the files a run writes\n")
    return p
