"""In-process closed loop with the simulator core (quadmanip_sim.plant.Plant, no ROS): the chosen
gains of the parameter file, the paper's wind, sensor noise (mean 1e-3, std 5e-3) and contact.

Numbers measured when the thresholds were set (seed 1; docs/deviations.md, "Control"):
hover max |e_p| 7 mm, |e_angle| 26 mrad; z step 0.2 m: 2 % overshoot, 2.4 s to 5 %; psi step 0.2 rad:
no overshoot, 6.7 s to 5 %; helix rms e_p 3.3 / 3.3 / 1.7 mm, e_Phi 7 / 12 / 8 mrad, max 10 mm,
36 mrad; with the 10 % uncertainty step at 15 s: z sags 0.16 m and recovers.
"""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_control.controller import Controller
from quadmanip_control.reference import HelixQuinticReference

Plant = pytest.importorskip('quadmanip_sim.plant').Plant


def run(params, T, ref_fn=None, step=None, seed=1, events=None):
    scenario = {'noise': True}
    if events:
        scenario['events'] = events
    plant = Plant(params, scenario, np.random.default_rng(seed))
    ctrl = Controller(params)
    q0 = plant.truth().q
    ctrl.reset(q0)
    chi0 = ctrl.kin.end_effector(q0)
    ref = ref_fn(chi0) if ref_fn else None
    n = int(round(T / plant.dt))
    err = np.empty((n, 6))
    chi = np.empty((n, 6))
    zero = np.zeros(6)
    for k in range(n):
        t = k * plant.dt
        if ref is not None:
            r = ref.sample(t)
        else:
            c = chi0.copy()
            if step is not None and t >= 1.0:
                c[step[0]] += step[1]
            r = (c, zero, zero)
        u = ctrl.step(plant.measure(), r)
        assert np.all(np.isfinite(u))
        tr = plant.truth()
        e = r[0] - tr.chi_e
        e[3:] = (e[3:] + np.pi) % (2 * np.pi) - np.pi
        err[k] = e
        chi[k] = tr.chi_e
        plant.step(u)
    return err, chi, plant, ctrl


def test_hover_holds_with_wind_and_noise(params):
    err, _, plant, ctrl = run(params, 8.0)
    e = err[2000:]
    assert np.abs(e[:, 0:3]).max() < 0.015
    assert np.abs(e[:, 3:6]).max() < 0.05
    assert ctrl.faults == 0
    assert plant.clip_counts[:4].max() < 0.01 * len(err)


@pytest.mark.parametrize('axis,amp,settle_max', [(2, 0.2, 4.0), (3, 0.2, 9.0)])
def test_step_in_z_and_psi(params, axis, amp, settle_max):
    """0.2 m step of the end-effector height, 0.2 rad step of its yaw, at t = 1 s."""
    err, chi, _, _ = run(params, 1.0 + settle_max + 1.0, step=(axis, amp))
    y = chi[1000:, axis] - chi[999, axis]
    overshoot = y.max() / amp - 1.0
    assert overshoot <= 0.20
    outside = np.where(np.abs(y - amp) > 0.05 * amp)[0]
    t_settle = (outside[-1] + 1) * 1e-3 if len(outside) else 0.0
    assert t_settle <= settle_max, t_settle


@pytest.mark.slow
def test_helix_tracked_with_wind_and_noise(params):
    err, _, plant, ctrl = run(params, 25.0, ref_fn=HelixQuinticReference)
    e = err[2000:]
    rms = np.sqrt((e ** 2).mean(axis=0))
    assert np.all(rms[0:3] < 0.006), rms
    assert np.all(rms[3:6] < 0.02), rms
    assert np.abs(e[:, 0:3]).max() < 0.02
    assert np.abs(e[:, 3:6]).max() < 0.06
    assert ctrl.faults == 0 and ctrl.impedance.singular_count == 0
    assert plant.clip_counts[:4].max() < 0.01 * len(err)


@pytest.mark.slow
def test_helix_survives_the_uncertainty_step(params):
    """"10 % on M(q) and N" at 15 s (the simulator's reading: all inertias x1.1, actuators x0.9, i.e.
    22 % more thrust needed): the height sags (the z DOb is slow, docs/deviations.md) and recovers."""
    ev = [{'time': 15.0, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9}]
    err, _, _, ctrl = run(params, 25.0, ref_fn=HelixQuinticReference, events=ev)
    assert np.abs(err[15000:, 2]).max() < 0.25
    late = err[20000:]
    assert np.all(np.sqrt((late[:, 0:3] ** 2).mean(axis=0)) < 0.01)
    assert np.all(np.abs(late[:, 3:6]).max(axis=0) < 0.06)
    assert ctrl.faults == 0
