"""Helix + quintic reference: analytic derivatives vs finite differences; the validator."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_control.reference import (DEFAULT_REFERENCE, HelixQuinticReference, ReferenceValidator,
                                         reference_from_scenario, smoothstep5)

CHI0 = np.array([0.0, 0.0, 0.815, 0.0, 0.0, 0.0])


def test_starts_and_ends_at_rest_at_the_start_pose():
    ref = HelixQuinticReference(CHI0)
    for t in (0.0, 0.5, ref.t0):
        chi, dchi, ddchi = ref.sample(t)
        np.testing.assert_allclose(chi, CHI0, atol=1e-15)
        np.testing.assert_allclose(dchi, 0, atol=1e-15)
        np.testing.assert_allclose(ddchi, 0, atol=1e-15)
    chi, dchi, ddchi = ref.sample(ref.t_end + 1.0)
    np.testing.assert_allclose(dchi, 0, atol=1e-12)
    np.testing.assert_allclose(ddchi, 0, atol=1e-12)
    h = DEFAULT_REFERENCE['helix']
    # after `turns` full turns the helix is back above the start, higher by turns * pitch
    np.testing.assert_allclose(chi[0:2], CHI0[0:2], atol=1e-9)
    np.testing.assert_allclose(chi[2], CHI0[2] + h['turns'] * h['pitch'], atol=1e-9)


def test_derivatives_match_finite_differences():
    ref = HelixQuinticReference(CHI0 + np.array([0.1, -0.2, 0.0, 0.3, 0.0, 0.0]))
    h = 1e-5
    ts = np.r_[np.linspace(0.0, ref.t_end + 1.0, 397), ref.t0 + 1e-3, ref.t0 + ref.Tr, 6.0, 10.0 + 1e-4]
    for t in ts:
        c, dc, ddc = ref.sample(t)
        cp, dcp, _ = ref.sample(t + h)
        cm, dcm, _ = ref.sample(t - h)
        np.testing.assert_allclose((cp - cm) / (2 * h), dc, atol=2e-8, err_msg=f't={t}')
        np.testing.assert_allclose((dcp - dcm) / (2 * h), ddc, atol=2e-6, err_msg=f't={t}')


def test_acceleration_is_continuous():
    ref = HelixQuinticReference(CHI0)
    t = np.arange(0.0, ref.t_end + 1.0, 1e-3)
    dd = np.array([ref.sample(tk)[2] for tk in t])
    assert np.max(np.abs(np.diff(dd, axis=0))) < 1e-2      # no jumps (a jump would be O(1))


def test_helix_geometry_and_peaks():
    ref = HelixQuinticReference(CHI0)
    pk = ref.peak_values()
    R, T = DEFAULT_REFERENCE['helix']['radius'], DEFAULT_REFERENCE['helix']['period']
    assert pk['accel'] == pytest.approx(R * (2 * math.pi / T) ** 2)
    t = ref.t0 + ref.Tr + 0.3 * ref.Tc
    chi = ref.sample(t)[0]
    centre = CHI0[0:2] - np.array([R, 0.0])
    assert np.hypot(*(chi[0:2] - centre)) == pytest.approx(R, abs=1e-12)


def test_smoothstep():
    assert smoothstep5(0.0) == (0.0, 0.0, 0.0) and smoothstep5(1.0) == (1.0, 0.0, 0.0)
    assert smoothstep5(0.5)[0] == pytest.approx(0.5)


def test_scenario_section_and_bad_config():
    ref = reference_from_scenario(CHI0, {'reference': {'helix': {'radius': 0.1}}})
    assert ref.R == 0.1 and ref.period == DEFAULT_REFERENCE['helix']['period']
    with pytest.raises(ValueError, match='radius'):
        HelixQuinticReference(CHI0, {'helix': {'radius': -1}})
    with pytest.raises(ValueError, match='waypoints'):
        HelixQuinticReference(CHI0, {'orientation': {'waypoints': [[1, 0, 0, 0], [0.5, 0, 0, 0]]}})


def _validator():
    return ReferenceValidator([-2, -2, 0.2], [2, 2, 3], [1, 1, 1, 1, 1, 1], [5] * 6, dt=1e-3,
                              initial=CHI0)


def test_validator_accepts_good_and_rejects_bad_keeping_the_last_good():
    v = _validator()
    good = CHI0 + np.array([1e-4, 0, 0, 0, 0, 0])
    out = v.step(good, np.zeros(6), np.zeros(6))
    assert out[3] and v.accepted == 1
    bad_cases = [
        (np.r_[np.nan, 0, 0.8, 0, 0, 0], np.zeros(6), np.zeros(6), 'not finite'),
        (np.r_[0, 0, 0.1, 0, 0, 0], np.zeros(6), np.zeros(6), 'outside workspace'),
        (good, np.r_[2.0, 0, 0, 0, 0, 0], np.zeros(6), 'rate too high'),
        (good, np.zeros(6), np.r_[0, 0, 0, 0, 0, 9.0], 'acceleration too high'),
        (good + np.r_[0.5, 0, 0, 0, 0, 0], np.zeros(6), np.zeros(6), 'jump'),
        (np.zeros(5), np.zeros(6), np.zeros(6), 'shape'),
    ]
    for k, (c, dc, ddc, why) in enumerate(bad_cases):
        chi, dchi, ddchi, ok = v.step(c, dc, ddc)
        assert not ok and v.last_reason == why
        np.testing.assert_allclose(chi, good)
        assert np.all(dchi == 0) and np.all(ddchi == 0)
        assert v.rejected == k + 1
    # angle jump across +-pi is not a jump
    v2 = ReferenceValidator([-2, -2, 0.2], [2, 2, 3], [1] * 6, [5] * 6, initial=np.r_[0, 0, 1, math.pi - 1e-4, 0, 0])
    assert v2.step(np.r_[0, 0, 1, -math.pi + 1e-4, 0, 0], np.zeros(6), np.zeros(6))[3]
