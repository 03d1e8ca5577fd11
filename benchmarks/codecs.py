r"""Compressed video against raw frames: what storage does to scores, and a remedy.

The same toy episodes are stored three ways, as users have them: raw ROS 2 bags
(sensor_msgs/Image), bags of JPEG CompressedImage, and a LeRobot v2.1 dataset of video
(AV1 with SVT-AV1 at LeRobot's defaults: crf 30, g 2, yuv420p; H.264 where the PyAV build
has no AV1 encoder). A memory is built from each storage's demonstrations and scored, through
the real readers and the online pipeline, on each storage's test episodes, with and without a
domain step before the encoder (``--domain``). Reported per memory/query pair: frame AUROC,
the fraction of nominal frames flagged (cp_space), nominal test episodes with an alarm, and
the median score of nominal frames.

    nice -n 10 python -m benchmarks.codecs -o /tmp/codec_study \
        --domains none blur:1 blur:2 jpeg:75
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time
from typing import Any, Sequence, cast

import av
import av.video.stream
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from fidel_ros.tools.build import build_memory_from_sources
from fidel_ros.io.bags import write_episode_bag
from fidel_ros.io.episodes import find_episodes
from fidel_ros.io.storage import describe, episode_storage, storage_mismatch
from fidel_ros.core.encoders.backbones import build_encoder
from fidel_ros.core.encoders.encoder import Encoder
from fidel_ros.runtime.pipeline import OnlinePipeline
from fidel_ros.sim.toy import JOINT_NAMES, make_episode
from benchmarks.scenarios import CachingEncoder, score_metrics

RATE_HZ = 10
START_NS = 1_735_689_600 * 10**9
CAMERA = 'observation.images.front'
TEST_KINDS = (None, 'foreign_object', None, 'light_change', None, 'displaced_object', None,
              'put_back')
STORAGES = ('raw', 'jpeg', 'video')


def video_codec() -> str:
    """LeRobot's default encoder (SVT-AV1) where PyAV has it, else H.264."""
    for name in ('libsvtav1', 'libx264'):
        try:
            av.codec.Codec(name, 'w')
            return name
        except (av.codec.codec.UnknownCodecError, ValueError):
            continue
    return 'mpeg4'


def write_lerobot_video(root: Path, episodes: Sequence[Any], codec: str, task: str) -> Path:
    """A LeRobot v2.1 dataset (one camera as video, the joints as observation.state)."""
    h, w = episodes[0].frames.shape[1:3]
    codec_name = {'libsvtav1': 'av1', 'libx264': 'h264'}.get(codec, codec)
    features = {
        CAMERA: {'dtype': 'video', 'shape': [h, w, 3], 'names': ['height', 'width', 'channels'],
                 'info': {'video.codec': codec_name, 'video.pix_fmt': 'yuv420p',
                          'video.fps': RATE_HZ, 'video.height': h, 'video.width': w}},
        'observation.state': {'dtype': 'float32', 'shape': [len(JOINT_NAMES)],
                              'names': list(JOINT_NAMES)},
        'timestamp': {'dtype': 'float32', 'shape': [1], 'names': None},
    }
    for name in ('frame_index', 'episode_index', 'index', 'task_index'):
        features[name] = {'dtype': 'int64', 'shape': [1], 'names': None}
    (root / 'meta').mkdir(parents=True)
    (root / 'meta' / 'info.json').write_text(json.dumps({
        'codebase_version': 'v2.1', 'fps': RATE_HZ, 'chunks_size': 1000,
        'total_episodes': len(episodes),
        'data_path': 'data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet',
        'video_path': 'videos/chunk-{episode_chunk:03d}/{video_key}/'
                      'episode_{episode_index:06d}.mp4',
        'features': features}))
    (root / 'meta' / 'tasks.jsonl').write_text(json.dumps({'task_index': 0, 'task': task}))
    lines, start = [], 0
    for e, episode in enumerate(episodes):
        n = len(episode.frames)
        lines.append(json.dumps({'episode_index': e, 'tasks': [task], 'length': n}))
        data = root / 'data' / 'chunk-000' / f'episode_{e:06d}.parquet'
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({
            'observation.state': [list(map(float, j)) for j in episode.joints],
            'timestamp': pa.array([i / RATE_HZ for i in range(n)], pa.float32()),
            'frame_index': list(range(n)), 'episode_index': [e] * n,
            'index': list(range(start, start + n)), 'task_index': [0] * n}), data)
        start += n
        video = root / 'videos' / 'chunk-000' / CAMERA / f'episode_{e:06d}.mp4'
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), 'w', format='mp4') as container:
            stream = container.add_stream(codec, rate=RATE_HZ)
            assert isinstance(stream, av.video.stream.VideoStream)
            stream.width, stream.height, stream.pix_fmt = w, h, 'yuv420p'
            stream.options = {'crf': '30', 'g': '2'}
            for rgb in episode.frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, 'rgb24')):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
    (root / 'meta' / 'episodes.jsonl').write_text('\n'.join(lines) + '\n')
    return root


def write_study_data(out: Path, n_demos: int, size: int, n_frames: int, jpeg_quality: int,
                     codec: str) -> dict[str, Any]:
    """Render the episodes once and store them raw, as JPEG bags and as a video dataset."""
    demos = [make_episode(i, n_frames=n_frames, size=(size, size)) for i in range(n_demos)]
    tests = [make_episode(1000 + i, n_frames=n_frames, anomaly=kind, size=(size, size))
             for i, kind in enumerate(TEST_KINDS)]
    period = int(1e9 / RATE_HZ)
    for split, episodes in (('demos', demos), ('tests', tests)):
        for i, episode in enumerate(episodes):
            frames = [(START_NS + k * period, rgb, j)
                      for k, (rgb, j) in enumerate(zip(episode.frames, episode.joints))]
            name = f'episode_{i:06d}'
            write_episode_bag(out / 'raw' / split / name, frames, joint_names=JOINT_NAMES)
            write_episode_bag(out / 'jpeg' / split / name, frames, joint_names=JOINT_NAMES,
                              compressed=True, jpeg_quality=jpeg_quality)
        write_lerobot_video(out / 'video' / split, episodes, codec, demos[0].task)
    labels = {f'episode_{i:06d}': np.asarray(e.anomaly_labels, bool) for i, e in
              enumerate(tests)}
    return {'labels': labels, 'kinds': [k or 'nominal' for k in TEST_KINDS]}


def _sources(out: Path, storage: str, split: str) -> list:
    return find_episodes([out / storage / split])


def _short(name: str) -> str:
    return name.rsplit('/', 1)[-1]


def run_pair(pipeline: OnlinePipeline, sources: list, labels: dict[str, np.ndarray],
             kinds: list[str]) -> dict[str, Any]:
    scores, truth, flags = [], [], []
    alarms = 0
    for source, kind in zip(sources, kinds):
        pipeline.reset()
        episode = source.open(camera=CAMERA)
        flagged = []
        for frame in episode:
            result = pipeline.process(frame.rgb, frame.joints, frame.stamp_ns)
            scores.append(result.score)
            flagged.append(bool(result.anomaly))
        label = labels[_short(source.name)][:len(flagged)]
        truth.append(label)
        flags.append(np.array(flagged))
        alarms += kind == 'nominal' and any(flagged)
    y, s, f = np.concatenate(truth), np.array(scores), np.concatenate(flags)
    return {'auroc': score_metrics(s, y)['auroc'], 'nominal_flagged': float(f[~y].mean()),
            'nominal_alarms': int(alarms), 'nominal_episodes': kinds.count('nominal'),
            'anomalous_flagged': float(f[y].mean()), 'median_nominal_score':
            float(np.median(s[~y]))}


def run_study(out: Path, domains: Sequence[str], n_demos: int = 14, size: int = 128,
              n_frames: int = 40, jpeg_quality: int = 75, alpha: float = 0.2,
              encoder_name: str = 'efficientnet-lite0') -> dict[str, Any]:
    torch.set_num_threads(1)
    codec = video_codec()
    started = time.monotonic()
    if not (out / 'data.json').is_file():
        info = write_study_data(out, n_demos, size, n_frames, jpeg_quality, codec)
        (out / 'data.json').write_text(json.dumps(
            {'kinds': info['kinds'], 'codec': codec,
             'labels': {k: v.astype(int).tolist() for k, v in info['labels'].items()}}))
    data = json.loads((out / 'data.json').read_text())
    labels = {k: np.array(v, bool) for k, v in data['labels'].items()}
    kinds = data['kinds']
    storage_of = {s: describe(episode_storage(_sources(out, s, 'tests')[0].open(camera=CAMERA)))
                  for s in STORAGES}
    report: dict[str, Any] = {'codec': data['codec'], 'jpeg_quality': jpeg_quality,
                              'storage': storage_of, 'pairs': []}
    for domain in domains:
        # CachingEncoder stands in for the Encoder it wraps (it delegates every attribute)
        encoder = cast(Encoder, CachingEncoder(build_encoder(encoder_name, domain=domain)))
        for memory_storage in STORAGES:
            memory, _ = build_memory_from_sources(
                _sources(out, memory_storage, 'demos'), encoder, steps=None, alpha=alpha,
                patch_fraction=0.05, mask_path=None, seed=0, task='toy', camera=CAMERA,
                progress=False)
            pipeline = OnlinePipeline(memory, encoder)
            for query_storage in STORAGES:
                queries = _sources(out, query_storage, 'tests')
                row = run_pair(pipeline, queries, labels, kinds)
                warned = storage_mismatch(memory.first.metadata.get('source_storage'),
                                          episode_storage(queries[0].open(camera=CAMERA)))
                row.update(domain=domain, memory=memory_storage, query=query_storage,
                           warned=warned is not None)
                report['pairs'].append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    report['seconds'] = round(time.monotonic() - started, 1)
    return report


def format_report(report: dict[str, Any]) -> str:
    lines = [f"storage: raw = {report['storage']['raw']}, jpeg = {report['storage']['jpeg']}, "
             f"video = {report['storage']['video']} (encoder {report['codec']})", '',
             '| domain step | memory | query | warned | frame AUROC | nominal frames flagged '
             '| nominal episodes with alarm | anomalous frames flagged | median nominal score |',
             '|---|---|---|---|---|---|---|---|---|']
    for r in report['pairs']:
        auroc = '-' if r['auroc'] is None else f"{r['auroc']:.3f}"
        lines.append(
            f"| {r['domain']} | {r['memory']} | {r['query']} | {'yes' if r['warned'] else 'no'}"
            f" | {auroc} | {r['nominal_flagged']:.2f} | {r['nominal_alarms']}/"
            f"{r['nominal_episodes']} | {r['anomalous_flagged']:.2f} | "
            f"{r['median_nominal_score']:.2f} |")
    lines.append(f"\n{report['seconds']} s")
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('-o', '--output', required=True, type=Path)
    parser.add_argument('--domains', nargs='+', default=['none', 'blur:1', 'blur:2', 'jpeg:75'])
    parser.add_argument('--demos', type=int, default=14)
    parser.add_argument('--size', type=int, default=128)
    parser.add_argument('--frames', type=int, default=40)
    parser.add_argument('--jpeg-quality', type=int, default=75)
    parser.add_argument('--encoder', default='efficientnet-lite0')
    args = parser.parse_args(argv)
    args.output.mkdir(parents=True, exist_ok=True)
    report = run_study(args.output, args.domains, n_demos=args.demos, size=args.size,
                       n_frames=args.frames, jpeg_quality=args.jpeg_quality,
                       encoder_name=args.encoder)
    (args.output / 'report.json').write_text(json.dumps(report, indent=1))
    print(format_report(report))
    return 0


if __name__ == '__main__':
    sys.exit(main())
