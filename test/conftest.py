"""Shared pytest fixtures: an isolated DDS domain per test and small memories on toy scenes."""

import os

import pytest

from ros_helpers import next_domain_id


def _fresh_domain_id() -> int:
    # One sequence for every test of the session (ros_helpers'), so a fixture's domain never
    # meets the domain another test took from a second counter.
    return next_domain_id()


@pytest.fixture(scope='session', autouse=True)
def fidel_cache_dir(tmp_path_factory):
    """Exported encoder graphs go to a temporary cache, so tests leave nothing in ~/.cache
    (child processes inherit the variable)."""
    path = tmp_path_factory.mktemp('fidel_cache')
    previous = os.environ.get('FIDEL_CACHE_DIR')
    os.environ['FIDEL_CACHE_DIR'] = str(path)
    yield path
    if previous is None:
        os.environ.pop('FIDEL_CACHE_DIR', None)
    else:
        os.environ['FIDEL_CACHE_DIR'] = previous


@pytest.fixture(autouse=True)
def ros_home(tmp_path_factory, monkeypatch):
    """Each test's own ROS_HOME (child processes inherit it): a monitor's failure latch file
    (failure_latch_file auto) never outlives its test into the next one's monitor."""
    path = tmp_path_factory.mktemp('ros_home')
    monkeypatch.setenv('ROS_HOME', str(path))
    return path


@pytest.fixture
def ros_env() -> dict:
    """Environment for child processes that talk DDS: localhost discovery, a fresh domain."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(_fresh_domain_id())
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture(scope='session')
def toy_scenarios(tmp_path_factory):
    """A small toy scenario set on disk: 12 demonstration bags, 5 test bags, labels.csv."""
    from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
    out = tmp_path_factory.mktemp('toy_scenarios')
    generate_toy_scenarios(out, n_demos=12, n_tests=5, seed=3, size=(96, 96), n_frames=24,
                           progress=False)
    return out


@pytest.fixture(scope='session')
def small_memory_path(toy_scenarios, tmp_path_factory):
    """A calibrated memory (alpha 0.25) built by `fidel build-memory` from the toy demos."""
    from fidel_ros.tools.cli import main
    path = tmp_path_factory.mktemp('memory') / 'toy_memory.safetensors'
    code = main(['build-memory', str(toy_scenarios / 'demos'), '-o', str(path),
                 '--alpha', '0.25', '--task', 'toy task', '--quiet', '--device', 'cpu'])
    assert code == 0
    return path
