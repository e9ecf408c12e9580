"""Config loading: units, and a clear error naming the field for every bad value."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.problem import load_problem, problem_from_dict

CONFIG = Path(__file__).resolve().parents[1] / 'config'


@pytest.fixture(scope='module')
def raw():
    return yaml.safe_load((CONFIG / 'uav_climb.yaml').read_text())


def test_shipped_configs_load_with_units_converted():
    pb = load_problem(CONFIG / 'uav_climb.yaml')
    m = pb.model
    assert m.state_names == ['x', 'y', 'h', 'chi', 'gamma', 'V']
    assert m.control_names == ['C_L', 'mu', 'delta_T']
    chi = m.states[3]
    assert chi.lower == pytest.approx(-math.pi / 3) and chi.upper == pytest.approx(math.pi / 3)
    mu = m.controls[1]
    assert mu.rate_upper == pytest.approx(math.radians(30))
    assert m.controls[0].rate_upper == pytest.approx(0.1)   # C_L rate is not an angle
    assert m.p0.tolist() == [0.015] and m.p_lb.tolist() == [0.0105] and m.p_ub.tolist() == [0.0195]
    assert pb.ocp.tf_upper == 10.0 and pb.ocp.nodes == 100
    assert pb.ocp.gain_lower == -0.5 and pb.ocp.gain_upper == 0.5
    assert m.states[2].initial == 30 and m.states[2].final == 100
    assert m.states[0].final is None
    wl = load_problem(CONFIG / 'uav_climb_wings_level.yaml')
    assert wl.model.controls[1].fixed == 0.0 and m.controls[1].fixed is None


def test_an_empty_config_is_the_shipped_problem():
    """'' is the shipped problem for the CLI's --config as for the nodes' config_file and
    the launch files' config argument (sitl.launch.py passes --config={config} on)."""
    shipped = load_problem(CONFIG / 'uav_climb.yaml')
    for pb in (load_problem(''), load_problem(None)):
        assert Path(pb.source).resolve() == Path(shipped.source).resolve()
        assert pb.raw == shipped.raw and pb.name == shipped.name


def test_dynamics_match_spec_equations(problem):
    """f at a point against the equations (16)-(24) written out independently."""
    x = np.array([1.0, 2.0, 40.0, 0.2, 0.1, 18.0])
    u = np.array([0.5, 0.3, 0.7])
    cd0 = 0.017
    f = np.array(problem.model.f(x, u, [cd0])).ravel()
    m, g, rho, Tmax, S, k = 6.0, 9.81, 1.225, 70.632, 0.7, 0.02
    V, chi, gam = x[5], x[3], x[4]
    q = 0.5 * rho * V**2 * S
    L, D, T = q * u[0], q * (cd0 + k * u[0]**2), u[2] * Tmax
    ref = [V * np.cos(chi) * np.cos(gam), V * np.sin(chi) * np.cos(gam), V * np.sin(gam),
           L * np.sin(u[1]) / (m * V * np.cos(gam)),
           (L * np.cos(u[1]) - m * g * np.cos(gam)) / (m * V),
           (T - D) / m - g * np.sin(gam)]
    np.testing.assert_allclose(f, ref, rtol=1e-12)


def _mutate(raw, path, value):
    d = copy.deepcopy(raw)
    node = d
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


BAD = [
    (('constants', 'm'), KeyError, r'constants: missing \[\'m\'\]'),
    (('constants', 'm'), 'six', r'constants\.m: expected a number'),
    (('constants', 'rho'), float('nan'), r'constants\.rho: NaN'),
    (('constants', 'S'), -1.0, r'constants\.S: -1\.0 is outside the allowed range \[0\.0'),
    (('uncertain', 'CD0', 'nominal'), 0.03,
     r'uncertain\.CD0\.nominal: 0\.03 is outside the allowed range \[0\.0105, 0\.0195\]'),
    (('uncertain', 'CD0', 'lower'), 0.02, r'uncertain\.CD0: lower 0\.02 must be < upper 0\.0195'),
    (('uncertain', 'CD0', 'upper'), KeyError, r'uncertain\.CD0\.upper: missing required key'),
    (('uncertain', 'CD0', 'lower'), float('nan'), r'uncertain\.CD0\.lower: NaN'),
    (('states', 'V', 'lower'), 30, r'states\.V: lower 30\.0 > upper 20\.0'),
    (('states', 'h', 'lower'), 200,
     r'states\.h\.initial: 30\.0 is outside the allowed range \[200\.0, inf\]'),
    (('states', 'V', 'initial'), 25,
     r'states\.V\.initial: 25\.0 is outside the allowed range \[0\.0, 20\.0\]'),
    (('states', 'chi', 'final'), KeyError, r'states\.chi\.final: missing required key'),
    (('states', 'gamma', 'upper'), 'thirty', r'states\.gamma\.upper: expected a number'),
    (('controls', 'mu', 'lower'), 40, r'controls\.mu: lower 40\.0 > upper 30\.0'),
    (('controls', 'C_L', 'rate'), [0.1, -0.1],
     r'^controls\.C_L\.rate: lower bound 0\.1 > upper bound -0\.1$'),
    # the rate limits must admit holding the control: the rule of the API's Control too
    (('controls', 'mu', 'rate'), [5, 30],
     r'^controls\.mu\.rate: rate limits \[5\.0, 30\.0\] must admit 0: the lower limit '
     r'5\.0 is > 0 \(a lower limit is in \[-inf, 0\], an upper limit in \[0, inf\]: the '
     r'control can be held\)$'),
    (('controls', 'C_L', 'rate'), [-0.1, -0.05],
     r'^controls\.C_L\.rate: rate limits \[-0\.1, -0\.05\] must admit 0: the upper limit '
     r'-0\.05 is < 0'),
    (('controls', 'C_L', 'rate'), 0.1, r'controls\.C_L\.rate: expected \[lower, upper\]'),
    (('controls', 'delta_T', 'colour'), 'red',
     r'controls\.delta_T: unknown key\(s\) \[\'colour\'\]'),
    (('final_time', 'upper'), 0.5, r'final_time\.upper: 0\.5 is outside the allowed range \[1\.0'),
    (('final_time', 'lower'), float('nan'), r'final_time\.lower: NaN'),
    (('ocp', 'nodes'), 1, r'ocp\.nodes: 1 is outside the allowed range \[2, 100000\]'),
    (('ocp', 'nodes'), 10.5, r'ocp\.nodes: expected an integer'),
    (('ocp', 'gain_hold'), 0, r'ocp\.gain_hold: 0 is outside the allowed range \[1, 100\]'),
    (('ocp', 'gain_hold'), 101, r'ocp\.gain_hold: 101 is outside the allowed range \[1, 100\]'),
    (('ocp', 'gain_hold'), 2.5, r'ocp\.gain_hold: expected an integer'),
    (('ocp', 'gain_regularization'), -1.0,
     r'ocp\.gain_regularization: -1\.0 is outside the allowed range \[0\.0, 1000\.0\]'),
    (('ocp', 'gain_regularization'), float('nan'), r'ocp\.gain_regularization: NaN'),
    (('ocp', 'method'), 'euler',
     r"ocp\.method: 'euler' is not one of \['trapezoidal', 'hermite-simpson'\]"),
    (('ocp', 'gain_bounds', 'lower'), 0.5,
     r'ocp\.gain_bounds\.lower: 0\.5 is outside the allowed range \[-1000000\.0, 0'),
    (('ocp', 'sensitivity_weights', 'x', 'CD0'), -1.0,
     r'ocp\.sensitivity_weights\.x\.CD0: -1\.0 is outside'),
    (('ocp', 'sensitivity_weights', 'q'), {'CD0': 1.0},
     r'ocp\.sensitivity_weights\.q: unknown state'),
    (('ocp', 'sensitivity_weights', 'x'), {'mass': 1.0},
     r'ocp\.sensitivity_weights\.x\.mass: unknown uncertain parameter'),
    (('validation', 'sim_dt'), 0.0, r'validation\.sim_dt: 0\.0 is outside the allowed range'),
    (('model',), 'quadrotor', r"model: 'quadrotor' is not one of"),
    (('format',), 'robust_traj_ros/problem/9', r'format: .* is not supported'),
    (('uncertain',), {}, r'uncertain: at least one uncertain parameter'),
    # an uncertain constant keeps the constant's physical range, and one nominal value
    (('uncertain', 'm'), {'nominal': 6.0, 'lower': 0.0, 'upper': 7.0},
     r'uncertain\.m\.lower: must be > 0'),
    (('uncertain', 'CD0', 'lower'), -0.0105,
     r'uncertain\.CD0\.lower: -0\.0105 is outside the allowed range \[0\.0'),
    (('constants', 'k'), -0.01, r'constants\.k: -0\.01 is outside the allowed range \[0\.0'),
    (('constants', 'CD0'), 0.5,
     r'constants\.CD0 = 0\.5 differs from uncertain\.CD0\.nominal = 0\.015'),
    # units: a variable's SI unit, or deg for an angle; nothing else is converted
    (('controls', 'mu', 'unit'), 'degrees',
     r"controls\.mu\.unit: 'degrees' is not one of \['rad', 'deg'\]"),
    (('states', 'V', 'unit'), 'km/h', r"states\.V\.unit: 'km/h' is not one of \['m/s'\]"),
    (('uncertain', 'CD0', 'unit'), 5, r'uncertain\.CD0\.unit: expected a string'),
    (('uncertain', 'CD0', 'unit'), 'kg', r"uncertain\.CD0\.unit: 'kg' is not one of \['-'\]"),
    # IPOPT's integer options: CasADi would cut a float (inf -> 0 iterations, 2.5 -> 2)
    (('solver', 'max_iter'), float('inf'), r'solver\.max_iter: inf is not an integer'),
    (('solver', 'max_iter'), 2.5, r'solver\.max_iter: 2\.5 is not an integer'),
    (('solver', 'case3.max_iter'), 1e20,
     r"solver\.case3\.max_iter: 1e\+20 is outside IPOPT's integer range"),
    # a boolean is no IPOPT value: `max_iter: true` ran 1 iteration, `yes` unquoted is true
    (('solver', 'max_iter'), True,
     r"solver\.max_iter: expected an IPOPT option value \(number or string\), got the "
     r"boolean True \(IPOPT's yes/no options take the strings 'yes' and 'no'"),
    (('solver', 'warm_start_init_point'), True, r"solver\.warm_start_init_point: .*boolean"),
    (('solver',), 5, r'solver: expected a mapping of IPOPT option names'),
    (('solver',), [['max_iter', 10]], r'solver: expected a mapping of IPOPT option names'),
    # no finite value between the bounds (loaded, and no solve could start)
    (('states', 'V'), {'lower': math.inf, 'upper': math.inf, 'initial': 'free',
                       'final': 'free'},
     r'states\.V: bounds \[inf, inf\] admit no finite value'),
    # the dynamics at the default initial guess: a fixed-wing at V = 0 has d chi/dt = 0/0
    (('states', 'V', 'initial'), 0,
     r'model: the dynamics dchi/dt is nan at node 0 \(t = 0 s\) of the default initial '
     r'guess, where the solve starts \(gamma = 0, V = 0, C_L = 0\.5, mu = 0\); it must be '
     r'finite there'),
]


@pytest.mark.parametrize('path,value,message', BAD,
                         ids=['.'.join(b[0]) + '=' + repr(b[1])[:12] for b in BAD])
def test_bad_values_name_the_field_and_range(raw, path, value, message):
    with pytest.raises(ConfigError, match=message):
        problem_from_dict(_mutate(raw, path, value))


def test_bad_files(tmp_path):
    empty = tmp_path / 'empty.yaml'
    empty.write_text('')
    with pytest.raises(ConfigError, match='empty'):
        load_problem(empty)
    broken = tmp_path / 'broken.yaml'
    broken.write_text('constants: {m: [1, 2\n')
    with pytest.raises(ConfigError, match='invalid YAML'):
        load_problem(broken)
    with pytest.raises(ConfigError, match='cannot read'):
        load_problem(tmp_path / 'missing.yaml')
    lst = tmp_path / 'list.yaml'
    lst.write_text('- 1\n- 2\n')
    with pytest.raises(ConfigError, match='expected a mapping'):
        load_problem(lst)
    # a key given twice: PyYAML kept the last silently (a second CD0 replaced the first)
    text = (CONFIG / 'uav_climb.yaml').read_text()
    twice = tmp_path / 'twice.yaml'
    twice.write_text(text.replace('  CD0: 0.015 ', '  CD0: 0.015\n  CD0: 0.5 ', 1))
    line = text[:text.index('  CD0: 0.015 ')].count('\n') + 1
    with pytest.raises(ConfigError, match=rf"(?s)invalid YAML: duplicate key 'CD0' \(first at "
                                          rf"line {line}\).*line {line + 1}"):
        load_problem(twice)


def test_uncertain_mass_and_thrust(raw):
    """np > 1: any Table 1 constant can be declared uncertain."""
    d = copy.deepcopy(raw)
    d['uncertain']['m'] = {'nominal': 6.0, 'lower': 5.5, 'upper': 6.5}
    d['uncertain']['Tmax'] = {'nominal': 70.632, 'lower': 65.0, 'upper': 75.0}
    d['ocp']['sensitivity_weights']['x']['m'] = 1e-3
    pb = problem_from_dict(d)
    assert pb.model.parameter_names == ['CD0', 'm', 'Tmax']
    assert pb.ocp.weights.shape == (6, 3) and pb.ocp.weights[0, 1] == 1e-3


def test_an_uncertain_constant_is_one_value_and_the_estimator_takes_it():
    """A constant that is uncertain may be left out of ``constants``: the model's constants
    then hold its nominal value (p0), and so do the EKF's (method.md section 10: m and Tmax
    at their nominal values; it read ``constants`` and failed with KeyError 'm')."""
    from robust_traj_ros.core.estimation.drag_estimator import estimator_config
    d = yaml.safe_load((CONFIG / 'uav_climb_np3.yaml').read_text())
    for name in ('m', 'Tmax', 'CD0'):
        del d['constants'][name]
    d['uncertain']['m'].update(nominal=6.2)
    pb = problem_from_dict(d)
    assert pb.model.constants['m'] == 6.2 and pb.model.constants['CD0'] == 0.015
    cfg = estimator_config(pb.model)
    assert cfg.m == 6.2 and cfg.Tmax == 70.632
    assert list(pb.model.p0) == [6.2, 70.632, 0.015]


def test_units_default_to_si_and_degrees_convert(raw):
    d = copy.deepcopy(raw)
    del d['states']['V']['unit'], d['states']['x']['unit']
    pb = problem_from_dict(d)
    assert [s.unit for s in pb.model.states] == ['m', 'm', 'm', 'rad', 'rad', 'm/s']
    d['controls']['mu'].update(unit='rad', lower=-0.5, upper=0.5, rate=[-0.5, 0.5], scale=0.5)
    mu = problem_from_dict(d).model.controls[1]
    assert (mu.lower, mu.upper, mu.rate_upper) == (-0.5, 0.5, 0.5)


def test_a_file_that_is_not_text_is_a_config_error(tmp_path):
    """A binary file (an executable given as the config file) or a path that the OS cannot
    take is a ConfigError naming the file, not a decoding error."""
    binary = tmp_path / 'a.out'
    binary.write_bytes(b'\x7fELF\x02\x01\x01\x00' + bytes(range(128, 256)))
    with pytest.raises(ConfigError, match=r'cannot read config file .*a\.out: not a UTF-8 '
                                          r'text file'):
        load_problem(binary)
    with pytest.raises(ConfigError, match='cannot read config file'):
        load_problem(str(tmp_path / 'a\0b.yaml'))


def test_a_bare_name_is_a_shipped_config_unless_a_file_of_that_name_is_here(tmp_path,
                                                                              monkeypatch):
    """``config_file:=uav_climb_np3.yaml`` (a ROS user's package file) is the shipped one;
    before, it was read relative to the working directory and not found."""
    monkeypatch.chdir(tmp_path)
    np3 = load_problem('uav_climb_np3.yaml')
    assert np3.model.np == 3 and np3.source.endswith('config/uav_climb_np3.yaml')
    with pytest.raises(ConfigError, match=r"cannot read config file nope\.yaml: no such file "
                                          r"here, and no shipped config of that name "
                                          r"\(shipped: .*uav_climb\.yaml.*uav_climb_np3\.yaml"):
        load_problem('nope.yaml')
    with pytest.raises(ConfigError, match=r'cannot read config file sub/uav_climb_np3\.yaml'):
        load_problem('sub/uav_climb_np3.yaml')          # a path is a path
    (tmp_path / 'uav_climb_np3.yaml').write_text('format: [\n')
    with pytest.raises(ConfigError, match=r'^uav_climb_np3\.yaml: invalid YAML'):
        load_problem('uav_climb_np3.yaml')              # the file here comes first


def test_dynamics_that_make_the_guess_non_finite_are_named_at_the_guess_before_it(raw):
    """chi free at tf and V(0) = 0: the guess integrates d chi/dt = nan into chi; the error
    is the dynamics at the guess before that integration (node 0, V = 0), not nan states."""
    d = copy.deepcopy(raw)
    d['states']['chi']['final'] = 'free'
    d['states']['V']['initial'] = 0
    with pytest.raises(ConfigError, match=r'^model: the dynamics dchi/dt is nan at node 0 '
                                          r'\(t = 0 s\) .*\(gamma = 0, V = 0, C_L = 0\.5'):
        problem_from_dict(d)
