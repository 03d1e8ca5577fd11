"""A memory of one camera built before memories could hold several (format version 1)
loads and decides exactly as it did: replayed today, the rows it gave then, but for the
latency (test/data/memory_v1/make_fixture.py says how the files were made)."""

import csv
from pathlib import Path

import pytest

from fidel_ros.core.memory.file import load_memory, ONE_CAMERA_VERSION
from fidel_ros.tools.cli import main

DATA = Path(__file__).resolve().parents[1] / 'data' / 'memory_v1'


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return [{k: v for k, v in row.items() if k != 'latency_ms'}
                for row in csv.DictReader(handle)]


def test_an_old_memory_loads_as_one_camera():
    memory = load_memory(DATA / 'memory_v1.safetensors')
    assert memory.camera_names == ('camera',)  # named after its topic, /camera/image_raw
    assert memory.first.image_size == (64, 64) and memory.first.metadata['image_topic'] == \
        '/camera/image_raw'
    assert ONE_CAMERA_VERSION == 1


@pytest.mark.parametrize('extra, expected', [([], 'scores.csv'),
                                             (['--joint-topic', '/none'],
                                              'scores_without_joints.csv')])
def test_an_old_memory_decides_exactly_as_before(tmp_path, extra, expected):
    out = tmp_path / 'out'
    assert main(['replay', str(DATA / 'episode_v1'), '--memory',
                 str(DATA / 'memory_v1.safetensors'), '-o', str(out), '--compare-rules',
                 '--quiet', '--device', 'cpu', *extra]) == 0
    got = _rows(out / 'episode_v1' / 'scores.csv')
    assert len(got) == 16 and got == _rows(DATA / expected)
