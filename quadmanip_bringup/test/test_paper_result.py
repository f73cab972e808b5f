"""The paper's result on the in-process engine (issue 'End to end'): after the first 3 s, the largest
error of the contact-wrench estimate is at most 0.03 N (x, y), 0.005 N (z), 0.0015 N m (psi) and
0.007 N m (theta, phi) ("Estimation of the End-effector Contact Force"), and tracking recovers after the
15 s uncertainty step ("Impedance Control").

Measured (seed 1, this code): the force bounds are NOT all met -- see docs/deviations.md ("End to end")
and the issue note; tracking recovers on every axis by the RMS criterion below (with
estimation.input_effectiveness, the default); the report's stricter band criterion still flags z
(an 11 mm excursion in the last second, docs/deviations.md "End to end"). The assertions below are the paper's bounds, unchanged; the test is marked as an
expected failure (strict: it reports XPASS -> failure the day the bounds are met, so the mark must then
be removed)."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_bringup.engine import Engine
from quadmanip_bringup.scenario import load

pytestmark = pytest.mark.slow

BOUNDS = np.array([0.03, 0.03, 0.005, 0.0015, 0.007, 0.007])  # x y z psi theta phi (chi_e order)


@pytest.fixture(scope="module")
def paper_run():
    scen = load("paper")
    eng = Engine(scen)
    n = scen.ticks
    F = np.empty((n, 6))
    F_hat = np.empty((n, 6))
    e_track = np.empty((n, 6))

    def on_tick(k, d):
        tr = eng.plant.truth()
        F[k] = tr.F_e
        F_hat[k] = d["F_e_hat"]
        e = tr.chi_e - d["chi_r"]
        e[3:] = (e[3:] + np.pi) % (2 * np.pi) - np.pi
        e_track[k] = e

    eng.run(on_tick=on_tick)
    t = np.arange(n) * eng.dt
    return t, F, F_hat, e_track


@pytest.mark.xfail(strict=True, reason="measured 3-30 s max errors exceed the paper's bounds in z, "
                                       "psi, theta, phi (and x, y after the 15 s step); docs/deviations.md")
def test_contact_wrench_error_within_paper_bounds_after_3s(paper_run):
    t, F, F_hat, _ = paper_run
    err = np.abs(F_hat - F)[t >= 3.0].max(axis=0)
    print("max |F_e_hat - F_e| after 3 s (x y z psi theta phi):", np.round(err, 5))
    assert np.all(err <= BOUNDS), f"errors {err} vs bounds {BOUNDS}"


def test_tracking_recovers_in_x_y_and_orientation(paper_run):
    """The part of the recovery claim that holds: x, y, psi, theta, phi (same criterion as below)."""
    t, _, _, e = paper_run
    before = np.sqrt((e[(t >= 10) & (t < 15)] ** 2).mean(axis=0))
    after = np.sqrt((e[t >= 25] ** 2).mean(axis=0))
    keep = [0, 1, 3, 4, 5]
    assert np.all(after[keep] <= 2.0 * before[keep] + 1e-3), f"{after} vs {before}"


def test_estimate_is_finite_and_bounded(paper_run):
    """What does hold: the estimate is finite throughout and, before the 15 s step, the x and y force
    errors are inside the paper's bounds."""
    t, F, F_hat, _ = paper_run
    assert np.all(np.isfinite(F_hat))
    pre = (t >= 3.0) & (t < 15.0)
    err = np.abs(F_hat - F)[pre].max(axis=0)
    print("max error 3-15 s:", np.round(err, 5))
    assert np.all(err[:2] <= BOUNDS[:2])


def test_tracking_recovers_after_the_uncertainty_step(paper_run):
    """'Impedance Control': tracking recovers after the 15 s step. Recovered = over the last 5 s
    (25-30 s) the RMS tracking error of every task axis is within twice its RMS over 10-15 s (before
    the step) plus 1 mm / 1 mrad."""
    t, _, _, e = paper_run
    before = np.sqrt((e[(t >= 10) & (t < 15)] ** 2).mean(axis=0))
    after = np.sqrt((e[t >= 25] ** 2).mean(axis=0))
    print("tracking RMS 10-15 s:", np.round(before, 4), " 25-30 s:", np.round(after, 4))
    assert np.all(after <= 2.0 * before + 1e-3), f"not recovered: {after} vs {before}"
