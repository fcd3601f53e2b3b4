"""Every command, given a wrong value, says one line and exits non-zero: no traceback, no silent success."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from teleop.shared.runtime.cli import RUN_MARKER, UsageError, prepare_run_dir


def run(*argv: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=timeout)


def one_line_error(proc: subprocess.CompletedProcess[str], code: int, *needles: str) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == code, (proc.returncode, proc.stdout[-500:], err[-2000:])
    assert "Traceback" not in err and "Traceback" not in proc.stdout, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.mark.multiprocess
@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["--rate", "0"], ["--rate", ">= 10"]),
        (["--rate", "-5"], ["--rate", ">= 10"]),
        (["--rate", "1e6"], ["--rate", "<= 10000"]),
        (["--trace-decimation", "0"], ["--trace-decimation", ">= 1"]),
        (["--duration", "-1"], ["--duration", "> 0"]),
        (["--duration", "0"], ["--duration", "> 0"]),
        (["--out", "/proc/x"], ["--out /proc/x", "cannot write"]),
        (["--scenario", "nope"], ["scenario 'nope' not found"]),
        (["--viewer", "bogus"], ["--viewer 'bogus'"]),
        (["--rt-priority", "0"], ["--rt-priority must be 1-99"]),
        (["--receive", "bogus"], ["--receive must be one of tick, thread"]),
        (["--cpu", "99"], ["--cpu 99", "not available here"]),
        (["--ros2", "233"], ["--ros2 must be <= 232"]),
        (["--ros2", "0", "--ros2-rate", "0"], ["--ros2-rate must be > 0"]),
        (["--ros2", "0"], ["--ros2-router tcp/127.0.0.1:7447 is the pair's own endpoint"]),  # the default --connect
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) and v and v[0].startswith("--") else None,
)
def test_daemon_flags_refused_with_one_line(argv: list[str], needles: list[str]) -> None:
    proc = run("local_station", *argv, timeout=60)
    line = one_line_error(proc, 2, *needles)
    assert line.startswith("teleop-local: ")


@pytest.fixture
def key_files(tmp_path: Path) -> dict[str, Path]:
    """A good key, one others can read, one of the wrong length, a directory."""
    import os

    from teleop.shared.runtime.keys import write_key_file

    good = write_key_file(tmp_path / "good.key")
    open_ = write_key_file(tmp_path / "open.key")
    os.chmod(open_, 0o644)
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    os.chmod(short, 0o600)
    return {"good": good, "open": open_, "short": short, "dir": tmp_path}


@pytest.mark.multiprocess
@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        ([], ["no pair key", "--key-file FILE", "--insecure"]),
        (["--key-file", "{open}"], ["open.key is open to others (mode 0644)", "chmod 600"]),
    ],
    ids=["no-key", "mode-0644"],
)
def test_a_daemon_without_a_usable_key_is_refused_with_one_line(argv: list[str], needles: list[str],
                                                                key_files: dict[str, Path]) -> None:  # fmt: skip
    args = [a.format(**{k: str(v) for k, v in key_files.items()}) for a in argv]
    line = one_line_error(run("remote_station", *args, timeout=60), 2, *needles)
    assert line.startswith("teleop-remote: ")


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--key-file", "{short}"], "64 hexadecimal digits"),
        (["--key-file", "{dir}/missing.key"], "missing.key not found (make one with: teleop-keys"),
        (["--key-file", "{dir}"], "is not a regular file"),
        (["--key-file", "{good}", "--insecure"], "--key-file and --insecure exclude each other"),
        (["--tls-dir", "{dir}"], "no pair key"),  # a tls dir without teleop-SESSION.pairkey
    ],
    ids=["short", "missing", "directory", "both", "tls-dir-without-key"],
)
def test_every_unusable_key_is_named(argv: list[str], needle: str, key_files: dict[str, Path]) -> None:
    """The same refusals in-process (the command line turns a KeyFileError into one line, exit 2)."""
    from teleop.shared.runtime.cli import UsageError
    from teleop.shared.runtime.daemon_cli import build_parser
    from teleop.shared.runtime.keys import KeyFileError, auth_from_args

    args = build_parser("remote").parse_args([a.format(**{k: str(v) for k, v in key_files.items()}) for a in argv])
    with pytest.raises(KeyFileError, match=re.escape(needle)) as info:
        auth_from_args(args, "lab", prog="teleop-remote")
    assert isinstance(info.value, UsageError)
    good = build_parser("remote").parse_args(["--key-file", str(key_files["good"])])
    assert auth_from_args(good, "lab", prog="teleop-remote").secure


@pytest.mark.multiprocess
def test_insecure_runs_and_says_so(tmp_path: Path) -> None:
    """--insecure is the only way to run without a key, and it prints a warning first."""
    proc = run("local_station", "--insecure", "--connect", "tcp/127.0.0.1:1", "--duration", "0.3",
               "--session", "insecure-test", "--out", str(tmp_path), timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.splitlines()[0].startswith("teleop-local: WARNING: --insecure: messages are not authenticated")
    import json

    assert json.loads((tmp_path / "local.summary.json").read_text())["auth"]["authenticated"] is False


@pytest.mark.multiprocess
def test_teleop_keys_writes_an_owner_only_key_and_never_overwrites_silently(tmp_path: Path) -> None:
    import os
    import stat

    from teleop.shared.runtime.keys import read_key_file

    path = tmp_path / "lab.key"
    proc = run("teleop.tools.keys", str(path))
    assert proc.returncode == 0 and "--key-file" in proc.stdout, proc.stderr
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and len(read_key_file(path)) == 32
    first = path.read_text()
    one_line_error(run("teleop.tools.keys", str(path)), 2, "teleop-keys", "exists", "--force")
    assert path.read_text() == first
    assert run("teleop.tools.keys", str(path), "--force").returncode == 0 and path.read_text() != first
    one_line_error(run("teleop.tools.keys", "/proc/x/y.key"), 2, "teleop-keys")


@pytest.mark.multiprocess
def test_daemon_debug_shows_the_traceback() -> None:
    proc = run("remote_station", "--rate", "0", "--debug", timeout=60)
    assert proc.returncode == 2 and "Traceback" in proc.stderr and "--rate must be >= 10" in proc.stderr


@pytest.mark.multiprocess
def test_a_port_in_use_is_named_with_the_fix(tmp_path: Path) -> None:
    from teleop.shared.runtime.keys import write_key_file

    key = write_key_file(tmp_path / "pair.key")
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        proc = run(
            "remote_station", "--listen", f"tcp/127.0.0.1:{port}", "--duration", "1", "--key-file", str(key), timeout=60
        )
    line = one_line_error(proc, 2, f"cannot listen on tcp/127.0.0.1:{port}", "address already in use", "--listen")
    assert line.startswith("teleop-remote: ")


@pytest.mark.multiprocess
@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["teleop.tools.sim", "--duration", "-1"], ["teleop-sim", "--duration must be > 0"]),
        (["teleop.tools.sim", "--out", "/proc/x", "--duration", "0.1"], ["teleop-sim", "--out /proc/x"]),
        (["teleop.tools.sim", "--scenario", "nope"], ["teleop-sim", "not found"]),
        (["teleop.tools.demo", "--duration", "-1"], ["teleop-demo", "--duration must be > 0"]),
        (["teleop.tools.demo", "--out", "/proc/x", "--duration", "1"], ["teleop-demo", "--out /proc/x"]),
        (["teleop.tools.demo", "--scenario", "nope", "--duration", "1"], ["teleop-demo", "not found"]),
        (["teleop.tools.demo", "--viewer", "bogus", "--duration", "1"], ["teleop-demo", "--viewer 'bogus'"]),
        (["teleop.tools.demo", "--receive", "0", "--duration", "1"], ["teleop-demo", "--receive must be one of"]),
        (
            ["teleop.tools.demo", "--cpu", "0:99", "--duration", "1"],
            ["teleop-demo", "--cpu 0:99", "not available here"],
        ),
        (
            ["teleop.tools.soak", "--duration", "1", "--rt-priority", "100"],
            ["teleop-soak", "--rt-priority must be 1-99"],
        ),
        (["teleop.tools.status", "--every", "0"], ["teleop-status", "--every must be > 0"]),
        (
            ["teleop.tools.teleop_operator", "--replay", "/nonexistent.csv"],
            ["teleop-operator", "--replay /nonexistent.csv"],
        ),
        (["teleop.tools.teleop_operator", "--keyboard", "--rate", "0"], ["teleop-operator", "--rate must be > 0"]),
        (["teleop.tools.soak", "--duration", "-1"], ["teleop-soak", "--duration must be > 0"]),
        (["teleop.tools.soak", "--duration", "1", "--out", "/proc/x"], ["teleop-soak", "--out /proc/x"]),
        (["teleop.tools.plot", "out/nothere"], ["teleop-plot", "out/nothere", "no such trace"]),
        (["teleop.tools.certs", "/proc/x"], ["teleop-certs", "/proc/x", "cannot write"]),
        (["teleop.tools.certs", "/tmp/teleop-certs-bad-pair", "a*b"], ["teleop-certs", "PAIR", "must not contain *"]),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) and v and v[0].startswith("tools") else None,
)
def test_tools_refuse_bad_arguments_with_one_line(argv: list[str], needles: list[str], tmp_path: Path) -> None:
    proc = run(*argv)
    one_line_error(proc, 2, *needles)


@pytest.mark.multiprocess
def test_plot_out_unwritable(tmp_path: Path) -> None:
    trace = tmp_path / "trace.npz"
    import numpy as np

    np.savez(trace, t=np.zeros(3))
    one_line_error(run("teleop.tools.plot", str(trace), "--out", "/proc/x"), 2, "teleop-plot", "--out /proc/x")


@pytest.mark.multiprocess
def test_demo_refuses_a_foreign_non_empty_out_directory(tmp_path: Path, free_port: Any) -> None:
    """(On a free port: on the default one, a daemon of another checkout adds its own line.)"""
    (tmp_path / "thesis.tex").write_text("mine")
    argv = ("--out", str(tmp_path), "--duration", "1", "--port", str(free_port()))
    line = one_line_error(run("teleop.tools.demo", *argv), 2, "teleop-demo", "not empty")
    assert "--force" in line
    assert (tmp_path / "thesis.tex").read_text() == "mine"


def test_prepare_run_dir_clears_only_what_a_run_made(tmp_path: Path) -> None:
    run_dir = prepare_run_dir(tmp_path / "run")
    for name in ("local.npz", "recording.rrd", "remote.001.rrd", "joints.png", "summary.json"):
        (run_dir / name).write_bytes(b"old")
    (run_dir / "local.chunks").mkdir()
    (run_dir / "local.chunks" / "000000.npz").write_bytes(b"old")
    (run_dir / "notes.txt").write_text("mine")
    again = prepare_run_dir(run_dir)
    assert sorted(p.name for p in again.iterdir()) == sorted([RUN_MARKER, "notes.txt"])  # only a run's files go
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("x")
    (foreign / "local.npz").write_text("x")
    with pytest.raises(UsageError, match="not empty"):
        prepare_run_dir(foreign)
    assert prepare_run_dir(foreign, force=True) == foreign
    assert (foreign / "keep.txt").exists() and not (foreign / "local.npz").exists()
    for unsafe in (Path.home(), Path("/"), Path.cwd()):
        with pytest.raises(UsageError, match="refusing"):
            prepare_run_dir(unsafe, force=True)


@pytest.mark.multiprocess
@pytest.mark.parametrize("command", [["teleop.tools.sim", "--scenario", "paper-pdd", "--duration", "0.2", "--no-plots"],
                                     ["teleop.tools.sweep", "--scenario", "paper-pdd", "--vary", "gains.pdd.k_p=20:40:2",
                                      "--duration", "0.2", "--jobs", "1", "--no-plots"]])  # fmt: skip
def test_a_reader_that_went_away_is_no_failure(tmp_path: Path, command: list[str]) -> None:
    """``teleop-sim ... | head``: stdout's reader is gone before the first line; the run still
    writes its files and ends 0, with no traceback."""
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)  # every write to stdout now fails (EPIPE)
    try:
        proc = subprocess.run([sys.executable, "-m", *command, "--out", str(tmp_path / "out")], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, timeout=120)  # fmt: skip
    finally:
        os.close(write_end)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert (tmp_path / "out" / ("trace.npz" if command[0].endswith("sim") else "results.csv")).exists()
