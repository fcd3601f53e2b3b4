"""Both sides hold together, and re-arm together (two whole daemons over the memory hub)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import pytest
from teleop.local_station.station import LocalStation
from teleop.remote_station.station import make_plant
from teleop.shared.core.compiled_station import CompiledStation
from teleop.shared.core.coupling import CouplingMode
from teleop.shared.core.trace import load_trace

pytestmark = pytest.mark.serial  # two daemons at 1 kHz in this process

TRIP_AT, REARM_AT, DURATION = 1.5, 2.6, 5.0


class TrippingRemote(CompiledStation):
    """A remote whose reflex trips once at TRIP_AT (a fault: latched until re-armed)."""

    side_name = "remote"
    tripped = False

    def __init__(self, scenario: Any, side: str, **kwargs: Any) -> None:
        super().__init__(scenario, side, plant=make_plant(scenario), **kwargs)  # the scenario's pymunk world

    def step(self, t: float, inbox: Any, **kwargs: Any) -> Any:
        if t >= TRIP_AT and not self.tripped:
            self.tripped = True
            self.fault()
        return super().step(t, inbox, **kwargs)


def test_one_side_trips_both_hold_both_rearm(tmp_path: Path, memory_stations: Any) -> None:
    stations = memory_stations(session="hold")
    local, remote = (
        stations.daemon(cls, duration=DURATION, out=str(tmp_path)) for cls in (LocalStation, TrippingRemote)
    )

    async def rearm_later() -> None:
        await asyncio.sleep(max(0.0, stations.start_at + REARM_AT - time.perf_counter()))
        remote.request_rearm()

    s_local, s_remote, _ = stations.run(local, remote, rearm_later())
    assert (
        s_remote["coupling"]["safety"]["trips"]["fault"] == 1 and s_remote["coupling"]["safety"]["explicit_rearms"] == 1
    )
    assert s_local["coupling"]["hold_reasons"]["peer_hold"] == 1, s_local["coupling"]
    lt, rt = load_trace(tmp_path / "local.npz"), load_trace(tmp_path / "remote.npz")
    t_l, m_l = lt["t_scenario"], lt["mode_l"]
    t_r, m_r = rt["t_scenario"], rt["mode_r"]
    # the remote holds from the trip to the re-arm; the local follows once the remote's word arrives
    held_r = (t_r > TRIP_AT + 0.01) & (t_r < REARM_AT)
    assert (m_r[held_r] == CouplingMode.HOLDING).all()
    t_local_hold = t_l[(t_l > TRIP_AT) & (m_l == CouplingMode.HOLDING)][0]
    assert t_local_hold - TRIP_AT < 0.8  # T_r ~ 0.5 s plus ticks: the remote's hold reaches the local
    assert (m_l[(t_l > t_local_hold) & (t_l < REARM_AT)] == CouplingMode.HOLDING).all()  # held while the remote is
    # both re-armed after the explicit re-arm, and both coupled at the end
    assert m_r[-1] == CouplingMode.COUPLED and m_l[-1] == CouplingMode.COUPLED
    assert (
        t_l[(t_l > REARM_AT) & (m_l == CouplingMode.COUPLED)][0]
        > t_r[(t_r > REARM_AT) & (m_r == CouplingMode.COUPLED)][0] - 0.2
    )
