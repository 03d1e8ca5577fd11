"""The failure latch and the file that keeps it across a restart of the monitor."""

import json
from pathlib import Path

import pytest

from fidel_ros.runtime.latch import default_latch_path, FailureLatch, LATCH_FORMAT, latch_path


def test_a_latch_confirmed_in_one_process_is_latched_in_the_next_until_reset(
        tmp_path: Path) -> None:
    path = tmp_path / 'state' / 'fidel.failure_latch.json'
    first = FailureLatch(path, '/robot/fidel')
    assert not first.restore() and not path.exists()
    assert first.check_writable() == '' and path.parent.is_dir()
    assert first.confirm(123, 'VLM: the cup fell') and path.is_file()
    assert not first.confirm(456, 'another')  # the rising edge only: the file keeps the first
    record = json.loads(path.read_text())
    assert record['format'] == LATCH_FORMAT and record['reason'] == 'VLM: the cup fell'
    assert record['stamp_ns'] == 123 and record['node'] == '/robot/fidel'
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left

    again = FailureLatch(path, '/robot/fidel')  # the monitor restarted
    assert again.restore() and again.failed and again.onset_stamp_ns == 123
    assert 'before this monitor started' in again.reason and 'the cup fell' in again.reason
    assert record['latched_at'] in again.reason
    again.reset()
    assert not again.failed and again.reason == '' and not path.exists()
    assert again.file_error == ''
    assert not FailureLatch(path).restore()  # reset: the next start is not latched


@pytest.mark.parametrize('content', [b'', b'{"format": "fidel-failure-latch/1"}',
                                     b'[1, 2]', b'\xff\xfe not json'])
def test_a_latch_file_that_cannot_be_read_latches_and_names_the_file(
        content: bytes, tmp_path: Path) -> None:
    path = tmp_path / 'latch.json'
    path.write_bytes(content)
    latch = FailureLatch(path)
    assert latch.restore() and latch.failed
    assert str(path) in latch.reason and 'cannot be read' in latch.reason
    latch.reset()
    assert not path.exists() and not latch.failed


def test_a_latch_file_that_cannot_be_written_is_reported_and_the_latch_holds(
        tmp_path: Path) -> None:
    """Its directory cannot be made (a file is in the way; root or not)."""
    blocker = tmp_path / 'state'
    blocker.write_text('a file, not a directory')
    latch = FailureLatch(blocker / 'latch.json')
    assert 'cannot be written' in latch.check_writable()  # said at start-up
    assert latch.confirm(1, 'anomaly (no VLM configured)') and latch.failed
    assert 'could not write the latch file' in latch.file_error
    assert str(blocker / 'latch.json') in latch.file_error
    assert latch.confirm(2, 'again') is False  # latched in this process all the same
    latch.reset()  # nothing to remove: not an error
    assert not latch.failed and latch.file_error == ''


def test_without_a_path_nothing_is_written(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    latch = FailureLatch(None)
    assert not latch.restore()
    assert latch.confirm(1, 'anomaly') and latch.failed and latch.reason == 'anomaly'
    latch.reset()
    assert not latch.failed and list(tmp_path.iterdir()) == []


def test_a_deliberate_stop_forgets_the_file_and_writes_it_no_more(tmp_path: Path) -> None:
    path = tmp_path / 'latch.json'
    latch = FailureLatch(path)
    assert latch.confirm(1, 'anomaly')
    latch.forget_file()
    assert latch.failed and not path.exists()  # latched still, in this process
    latch.reset()
    assert latch.confirm(2, 'a frame in flight while it stops') and not path.exists()


def test_the_setting_auto_is_under_ros_home_by_domain_and_name(tmp_path: Path) -> None:
    env = {'ROS_HOME': str(tmp_path), 'ROS_DOMAIN_ID': '7'}
    assert default_latch_path('/robot/arm/fidel', env) == \
        tmp_path / 'fidel' / 'domain_7' / 'robot.arm.fidel.failure_latch.json'
    assert latch_path('auto', '/fidel', env) == \
        tmp_path / 'fidel' / 'domain_7' / 'fidel.failure_latch.json'
    assert latch_path('auto', '/fidel', {}) == \
        Path.home() / '.ros' / 'fidel' / 'domain_0' / 'fidel.failure_latch.json'
    assert latch_path('', '/fidel', env) is None
    assert latch_path(str(tmp_path / 'x.json'), '/fidel', env) == tmp_path / 'x.json'
