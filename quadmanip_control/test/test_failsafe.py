"""The stages' failsafes (docs/integration.md, "Failsafe chain"), without ROS: what ImpedanceStage and
DObStage do with an absent (stale) input, checked bit for bit where it is a hold and physically, in
closed loop with the simulator core, where it is a position hold."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_control.controller import Controller
from quadmanip_model.supervision import (STATUS_DAMPED, STATUS_ESTIMATE_STALE, STATUS_FAILSAFE_HOLD, STATUS_HOLD,
                                         STATUS_MEASUREMENT_STALE, STATUS_REFERENCE_STALE)

Plant = pytest.importorskip('quadmanip_sim.plant').Plant


def _hover_q():
    q = np.zeros(8)
    q[2] = 1.0
    return q


def test_impedance_measurement_stale_holds_the_last_command(params):
    ctrl = Controller(params)
    imp = ctrl.impedance
    q = _hover_q()
    ctrl.reset(q)
    chi = ctrl.kin.end_effector(q) + np.array([0.05, 0, 0, 0, 0, 0])
    ref = (chi, np.zeros(6), np.zeros(6))
    dd = imp.step(q, ref).copy()
    assert imp.status & ~STATUS_DAMPED == 0 and np.abs(dd).max() > 0
    state = imp.state_vector()
    held = imp.step(None, ref)
    assert np.array_equal(held, dd)
    assert imp.status == STATUS_HOLD | STATUS_MEASUREMENT_STALE
    assert np.array_equal(imp.state_vector(), state), "a held tick must not step the filters"


def test_impedance_reference_stale_holds_the_last_good_pose_at_rest(params):
    q = _hover_q()
    a, b = Controller(params), Controller(params)
    a.reset(q)
    b.reset(q)
    chi = a.kin.end_effector(q) + np.array([0.02, -0.01, 0.03, 0.0, 0.0, 0.0])
    moving = (chi, np.full(6, 0.05), np.full(6, 0.1))
    a.impedance.step(q, moving)
    b.impedance.step(q, moving)
    dd_a = a.impedance.step(q, None).copy()                       # stale: last good pose, at rest
    dd_b = b.impedance.step(q, (chi, np.zeros(6), np.zeros(6))).copy()
    assert a.impedance.status & STATUS_REFERENCE_STALE
    assert not b.impedance.status & STATUS_REFERENCE_STALE
    assert np.array_equal(dd_a, dd_b)


def test_impedance_estimate_stale_uses_a_zero_wrench(params):
    q = _hover_q()
    a, b = Controller(params), Controller(params)
    a.reset(q)
    b.reset(q)
    ref = (a.kin.end_effector(q), np.zeros(6), np.zeros(6))
    F = np.array([0.5, -0.3, 0.2, 0.01, 0.02, -0.01])
    a.impedance.step(q, ref, F)
    b.impedance.step(q, ref, F)
    dd_a = a.impedance.step(q, ref, F, estimate_stale=True).copy()   # the (old) F is ignored
    dd_b = b.impedance.step(q, ref, np.zeros(6)).copy()
    assert a.impedance.status & STATUS_ESTIMATE_STALE and not b.impedance.status & STATUS_ESTIMATE_STALE
    assert np.array_equal(dd_a, dd_b)


def test_dob_measurement_stale_holds_the_last_command(params):
    ctrl = Controller(params)
    q = _hover_q()
    ctrl.reset(q)
    dob = ctrl.dob
    u, tau, tau_dis = (x.copy() for x in dob.step(q, np.array([0.1, 0, 0.2, 0, 0, 0])))
    state = dob.state_vector()
    u2, tau2, tau_dis2 = dob.step(None, np.array([5.0, 5.0, 5.0, 0, 0, 0]))
    assert dob.status == STATUS_HOLD | STATUS_MEASUREMENT_STALE
    assert np.array_equal(u2, u) and np.array_equal(tau2, tau) and np.array_equal(tau_dis2, tau_dis)
    assert np.array_equal(dob.state_vector(), state)


def test_dob_position_hold_is_a_pd_toward_the_latched_pose(params):
    ctrl = Controller(params)
    q = _hover_q()
    ctrl.reset(q)
    dob = ctrl.dob
    dob.step(q, np.zeros(6))
    assert not dob.holding and dob.status == 0
    dob.step(q, None)                                   # trip: latch zeta of this tick
    assert dob.holding and dob.status == STATUS_FAILSAFE_HOLD
    assert np.array_equal(dob.zeta_hold, q[[0, 1, 2, 3, 6, 7]])
    q2 = q.copy()
    q2[0] += 0.1
    q2[3] += 2 * np.pi - 0.05                            # yaw error wrapped: +0.05 rad, not -2 pi
    dob.step(q2, None)
    e = np.array([-0.1, 0, 0, 0.05, 0, 0])
    want = ctrl.cfg.hold_stiffness * e - ctrl.cfg.hold_damping * dob.zeta_dob.dq_hat
    assert np.allclose(dob.ddzeta_hold, want, atol=1e-9)
    assert np.array_equal(dob.zeta_hold, q[[0, 1, 2, 3, 6, 7]]), "the latched pose stays"
    dob.step(q2, np.zeros(6))                            # the command is back: re-armed
    assert not dob.holding and dob.status == 0
    dob.step(q2, None)                                   # a new trip latches the pose of now
    assert np.array_equal(dob.zeta_hold, q2[[0, 1, 2, 3, 6, 7]])


def test_hold_gains_are_validated(params):
    with pytest.raises(ValueError, match=r"control\.dob\.hold_damping.*> 0"):
        Controller(params, hold_damping=[15.0, 15.0, 25.0, 100.0, 100.0, -1.0])
    with pytest.raises(ValueError, match=r"control\.dob\.hold_stiffness"):
        Controller(params, hold_stiffness=[1.0, np.nan, 1.0, 1.0, 1.0, 1.0])


@pytest.mark.parametrize("seed", [1, 2])
def test_position_hold_keeps_the_vehicle_in_place_in_closed_loop(params, seed):
    """Fly 2 s of hover, then the acceleration command is gone (the impedance stage is dead): 5 s of
    DOb position hold with wind, noise and contact keep the base within 0.5 m (measured: 10 mm and
    8 mm for seeds 1 and 2)."""
    plant = Plant(params, {'noise': True}, np.random.default_rng(seed))
    ctrl = Controller(params)
    q0 = plant.truth().q
    ctrl.reset(q0)
    ref = (ctrl.kin.end_effector(q0), np.zeros(6), np.zeros(6))
    k_trip, n = 2000, 7000
    p_trip = None
    drift = 0.0
    for k in range(n):
        y = plant.measure()
        if k < k_trip:
            u = ctrl.step(y, ref)
        else:
            u, _, _ = ctrl.dob.step(y, None)
            assert ctrl.dob.status & STATUS_FAILSAFE_HOLD
        assert np.all(np.isfinite(u))
        tr = plant.truth()
        if k == k_trip:
            p_trip = tr.q[:3].copy()
        if p_trip is not None:
            drift = max(drift, float(np.linalg.norm(tr.q[:3] - p_trip)))
        plant.step(u)
    print(f"\nseed {seed}: max drift during 5 s of position hold {drift * 1e3:.1f} mm, "
          f"max |tilt| {np.abs(plant.truth().q[4:6]).max():.3f} rad")
    assert drift < 0.5
    assert ctrl.dob.hold_ticks == n - k_trip
