"""A plain wheel, installed into a fresh venv, gives working commands from any directory.

The wheel is built from a copy of the working tree (``pip wheel . --no-deps``; the build leaves
nothing in the checkout) and installed without its dependencies into a new venv, which sees
the project venv's site-packages through one plain path line in a ``.pth`` file: installing
numpy, pymunk, rerun-sdk, zenoh, matplotlib, ... from the registry into the fresh venv took
54 s here with a warm pip cache (``time pip install teleop-0.1.0-py3-none-any.whl``), and a
plain path line does not run the project venv's editable finder, so ``teleop`` is the wheel's
(asserted below).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOT_SOURCES = (".venv", ".git", "out", "build", "dist", "*.egg-info", "__pycache__", ".mypy_cache", ".ruff_cache",
               ".pytest_cache", ".hypothesis", "*.rrd")  # fmt: skip


def run(cmd: list[str], *, cwd: Path, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, (cmd, proc.stdout[-2000:], proc.stderr[-3000:])
    return proc


@pytest.mark.slow
@pytest.mark.multiprocess
@pytest.mark.timeout(600)
def test_a_wheel_in_a_fresh_venv_runs_teleop_sim_from_another_directory(tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_SOURCES), symlinks=True)
    run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-w", str(tmp_path / "dist"), "-q"], cwd=tmp_path)
    (wheel,) = (tmp_path / "dist").glob("teleop-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"teleop"}, top  # no generic top-level `shared` or `tools`
    assert "teleop/scenarios/paper-law1.toml" in names and "teleop/local_station/station.py" in names

    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path)
    py = venv / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)], cwd=tmp_path)
    site = Path(
        run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path).stdout.strip()
    )
    (site / "zz_project_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    assert not (site / "shared").exists() and not (site / "tools").exists()
    assert sorted(p.name for p in site.iterdir() if p.is_dir() and not p.name.endswith(".dist-info")) == ["teleop"]

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = run(
        [str(py), "-c", "import teleop, teleop.tools.sim; print(teleop.__file__)"], cwd=elsewhere
    ).stdout.strip()
    assert Path(where).is_relative_to(venv), where  # the wheel's package, not the checkout's
    proc = run([str(venv / "bin" / "teleop-sim"), "--scenario", "paper-law1", "--out", "out"], cwd=elsewhere)
    out = elsewhere / "out"
    assert (out / "trace.npz").stat().st_size > 100_000 and "verdict: control worked" in proc.stdout, proc.stdout
    meta = json.loads((out / "meta.json").read_text())
    assert meta["scenario"] == "paper-law1" and Path(meta["scenario_path"]).is_relative_to(venv), meta["scenario_path"]
    version = run([str(venv / "bin" / "teleop-local"), "--version"], cwd=elsewhere).stdout
    assert version.strip() == "teleop-local 0.1.0"
