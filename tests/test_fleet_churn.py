"""``teleop-fleet --churn-every``: pair 0's remote SIGKILLed and restarted while pair 1 runs (after a
run of the same size without churn): pair 0 couples again after each restart, pair 1 never holds
and keeps its one peer, the console puts pair 0 above pair 1 while it holds. ~35 s: make test-long."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.long, pytest.mark.serial, pytest.mark.multiprocess]


@pytest.fixture(scope="module")
def churn(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("churn") / "out"
    cmd = [sys.executable, "-m", "teleop.tools.fleet", "--pairs", "2", "--duration", "12", "--churn-every", "5",
           "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    return {"out": out, "proc": proc, "report": json.loads((out / "report.json").read_text())}


def test_the_churned_pair_couples_again_and_the_other_is_untouched(churn: dict[str, Any]) -> None:
    assert churn["proc"].returncode == 0, churn["proc"].stdout + churn["proc"].stderr
    base, churned = churn["report"]["sizes"]
    assert not base["churn_events"] and len(churned["churn_events"]) >= 1
    local0 = churned["pairs"][0]["stations"]["local"]
    for c in local0["churn"]:
        assert c["coupled_again_s"] is not None and c["coupled_after_first_tick_s"] < 3.0, local0["churn"]
    for side, st in churned["pairs"][1]["stations"].items():
        assert st["holds"] == 0 and st["first_coupled_s"] is not None, (side, st["mode_changes"])
    d = churn["out"] / "pairs-2-churn" / "pair-1"
    for side in ("local", "remote"):
        link = json.loads((d / f"{side}.summary.json").read_text())["link"]
        assert link["sessions"] == 1 and link["new_sessions"] == 0 and link["rejected"] == 0, link
    compare = churn["report"]["churn_compare"]
    assert compare["router_rss_churn"] is not None and compare["console_rss_churn"] is not None


def test_the_console_puts_the_holding_pair_first(churn: dict[str, Any]) -> None:
    churned = churn["report"]["sizes"][1]
    s0, s1 = (p["session"] for p in churned["pairs"])
    text = (Path(churn["out"]) / "pairs-2-churn" / "console.log").read_text()
    tables = [t.splitlines() for t in text.split("\n\n") if t.startswith("PAIR")]
    holding = [t for t in tables if len(t) >= 3 and t[1].startswith(s0) and ("holding" in t[1] or "gone" in t[1])
               and t[2].startswith(s1) and " coupled " in t[2]]  # fmt: skip
    assert holding, "\n\n".join("\n".join(t) for t in tables[-6:])
