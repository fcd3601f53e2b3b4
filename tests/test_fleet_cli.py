"""``teleop-fleet``'s bad flags: one line on stderr naming the flag, exit 2, before anything starts."""

from __future__ import annotations

from pathlib import Path

import pytest
from teleop.tools.fleet import main, sizes_from


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--pairs", "0"], "--pairs"),
        (["--pairs", "two"], "--pairs"),
        (["--pairs", "33"], "--pairs"),
        (["--routers", "3"], "--routers"),
        (["--rate", "5"], "--rate"),
        (["--sweep", "1,,2"], "--sweep"),
        (["--sweep", "1,x"], "--sweep"),
        (["--duration", "2"], "--duration"),
        (["--churn-every", "1"], "--churn-every"),
        (["--churn-every", "30", "--duration", "20"], "--churn-every"),
        (["--router-restart-at", "19", "--duration", "20"], "--router-restart-at"),
        (["--router-down", "-1"], "--router-down"),
        (["--scenario", "nope"], "not found"),
        (["--variants", "peer,bogus"], "--variants"),
        (["--repeat", "0"], "--repeat"),
        (["--isolation-check", "--pairs", "1"], "--isolation-check"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(
    argv: list[str], needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main([*argv, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("teleop-fleet: ") and needle in err, err
    assert not (tmp_path / "out").exists()  # refused before the output folder was made


def test_sweep_sizes() -> None:
    assert sizes_from("1,2,4", 7) == [1, 2, 4]
    assert sizes_from(None, 3) == [3]
