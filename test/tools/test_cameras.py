"""Several cameras, one guarantee (issue 27), the tools' side: a memory of two cameras built
from two-camera bags, saved and loaded; replay with two --image-topic decides exactly as the
pipeline fed the same frame sets; scores.csv, the plot and the VLM request name each camera;
fidel calibrate recalibrates the one band."""

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from fidel_ros.core.detection.conformal import band_quantile
from fidel_ros.core.memory.file import load_memory, MemoryFileError, save_memory
from fidel_ros.core.detection.threshold_state import calibration_from_state
from fidel_ros.io.episodes import find_episodes
from fidel_ros.io.results import camera_columns
from fidel_ros.runtime.decision import DecisionPath
from fidel_ros.runtime.pipeline import FrameSizeError, OnlinePipeline, PipelineError
from fidel_ros.semantic import build_judge_prompt
from fidel_ros.sim.toy_scenarios import generate_toy_scenarios
from fidel_ros.tools.cameras import FrameSets, memory_inputs
from fidel_ros.tools.cli import main

TOPICS = ['--image-topic', 'fixed=/camera/image_raw', '--image-topic', '/wrist/image_raw']
CAMERAS = ('fixed', 'wrist')


@pytest.fixture(scope='module')
def scenes(tmp_path_factory) -> Path:
    """Toy episodes with a fixed and a wrist camera: 8 demonstrations, a nominal test, a
    displaced object, and 4 slower runs of the policy."""
    out = tmp_path_factory.mktemp('two_cameras')
    generate_toy_scenarios(out, n_demos=8, seed=4, size=(48, 48), n_frames=16,
                           progress=False, wrist=True,
                           counts={'nominal': 1, 'displaced_object': 1, 'slower': 4})
    return out


@pytest.fixture(scope='module')
def memory_path(scenes: Path) -> Path:
    path = scenes / 'memory.safetensors'
    assert main(['build-memory', str(scenes / 'demos'), '-o', str(path), *TOPICS,
                 '--encoder', 'random-resnet', '--alpha', '0.25', '--task', 'toy',
                 '--quiet', '--device', 'cpu']) == 0
    return path


def _tests(scenes: Path, kind: str) -> list[Path]:
    return sorted(p for p in (scenes / 'tests').iterdir() if p.name.endswith(kind))


def test_a_memory_of_two_cameras_is_built_saved_and_loaded(memory_path: Path, tmp_path):
    memory = load_memory(memory_path)
    assert memory.camera_names == CAMERAS
    fixed, wrist = memory.cameras
    assert (fixed.metadata['image_topic'], wrist.metadata['image_topic']) == \
        ('/camera/image_raw', '/wrist/image_raw')
    assert fixed.image_size == wrist.image_size == (48, 48)
    assert len(fixed.reference_frames) == len(wrist.reference_frames) == memory.steps
    assert not torch.equal(fixed.mean, wrist.mean)  # each camera its own statistics
    thresholds, without = calibration_from_state(memory.calibration, memory.calibration_meta,
                                                 memory.camera_names)
    assert thresholds.names == CAMERAS and without is not None and without.names == CAMERAS
    assert 'wrist/time' in thresholds.fused_scales and 'joint' in thresholds.fused_scales
    # A round trip keeps every camera's part.
    again = load_memory(save_memory(memory, tmp_path / 'again.safetensors'))
    for a, b in zip(memory.cameras, again.cameras):
        assert (a.name, a.metadata, a.reference_frames) == (b.name, b.metadata,
                                                            b.reference_frames)
        assert torch.equal(a.mean, b.mean) and torch.equal(a.std, b.std)


def test_a_mismatched_camera_part_is_refused_naming_the_camera(memory_path: Path, tmp_path,
                                                               monkeypatch):
    from fidel_ros.core.memory import file
    memory = load_memory(memory_path)
    memory.camera('wrist').std = memory.camera('wrist').std[:, :-1]
    with pytest.raises(MemoryFileError, match="camera 'wrist': std has shape"):
        save_memory(memory, tmp_path / 'refused.safetensors')
    # Written anyway (checksum valid), it is refused on loading, naming the camera.
    monkeypatch.setattr(file, 'validate_memory', lambda memory: None)
    bad = save_memory(memory, tmp_path / 'bad.safetensors')
    monkeypatch.undo()
    with pytest.raises(MemoryFileError, match="camera 'wrist': std has shape"):
        load_memory(bad)


def _without(src: Path, dst: Path, drop=lambda key: False, header=lambda h: None) -> Path:
    """A copy of a memory file without the tensors ``drop`` picks, its header changed by
    ``header``, rehashed (as if the project's save code had written it)."""
    import json
    from safetensors import safe_open
    from safetensors.torch import save_file
    from fidel_ros.core.memory.file import tensors_checksum
    with safe_open(str(src), framework='pt') as handle:
        meta = dict(handle.metadata())
        tensors = {k: handle.get_tensor(k) for k in handle.keys() if not drop(k)}
    parsed = json.loads(meta['fidel'])
    header(parsed)
    meta['fidel'] = json.dumps(parsed)
    meta['sha256'] = tensors_checksum(tensors, meta['fidel'])
    save_file(tensors, str(dst), metadata=meta)
    return dst


@pytest.mark.parametrize('drop, header, reason', [
    (lambda k: k.startswith('cameras.wrist.'), lambda h: None,
     "lacks the 'cameras.wrist.reference_jpeg' and 'cameras.wrist.reference_offsets' tensors"),
    (lambda k: k.startswith('calibration.camera.wrist.'), lambda h: None,
     "camera 'wrist': calibration lacks time.mean"),
    (lambda k: False, lambda h: h['calibration_meta'].pop('cameras'),
     'a calibration of one camera for the 2 cameras fixed, wrist'),
    (lambda k: False, lambda h: h['metadata']['cameras'].reverse(),
     "a calibration of the cameras ['fixed', 'wrist'] for the memory's ['wrist', 'fixed']"),
], ids=['tensors', 'calibration', 'calibration of one camera', 'cameras reordered'])
def test_a_memory_missing_a_cameras_part_is_refused_naming_the_camera(
        memory_path: Path, tmp_path, drop, header, reason):
    """Once 'lacks the reference frame tensors' (which camera's?), a long list of calibration
    keys without the camera, or, for a calibration of other cameras, an error from the
    pipeline naming no file."""
    bad = _without(memory_path, tmp_path / 'bad.safetensors', drop, header)
    with pytest.raises(MemoryFileError) as info:
        load_memory(bad)
    message = str(info.value)
    assert reason in message and str(bad) in message and 'rebuild' in message, message


def test_a_frame_of_the_wrong_size_names_its_camera(memory_path: Path):
    pipeline = OnlinePipeline.from_memory_file(str(memory_path), device='cpu')
    assert pipeline.cameras == CAMERAS and pipeline.image_size('wrist') == (48, 48)
    good = np.zeros((48, 48, 3), np.uint8)
    with pytest.raises(FrameSizeError, match="frame of camera 'wrist' is 40x48") as info:
        pipeline.process({'fixed': good, 'wrist': np.zeros((48, 40, 3), np.uint8)})
    assert info.value.camera == 'wrist'
    with pytest.raises(PipelineError, match='missing wrist'):
        pipeline.process({'fixed': good})
    with pytest.raises(PipelineError, match='give a frame set'):
        pipeline.process(good)


def test_replay_with_two_topics_decides_as_the_pipeline_fed_the_same_frame_sets(
        scenes: Path, memory_path: Path, tmp_path):
    episode = _tests(scenes, 'displaced_object')[0]
    out = tmp_path / 'out'
    assert main(['replay', str(episode), '--memory', str(memory_path), '-o', str(out),
                 *TOPICS, '--quiet', '--device', 'cpu']) == 0
    with (out / episode.name / 'scores.csv').open() as handle:
        rows = list(csv.DictReader(handle))
    # The pipeline fed the bag's frame sets, paired by the same rule.
    pipeline = OnlinePipeline.from_memory_file(str(memory_path), device='cpu')
    path = DecisionPath(pipeline)
    memory = pipeline.memory
    inputs, _ = memory_inputs(memory)
    source = find_episodes([episode])[0]
    frame_sets = FrameSets(source, inputs, '/joint_states', 0.02)
    expected = []
    for frame_set in frame_sets:
        first = next(iter(frame_set.frames.values()))
        decision = path.step({n: f.rgb for n, f in frame_set.frames.items()}, first.joints,
                             first.stamp_ns)
        expected.append(decision)
    assert frame_sets.unpaired == 0 and len(rows) == len(expected) == 16
    for row, decision in zip(rows, expected):
        result = decision.result
        assert float(row['score']) == result.score and float(row['threshold']) == \
            result.threshold
        assert int(row['anomaly']) == result.anomaly
        assert int(row['failure']) == decision.failure
        for part in result.cameras:
            assert float(row[f'{part.camera}/transport_cost']) == part.transport_cost
    # Each camera's columns; the crossing channel names its camera.
    assert set(camera_columns(CAMERAS)) <= set(rows[0])
    channels = {row['channel'] for row in rows if row['channel']}
    assert channels and all(c in ('joint', 'regress') or c.split('/')[0] in CAMERAS
                            for c in channels)
    # The plot shows each camera's first-alarm frame, heatmap and reference: a strip each
    # (300 pixels high) under the curve.
    from fidel_ros.tools.plots import plot_episode
    assert any(r['anomaly'] == '1' for r in rows)
    curve = plot_episode(tmp_path / 'curve.png', [0, 1], [0.0, 1.0])
    height = Image.open(out / episode.name / 'plot.png').size[1]
    assert height == Image.open(curve).size[1] + 2 * 300


def test_two_cameras_replay_alike_in_processes_and_on_video(scenes: Path,
                                                            memory_path: Path, tmp_path):
    """--jobs 2 gives a serial run's rows; --video shows the cameras side by side."""
    from fidel_ros.io.results import read_results
    episodes = [str(p) for p in sorted((scenes / 'tests').iterdir())[:2]]
    serial, parallel = tmp_path / 'serial', tmp_path / 'parallel'
    assert main(['replay', *episodes, '--memory', str(memory_path), '-o', str(serial),
                 '--quiet', '--device', 'cpu', '--video']) == 0
    assert main(['replay', *episodes, '--memory', str(memory_path), '-o', str(parallel),
                 '--quiet', '--device', 'cpu', '--jobs', '2']) == 0
    one, two = read_results(serial / 'scores.csv'), read_results(parallel / 'scores.csv')
    for column in ('score', 'threshold', 'anomaly', 'wrist/transport_cost', 'channel'):
        np.testing.assert_array_equal(one[column], two[column])
    import av
    with av.open(str(serial / Path(episodes[0]).name / 'heatmap.mp4')) as container:
        stream = container.streams.video[0]
        assert stream.width == 2 * stream.height  # the two 48x48 views side by side


def test_the_vlm_request_shows_every_camera_labelled(memory_path: Path, scenes: Path):
    pipeline = OnlinePipeline.from_memory_file(str(memory_path), device='cpu')
    path = DecisionPath(pipeline)
    inputs, _ = memory_inputs(pipeline.memory)
    source = find_episodes(_tests(scenes, 'displaced_object'))[0]
    requests = []
    for frame_set in FrameSets(source, inputs, '/joint_states', 0.02):
        first = next(iter(frame_set.frames.values()))
        decision = path.step({n: f.rgb for n, f in frame_set.frames.items()}, first.joints,
                             first.stamp_ns)
        if decision.request is not None:
            requests.append((decision, {n: f.rgb for n, f in frame_set.frames.items()}))
    decision, frames = requests[0]
    request = decision.request
    assert request.camera == 'fixed' and [c.camera for c in request.other_cameras] == ['wrist']
    wrist = request.other_cameras[0]
    np.testing.assert_array_equal(wrist.current_rgb, frames['wrist'])
    np.testing.assert_array_equal(wrist.reference_rgb, pipeline.reference_frame(
        decision.result.memory_step, 'wrist'))
    assert wrist.heatmap_rgb is decision.overlays['wrist']
    prompt = build_judge_prompt(request)
    text = ''.join(p for p in prompt.parts if isinstance(p, str))
    images = [p for p in prompt.parts if isinstance(p, np.ndarray)]
    assert len(images) == 6  # reference, current and heatmap of each camera
    for camera in CAMERAS:
        assert f'reference of camera {camera}' in text and f'current: camera {camera} now' \
            in text and f'heatmap overlay of camera {camera}' in text
        # what the detector measured, per camera: which camera saw the change
        assert f'{camera}/visual ' in request.evidence and f'{camera}/place ' in request.evidence
    assert request.evidence in text


def test_calibrate_recalibrates_the_one_band_on_two_camera_runs(scenes: Path,
                                                                memory_path: Path, tmp_path,
                                                                capsys):
    out = tmp_path / 'runs.safetensors'
    runs = _tests(scenes, 'slower')
    assert main(['calibrate', str(memory_path), *map(str, runs), '-o', str(out), '--quiet',
                 '--device', 'cpu']) == 0
    assert 'calibrated on 4 successful runs of the policy' in capsys.readouterr().out
    before, after = load_memory(memory_path), load_memory(out)
    assert after.camera_names == CAMERAS
    demo, _ = calibration_from_state(before.calibration, before.calibration_meta, CAMERAS)
    band, without = calibration_from_state(after.calibration, after.calibration_meta, CAMERAS)
    assert band.band_source == without.band_source == 'runs' and band.n_b == 4
    assert band.fused_scales == demo.fused_scales
    assert band.h_fused == max(band_quantile(band.fused_stats_b, 0.25), demo.h_fused)
    assert band.h_fused >= demo.h_fused  # never below the demonstrations'
    for camera in CAMERAS:
        assert torch.equal(before.camera(camera).mean, after.camera(camera).mean)
    pipeline = OnlinePipeline.from_memory_file(str(out), device='cpu')
    assert pipeline.thresholds.h_fused == band.h_fused
    assert pipeline.band_source == '4 successful runs of the policy (fidel calibrate)'


def _without_frames_of(bag: Path, topic: str, out: Path) -> Path:
    """A copy of ``bag`` whose ``topic`` is recorded but holds no message (a camera that
    published nothing)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from fidel_ros.io.bags import typestore
    with Reader(bag) as reader, Writer(out, version=9,
                                       storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=typestore())
                       for c in reader.connections}
        for connection, stamp_ns, raw in reader.messages():
            if connection.topic != topic:
                writer.write(connections[connection.id], stamp_ns, raw)
    return out


def test_a_camera_without_a_frame_is_named_in_the_error(scenes: Path, memory_path: Path,
                                                        tmp_path, capsys):
    """replay once said 'the recording holds no image frame' of a bag with frames of the
    first camera and none of the second; calibrate said '0 skipped: []'."""
    runs = _tests(scenes, 'slower')
    silent = _without_frames_of(runs[0], '/wrist/image_raw', tmp_path / 'silent_wrist')
    says = 'camera wrist: no decodable frame in the recording (topic /wrist/image_raw)'
    assert main(['replay', str(silent), '--memory', str(memory_path), '-o',
                 str(tmp_path / 'out'), '--quiet', '--device', 'cpu']) == 1
    err = capsys.readouterr().err
    error = [line for line in err.splitlines() if 'error:' in line]
    assert len(error) == 1 and 'episode silent_wrist scored no frame' in error[0], err
    assert says in error[0] and 'holds no image frame' not in err
    assert main(['calibrate', str(memory_path), *map(str, runs[1:]), str(silent), '-o',
                 str(tmp_path / 'runs.safetensors'), '--quiet', '--device', 'cpu']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'run silent_wrist' in err and says in err, err
    assert not (tmp_path / 'runs.safetensors').exists()
