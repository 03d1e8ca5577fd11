"""Style and manifest checks: flake8 with the ROS 2 line length, pep257 (ament_pep257, as
ros2/examples runs it), and both package.xml files."""

import ast
import pathlib
import subprocess
import sys

from ament_pep257.main import main as pep257_main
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


# The ament convention's ignore list (D100-D107: a docstring on everything; D203, D212,
# D404), plus what this project writes otherwise: the summary starts on the first line, as
# PEP 257 shows it (D213); it says what a function gives rather than an imperative (D401);
# it may wrap onto a second line (D205, D209, D400, D415); its first word may be an
# identifier such as LeRobot or torch (D403 would capitalise it).
PEP257_IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107', 'D203',
                 'D212', 'D404', 'D205', 'D209', 'D213', 'D400', 'D401', 'D403', 'D415']


def test_pep257_clean(capsys):
    status = pep257_main(argv=['--ignore', *PEP257_IGNORE, '--', *(
        str(ROOT / name) for name in ('fidel_ros', 'test', 'benchmarks', 'scripts', 'launch',
                                      'setup.py'))])
    output = capsys.readouterr()
    problems = [line for line in (output.out + output.err).splitlines() if ': D' in line]
    assert status == 0 and not problems, 'pep257 found problems:\n' + '\n'.join(problems)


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
