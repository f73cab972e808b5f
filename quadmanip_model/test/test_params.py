"""params.py: loading, flatten/unflatten, validation messages, overrides, derived quantities."""
import math

import numpy as np
import pytest

from quadmanip_model.params import (ParameterError, Params, default_params_path, flatten,
                                    load_param_tree, unflatten)


@pytest.fixture(scope='module')
def p():
    return Params.load()


def test_default_path_and_values(p):
    path = default_params_path()
    assert path.is_file() and path.name == 'paper.params.yaml'
    assert p.robot.base.mass == 1.0
    np.testing.assert_allclose(p.robot.base.inertia, [13.2e-3, 12.5e-3, 23.5e-3])
    np.testing.assert_allclose(p.robot.arm.link_lengths, [0.03, 0.07, 0.085])
    assert p.control.dob.velocity_filter_bandwidth == 100.0
    assert p.extras == {}


def test_derived(p):
    assert p.robot.total_mass == pytest.approx(1.0 + 0.03 + 0.055 + 0.112)
    np.testing.assert_allclose(p.robot.gamma, [3.9e-7 / 1.6e-5, 2.8e-7 / 1.2e-5,
                                               4.4e-7 / 1.7e-5, 3.1e-7 / 1.5e-5])
    assert p.robot.hover_thrust_total == pytest.approx(p.robot.total_mass * 9.81)
    assert (p.robot.L0, p.robot.L1, p.robot.L2) == (0.03, 0.07, 0.085)
    assert p.control.dt == pytest.approx(1e-3)


def test_frozen_and_read_only(p):
    with pytest.raises(dataclasses_frozen_error()):
        p.robot.base.mass = 2.0
    with pytest.raises(ValueError):
        p.robot.base.inertia[0] = 1.0


def dataclasses_frozen_error():
    import dataclasses
    return dataclasses.FrozenInstanceError


def test_flatten_unflatten_round_trip(p):
    tree = p.to_tree()
    flat = flatten(tree)
    assert flat['robot.base.mass'] == 1.0
    assert flat['control.impedance.stiffness'] == [20.0, 20.0, 30.0, 50.0, 100.0, 500.0]  # Table CP
    assert unflatten(flat) == tree
    p2 = Params.from_tree(tree)
    assert flatten(p2.to_tree()) == flat
    with pytest.raises(ParameterError, match="'a.b'"):
        unflatten({'a.b': 1, 'a.b.c': 2})


def test_with_overrides_copy(p):
    q = p.with_overrides({'robot.base.mass': 1.2, 'wind.enabled': False})
    assert q.robot.base.mass == 1.2 and p.robot.base.mass == 1.0
    np.testing.assert_array_equal(q.wind.coefficients, np.zeros(4))
    with pytest.raises(ParameterError, match="robot.base.masss"):
        p.with_overrides({'robot.base.masss': 1.0})


@pytest.mark.parametrize('key,value,fragment', [
    ('robot.base.mass', -1.0, '> 0'),
    ('robot.base.mass', float('nan'), 'NaN'),
    ('robot.base.mass', 'heavy', 'finite number'),
    ('robot.base.inertia', [13.2e-3, -12.5e-3, 23.5e-3], 'positive definite'),
    ('robot.base.inertia', [1.0, 1.0, 1.0, 2.0, 0.0, 0.0], 'positive definite'),
    ('robot.base.inertia', [1.0, 1.0, 3.0], 'triangle'),
    ('robot.base.inertia', [13.2e-3, 12.5e-3], 'length 2'),
    ('robot.rotors.k_thrust', [1.6e-5, 1.2e-5, 1.7e-5], 'length 3'),
    ('robot.rotors.k_thrust', [1.6e-5, float('inf'), 1.7e-5, 1.5e-5], 'NaN/Inf'),
    ('robot.arm.link_lengths', [0.03, -0.07, 0.085], '> 0'),
    ('robot.arm.link_masses', [0.03, -0.055, 0.112], '>= 0'),
    ('robot.rotors.spin', [1.0, 1.0, -1.0, 0.5], '+1 or -1'),
    ('environment.kind', 'rubber', "'linear'"),
    ('environment.stiffness', [0.1] * 5, 'length 5'),
    ('wind.enabled', 1, 'true or false'),
    ('wind.reference_altitude', 0.0, '> 0'),
    ('estimation.min_forgetting_factor', 1.5, '<= 1'),
    ('estimation.block_forgetting_scale', [0.1, 1.0], 'length 2'),
    ('estimation.block_forgetting_scale', [0.1, -1.0, 10.0], '>= 0'),
    ('control.dob.zeta_bandwidth', [800.0] * 6 + [1.0], 'length 7'),
])
def test_invalid_values_name_key_value_and_rule(p, key, value, fragment):
    with pytest.raises(ParameterError) as info:
        p.with_overrides({key: value})
    msg = str(info.value)
    assert repr(key) in msg
    assert fragment in msg
    assert 'must' in msg
    if not (isinstance(value, float) and math.isnan(value)):
        assert repr(value)[:6] in msg or str(value)[:6] in msg


def test_missing_key_and_strict(p):
    tree = p.to_tree()
    del tree['robot']['base']['mass']
    with pytest.raises(ParameterError, match="'robot.base.mass' is missing"):
        Params.from_tree(tree)
    tree = p.to_tree()
    tree['robot']['base']['colour'] = 'red'
    tree['sim'] = {'substeps': 4}
    lenient = Params.from_tree(tree)
    assert lenient.extras == {'robot.base.colour': 'red', 'sim.substeps': 4}
    assert flatten(lenient.to_tree())['sim.substeps'] == 4
    assert lenient.with_overrides({'sim.substeps': 8}).extras['sim.substeps'] == 8
    with pytest.raises(ParameterError, match="'robot.base.colour'"):
        Params.from_tree(tree, strict=True)


def test_surface_section(p):
    with pytest.raises(ParameterError, match="'environment.surface'"):
        p.with_overrides({'environment.kind': 'surface'})
    q = p.with_overrides({'environment.kind': 'surface', 'environment.surface.point': [0, 0, 0.5],
                          'environment.surface.normal': [0, 0, 2], 'environment.surface.stiffness': 100,
                          'environment.surface.damping': 1})
    np.testing.assert_allclose(q.environment.surface.normal, [0, 0, 1])


def test_load_param_tree_forms(tmp_path):
    f = tmp_path / 'a.yaml'
    f.write_text('my_node:\n  ros__parameters:\n    x: 1e-3\n    y: [1, 2.5e3]\n')
    tree = load_param_tree(f)
    assert tree == {'x': 1e-3, 'y': [1, 2.5e3]}
    assert isinstance(tree['x'], float)
    g = tmp_path / 'b.yaml'
    g.write_text('just: a mapping\n')
    with pytest.raises(ParameterError, match='ros__parameters'):
        load_param_tree(g)
    with pytest.raises(ParameterError, match='cannot read'):
        load_param_tree(tmp_path / 'missing.yaml')


def test_default_path_from_an_install_layout(tmp_path, monkeypatch):
    """In a colcon install (no ../config next to the module) the share directory is found."""
    import importlib.util
    import shutil

    src = default_params_path()
    pkg = tmp_path / 'install' / 'lib' / 'python3' / 'site-packages' / 'quadmanip_model'
    pkg.mkdir(parents=True)
    shutil.copy(src.parent.parent / 'quadmanip_model' / 'params.py', pkg / 'params.py')
    share = tmp_path / 'install' / 'share' / 'quadmanip_model' / 'config'
    share.mkdir(parents=True)
    shutil.copy(src, share / src.name)
    index = tmp_path / 'install' / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'quadmanip_model').write_text('')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path / 'install'))
    spec = importlib.util.spec_from_file_location('qm_params_install_copy', pkg / 'params.py')
    mod = importlib.util.module_from_spec(spec)
    import sys
    monkeypatch.setitem(sys.modules, 'qm_params_install_copy', mod)
    spec.loader.exec_module(mod)
    assert mod.default_params_path() == share / src.name
    monkeypatch.delenv('AMENT_PREFIX_PATH')       # no ament index: walk up from the module
    assert mod.default_params_path() == share / src.name
