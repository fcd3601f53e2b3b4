"""The passivity layer (issue 27, docs/PASSIVITY.md), tested through the compiled engines by its own
identities: the observer's books, the controller's damping, the received energy. The Python reference
stations run without the layer (they only hold the layer-off traces equal, tests/test_compiled_station.py).

"Observer only" runs below keep the layer's books with ``alpha_max`` 1e-12 N m s/rad: the controller
adds no measurable damping, so W is the energy the coupling generated with the layer, in effect, off.
"""

from __future__ import annotations

import random
import tomllib
from typing import Any

import numpy as np
import pytest
from teleop.remote_station.station import compiled_station
from teleop.shared.core.kernel_engine import _packed, disturbance_array, operator_array, run_kernel_engine, wall_array
from teleop.shared.core.scenario import Scenario, parse_scenario
from teleop.shared.core.trace import local_schema, remote_schema, rows_to_arrays
from teleop.shared.model import kernel
from teleop.shared.protocol.wire import StateMsg, make_state
from test_kernel_engine import scenario

OBSERVE = {"enabled": True, "alpha_max": 1e-12}
"""The observer with a controller too weak to matter: the layer's books of a run that is, in effect, off."""
ON = {"enabled": True}
ARM = {"m": [1.4, 1.0], "inertia": [0.22, 0.24], "length": [0.6, 0.4], "gravity": 0.0}
ARM_R = {"m": [1.8, 1.6], "inertia": [0.35, 0.33], "length": [0.8, 0.6], "gravity": 0.0}


def spring_pair(delay_s: float, passivity: dict[str, Any], *, duration: float = 12.0) -> Scenario:
    """A pure spring between two arms without gravity, disturbance or friction (PD+d, k_p 40, the arms'
    own damping b 0.5 N m s/rad), started at rest in the same pose; the operator moves the master back
    and forth (set-points every 2 s); ``delay_s`` each way, no loss."""
    q0 = [1.0, 1.0]
    points = [{"t": 0.5 + 2.0 * k, "q": [1.0 + 0.3 * (-1) ** k, 1.0 - 0.2 * (-1) ** k]} for k in range(6)]
    channel = {"delay": {"kind": "constant", "seconds": delay_s}, "loss": {"kind": "none"}}
    doc = {
        "scenario": {"name": "spring", "law": "pdd", "duration": duration, "dt": 0.001, "seed": 1},
        "local": {"arm": ARM, "theta0": [0.99, 0.12, 0.28, 0.0, 0.0], "q0": q0, "dq0": [0.0, 0.0],
                  "torque_limit": [200.0, 200.0]},
        "remote": {"arm": ARM_R, "theta0": [2.14, 0.38, 0.47, 0.0, 0.0], "q0": q0, "dq0": [0.0, 0.0],
                   "torque_limit": [200.0, 200.0], "physics": "model"},
        "gains": {"pdd": {"k_p": 40.0, "b": 0.5}},
        "operator": {"stiffness": 20.0, "damping": 1.0, "torque_limit": [50.0, 50.0], "setpoints": points},
        "channel": {"local_to_remote": channel, "remote_to_local": channel},
        "station": {"coupling": {"start": "history"}, "safety": {"coordination_error": 3.0}},
        "passivity": passivity,
    }  # fmt: skip
    return parse_scenario(doc)


def traces(sc: Scenario, *, gains_edit: Any = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], Any]:
    """Both stations' traces of a kernel-engine run (``gains_edit(gains)``: a test-only change of the
    packed gains array (2, width), which the scenario loader would refuse)."""
    if gains_edit is None:
        run = run_kernel_engine(sc)
        rows_l, rows_r, counters = run.rows_local, run.rows_remote, run.counters
    else:
        kernel.warm_engine()
        p = _packed(sc, None)
        width = max(len(s["gains"]) for s in p.sides)
        packed = {}
        for key in ("plant", "gains", "hold", "safety", "coupling"):
            w = max(len(s[key]) for s in p.sides)
            packed[key] = np.zeros((2, w))
            for i, s in enumerate(p.sides):
                packed[key][i, : len(s[key])] = s[key]
        assert packed["gains"].shape[1] == width
        gains_edit(packed["gains"])
        kernel.run_scenario(p.steps, sc.dt, *packed.values(), wall_array(sc), disturbance_array(sc),
                            operator_array(sc), p.to_local, p.to_remote, p.rows_l, p.rows_r, p.states)  # fmt: skip
        rows_l, rows_r, counters = p.rows_l, p.rows_r, {"local": {"holds": int(p.states[0, kernel.V_HOLDS])}}
    n = sc.dof
    return rows_to_arrays(local_schema(n), rows_l), rows_to_arrays(remote_schema(n), rows_r), counters


def generated(tr: dict[str, np.ndarray], s: str) -> np.ndarray:
    """The energy generated so far per tick, max(-W, 0) summed over the channels (J)."""
    return np.clip(-tr[f"W_{s}"], 0.0, None).sum(axis=1)


# -- the observer's identities ------------------------------------------------------------------


def test_the_books_add_up_and_the_layer_off_writes_zeros() -> None:
    loc, rem, _ = traces(spring_pair(0.2, {"enabled": False}, duration=3.0))
    for tr, s in ((loc, "l"), (rem, "r")):
        for name in ("W", "alpha_pc", "E_in", "E_out", "E_diss"):
            assert not tr[f"{name}_{s}"].any()
    loc, rem, _ = traces(spring_pair(0.2, ON, duration=3.0))
    for tr, s in ((loc, "l"), (rem, "r")):
        for name in ("E_in", "E_out", "E_diss"):  # monotone counters
            assert (np.diff(tr[f"{name}_{s}"], axis=0) >= 0.0).all(), name
    assert loc["E_in_l"][-1].sum() > 0.1 and rem["E_out_r"][-1].sum() > 0.1  # energy went master -> remote


def test_delay_free_spring_the_controller_costs_little() -> None:
    """Without delay the controller still fires now and then: the observer is per port (Ryu and
    Preusche's network), so energy a side's spring stored and gave back to the same side counts as
    generated (docs/PASSIVITY.md). Measured: duty 0.8 % (local), 18 % (remote), E_diss 2 % of the
    energy moved; the tracking RMS within 2 % of the layer off. Asserted with margin."""
    loc, rem, _ = traces(spring_pair(0.0, ON))
    loc_off, rem_off, _ = traces(spring_pair(0.0, {"enabled": False}))
    for tr, s in ((loc, "l"), (rem, "r")):
        moved = tr[f"E_in_{s}"][-1].sum() + tr[f"E_out_{s}"][-1].sum()
        assert moved > 0.1
        assert tr[f"E_diss_{s}"][-1].sum() <= 0.05 * moved, (s, tr[f"E_diss_{s}"][-1], moved)
    rms_on = np.sqrt(((loc["q_l"] - rem["q_r"]) ** 2).mean())
    rms_off = np.sqrt(((loc_off["q_l"] - rem_off["q_r"]) ** 2).mean())
    assert rms_on <= 1.1 * rms_off, (rms_on, rms_off)


def limited(tr: dict[str, np.ndarray], s: str, floor: float = 1e-3, alpha_max: float = 5000.0) -> np.ndarray:
    """The ticks (per channel) where the velocity floor or alpha_max limited the controller."""
    alpha, dq = tr[f"alpha_pc_{s}"], tr[f"dq_{s}"]
    return (alpha > 0.0) & ((np.abs(dq) < floor) | (alpha >= alpha_max))


def test_half_a_second_of_delay_the_spring_generates_energy_off_and_none_on() -> None:
    loc, rem, _ = traces(spring_pair(0.5, OBSERVE))
    worst = np.maximum(generated(loc, "l"), generated(rem, "r"))
    assert 0.01 < worst[1000] < worst[2000] < worst[3000] < worst[4000] and worst[-1] > 10.0  # grows
    loc, rem, _ = traces(spring_pair(0.5, ON))
    for tr, s in ((loc, "l"), (rem, "r")):
        w = tr[f"W_{s}"]
        assert w[~limited(tr, s)].min() >= -1e-9, (s, w[~limited(tr, s)].min())
        assert generated(tr, s).max() <= 1e-3 and limited(tr, s).mean() < 0.05  # measured: 3e-5 J, 2.2 %
        assert tr[f"E_diss_{s}"][-1].sum() > 0.01


def _active_law2(gains: np.ndarray) -> None:
    """Hannaford and Ryu's active environment, inside the coupling: Law 2 with k_d = -60 N m s/rad
    (the coupling's damping on e' negative, more than the law's own k_t damping)."""
    gains[:, kernel.G_KD] = -60.0


def test_an_active_coupling_diverges_off_and_stays_bounded_on() -> None:
    def sc(passivity: dict[str, Any]) -> Scenario:
        return scenario("paper-law2", "model", passivity=passivity, **{"scenario.duration": 8.0},
                        **{"channel.local_to_remote.delay": {"kind": "constant", "seconds": 0.0},
                           "channel.remote_to_local.delay": {"kind": "constant", "seconds": 0.0}})  # fmt: skip

    loc, rem, off = traces(sc({"enabled": False}), gains_edit=_active_law2)
    e_off = np.abs(loc["q_l"] - rem["q_r"]).max()
    speed_off = max(np.abs(loc["dq_l"]).max(), np.abs(rem["dq_r"]).max())
    loc, rem, on = traces(sc(ON), gains_edit=_active_law2)
    e_on = np.abs(loc["q_l"] - rem["q_r"]).max()
    speed_on = max(np.abs(loc["dq_l"]).max(), np.abs(rem["dq_r"]).max())
    assert off["local"]["holds"] >= 1 or speed_off > 10.0, (off, speed_off)  # diverged: a reflex held it
    assert on["local"]["holds"] == 0 and speed_on < 5.0 and e_on < 0.5, (on, speed_on, e_on)
    assert e_on < e_off or speed_on < speed_off


def test_at_rest_the_floor_is_used_and_nothing_is_inf_or_nan() -> None:
    """A large velocity floor (1 rad/s) binds on most ticks: where it does, alpha = -W_before / (dt
    v_floor^2), so W after = alpha dt (|dq|^2 - v_floor^2); every value finite."""
    floor, dt = 1.0, 0.001
    loc, rem, _ = traces(spring_pair(0.5, {"enabled": True, "velocity_floor": floor}))
    for tr, s in ((loc, "l"), (rem, "r")):
        for name in ("W", "alpha_pc", "E_in", "E_out", "E_diss"):
            assert np.isfinite(tr[f"{name}_{s}"]).all()
        alpha, w, dq = tr[f"alpha_pc_{s}"], tr[f"W_{s}"], tr[f"dq_{s}"]
        bound = (alpha > 0.0) & (np.abs(dq) < floor) & (alpha < 5000.0)
        assert bound.sum() > 100
        np.testing.assert_allclose(w[bound], alpha[bound] * dt * (dq[bound] ** 2 - floor**2), rtol=1e-6, atol=1e-12)
        assert (w[~bound & (alpha > 0.0)] >= -1e-9).all()  # elsewhere the controller brought W back to 0


def test_per_arm_keeps_one_channel() -> None:
    loc, rem, _ = traces(spring_pair(0.5, {"enabled": True, "per_joint": False}))
    for tr, s in ((loc, "l"), (rem, "r")):
        assert not tr[f"E_in_{s}"][:, 1:].any() and not tr[f"W_{s}"][:, 1:].any()
        assert tr[f"E_in_{s}"][-1, 0] > 0.0
        speed = np.sqrt((tr[f"dq_{s}"] ** 2).sum(axis=1))
        free = (tr[f"alpha_pc_{s}"][:, 0] < 5000.0) & (speed >= 1e-3)  # neither alpha_max nor the floor limited
        assert tr[f"W_{s}"][free, 0].min() >= -1e-9 and generated(tr, s).max() <= 1e-3


# -- the energy the packets carry ----------------------------------------------------------------


def test_loss_and_reordering_cannot_make_the_received_energy_go_backwards() -> None:
    """A compiled station fed the peer's states with loss, duplicates and reordering: the energy it
    keeps of the peer's is the largest taken so far, never less."""
    sc = spring_pair(0.0, ON, duration=2.0)
    station = compiled_station(sc, "local", epoch=5)
    n, rng = sc.dof, random.Random(3)
    at = kernel.passivity_state(n) + kernel.PV_E_PEER * n
    sent: list[StateMsg] = [
        make_state(1, 9, k + 1, k * 0.001, k * 0.001, (1.0, 1.0), (0.0, 0.0), 2, 0, (0.01 * k, 0.02 * k))
        for k in range(400)
    ]
    kept, best = [], np.zeros(n)
    pending: list[StateMsg] = []
    for k in range(400):
        if rng.random() > 0.05:  # 5 % loss
            pending.append(sent[k])
        if rng.random() < 0.2 and k > 5:
            pending.append(sent[rng.randrange(k)])  # an old one again (reordered or duplicated)
        rng.shuffle(pending)
        box, pending = pending[:3], pending[3:]
        station.step(k * 0.001, box)
        now = station._st[at : at + n].copy()
        kept.append(now)
        best = np.maximum(best, now)
        assert (now == best).all()
    kept_a = np.array(kept)
    assert (np.diff(kept_a, axis=0) >= 0.0).all() and kept_a[-1, 0] > 3.0


def test_a_station_sends_its_energy_in_with_the_layer_on_and_none_off() -> None:
    for passivity, some in (({"enabled": False}, False), (ON, True)):
        sc = spring_pair(0.0, passivity, duration=1.0)
        local = compiled_station(sc, "local", epoch=5)
        out = []
        for k in range(1000):
            out += local.step(k * 0.001, ()).outbox
        assert any(m.energy for m in out) == some
        if some:
            assert all(m.energy == () or len(m.energy) == sc.dof for m in out)


# -- the shipped PD+d scenario, ten times stiffer -------------------------------------------------


@pytest.fixture(scope="module")
def stiff_pdd() -> dict[str, Any]:
    out = {}
    for name, passivity in (("off", {"enabled": False}), ("on", ON)):
        sc = scenario("paper-pdd", "model", passivity=passivity, **{"gains.pdd.k_p": 400.0, "scenario.duration": 20.0})
        out[name] = traces(sc)
    return out


def test_pdd_k_p_400_oscillates_off_and_settles_on(stiff_pdd: dict[str, Any]) -> None:
    late = {}
    for name, (loc, rem, counters) in stiff_pdd.items():
        t = loc["t"]
        e = loc["q_l"] - rem["q_r"]
        late[name] = (np.abs(e[t > 15.0]).max(), counters["local"]["holds"] + counters["remote"]["holds"])
    assert late["off"][0] > 1.0 or late["off"][1] >= 1, late  # oscillated until a reflex held the pair
    assert late["on"][0] < 0.5 and late["on"][1] == 0, late  # settled, coupled throughout


def test_pdd_k_p_400_the_limited_ticks_are_few_and_small(stiff_pdd: dict[str, Any]) -> None:
    loc, rem, _ = stiff_pdd["on"]
    for tr, s in ((loc, "l"), (rem, "r")):
        assert generated(tr, s).max() <= 0.05, (s, generated(tr, s).max())


# -- every engine runs the same layer -------------------------------------------------------------


def test_the_layer_is_the_same_in_the_stations_and_kernel_engines() -> None:
    """teleop-sim's stations engine (the daemons' compiled stations, states through the emulated
    channel as StateMsg with their energy) and the kernel engine (the energy read from the peer's row)
    give the same trace bit for bit with the layer on."""
    from teleop.tools.sim import simulate
    from test_kernel_engine import assert_same

    sc = scenario("paper-pdd", "model", passivity=ON, **{"gains.pdd.k_p": 400.0})
    stations, _ = simulate(sc, duration=3.0, engine="stations")
    kern, _ = simulate(sc, duration=3.0, engine="kernel")
    assert stations["E_in_l"][-1].sum() > 0.0
    assert_same(stations, kern)


# -- a daemon pair ----------------------------------------------------------------------------------

PAIR_CHANNEL = {"delay": {"kind": "constant", "seconds": 0.3}, "loss": {"kind": "bernoulli", "p": 0.05}}
PAIR_TABLES = {"gains.pdd.k_p": 400.0, "scenario.duration": 8.0, "channel.local_to_remote": PAIR_CHANNEL,
               "channel.remote_to_local": PAIR_CHANNEL}  # fmt: skip


@pytest.mark.serial
@pytest.mark.multiprocess
def test_a_daemon_pair_at_300_ms_and_5_percent_loss_stays_coupled_and_passive(tmp_path: Any, free_port: Any) -> None:
    """teleop-demo (two station daemons over Zenoh, the states on the wire with their energy in) of
    paper-pdd with k_p 400 at 300 ms each way and 5 % loss, the layer on, 8 s: both stations coupled
    to the end without a hold, the energy generated (max(-W, 0), on the ticks the floor or alpha_max
    limited the controller) <= 1e-3 J on each side, and |e| at the end below the layer-off run's. The
    layer-off run is the simulator's (kernel engine, same scenario and seed: measured final |e| 1.0 rad,
    oscillating; the pair's own layer-off run would cost a second daemon pair)."""
    import json
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    text = (root / "scenarios" / "paper-pdd.toml").read_text()
    text = re.sub(r"(?m)^k_p = 40\.0", "k_p = 400.0", text)
    text = re.sub(r'(?m)^physics = "pymunk"', 'physics = "model"', text)
    text = re.sub(r"(?m)^duration = 35\.0", "duration = 8.0", text)
    text = re.sub(r'(?m)^delay = \{ kind = "paper_T_[lr]" \}', 'delay = { kind = "constant", seconds = 0.3 }', text)
    text = re.sub(r'(?m)^loss = \{ kind = "none" \}', 'loss = { kind = "bernoulli", p = 0.05 }', text)
    text += "\n[passivity]\nenabled = true\n"
    path = tmp_path / "pdd-stiff-passive.toml"
    path.write_text(text)
    sc = parse_scenario(tomllib.loads(text))
    assert sc.passivity.enabled and sc.make_law("local").k_p == 400.0 and sc.remote.physics == "model"
    out, port = tmp_path / "demo", free_port()
    proc = subprocess.run([sys.executable, "-m", "teleop.tools.demo", "--scenario", str(path), "--duration", "8",
                           "--viewer", "none", "--out", str(out), "--port", str(port), "--session", f"pc{port}"],
                          cwd=root, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    from teleop.shared.core.trace import load_trace

    local, remote = load_trace(out / "local.npz"), load_trace(out / "remote.npz")
    for tr, s in ((local, "l"), (remote, "r")):
        mode = tr[f"mode_{s}"]
        coupled = np.nonzero(mode == 2.0)[0]
        assert len(coupled) and (mode[coupled[0] :] == 2.0).all(), f"{s}: left coupling"
        assert generated(tr, s).max() <= 1e-3, (s, generated(tr, s).max())
        assert tr[f"E_in_{s}"][-1].sum() > 0.0
    for side in ("local", "remote"):
        summary = json.loads((out / f"{side}.summary.json").read_text())
        pc = summary["coupling"]["passivity"]
        assert pc["generated_max_J"] <= 1e-3 and pc["E_peer_J"] > 0.0, pc  # the peer's energy arrived by wire
    e_end = max(np.abs(local["e_l"][-200:]).max(), np.abs(remote["e_r"][-200:]).max())
    off = scenario("paper-pdd", "model", passivity={"enabled": False}, **PAIR_TABLES)
    loc_off, rem_off, _ = traces(off)
    e_off = max(np.abs(loc_off["e_l"][-200:]).max(), np.abs(rem_off["e_r"][-200:]).max())
    assert e_end < e_off, (e_end, e_off)
