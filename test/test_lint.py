"""Style and manifest checks: flake8 with the ROS 2 line length, and both package.xml files."""

import ast
import pathlib
import subprocess
import sys

from catkin_pkg.package import parse_package

ROOT = pathlib.Path(__file__).resolve().parents[1]
ROS_PACKAGES_IMPORTED_AS = {
    'rclpy': 'rclpy', 'std_msgs': 'std_msgs', 'std_srvs': 'std_srvs',
    'sensor_msgs': 'sensor_msgs', 'diagnostic_msgs': 'diagnostic_msgs',
    'rosgraph_msgs': 'rosgraph_msgs', 'lifecycle_msgs': 'lifecycle_msgs',
    'fidel_msgs': 'fidel_msgs', 'ament_index_python': 'ament_index_python',
    'rcl_interfaces': 'rcl_interfaces', 'builtin_interfaces': 'builtin_interfaces',
    'rosidl_runtime_py': 'rosidl_runtime_py',
}


def test_flake8_clean():
    result = subprocess.run(
        [sys.executable, '-m', 'flake8', 'fidel_ros', 'test', 'benchmarks', 'scripts', 'setup.py'],
        cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, f'flake8 found problems:\n{result.stdout}{result.stderr}'


def test_fidel_ros_manifest():
    package = parse_package(str(ROOT / 'package.xml'))
    package.validate()
    assert package.name == 'fidel_ros'
    assert package.package_format == 3
    assert package.get_build_type() == 'ament_python'
    exec_depends = {dep.name for dep in package.exec_depends}
    imported = set()
    for path in (ROOT / 'fidel_ros').rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported.update(alias.name.split('.')[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                imported.add(node.module.split('.')[0])
    ros_imports = {ROS_PACKAGES_IMPORTED_AS[name] for name in imported
                   if name in ROS_PACKAGES_IMPORTED_AS}
    missing = ros_imports - exec_depends
    assert not missing, f'package.xml lacks <exec_depend> for imported ROS packages: {missing}'


def test_fidel_msgs_manifest_is_an_interface_package():
    package = parse_package(str(ROOT / 'msg_defs' / 'package.xml'))
    package.validate()
    assert package.name == 'fidel_msgs'
    assert package.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in {group.name for group in package.member_of_groups}
    assert 'rosidl_default_generators' in {dep.name for dep in package.buildtool_depends}
    assert 'rosidl_default_runtime' in {dep.name for dep in package.exec_depends}
    messages = sorted(p.name for p in (ROOT / 'msg_defs' / 'msg').glob('*.msg'))
    cmake = (ROOT / 'msg_defs' / 'CMakeLists.txt').read_text()
    for name in messages:
        assert f'msg/{name}' in cmake, f'{name} is not listed in msg_defs/CMakeLists.txt'


def test_core_does_not_import_ros():
    # The algorithm core must run without ROS; only fidel_ros/ros/ may import rclpy or messages.
    offenders = []
    for path in (ROOT / 'fidel_ros').rglob('*.py'):
        if 'ros' in path.relative_to(ROOT / 'fidel_ros').parts[:-1]:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name.split('.')[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module.split('.')[0]]
            offenders += [f'{path.relative_to(ROOT)}: {n}' for n in names
                          if n in ROS_PACKAGES_IMPORTED_AS and n != 'ament_index_python']
    assert not offenders, offenders
