"""The package's layers: library below, apps above, every import points down.

Walks the imports of every module (top-level and function-local) with ``ast`` and checks
them against the layer table below. A module may import its own package (its siblings)
and any lower layer, never a higher one nor a package of the same rank. The core imports
no ROS, the library no app.
"""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / 'robust_traj_ros'

#: rank of each package (the longest matching prefix counts); equal ranks may not import
#: each other
LAYERS = {
    'robust_traj_ros.version': 0,
    'robust_traj_ros.core.checks': 0,
    'robust_traj_ros.core.jsonio': 0,
    'robust_traj_ros.core.atomic': 0,
    'robust_traj_ros.core.codegen': 0,
    'robust_traj_ros.core.symbolics': 0,
    'robust_traj_ros.core.model': 1,
    'robust_traj_ros.core.ocp': 2,
    'robust_traj_ros.core.control': 3,
    'robust_traj_ros.core.estimation': 3,
    'robust_traj_ros.core.sim': 4,
    'robust_traj_ros.core.problem': 5,
    'robust_traj_ros.core.evaluation': 6,
    'robust_traj_ros.mavlink': 7,
    'robust_traj_ros.campaign': 7,
    'robust_traj_ros.jsbsim': 7,
    'robust_traj_ros.ros': 8,
    'robust_traj_ros.nodes': 9,
    'robust_traj_ros.apps': 10,
}
#: package containers that hold only a docstring (no layer of their own)
CONTAINERS = ('robust_traj_ros', 'robust_traj_ros.core')
#: imports that still point the wrong way, to be removed (empty when the layering holds)
KNOWN_VIOLATIONS: set[tuple[str, str]] = set()
ROS_MODULES = ('rclpy', 'rosgraph_msgs', 'std_msgs', 'nav_msgs', 'sensor_msgs', 'geometry_msgs',
               'trajectory_msgs', 'diagnostic_msgs', 'rcl_interfaces', 'std_srvs',
               'lifecycle_msgs', 'builtin_interfaces', 'tf2_msgs', 'launch', 'launch_ros')


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix('')
    parts = list(rel.parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def layer_of(mod: str):
    best = None
    for prefix, rank in LAYERS.items():
        if (mod == prefix or mod.startswith(prefix + '.')) and (
                best is None or len(prefix) > len(best[0])):
            best = (prefix, rank)
    return best


def imports(path: Path):
    """(line, imported module) of every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text())
    me = module_name(path)
    pkg = me if path.name == '__init__.py' else me.rpartition('.')[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split('.')
                base = base[:len(base) - (node.level - 1)]
                mod = '.'.join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            yield node.lineno, mod
            for a in node.names:       # `from pkg import submodule`
                yield node.lineno, f'{mod}.{a.name}'


def modules():
    return sorted(p for p in PKG.rglob('*.py'))


def test_every_module_has_a_layer():
    missing = [module_name(p) for p in modules()
               if module_name(p) not in CONTAINERS and layer_of(module_name(p)) is None]
    assert not missing, f'modules outside the layer table: {missing}'


@pytest.mark.parametrize('path', modules(), ids=lambda p: module_name(p))
def test_imports_point_down(path):
    me = module_name(path)
    if me == 'robust_traj_ros':
        return          # the package root only re-exports the public API (lazily)
    mine = layer_of(me)
    bad = []
    for line, mod in imports(path):
        if mod == 'robust_traj_ros':
            bad.append(f'{me}:{line} imports the package root (import the defining module)')
            continue
        other = layer_of(mod) if mod.startswith('robust_traj_ros.') else None
        if other is None:
            continue
        if other[0] == mine[0] or mod.startswith(mine[0] + '.'):
            continue    # its own package
        if other[1] >= mine[1] and not any(me == a and (mod == b or mod.startswith(b + '.'))
                                           for a, b in KNOWN_VIOLATIONS):
            bad.append(f'{me}:{line} ({mine[0]}, rank {mine[1]}) imports {mod} '
                       f'({other[0]}, rank {other[1]})')
    assert not bad, '\n'.join(bad)


@pytest.mark.parametrize('path', [p for p in modules()
                                  if module_name(p).startswith(('robust_traj_ros.core',
                                                                'robust_traj_ros.mavlink',
                                                                'robust_traj_ros.campaign',
                                                                'robust_traj_ros.jsbsim'))],
                         ids=lambda p: module_name(p))
def test_the_library_imports_no_ros(path):
    ros = [f'{module_name(path)}:{line} imports {mod}' for line, mod in imports(path)
           if mod.split('.')[0] in ROS_MODULES]
    assert not ros, '\n'.join(ros)


def test_the_simulator_node_does_not_import_the_estimator_or_the_flown_loop():
    """The simulated UAV selects its vehicle by name (core/sim/vehicles.py) and imports
    neither the flown loop nor the EKF (filterpy, and with it scipy.stats: ~0.45 s of every
    start of the simulator node); checked in a fresh interpreter."""
    import subprocess
    import sys
    code = ('import sys, robust_traj_ros.nodes.sim_uav; '
            'print(sorted(m for m in ("filterpy", "scipy.stats", '
            '"robust_traj_ros.core.estimation.drag_estimator", '
            '"robust_traj_ros.core.evaluation.flight")'
            ' if m in sys.modules))')
    pytest.importorskip('rclpy')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, cwd=str(PKG.parent), check=True).stdout
    assert out.strip().splitlines()[-1] == '[]', out
