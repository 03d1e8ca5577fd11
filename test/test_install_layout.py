"""The install layout, found the way `ros2 run` finds executables, and their --help."""

import os
import pathlib
import subprocess

from ament_index_python.packages import get_package_prefix, get_package_share_directory
import pytest

EXECUTABLES = ['monitor', 'stop_bridge', 'play', 'fidel']


def executable_path(name: str) -> pathlib.Path:
    # ros2run: <prefix of the package>/lib/<package>/<executable>
    return pathlib.Path(get_package_prefix('fidel_ros')) / 'lib' / 'fidel_ros' / name


@pytest.mark.parametrize('name', EXECUTABLES)
def test_executable_installed_where_ros2_run_looks(name):
    path = executable_path(name)
    assert path.is_file(), f'{path} missing: run make setup'
    assert os.access(path, os.X_OK)


@pytest.mark.parametrize('name', EXECUTABLES)
def test_help_exits_zero_and_describes_itself(name):
    result = subprocess.run([str(executable_path(name)), '--help'], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.lower().startswith('usage:')
    assert len(result.stdout.splitlines()) > 3
    assert 'Traceback' not in result.stderr


def test_package_share_has_manifest_and_config():
    share = pathlib.Path(get_package_share_directory('fidel_ros'))
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'monitor.yaml').is_file()


def test_fidel_msgs_interfaces_are_indexed():
    share = pathlib.Path(get_package_share_directory('fidel_msgs'))
    assert (share / 'msg' / 'AnomalyScore.msg').is_file()
    assert (share / 'msg' / 'FailureEvent.msg').is_file()


def test_research_studies_are_not_installed():
    # benchmarks/ is run from the checkout; the built distribution holds fidel_ros only.
    egg_info = pathlib.Path(__file__).resolve().parents[1] / 'build' / 'fidel_ros' / \
        'fidel_ros.egg-info'
    assert (egg_info / 'top_level.txt').read_text().split() == ['fidel_ros']
    sources = (egg_info / 'SOURCES.txt').read_text().splitlines()
    assert any(s.startswith('fidel_ros/core/') for s in sources)
    assert not [s for s in sources if s.startswith('benchmarks/')]
