"""catch_up: a stage that computes only some ticks (realtime: backlog skipped) keeps its time base.

A velocity filter stepped once over a gap of n ticks differences n ticks of motion in one period,
so its estimate is n times the velocity; with catch_up the filters see the gap's ticks with q linear
in between, which for a ramp is exactly what they would have seen."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_control.controller import DOB_CATCH_UP_MAX_GAP, MAX_CATCH_UP, Controller


def _ramp(q0, v, k, dt):
    return q0 + v * (k * dt)


@pytest.fixture
def fresh(params, hover_q):
    def make():
        c = Controller(params)
        c.reset(hover_q)
        return c
    return make


V = np.array([0.1, -0.05, 0.02, 0.03, 0.01, -0.01, 0.2, -0.1])   # [m/s, rad/s]: a slow ramp in every q


@pytest.mark.parametrize("gap", [2, 3, 7])
def test_impedance_velocity_over_gaps_equals_every_tick(fresh, hover_q, gap):
    every, gapped, plain = fresh(), fresh(), fresh()
    dt = every.impedance.dt
    ref = (every.kin.end_effector(hover_q), np.zeros(6), np.zeros(6))
    advanced = 0
    for k in range(1, 421):          # 420: a multiple of every gap, so both end on the same tick
        q = _ramp(hover_q, V, k, dt)
        every.impedance.step(q, ref)
        if k % gap == 0:
            advanced += gapped.impedance.catch_up(q, gap)
            gapped.impedance.step(q, ref)
            plain.impedance.step(q, ref)
    assert advanced == (420 // gap) * (gap - 1)
    np.testing.assert_allclose(gapped.impedance.dq_hat, every.impedance.dq_hat, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gapped.impedance.ddzeta_des, every.impedance.ddzeta_des, rtol=1e-7, atol=1e-9)
    # without it: the estimate is `gap` times the ramp's slope
    np.testing.assert_allclose(plain.impedance.dq_hat, gap * every.impedance.dq_hat, rtol=1e-2)


def test_dob_velocity_and_estimate_over_gaps(fresh, hover_q):
    """The DObs observe the gap's ticks with the held command: on a ramp their velocity estimates
    are those of an observer that saw every tick, and their disturbance estimates stay bounded by
    the every-tick ones, while without catch_up the velocity estimate is 3 times the slope."""
    gap = 3
    gapped, plain = fresh(), fresh()
    dob_g, dob_p = gapped.dob, plain.dob
    dt = dob_g.dt
    dd = np.zeros(6)
    for k in range(1, 601):
        if k % gap:
            continue
        q = _ramp(hover_q, V, k, dt)
        assert dob_g.catch_up(q, gap) == gap - 1
        dob_g.step(q, dd)
        dob_p.step(q, dd)
    np.testing.assert_allclose(dob_g.dq_hat, V, rtol=1e-6)
    np.testing.assert_allclose(dob_p.dq_hat, gap * V, rtol=1e-3)
    assert np.all(np.isfinite(dob_g.tau_dis_hat)) and np.all(np.isfinite(dob_g.u))


def test_catch_up_ignores_what_it_cannot_use(fresh, hover_q):
    c = fresh()
    imp = c.impedance
    before = imp.state_vector().copy()
    assert imp.catch_up(hover_q, 1) == 0
    assert imp.catch_up(hover_q, 0) == 0
    bad = hover_q.copy()
    bad[2] = np.nan
    assert imp.catch_up(bad, 5) == 0
    assert c.dob.catch_up(bad, 5) == 0
    np.testing.assert_array_equal(imp.state_vector(), before)
    # a gap longer than MAX_CATCH_UP: only its last MAX_CATCH_UP ticks are filled (impedance)
    assert imp.catch_up(hover_q + 0.001, MAX_CATCH_UP + 50) == MAX_CATCH_UP


def test_the_dobs_do_not_catch_up_a_gap_in_which_the_plant_stopped_holding_the_command(fresh, hover_q):
    """Beyond the plant's command timeout its failsafe replaced the held command: the DObs then
    step once (the impedance stage's velocity filters, which do not depend on the command, go on)."""
    c = fresh()
    dob = c.dob
    before = dob.state_vector().copy()
    assert dob.catch_up(hover_q + 0.001, DOB_CATCH_UP_MAX_GAP + 1) == 0
    np.testing.assert_array_equal(dob.state_vector(), before)
    assert dob.catch_up(hover_q + 0.001, DOB_CATCH_UP_MAX_GAP) == DOB_CATCH_UP_MAX_GAP - 1
    assert c.impedance.catch_up(hover_q + 0.001, DOB_CATCH_UP_MAX_GAP + 1) == DOB_CATCH_UP_MAX_GAP
    dob.catch_up_max_gap = 10**6                     # the cap is a plain attribute (studies)
    assert dob.catch_up(hover_q + 0.002, 120) == 119


def test_catch_up_to_counts_the_ticks_between_the_ticks_it_is_given(fresh, hover_q):
    """The tick bookkeeping of the nodes: nothing before the first tick (or after reset), then the
    ticks missed between two given ticks."""
    c = fresh()
    for stage in (c.impedance, c.dob):
        assert stage.catch_up_to(5, hover_q) == 0          # the first tick: nothing to fill
        assert stage.catch_up_to(6, hover_q) == 0          # consecutive
        assert stage.catch_up_to(9, hover_q + 1e-4) == 2   # ticks 7 and 8 were not computed
    c.impedance.reset(hover_q)
    c.dob.reset(hover_q)
    assert c.impedance.catch_up_to(20, hover_q) == 0 and c.dob.catch_up_to(20, hover_q) == 0
