"""A plain wheel, installed into a fresh venv, gives working commands from any directory.

The wheel is built from a copy of the working tree (``pip wheel . --no-deps --no-build-isolation``:
setuptools is in the locked venv, so no isolated build environment is made and nothing is fetched;
the build leaves nothing in the checkout) and installed without its dependencies into a new venv,
which sees the project venv's site-packages through one plain path line in a ``.pth`` file:
installing numpy, pymunk, rerun-sdk, zenoh, matplotlib, ... from the registry into the fresh venv
took 54 s here with a warm pip cache (``time pip install teleop-0.1.0-py3-none-any.whl``), and a
plain path line does not run the project venv's editable finder, so ``teleop`` is the wheel's
(asserted below).

One wheel and one venv a module (:func:`wheel_venv`, ~6 s). ``teleop-sim`` runs the whole
paper-law1 scenario there with the kernel as plain Python (``TELEOP_NO_NUMBA=1``, ~6 s); the same
command with numba JIT-compiling the kernel and the hybrid engine from scratch in the fresh venv
(35-85 s) is the ``long`` test, for ``make test-long``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOT_SOURCES = (".venv", ".venv-*", ".uv", ".git", "out", "build", "dist", "*.egg-info", "__pycache__", ".mypy_cache",
               ".ruff_cache", ".pytest_cache", ".hypothesis", "*.rrd", "*.so")  # fmt: skip


def run(cmd: list[str], *, cwd: Path, timeout: float = 300.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:  # fmt: skip
    base = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    proc = subprocess.run(cmd, cwd=cwd, env=base | (env or {}), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (cmd, proc.stdout[-2000:], proc.stderr[-3000:])
    return proc


@dataclass(frozen=True)
class WheelVenv:
    wheel: Path
    venv: Path
    site: Path
    elsewhere: Path  # an empty folder outside the checkout and the venv


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory: pytest.TempPathFactory) -> WheelVenv:
    tmp = tmp_path_factory.mktemp("packaging")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_SOURCES), symlinks=True)
    run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-w", str(tmp / "dist"),
         "-q"], cwd=tmp)  # fmt: skip
    (wheel,) = (tmp / "dist").glob("teleop-*.whl")
    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    py = venv / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)], cwd=tmp)
    site = Path(
        run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp).stdout.strip()
    )
    (site / "zz_project_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    return WheelVenv(wheel, venv, site, elsewhere)


@pytest.mark.multiprocess
def test_the_wheel_installs_the_teleop_package_alone(wheel_venv: WheelVenv) -> None:
    names = zipfile.ZipFile(wheel_venv.wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"teleop"}, top  # no generic top-level `shared` or `tools`
    assert "teleop/scenarios/paper-law1.toml" in names and "teleop/local_station/station.py" in names
    site = wheel_venv.site
    assert not (site / "shared").exists() and not (site / "tools").exists()
    assert sorted(p.name for p in site.iterdir() if p.is_dir() and not p.name.endswith(".dist-info")) == ["teleop"]
    where = run(
        [str(wheel_venv.venv / "bin" / "python"), "-c", "import teleop, teleop.tools.sim; print(teleop.__file__)"],
        cwd=wheel_venv.elsewhere,
    ).stdout.strip()
    assert Path(where).is_relative_to(wheel_venv.venv), where  # the wheel's package, not the checkout's
    version = run([str(wheel_venv.venv / "bin" / "teleop-local"), "--version"], cwd=wheel_venv.elsewhere).stdout
    assert version.strip() == "teleop-local 0.1.0"


def assert_sim_worked(wheel_venv: WheelVenv, out: Path, proc: subprocess.CompletedProcess[str]) -> None:
    assert (out / "trace.npz").stat().st_size > 100_000 and "verdict: control worked" in proc.stdout, proc.stdout
    assert all((out / f"{name}.png").exists() for name in ("joints", "errors", "torques", "contact")), sorted(
        out.iterdir()
    )
    meta = json.loads((out / "meta.json").read_text())
    assert meta["scenario"] == "paper-law1" and Path(meta["scenario_path"]).is_relative_to(wheel_venv.venv), meta[
        "scenario_path"
    ]


@pytest.mark.multiprocess
def test_a_wheel_in_a_fresh_venv_runs_teleop_sim_from_another_directory(wheel_venv: WheelVenv) -> None:
    """The whole paper-law1 scenario, its scenario file the wheel's, the kernel as plain Python."""
    cmd = [str(wheel_venv.venv / "bin" / "teleop-sim"), "--scenario", "paper-law1", "--out", "out-python"]
    proc = run(cmd, cwd=wheel_venv.elsewhere, env={"TELEOP_NO_NUMBA": "1"})
    assert_sim_worked(wheel_venv, wheel_venv.elsewhere / "out-python", proc)


@pytest.mark.long
@pytest.mark.slow
@pytest.mark.multiprocess
@pytest.mark.timeout(600)
def test_a_wheel_in_a_fresh_venv_compiles_the_kernel_and_runs_teleop_sim(wheel_venv: WheelVenv) -> None:
    """As a user runs it: numba JIT-compiles the kernel and the hybrid engine from scratch inside
    the fresh venv (no AOT build, an empty cache: 35 s on a quiet machine, 85 s under load)."""
    cmd = [str(wheel_venv.venv / "bin" / "teleop-sim"), "--scenario", "paper-law1", "--out", "out-jit"]
    proc = run(cmd, cwd=wheel_venv.elsewhere)
    assert "compiling the numba kernel" in proc.stderr, proc.stderr
    assert_sim_worked(wheel_venv, wheel_venv.elsewhere / "out-jit", proc)
