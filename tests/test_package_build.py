"""Build the package with colcon in a scratch workspace and check the install tree."""
import ast
import glob
import importlib
import importlib.util
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = 'robust_traj_ros'

# ROS interface packages listed as exec_depend that must be importable.
ROS_MSG_PACKAGES = {
    'std_msgs', 'geometry_msgs', 'nav_msgs', 'trajectory_msgs',
    'diagnostic_msgs', 'std_srvs', 'rosgraph_msgs', 'sensor_msgs',
}


def console_scripts():
    """Executable names from setup.py's ENTRY_POINTS list (parsed, not executed)."""
    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == 'ENTRY_POINTS' for t in node.targets):
            entries = ast.literal_eval(node.value)
            return [e.split('=', 1)[0].strip() for e in entries]
    raise AssertionError('setup.py defines no top-level ENTRY_POINTS list')


def package_xml():
    return ET.parse(REPO / 'package.xml').getroot()


def test_package_xml_format():
    root = package_xml()
    assert root.tag == 'package'
    assert root.get('format') == '3'
    assert root.findtext('name') == PKG
    assert root.findtext('export/build_type') == 'ament_python'


def test_entry_points_parse():
    scripts = console_scripts()
    assert 'robust-traj' in scripts
    assert len(scripts) == len(set(scripts)), scripts


@pytest.mark.parametrize('name', sorted(ROS_MSG_PACKAGES))
def test_ros_msg_exec_depends_importable(name):
    deps = {e.text.strip() for e in package_xml().findall('exec_depend')}
    assert name in deps, f'{name} missing from package.xml exec_depend'
    mod = 'srv' if name == 'std_srvs' else 'msg'
    importlib.import_module(f'{name}.{mod}')


def test_every_dependency_resolves_with_rosdep_on_jazzy():
    """Each key of package.xml is a rosdep key of rosdistro's rosdep/python.yaml or
    rosdep/base.yaml, or a package of the Jazzy distribution (the list kept, with its
    source, in tests/data/rosdep_keys.yaml); every pip key's PyPI package is in setup.py."""
    import yaml
    kept = yaml.safe_load((REPO / 'tests' / 'data' / 'rosdep_keys.yaml').read_text())
    assert kept['source']['repository'] == 'ros/rosdistro' and len(kept['source']['commit']) == 40
    keys, packages = kept['keys'], set(kept['jazzy_packages'])
    deps = [e.text.strip() for tag in ('depend', 'exec_depend', 'build_depend',
                                       'test_depend', 'buildtool_depend')
            for e in package_xml().findall(tag)]
    unresolved = [d for d in deps if d not in keys and d not in packages]
    assert not unresolved, f'not rosdep keys of rosdistro (tests/data/rosdep_keys.yaml): ' \
        f'{unresolved}'
    setup = (REPO / 'setup.py').read_text()
    for d in deps:
        rule = keys.get(d, {}).get('ubuntu')
        if isinstance(rule, dict) and 'pip' in rule:
            for pkg in rule['pip']['packages']:
                assert f"'{pkg}" in setup, f'{d}: PyPI package {pkg} is not in setup.py'
    for lint in ('ament_copyright', 'ament_flake8', 'ament_pep257'):
        assert lint in {e.text.strip() for e in package_xml().findall('test_depend')}


#: The rosdep key of each module the package imports that is not its own or the standard
#: library's (a ROS package's module is its own key).
IMPORT_KEYS = {
    'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib', 'PIL': 'python3-pil', 'casadi': 'casadi-pip',
    'filterpy': 'python3-filterpy-pip', 'pymavlink': 'python3-pymavlink-pip',
    'mcap': 'mcap-ros2-support', 'mcap_ros2': 'mcap-ros2-support',
}
#: Imported, with no rosdep key in rosdistro (README.md, Install): pip installs them.
NO_ROSDEP_KEY = {
    'jsbsim': 'the JSBSim vehicle (setup.py install_requires)',
    'dask': "robust-traj campaign (the 'campaign' extra)",
    'distributed': "robust-traj campaign (the 'campaign' extra)",
    'pyarrow': "robust-traj campaign (the 'campaign' extra)",
    'tqdm': "robust-traj campaign (the 'campaign' extra, with dask)",
}


def _imported_modules():
    """Top-level names of every module imported by the package and the launch files
    (module level or inside a function), with one file importing each."""
    found = {}
    files = sorted((REPO / PKG).rglob('*.py')) + sorted((REPO / 'launch').glob('*.py'))
    for f in files:
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                found.setdefault(n.split('.')[0], f.relative_to(REPO))
    return found


def test_every_runtime_import_is_an_exec_depend():
    """Each module the package imports is declared in package.xml by its rosdep key (a ROS
    package by its name), or is one of the few that have no key."""
    import yaml
    kept = yaml.safe_load((REPO / 'tests' / 'data' / 'rosdep_keys.yaml').read_text())
    ros_packages = set(kept['jazzy_packages'])
    deps = {e.text.strip() for e in package_xml().findall('exec_depend')} | \
        {e.text.strip() for e in package_xml().findall('depend')}
    missing = []
    for mod, where in sorted(_imported_modules().items()):
        if mod in sys.stdlib_module_names or mod in (PKG, '__future__'):
            continue
        if mod in NO_ROSDEP_KEY:
            continue
        key = mod if mod in ros_packages else IMPORT_KEYS.get(mod)
        assert key is not None, f'{where} imports {mod}: give it its rosdep key in IMPORT_KEYS'
        if key not in deps:
            missing.append(f'{key} ({mod}, imported by {where})')
    assert not missing, f'package.xml has no <exec_depend> for {missing}'


def test_a_serial_link_needs_pyserial_which_is_declared(monkeypatch):
    """pymavlink opens a serial device (docs/mavlink.md: a companion computer's TELEM port)
    with pyserial, which pymavlink does not require: package.xml and setup.py declare it."""
    pytest.importorskip('pymavlink')
    from robust_traj_ros.mavlink.link import LinkError, MavlinkLink
    monkeypatch.setitem(sys.modules, 'serial', None)          # pyserial not installed
    with pytest.raises(LinkError, match='serial'):
        MavlinkLink('/dev/ttyACM0,921600', 255, 190)
    assert 'python3-serial' in {e.text.strip() for e in package_xml().findall('exec_depend')}
    assert "'pyserial" in (REPO / 'setup.py').read_text().split("'mavlink':")[1].split(']')[0]


@pytest.mark.slow
def test_colcon_build_install_tree(tmp_path):
    if importlib.util.find_spec('colcon_core') is None:
        pytest.skip('colcon is not importable in this interpreter')

    configs = sorted(glob.glob(str(REPO / 'config' / '*.yaml')))
    assert configs, f'glob found no config: {REPO}/config/*.yaml is empty or missing'
    assert (REPO / PKG / '__init__.py').is_file(), f'{PKG}/__init__.py missing'

    src = tmp_path / 'src' / PKG
    src.mkdir(parents=True)
    for f in ('package.xml', 'setup.py', 'setup.cfg'):
        shutil.copy2(REPO / f, src / f)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for d in ('resource', 'config', 'launch', PKG):
        shutil.copytree(REPO / d, src / d, ignore=ignore)

    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['COLCON_HOME'] = str(tmp_path / 'colcon_home')  # ignore user colcon defaults
    env.pop('COLCON_DEFAULTS_FILE', None)
    cmd = [sys.executable, '-m', 'colcon', '--log-base', str(tmp_path / 'log'),
           'build', '--base-paths', 'src', '--build-base', 'build',
           '--install-base', 'install', '--event-handlers', 'console_direct-']
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, (
        f'colcon build failed ({proc.returncode})\n--- stdout\n{proc.stdout[-6000:]}'
        f'\n--- stderr\n{proc.stderr[-6000:]}')

    inst = tmp_path / 'install' / PKG
    marker = inst / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG
    assert marker.is_file(), f'missing ament index marker {marker}'
    assert (inst / 'share' / PKG / 'package.xml').is_file()
    for cfg in configs:
        installed = inst / 'share' / PKG / 'config' / Path(cfg).name
        assert installed.is_file(), f'config not installed: {installed}'
    for f in sorted(glob.glob(str(REPO / 'config' / 'params' / '*.yaml'))):
        installed = inst / 'share' / PKG / 'config' / 'params' / Path(f).name
        assert installed.is_file(), f'params file not installed: {installed}'
    for f in ('sim.launch.py', 'sitl.launch.py', '_loop.py'):
        installed = inst / 'share' / PKG / 'launch' / f
        assert installed.is_file(), f'launch file not installed: {installed}'
    libdir = inst / 'lib' / PKG
    for script in console_scripts():
        exe = libdir / script
        assert exe.is_file(), (f'console script {script!r} not installed in {libdir}; '
                               f'found {sorted(p.name for p in libdir.glob("*"))}')
        assert os.access(exe, os.X_OK), f'{exe} is not executable'
