"""The package's layering, checked on the source: which layer may import which, where the heavy
third-party libraries are confined, no ROS in the library, no import cycle (ARCHITECTURE.md).

Imports are read from the syntax tree, function-local ones included, so a lazy import cannot
hide a violation.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Layer of each module, by the first rule whose prefix matches (longest prefixes first).
LAYERS = {
    'kinect_slam.errors': 'core', 'kinect_slam.geometry': 'core', 'kinect_slam.types': 'core',
    'kinect_slam.config': 'core', 'kinect_slam.files': 'core', 'kinect_slam.native': 'core',
    'kinect_slam.threads': 'core', 'kinect_slam.stats': 'core',
    'kinect_slam.io': 'io',
    'kinect_slam.frontend': 'frontend',
    'kinect_slam.backend': 'backend',
    'kinect_slam.mapping': 'mapping',
    'kinect_slam.datasets': 'datasets',
    'kinect_slam': 'application',  # slam, localization, evaluation, plotting, pipeline, cli
    'kinect_slam_ros': 'ros',
}
# What each layer may import from the project (its own layer included).
ALLOWED = {
    'core': {'core'},
    'io': {'core', 'io'},
    'frontend': {'core', 'frontend'},
    'backend': {'core', 'frontend', 'backend'},
    'mapping': {'core', 'io', 'mapping'},
    'datasets': {'core', 'io', 'datasets'},
    'application': {'core', 'io', 'frontend', 'backend', 'mapping', 'datasets', 'application'},
    'ros': {'core', 'io', 'frontend', 'backend', 'mapping', 'datasets', 'application', 'ros'},
}
# Third-party packages only these modules may import.
CONFINED = {
    'gtsam': {'kinect_slam.backend.pose_graph', 'kinect_slam.backend.bundle'},
    'pyoctomap': {'kinect_slam.mapping.octree', 'kinect_slam.mapping.octree_native'},
    'distributed': {'kinect_slam.batch'},  # the optional `batch` extra
    'dask': {'kinect_slam.batch'},
}
ROS_PACKAGES = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'std_srvs',
                'sensor_msgs', 'geometry_msgs', 'nav_msgs', 'visualization_msgs', 'tf2_ros',
                'tf2_msgs', 'octomap_msgs', 'rosgraph_msgs', 'ament_index_python', 'launch',
                'launch_ros')


def layer_of(module: str) -> str | None:
    for prefix in sorted(LAYERS, key=len, reverse=True):
        if module == prefix or module.startswith(prefix + '.'):
            return LAYERS[prefix]
    return None


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts.pop()
    return '.'.join(parts)


def imports_of(source: str, modules: set[str]) -> list[tuple[str, int]]:
    """(imported module, line) of every import in `source`; `from package import name` names
    the submodule when `package.name` is one of `modules`."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                child = f'{node.module}.{alias.name}'
                found.append((child if child in modules else node.module, node.lineno))
    return found


def scan(sources: dict[str, str]) -> tuple[list[str], dict[str, set[str]]]:
    """(violations, project import graph) of {module name: source}."""
    modules = set(sources)
    problems, graph = [], {name: set() for name in sources}
    for name, source in sources.items():
        layer = layer_of(name)
        for imported, line in imports_of(source, modules):
            top = imported.split('.')[0]
            where = f'{name}:{line} imports {imported}'
            if top in CONFINED and name not in CONFINED[top]:
                problems.append(f'{where} (only {sorted(CONFINED[top])} may)')
            if name.startswith('kinect_slam.') or name == 'kinect_slam':
                if top in ROS_PACKAGES or top == 'kinect_slam_ros':
                    problems.append(f'{where} (the library must run without ROS)')
            target = layer_of(imported)
            if target is None:
                continue
            if target not in ALLOWED[layer]:
                problems.append(f'{where} ({layer} may not import {target})')
            if imported in modules and imported != name:
                graph[name].add(imported)
    return problems, graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def project_sources() -> dict[str, str]:
    sources = {}
    for package in ('kinect_slam', 'kinect_slam_ros'):
        for path in sorted((ROOT / package).rglob('*.py')):
            sources[module_name(path, ROOT)] = path.read_text(encoding='utf-8')
    return sources


def test_every_module_has_a_layer():
    assert [name for name in project_sources() if layer_of(name) is None] == []


def test_the_layers_import_only_downwards_and_confine_their_libraries():
    problems, _ = scan(project_sources())
    assert problems == []


def test_no_import_cycle():
    _, graph = scan(project_sources())
    assert cycles(graph) == []


@pytest.mark.parametrize('sources, expected', [
    ({'kinect_slam.frontend.odometry': 'from kinect_slam.backend.pose_graph import Edge',
      'kinect_slam.backend.pose_graph': 'import gtsam'},
     ['kinect_slam.frontend.odometry:1 imports kinect_slam.backend.pose_graph (frontend may not '
      'import backend)']),
    ({'kinect_slam.mapping.mapper': 'def f():\n    import gtsam\n    import rclpy'},
     ["kinect_slam.mapping.mapper:2 imports gtsam (only ['kinect_slam.backend.bundle', "
      "'kinect_slam.backend.pose_graph'] may)",
      'kinect_slam.mapping.mapper:3 imports rclpy (the library must run without ROS)']),
    ({'kinect_slam.mapping': '', 'kinect_slam.mapping.dense': '',
      'kinect_slam.frontend.features': 'from kinect_slam.mapping import dense'},
     ['kinect_slam.frontend.features:1 imports kinect_slam.mapping.dense (frontend may not '
      'import mapping)']),
])
def test_the_scan_finds_what_breaks_the_rules(sources, expected):
    assert scan(sources)[0] == expected


def test_the_scan_finds_a_cycle_through_a_function_local_import():
    sources = {'kinect_slam.slam': 'from kinect_slam.io.map_store import save',
               'kinect_slam.io.map_store': 'def load():\n    from kinect_slam.slam import Slam'}
    problems, graph = scan(sources)
    assert problems == ['kinect_slam.io.map_store:2 imports kinect_slam.slam (io may not import '
                        'application)']
    assert cycles(graph) == [['kinect_slam.io.map_store', 'kinect_slam.slam']]


def test_a_run_imports_neither_open3d_nor_matplotlib(tmp_path):
    """What the code runs, not only what it names: `kinect-slam run` with loop closure, the map
    and every output but the optional mesh leaves open3d (0.6 s of imports, its GICP computed by
    the native helper, the cloud written with numpy), matplotlib (the report processes draw)
    and scipy.spatial (0.3-0.5 s; the floor's neighbours found with numpy) out of the run's
    process."""
    import subprocess
    import sys
    script = ('import sys\nfrom kinect_slam.cli import main\n'
              f'code = main(["run", "synthetic", "--max-frames", "4", "--out", {str(tmp_path)!r},'
              ' "-q"])\n'
              'print(code, *sorted(m for m in ("open3d", "matplotlib", "scipy.spatial")\n'
              '                    if m in sys.modules))\n')
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert done.stdout.split()[-1:] == ['0'], done.stdout + done.stderr
    for name in ('cloud.ply', 'map.bt', 'report.html', 'trajectory.png', 'map/map.json'):
        assert (tmp_path / name).is_file(), name
