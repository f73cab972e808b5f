"""The failsafe chain on the in-process engine (same cores as the nodes, no ROS): a block that stops
producing at t0, and what the others do about it (docs/integration.md, "Failsafe chain")."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_bringup.engine import Engine
from quadmanip_bringup.scenario import load
from quadmanip_model.supervision import STATUS_ESTIMATE_STALE, STATUS_FAILSAFE_HOLD, STATUS_REFERENCE_STALE
from quadmanip_sim.failsafe import DEFAULT_COMMAND_HOLD, nominal_hover_input


def _fly(duration, outages, **kw):
    eng = Engine(load("paper", [f"duration={duration}"]))
    log = {"q": [], "chi_e": [], "u": [], "status": [], "mode": [], "chi_r": []}

    def on_tick(k, d):
        tr = eng.plant.truth()
        log["q"].append(tr.q)
        log["chi_e"].append(tr.chi_e)
        log["u"].append(np.array(d["u"]))
        log["status"].append(-1 if d["u_status"] is None else d["u_status"])
        log["mode"].append(d["failsafe"])
        log["chi_r"].append(np.array(d["chi_r"]))
    res = eng.run(on_tick=on_tick, outages=outages, **kw)
    return eng, res, {k: np.array(v) for k, v in log.items()}


def test_impedance_outage_dob_position_hold_keeps_the_vehicle_within_half_a_metre():
    t0, hold = 3.0, 5.0
    _, res, log = _fly(t0 + hold, {"impedance": (t0, None)})
    k0 = int(t0 * 1000)
    drift = np.linalg.norm(log["q"][k0:, :3] - log["q"][k0, :3], axis=1).max()
    print(f"\nimpedance out at {t0} s (on the helix): max drift over {hold} s = {drift * 1e3:.1f} mm")
    assert drift < 0.5
    assert np.all(log["status"][k0:] & STATUS_FAILSAFE_HOLD)
    assert not np.any(log["status"][:k0] & STATUS_FAILSAFE_HOLD)
    assert res.faults["position_hold_ticks"] == int(hold * 1000)


def test_estimator_outage_continues_with_a_zero_wrench_flagged_degraded():
    t0, t1 = 1.5, 3.0
    _, res, log = _fly(t1, {"estimator": (t0, None)})
    k0 = int(t0 * 1000)
    st = log["status"]
    assert np.all(st[k0 + 1:] & STATUS_ESTIMATE_STALE), "every tick after the first without an estimate"
    assert not np.any(st[:k0 + 1] & STATUS_ESTIMATE_STALE)
    e = log["chi_r"][:, :3] - log["chi_e"][:, :3]
    print(f"\nestimator out at {t0} s: max |e_p| after = {np.abs(e[k0:]).max() * 1e3:.1f} mm")
    assert np.abs(e[k0:]).max() < 0.05


def test_reference_outage_holds_the_last_good_pose():
    t0, t1 = 1.5, 3.0
    _, _, log = _fly(t1, {"reference": (t0, None)})
    k0 = int(t0 * 1000)
    assert np.all(log["status"][k0:] & STATUS_REFERENCE_STALE)
    held = log["chi_r"][k0 - 1, :3]                      # the last reference the impedance stage saw
    err = np.linalg.norm(log["chi_e"][-500:, :3] - held, axis=1).max()
    print(f"\nreference out at {t0} s: end-effector {err * 1e3:.1f} mm from the held pose after 1 s")
    assert err < 0.02


def test_dob_outage_plant_holds_the_last_command_then_the_nominal_hover_input():
    t0, t1 = 1.5, 2.0
    eng, res, log = _fly(t1, {"dob": (t0, None)})
    k0 = int(t0 * 1000)
    n_hold = int(round(DEFAULT_COMMAND_HOLD / 1e-3))
    u = log["u"]
    assert np.all(log["status"][k0:] == -1)                # no command from the DOb any more
    assert np.all(u[k0:k0 + n_hold] == u[k0 - 1]), "the last command is held for command_hold"
    assert set(log["mode"][k0:k0 + n_hold]) == {"hold"} and set(log["mode"][k0 + n_hold:]) == {"hover"}
    q_switch = log["q"][k0 + n_hold]
    want = nominal_hover_input(eng.plant.input_map, eng.plant.dynamics, q_switch)
    assert np.allclose(u[k0 + n_hold:], want, rtol=0, atol=1e-12)
    assert res.faults["failsafe_trips"] == 1
    assert res.faults["failsafe_hold_ticks"] == n_hold
    assert res.faults["failsafe_hover_ticks"] == int((t1 - t0) * 1000) - n_hold
    # the hover input balances the nominal gravity at the levelled configuration
    qh = q_switch.copy()
    qh[4:6] = 0.0
    assert np.allclose(eng.plant.input_map.B(qh) @ want, eng.plant.dynamics.gravity(qh), atol=1e-9)


def test_outage_names_are_checked():
    eng = Engine(load("paper", ["duration=0.01"]))
    with pytest.raises(ValueError, match="blocks are"):
        eng.run(outages={"plant": (0.0, None)})
