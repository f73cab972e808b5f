"""Plant: free fall, hover, eq:dyn_gen consistency of the ground truth, the uncertainty step at 15 s,
contact (eq:Tl, unilateral surface) and wind (eq:Fwxy) as applied in the plant."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_model.dynamics import Dynamics
from quadmanip_sim.events import ScenarioError
from quadmanip_sim.plant import Plant

PAPER_STEP = {'time': 15.0, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9}


def _hover_u(plant: Plant, params) -> np.ndarray:
    """The model package's hover helper if it has one, else the plant's own (B u = G at rest)."""
    try:
        from quadmanip_model.input_map import hover_input  # type: ignore[attr-defined]
    except ImportError:
        return plant.hover_input()
    return np.asarray(hover_input(params), dtype=float)


def _residual(plant: Plant) -> np.ndarray:
    """s_M (M ddq + C dq + G) + tau_w + tau_l - B u_applied - tau_gyro for the reported truth."""
    tr = plant.truth()
    lhs = tr.inertia_scale * plant.dynamics.inverse(tr.q, tr.dq, tr.ddq) + tr.tau_w + tr.tau_l
    return lhs - plant.input_map.B(tr.q) @ tr.u_applied - tr.tau_gyro


def test_free_fall(make_plant, quiet_params) -> None:
    """u = 0, no wind, no contact: the base accelerates at exactly -g, the arm stays at rest."""
    g = quiet_params.robot.gravity
    plant = make_plant()
    q0 = plant.truth().q
    expected = np.zeros(8)
    expected[2] = -g
    np.testing.assert_allclose(plant.truth().ddq, expected, rtol=0, atol=1e-12)
    for _ in range(1000):
        plant.step(np.zeros(6))
    tr = plant.truth()
    assert tr.t == pytest.approx(1.0, abs=1e-12) and tr.tick == 1000
    np.testing.assert_allclose(tr.ddq, expected, rtol=0, atol=1e-12)
    dq_exp = np.zeros(8)
    dq_exp[2] = -g * 1.0
    np.testing.assert_allclose(tr.dq, dq_exp, rtol=0, atol=1e-11)
    q_exp = q0.copy()
    q_exp[2] -= 0.5 * g
    np.testing.assert_allclose(tr.q, q_exp, rtol=0, atol=1e-11)


def test_hover_holds_within_1mm(make_plant, quiet_params) -> None:
    plant = make_plant({'start_position': [0.3, -0.2, 1.5], 'start_yaw': 0.4})
    u = _hover_u(plant, quiet_params)
    q0 = plant.truth().q
    np.testing.assert_allclose(q0[:4], [0.3, -0.2, 1.5, 0.4])
    np.testing.assert_allclose(plant.hover_input(), u, rtol=0, atol=1e-9)
    worst = 0.0
    for k in range(5000):
        plant.step(u)
        if k % 50 == 0:
            tr = plant.truth()
            worst = max(worst, float(np.max(np.abs(tr.q[:3] - q0[:3]))))
    worst = max(worst, float(np.max(np.abs(plant.truth().q[:3] - q0[:3]))))
    assert worst < 1e-3
    assert np.all(plant.clip_counts == 0)


@pytest.mark.parametrize('kind', ['linear', 'none'])
def test_truth_satisfies_eq_dyn_gen(params, kind) -> None:
    """The ground-truth tuple closes eq:dyn_gen (wind on, contact as given), also after the step."""
    sc = {'noise': False, 'dq0': [0.2, -0.1, 0.1, 0.3, 0.2, -0.2, 1.0, -0.5],
          'events': [{'time': 0.01, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9}]}
    plant = Plant(params.with_overrides({'environment.kind': kind}), sc)
    u = plant.hover_input() + np.array([0.1, 0.0, -0.1, 0.05, 0.01, -0.01])
    for _ in range(20):
        plant.step(u)
        assert np.max(np.abs(_residual(plant))) < 1e-10
    tr = plant.truth()
    assert tr.inertia_scale == 1.1
    assert np.linalg.norm(tr.F_w) > 0
    if kind == 'linear':
        S, D = params.environment.stiffness, params.environment.damping
        np.testing.assert_allclose(tr.F_e, S * tr.chi_e + D * tr.dchi_e, rtol=0, atol=1e-15)   # eq:Tl
        np.testing.assert_allclose(tr.tau_l, plant.kinematics.task_jacobian(tr.q).T @ tr.F_e, atol=1e-15)
    else:
        assert np.all(tr.F_e == 0) and np.all(tr.tau_l == 0)
    np.testing.assert_allclose(tr.chi_e, plant.kinematics.end_effector(tr.q), atol=1e-15)
    np.testing.assert_allclose(tr.dchi_e, plant.kinematics.ee_rate(tr.q, tr.dq), atol=1e-14)


@pytest.mark.parametrize('compiled', [True, False])
def test_truth_view_equals_the_copy_and_follows_the_plant(params, compiled, monkeypatch) -> None:
    """``truth(copy=False)`` has every field of ``truth()``, equal, in the plant's own buffers (so it
    changes with the next step), while the copy does not."""
    if not compiled:
        monkeypatch.setenv('QUADMANIP_COMPILED', '0')
    plant = Plant(params, {'noise': False, 'dq0': [0.2, -0.1, 0.1, 0.3, 0.2, -0.2, 1.0, -0.5]})
    assert plant.compiled is compiled
    u = plant.hover_input() + np.array([0.1, 0.0, -0.1, 0.05, 0.01, -0.01])
    for _ in range(3):
        plant.step(u)
    copy, view = plant.truth(), plant.truth(copy=False)
    assert type(view) is type(copy)
    assert set(vars(view)) == set(vars(copy))
    arrays = [f for f, v in vars(copy).items() if isinstance(v, np.ndarray)]
    assert len(arrays) == 15
    for f, v in vars(copy).items():
        if f in arrays:
            np.testing.assert_array_equal(getattr(view, f), v, err_msg=f)
            assert not np.shares_memory(getattr(plant.truth(), f), getattr(view, f)), f
        else:
            assert getattr(view, f) == v, f
    q_then, ddq_then = copy.q.copy(), copy.ddq.copy()
    plant.step(u)
    after = plant.truth()
    assert np.array_equal(copy.q, q_then) and np.array_equal(copy.ddq, ddq_then)     # the copy stays
    np.testing.assert_array_equal(view.q, after.q)          # the view is the plant's state now
    np.testing.assert_array_equal(view.ddq, after.ddq)
    assert not np.array_equal(view.q, q_then)


def test_wind_force_is_eq_Fwxy(params) -> None:
    plant = Plant(params.with_overrides({'environment.kind': 'none'}), {
        'noise': False, 'q0': [0, 0, 1.3, 0.2, 0.1, -0.05, 0, 0],
        'events': [{'time': 0.002, 'kind': 'wind', 'enabled': False}]})
    tr = plant.truth()
    f = params.wind.coefficients            # [f_wx1, f_wx2, f_wy1, f_wy2]
    z, th, ph = 1.3, 0.1, -0.05
    Fx = f[0] * z ** 2 * np.sin(th) + f[1] * z ** 2 * np.cos(th)
    Fy = f[2] * z ** 2 * np.sin(ph) + f[3] * z ** 2 * np.cos(ph)
    np.testing.assert_allclose(tr.F_w, [Fx, Fy, 0.0], rtol=1e-12)
    np.testing.assert_allclose(tr.tau_w[:3], -tr.F_w, rtol=1e-12)
    assert tr.wind_enabled
    plant.step(np.zeros(6))
    assert plant.truth().wind_enabled
    plant.step(np.zeros(6))
    tr = plant.truth()
    assert not tr.wind_enabled and np.all(tr.F_w == 0)


def _run_to(plant: Plant, u: np.ndarray, tick: int) -> None:
    while plant.tick < tick:
        plant.step(u)


def test_uncertainty_step_at_15s(make_plant) -> None:
    """M and N change by exactly 10 % at t = 15 s (tick 15000) and not before."""
    plant = make_plant({'events': [PAPER_STEP]})
    ref = make_plant()                                     # the same flight without the event
    u = plant.hover_input()
    dyn_scaled = Dynamics(plant.params.robot, inertia_scale=1.1)   # the model package's scaled copy
    _run_to(plant, u, 14999)
    _run_to(ref, u, 14999)
    assert plant.t == pytest.approx(14.999)
    q = plant.truth().q
    M0, B0 = plant.dynamics.mass_matrix(q), plant.input_map.B(q)
    np.testing.assert_array_equal(plant.mass_matrix(), M0)
    np.testing.assert_array_equal(plant.input_matrix(), B0)
    assert plant.truth().inertia_scale == 1.0 and np.all(plant.truth().actuator_scale == 1.0)
    np.testing.assert_array_equal(plant.truth().q, ref.truth().q)   # nothing happened before

    plant.step(u)
    ref.step(u)
    assert plant.tick == 15000 and plant.t == 15.0
    tr = plant.truth()
    np.testing.assert_array_equal(tr.q, ref.truth().q)             # the interval before was nominal
    q = tr.q
    np.testing.assert_allclose(plant.mass_matrix(), 1.1 * plant.dynamics.mass_matrix(q), rtol=1e-15)
    np.testing.assert_allclose(plant.mass_matrix(), dyn_scaled.mass_matrix(q), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(plant.input_matrix(), 0.9 * plant.input_map.B(q), rtol=1e-15)
    assert tr.inertia_scale == 1.1
    np.testing.assert_array_equal(tr.actuator_scale, np.full(6, 0.9))
    np.testing.assert_allclose(tr.u_applied, 0.9 * u, rtol=1e-15)
    # the acceleration is that of the scaled robot (Pinocchio model built with 1.1 x every inertia)
    ddq_scaled = dyn_scaled.forward(q, tr.dq, 0.9 * plant.input_map.B(q) @ u + tr.tau_gyro)
    np.testing.assert_allclose(tr.ddq, ddq_scaled, rtol=1e-9, atol=1e-12)
    assert tr.ddq[2] < -1.0                                          # 10 % heavier, 10 % weaker: sinks
    plant.step(u)
    ref.step(u)
    assert not np.array_equal(plant.truth().q, ref.truth().q)


def _surface_plant(params, z_surface: float, events=()) -> Plant:
    p = params.with_overrides({
        'wind.enabled': False, 'environment.kind': 'surface',
        'environment.surface.point': [0.0, 0.0, z_surface], 'environment.surface.normal': [0.0, 0.0, 1.0],
        'environment.surface.stiffness': 200.0, 'environment.surface.damping': 2.0})
    return Plant(p, {'noise': False, 'events': list(events)})


def test_surface_contact(params) -> None:
    # the end-effector hangs L0 + L1 + L2 = 0.185 m below the base at z = 1: z_e = 0.815
    above = _surface_plant(params, 0.80)             # surface 15 mm below the end-effector
    tr = above.truth()
    assert tr.chi_e[2] == pytest.approx(0.815, abs=1e-12)
    assert np.all(tr.F_e == 0) and np.all(tr.tau_l == 0)
    free_ddz = tr.ddq[2]

    pen = _surface_plant(params, 0.82, events=[
        {'time': 0.005, 'kind': 'environment', 'surface': {'stiffness': 400.0}},
        {'time': 0.010, 'kind': 'environment', 'model': 'none'}])
    tr = pen.truth()                                  # 5 mm into the surface
    assert np.linalg.norm(tr.F_e) > 0
    assert tr.F_e[2] == pytest.approx(-200.0 * 0.005, rel=1e-9)      # pushes on the surface (down)
    assert tr.ddq[2] > free_ddz                                      # the robot is pushed up
    np.testing.assert_allclose(tr.tau_l, pen.kinematics.task_jacobian(tr.q).T @ tr.F_e, atol=1e-14)
    u = pen.hover_input()
    _run_to(pen, u, 4)
    tr4 = pen.truth()
    assert tr4.F_e[2] == pytest.approx(pen.contact.wrench(tr4.chi_e, tr4.dchi_e)[2])
    pen.step(u)                                       # tick 5: stiffness doubled
    tr5 = pen.truth()
    depth = 0.82 - tr5.chi_e[2]
    assert depth > 0
    assert tr5.F_e[2] == pytest.approx(-(400.0 * depth - 2.0 * tr5.dchi_e[2]), rel=1e-9)
    assert tr4.F_e[2] == pytest.approx(-(200.0 * (0.82 - tr4.chi_e[2]) - 2.0 * tr4.dchi_e[2]), rel=1e-9)
    _run_to(pen, u, 9)
    assert pen.truth().contact_model == 'surface'
    pen.step(u)
    assert pen.truth().contact_model == 'none' and np.all(pen.truth().F_e == 0)


def test_environment_event_changes_linear_contact(params) -> None:
    S2 = [1.0, 2.0, 3.0, 0.4, 0.5, 0.6]
    D2 = [0.1] * 6
    plant = Plant(params.with_overrides({'wind.enabled': False}), {
        'noise': False, 'events': [{'time': 0.003, 'kind': 'environment', 'stiffness': S2, 'damping': D2}]})
    u = plant.hover_input()
    S, D = params.environment.stiffness, params.environment.damping
    for k in range(6):
        tr = plant.truth()
        Sk, Dk = (S, D) if k < 3 else (np.array(S2), np.array(D2))
        np.testing.assert_allclose(tr.F_e, Sk * tr.chi_e + Dk * tr.dchi_e, rtol=0, atol=1e-14)
        plant.step(u)


def test_reset_restores_everything(params) -> None:
    sc = {'events': [{'time': 0.002, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9},
                     {'time': 0.002, 'kind': 'environment', 'model': 'none'}]}
    plant = Plant(params, sc, np.random.default_rng(0))
    q_first = plant.truth().q
    for _ in range(5):
        plant.step(np.full(6, 7.0))
    assert plant.inertia_scale == 1.1 and plant.contact_model == 'none'
    plant.reset()
    tr = plant.truth()
    assert tr.tick == 0 and tr.t == 0.0 and tr.inertia_scale == 1.0 and tr.contact_model == 'linear'
    assert np.all(tr.clip_high == 0) and np.all(tr.u_applied == 0)
    np.testing.assert_array_equal(tr.q, q_first)
    plant.reset(q0=np.arange(8) * 0.1, dq0=np.ones(8))
    np.testing.assert_array_equal(plant.truth().q, np.arange(8) * 0.1)
    np.testing.assert_array_equal(plant.truth().dq, np.ones(8))


@pytest.mark.parametrize('scenario, key', [
    ({'events': [{'time': -1.0, 'kind': 'uncertainty'}]}, 'scenario.events[0].time'),
    ({'events': [{'time': 1.0, 'kind': 'quake'}]}, 'scenario.events[0].kind'),
    ({'events': [{'time': 1.0, 'kind': 'uncertainty', 'mass': 2}]}, 'scenario.events[0].mass'),
    ({'events': [{'time': 1.0, 'kind': 'environment', 'stiffness': [1, 2]}]}, 'scenario.events[0].stiffness'),
    ({'events': [{'time': 1.0, 'kind': 'environment', 'model': 'surface'}]}, 'scenario.events[0]'),
    ({'substeps': 0}, 'scenario.substeps'),
    ({'start_position': [0, 1]}, 'scenario.start_position'),
    ({'noise': 'yes'}, 'scenario.noise'),
    ({'substep': 2}, 'scenario.substep'),
    ({'plant': {'events': [{'time': 1.0, 'kind': 'wind', 'enabled': 1}]}, 'reference': {}},
     'scenario.events[0].enabled'),
])
def test_bad_scenarios_name_the_key(quiet_params, scenario, key) -> None:
    with pytest.raises(ScenarioError, match=key.replace('[', r'\[').replace(']', r'\]')):
        Plant(quiet_params, scenario, np.random.default_rng(0)).step(np.zeros(6))


def test_whole_scenario_uses_its_plant_section(quiet_params) -> None:
    plant = Plant(quiet_params, {'duration': 3.0, 'reference': {'helix': {}},
                                 'plant': {'noise': False, 'start_position': [1.0, 2.0, 3.0]}})
    np.testing.assert_array_equal(plant.measure()[:3], [1.0, 2.0, 3.0])


def test_event_time_quantised_to_ticks(make_plant) -> None:
    plant = make_plant({'events': [{'time': 0.0025, 'kind': 'uncertainty', 'inertia_scale': 2.0}]})
    assert [e.tick for e in plant.schedule.events] == [3]
    u = plant.hover_input()
    _run_to(plant, u, 2)
    assert plant.inertia_scale == 1.0
    plant.step(u)
    assert plant.inertia_scale == 2.0


@pytest.mark.parametrize('kind', ['linear', 'surface', 'none'])
def test_fast_rhs_equals_public_model_api(params, kind) -> None:
    """The plant's one-pass right-hand side equals InputMap.B u + rotor_gyro - Wind.generalized
    - Kinematics.task_jacobian^T F_e (the public quadmanip_model API) on random states."""
    p = params.with_overrides({
        'environment.kind': kind, 'environment.stiffness': [3.0, 2.0, 1.0, 0.5, 0.4, 0.3],
        'environment.surface.point': [0.0, 0.0, 2.0], 'environment.surface.normal': [0.1, 0.0, 1.0],
        'environment.surface.stiffness': 300.0, 'environment.surface.damping': 3.0})
    plant = Plant(p, {'noise': False, 'events': [
        {'time': 0.0, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'actuator_scale': 0.9}]})
    rng = np.random.default_rng(1)
    f = plant._forces
    for _ in range(20):
        q = rng.uniform(-1, 1, 8) + np.array([0, 0, 1.0, 0, 0, 0, 0, 0])
        dq = rng.uniform(-2, 2, 8)
        plant.actuators.apply(rng.uniform(0, 5, 6) * np.array([1, 1, 1, 1, 0.05, 0.05]))
        f.set_input()
        fast = f.external(q, dq).copy()
        ref = f.external_reference(q, dq)
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)
    if kind == 'surface':
        assert plant.contact.normal_force(plant.kinematics.end_effector(q), np.zeros(6)) >= 0


def test_inertia_mode_mass_matrix_only(make_plant) -> None:
    """The literal reading (M alone x 1.1): s M ddq + C dq + G = B u_applied + tau_gyro."""
    plant = make_plant({'dq0': [0.1, 0, 0, 0.2, 0.1, -0.1, 0.5, -0.3], 'events': [
        {'time': 0.0, 'kind': 'uncertainty', 'inertia_scale': 1.1, 'inertia_mode': 'mass_matrix'}]})
    u = plant.hover_input()
    plant.step(u)
    tr = plant.truth()
    assert tr.inertia_mode == 'mass_matrix'
    d = plant.dynamics
    lhs = 1.1 * d.mass_matrix(tr.q) @ tr.ddq + d.bias(tr.q, tr.dq)
    np.testing.assert_allclose(lhs, plant.input_map.B(tr.q) @ tr.u_applied + tr.tau_gyro, atol=1e-10)


def test_surface_impact_refines_the_switching_tick(params) -> None:
    """A tick in which the unilateral contact switches is re-integrated with finer substeps; through
    impacts, one substep per tick then agrees with eight to well below the sensor noise."""
    p = params.with_overrides({
        'wind.enabled': False, 'environment.kind': 'surface',
        'environment.surface.point': [0.0, 0.0, 0.80], 'environment.surface.normal': [0.0, 0.0, 1.0],
        'environment.surface.stiffness': 2000.0, 'environment.surface.damping': 5.0})
    runs = []
    for sub in (1, 8):
        plant = Plant(p, {'noise': False, 'substeps': sub, 'dq0': [0, 0, -0.2, 0, 0, 0, 0, 0]})
        u = plant.hover_input()
        contact_ticks = 0
        for _ in range(400):
            plant.step(u)
            contact_ticks += bool(plant.truth().F_e.any())
        assert contact_ticks > 5 and plant.refined_ticks >= 2
        runs.append(plant.truth().q)
    assert np.max(np.abs(runs[0] - runs[1])) < 1e-5     # 3e-5 without the refinement
