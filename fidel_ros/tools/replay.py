"""`fidel replay`: the node's decision path over recorded episodes, frame by frame.

Replay runs the decision path the live node runs (`fidel_ros.runtime.decision`): the same
pipeline, VLM gate and failure latch; only its VLM worker is synchronous (the verdict is
part of the frame's decision, the cooldown runs on the frames' stamps) where the node's is
a thread.

Results are never half-written: each episode is written into OUT/.<episode>.partial/ and
swapped into OUT/<episode>/ when it is complete (replacing an earlier run's folder whole,
plots and videos included); OUT/manifest.json says which episodes are complete. SIGINT
and SIGTERM stop the run between two statements, flush what was written and mark it. One
replay writes an OUT at a time: a second is refused at once, naming the first
(`fidel_ros.io.results.OutputLock`).
"""

from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
import csv
import itertools
from dataclasses import asdict
import math
import multiprocessing
import multiprocessing.util
import os
from pathlib import Path
import shutil
import signal
import sys
import time
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from fidel_ros.core.memory.memory import Memory
from fidel_ros.runtime.settings import set_threads
from fidel_ros.core.memory.file import load_memory
from fidel_ros.errors import ToolError
from fidel_ros.io.episodes import EpisodeSource, find_episodes
from fidel_ros.io.labels import read_labels
from fidel_ros.io.lerobot import parse_episode_selection
from fidel_ros.io.results import (check_episode_names, check_output_overlap,
                                  MANIFEST_FORMAT, MANIFEST_FILE, OutputLock, publish_episode,
                                  RESULT_COLUMNS, result_row, ResultWriter, SCORES_FILE,
                                  staging_dir, write_json_atomic)
from fidel_ros.io.images import kind_refusal
from fidel_ros.io.storage import episode_storage, memory_frame_kind, storage_mismatch
from fidel_ros.runtime.decision import DecisionPath
from fidel_ros.runtime.channels import crossing_channel, frame_channels
from fidel_ros.runtime.factory import decision_path, load_pipeline, semantic_filter
from fidel_ros.runtime.frames import EpisodeStamps
from fidel_ros.runtime.joints import pair_nearest
from fidel_ros.runtime.pipeline import PipelineError
from fidel_ros.runtime.settings import SETTING
from fidel_ros.semantic import SemanticFilter, VlmOnlyBaseline
from fidel_ros.tools.cameras import (camera_label, CameraInput, first_camera_frame, FrameSets,
                                     memory_inputs, open_cameras)
from fidel_ros.tools.plots import (alarm_frame, AlarmFrame, annotate, plot_episode, preload,
                                   side_by_side, write_heatmap_video)
from fidel_ros.tools.replay_ray import RayReplay
from fidel_ros.tools.replay_settings import EpisodeReplay, ReplaySettings, ReplayTask
from fidel_ros.tools.signals import Interrupted, StopSignals

# How an episode's warning about frames in no frame set (several cameras) begins.
UNPAIRED_WARNING = 'frames in no frame set, not scored'


def _video_size(rgb: np.ndarray, min_width: int = 320) -> np.ndarray:
    """Small camera frames are enlarged (nearest neighbour) so the caption fits."""
    factor = max(1, math.ceil(min_width / rgb.shape[1]))
    return np.repeat(np.repeat(rgb, factor, axis=0), factor, axis=1) if factor > 1 else rgb


def replay_episode(path: DecisionPath, source: EpisodeSource, out_dir: Path, *,
                   cameras: Sequence[CameraInput], joint_topic: str, joint_slop_s: float,
                   frame_slop_s: float = float(SETTING['frame_slop_s'].default),
                   video: bool = False, baseline: VlmOnlyBaseline | None = None,
                   labels: dict | None = None, bag: bool = False,
                   progress: bool = True) -> EpisodeReplay:
    """Replay one episode; writes OUT/<episode>/scores.csv and plot.png (and the video).

    The memory's ``cameras`` are read as frame sets by the node's pairing rule within
    ``frame_slop_s`` (tools.cameras.FrameSets; frames in no frame set are counted). Everything
    is written to a staging folder first and moved to OUT/<episode>/ only once the episode
    is complete: an interrupted episode leaves the earlier results untouched.
    """
    frame_sets = FrameSets(source, cameras, joint_topic, frame_slop_s)
    episode = frame_sets.episode
    pipeline = path.pipeline
    memory = pipeline.memory
    several = len(pipeline.cameras) > 1
    # the node's rule: frames of another kind than the camera's memory are not scored
    frame_kinds = {c.name: memory_frame_kind(c) for c in memory.cameras}
    memory_joints = memory.joint_dim or 0
    joint_names = memory.metadata.get('joint_names') or None
    joint_reason = ['']  # why the last frame without a usable joint state had none
    episode_dir = staging_dir(out_dir, source.name)
    if episode_dir.exists():
        shutil.rmtree(episode_dir)
    episode_dir.mkdir(parents=True)
    path.reset()
    summary = EpisodeReplay(source.name)
    series: dict[str, list] = {k: [] for k in ('frame', 'score', 'threshold',
                                               'anomaly', 'failure', 'channel')}
    first_alarm: list[AlarmFrame] = []  # the plot shows each camera's frame, heatmap, reference
    latencies, baseline_rows = [], []
    stamps = EpisodeStamps()
    if baseline is not None:
        baseline.reset()
    bar = tqdm(total=len(frame_sets), desc=source.name, unit='frame', disable=not progress,
               leave=False)
    output_bag = None
    if bag:
        from fidel_ros.io.output_bag import OutputBag  # rosbags writer: only with --bag
        bag_path = episode_dir / 'output_bag'
        if bag_path.exists():
            shutil.rmtree(bag_path)
        output_bag = OutputBag(bag_path)

    def scored_frames():
        """Score the episode frame set by frame set; yields the captioned overlays."""
        writer = ResultWriter(episode_dir / SCORES_FILE, pipeline.cameras if several else ())
        with writer as rows:
            for frame_set in frame_sets:
                frame = first_camera_frame(frame_set)
                bar.update(1)
                refusal = next((f'{camera_label(name, several)}{reason}'
                                for name, f in frame_set.frames.items()
                                if (reason := kind_refusal(frame_kinds[name],
                                                           (f.kind, f.encoding)))), None)
                if refusal is not None:  # of camera is skipped, never scored
                    summary.skipped += 1
                    summary.skip_reasons.append(f'frame {frame.index}: {refusal}')
                    continue
                joints = None
                if memory_joints:  # the node's rule: nearest in stamp within the slop, by name
                    paired = pair_nearest(frame.stamp_ns, frame.joint_state(), joint_slop_s,
                                          joint_names, memory_joints)
                    joints = paired.positions
                rgb = {name: f.rgb for name, f in frame_set.frames.items()}
                try:
                    decision = path.step(rgb, joints, frame.stamp_ns)
                except PipelineError as error:
                    summary.skipped += 1
                    summary.skip_reasons.append(f'frame {frame.index}: {error}')
                    continue
                result = decision.result
                stamps.add(frame.stamp_ns, frame.unstamped)  # the node's rule and count
                summary.vlm_calls += decision.verdict is not None
                if memory_joints and joints is None:
                    summary.without_joints += 1
                    joint_reason[0] = paired.reason
                channel = crossing_channel(pipeline.thresholds_for(joints), result)
                rows.write(result_row(source.name, frame.index, result, decision.failure,
                                      decision.verdict, channel))
                for key, value in (('frame', frame.index), ('score', result.score),
                                   ('threshold', result.threshold),
                                   ('anomaly', result.anomaly), ('failure', decision.failure),
                                   ('channel', channel)):
                    series[key].append(value)
                latencies.append(result.latency_s)
                if summary.first_anomaly is None and result.anomaly:
                    summary.first_anomaly = frame.index
                    first_alarm.extend(alarm_frame(
                        frame.index, rgb[name], path.overlay(decision, rgb, name),
                        result.memory_step, channel, memory.camera(name),
                        name if several else '') for name in pipeline.cameras)
                if summary.first_failure is None and decision.failure:
                    summary.first_failure = frame.index
                if video or output_bag is not None:
                    for name in pipeline.cameras:
                        path.overlay(decision, rgb, name)
                if video:
                    caption = (f'#{frame.index} {result.score:.2f}/{result.threshold:.2f}'
                               f'{" ANOMALY" if result.anomaly else ""}'
                               f'{" FAILURE" if decision.failure else ""}')
                    tiles = [decision.overlays[name] for name in pipeline.cameras]
                    yield annotate(_video_size(side_by_side(tiles)), caption)
                if output_bag is not None:
                    output_bag.write(result, decision.failure, decision.overlay,
                                     frame.frame_id or 'camera', channel,
                                     frame_channels(pipeline.thresholds_for(joints), result))
                if baseline is not None:
                    answer = baseline.push(frame.rgb)
                    if answer is not None:
                        baseline_rows.append((frame.index, answer.verdict, answer.ok,
                                              answer.explanation))

    # Streamed: the video encoder pulls frames as they are scored, nothing is held.
    if video and len(frame_sets):
        frames = scored_frames()
        first = next(frames, None)
        # every frame skipped: no video, and the episode says why (it scored no frame)
        if first is not None:
            write_heatmap_video(episode_dir / 'heatmap.mp4', itertools.chain([first], frames),
                                fps=10)
    else:
        for _ in scored_frames():
            pass
    bar.close()
    if output_bag is not None:
        output_bag.close()
    summary.frames = len(series['frame'])
    summary.frames_total = len(frame_sets)
    summary.skipped += frame_sets.skipped
    summary.skip_reasons += frame_sets.skip_reasons
    summary.unpaired = frame_sets.unpaired
    summary.mean_latency_ms = float(np.mean(latencies) * 1e3) if latencies else math.nan
    summary.stamps_zero, summary.stamps_repeated, summary.stamps_backwards = \
        stamps.zero, stamps.repeated, stamps.backwards
    if frame_sets.unpaired:
        summary.warnings.append(f'{UNPAIRED_WARNING}: '
                                + '; '.join(frame_sets.unpaired_reasons())
                                + ' (--frame-slop-s; docs/method.md, step 14)')
    if stamps.zero or stamps.repeated or stamps.backwards:
        summary.warnings.append(_stamp_warning(summary))
    if summary.without_joints:
        summary.warnings.append(_joint_warning(episode, joint_topic, summary.without_joints,
                                               summary.frames, joint_reason[0]))
    episode_labels = labels.get(source.name) if labels else None
    plot_episode(episode_dir / 'plot.png', frames=np.array(series['frame']),
                 scores=np.array(series['score']), threshold=np.array(series['threshold']),
                 anomaly_flags=np.array(series['anomaly'], dtype=bool),
                 failure_flags=np.array(series['failure'], dtype=bool),
                 labels=episode_labels, title=source.name, rule=pipeline.threshold_rule,
                 channels=series['channel'],
                 first_alarm=(first_alarm if several else first_alarm[0]) if first_alarm
                 else None)
    if baseline is not None:
        with (episode_dir / 'vlm_baseline.csv').open('w', newline='') as handle:
            writer = csv.writer(handle)
            writer.writerow(['frame', 'verdict', 'ok', 'explanation'])
            writer.writerows(baseline_rows)
    publish_episode(episode_dir, out_dir / source.name)
    return summary


def _joint_warning(episode: Any, joint_topic: str, without: int, scored: int,
                   reason: str) -> str:
    """One line: the memory has joint states, frames of this episode were scored without."""
    consequence = ('scored on the image alone (the band calibrated for frames without joint '
                   'states), which follows the robot less closely')
    if not getattr(episode, 'has_joints', True):
        state_key = getattr(episode, 'state_key', None)
        if state_key is not None:  # a LeRobot episode
            lacks = f'the dataset has no joint state feature {state_key!r} (--state-key)'
        else:
            others = getattr(episode, 'joint_topics', [])
            lacks = f'the bag has no joint state topic {joint_topic!r}' + (
                f' (its JointState topics: {", ".join(others)}; pass --joint-topic)'
                if others else ' (nor any JointState topic)')
        return (f'the memory was built with joint states but {lacks}: its {scored} frames '
                f'are {consequence}')
    return (f'{without} of {scored} frames without a usable joint state (last: {reason}): '
            f'those are {consequence}')


def _stamp_warning(summary: EpisodeReplay) -> str:
    """One line: frames scored on stamps that were zero, repeated or went backwards."""
    counts = [f'{n} {what}' for n, what in (
        (summary.stamps_zero, 'with a zero header stamp (their time in the bag stands in)'),
        (summary.stamps_repeated, "with the previous frame's stamp again"),
        (summary.stamps_backwards, "stamped before the previous frame")) if n]
    return (f'frames scored on irregular header stamps: {", ".join(counts)}; the live '
            'monitor treats them alike (docs/failure-modes.md)')


def _input_notes(memory: Memory, sources: list[EpisodeSource],
                 cameras: Sequence[CameraInput], joint_topic: str) -> list[str]:
    """Warnings about episodes whose cameras are stored unlike the memory's demonstrations
    (once each)."""
    domain = memory.first.encoder_config.get('domain')
    several = len(cameras) > 1
    notes: list[str] = []
    for source in sources:
        episodes = open_cameras(source, cameras, joint_topic)
        for camera in memory.cameras:
            note = storage_mismatch(camera.metadata.get('source_storage'),
                                    episode_storage(episodes[camera.name]), domain)
            line = f'warning: {camera_label(camera.name, several)}{note}'
            if note is not None and line not in notes:
                notes.append(line)
    return notes


def _write_combined(out_dir: Path, names: list[str]) -> None:
    """OUT/scores.csv: the rows of the given complete episodes, written atomically."""
    target = out_dir / SCORES_FILE
    tmp = target.with_name(f'.{SCORES_FILE}.tmp')
    with tmp.open('w', newline='') as out:
        header = None
        for name in names:
            file = out_dir / name / SCORES_FILE
            if not file.is_file():
                continue
            with file.open(newline='') as handle:
                first = handle.readline()
                if header is None:
                    header = first
                    out.write(first)
                shutil.copyfileobj(handle, out)
        if header is None:
            out.write(','.join(RESULT_COLUMNS) + '\r\n')
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, target)


def _manifest(memory: str, status: str, entries: dict[str, dict]) -> dict:
    return {'format': MANIFEST_FORMAT, 'version': 1, 'status': status,
            'memory': str(memory), 'updated': time.strftime('%Y-%m-%dT%H:%M:%S%z'),
            'episodes': entries}


def replay(episodes: Sequence[str | Path], settings: ReplaySettings, *, jobs: int = 1,
           ray_address: str | None = None, episode_selection: str | None = None,
           state_key: str = 'observation.state') -> int:
    """Replay recordings through the monitor's decision path into ``settings.output``;
    returns the exit status (0, or 1 when an episode scored no frame; 128 + N when signal N
    stopped it).

    ``settings`` are the node's settings (fidel_ros.runtime.settings.MonitorSettings: vlm_backend
    none, the default, is no VLM: every anomaly is a failure) and replay's own. ``jobs`` > 1
    scores episodes in that many one-thread processes. ``ray_address`` scores the episodes
    as Ray tasks (fidel_ros.tools.replay_ray): 'local' starts an instance of ``jobs`` CPUs
    (1: all of this machine's), else a cluster's address. ``episode_selection`` and
    ``state_key`` pick LeRobot episodes and their joint states (fidel_ros.io.episodes).
    """
    with StopSignals():
        try:
            return _replay([str(e) for e in episodes], settings, jobs=jobs,
                           episode_selection=episode_selection, state_key=state_key,
                           ray_address=ray_address)
        except Interrupted as stop:
            print(f'fidel replay: stopped by {signal.Signals(stop.signum).name}: complete '
                  f'episodes are kept, the others are marked incomplete in '
                  f'{Path(settings.output) / MANIFEST_FILE}', file=sys.stderr)
            return 128 + stop.signum


class _Runner:
    """What replays episodes in one process: the pipeline, the semantic filter and the
    decision path, built once; every episode starts from a reset path, so an episode's rows
    are the same whichever process replays it."""

    def __init__(self, settings: ReplaySettings, cameras: list[CameraInput] | None) -> None:
        self.settings, self.cameras = settings, cameras
        preload()  # the plots' matplotlib, while the pipeline loads and the first episode runs
        # a bad VLM setting fails before the encoder loads
        semantic = semantic_filter(settings)
        self.filter: SemanticFilter | None = semantic
        try:
            self.pipeline = load_pipeline(settings)
        except BaseException:
            semantic.close()
            raise
        # the node's decision path, with a synchronous VLM worker
        self.path = decision_path(self.pipeline, settings, semantic, threaded=False)
        # The paper's VLM-only baseline asks about the last five frames every fifth frame.
        self.baseline = VlmOnlyBaseline(semantic, self.path.task, n_frames=5,
                                        query_every=5) if settings.vlm_baseline else None
        self.labels = read_labels(settings.labels) if settings.labels else None

    def replay(self, source: EpisodeSource, progress: bool) -> EpisodeReplay:
        s = self.settings
        assert self.cameras is not None, 'the input is resolved before any episode'
        return replay_episode(
            self.path, source, Path(s.output), cameras=self.cameras,
            joint_topic=s.joint_topic, joint_slop_s=s.joint_slop_s,
            frame_slop_s=s.frame_slop_s, video=s.video,
            baseline=self.baseline, labels=self.labels, bag=s.bag, progress=progress)

    def close(self) -> None:
        if self.filter is not None:
            self.filter.close()
            self.filter = None


# The runner of a `--jobs` worker process, built on its first episode (an error there
# reaches the parent as that episode's error; a Pool initializer that fails would be
# restarted for ever).
_WORKER: dict[str, _Runner] = {}


def _replay_in_worker(task: ReplayTask) -> EpisodeReplay:
    settings, cameras, source = task
    if not _WORKER:
        set_threads(1)
        runner = _Runner(settings, cameras)
        multiprocessing.util.Finalize(None, runner.close, exitpriority=10)
        _WORKER['runner'] = runner
    return _WORKER['runner'].replay(source, progress=False)


def _replay(episodes: list[str], settings: ReplaySettings, *, jobs: int,
            episode_selection: str | None, state_key: str,
            ray_address: str | None = None) -> int:
    # First of all: a second replay into the same OUT is refused at once, before it loads
    # anything or touches the first one's files. Only this process (the --ray driver, the
    # --jobs parent) writes OUT's manifest and scores.csv, so only it holds the lock.
    with OutputLock(settings.output):
        return _replay_locked(episodes, settings, jobs=jobs,
                              episode_selection=episode_selection, state_key=state_key,
                              ray_address=ray_address)


def _replay_locked(episodes: list[str], settings: ReplaySettings, *, jobs: int,
                   episode_selection: str | None, state_key: str,
                   ray_address: str | None) -> int:
    sources = find_episodes(episodes, state_key=state_key,
                            episodes=parse_episode_selection(episode_selection))
    check_episode_names({source.name: source.path for source in sources})
    check_output_overlap(settings.output, {source.name: source.path for source in sources},
                         (settings.memory, settings.labels))
    if jobs < 1:
        raise ToolError(f'--jobs must be at least 1; got {jobs}')
    jobs = min(jobs, max(len(sources), 1))
    runner = None
    if jobs == 1 and ray_address is None:
        runner = _Runner(settings, None)
        memory, labels = runner.pipeline.memory, runner.labels
    else:
        # The workers load the pipeline; this process only checks the settings and plans.
        memory = load_memory(settings.memory)
        labels = read_labels(settings.labels) if settings.labels else None
        if settings.vlm_backend != 'transformers':  # a model load is not a check
            semantic_filter(settings).close()
    try:
        cameras, notes = memory_inputs(memory, settings.image_topic, settings.camera,
                                       settings.force_camera)
        notes += _input_notes(memory, sources, cameras, settings.joint_topic)
    except BaseException:
        if runner is not None:
            runner.close()
        raise
    if runner is not None:
        runner.cameras = cameras
    for note in notes:
        print(note, file=sys.stderr)
    out_dir = Path(settings.output)
    ray_run = None
    try:
        # Ray unreachable is refused before OUT's manifest and scores.csv are replaced
        if ray_address is not None:
            ray_run = RayReplay(ray_address, num_cpus=jobs if jobs > 1 else None)
        out_dir.mkdir(parents=True, exist_ok=True)
        entries: dict[str, dict] = {s.name: {'status': 'pending'} for s in sources}
        write_json_atomic(out_dir / MANIFEST_FILE,
                          _manifest(settings.memory, 'running', entries))
    except BaseException:
        for opened in (ray_run, runner):
            if opened is not None:
                opened.close()
        raise
    summaries: list[EpisodeReplay] = []
    status = 'interrupted'
    pool: ProcessPoolExecutor | None = None
    workers: set = set()
    try:
        if ray_run is not None:
            results = ray_run.imap(_replay_in_worker, [(settings, cameras, source)
                                                       for source in sources])
        elif runner is None:
            # Workers are spawned, not forked: a fork of a process whose OpenMP pool is
            # running can deadlock. Each runs one thread; results come back in order. An
            # executor, not a Pool: a worker that dies (killed, out of memory) breaks it
            # with an error, where a Pool would wait for that episode for ever.
            before = set(multiprocessing.active_children())
            pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context('spawn'))
            results = pool.map(_replay_in_worker,
                               [(settings, cameras, source) for source in sources])
            workers = set(multiprocessing.active_children()) - before
        else:
            results = (runner.replay(source, progress=not settings.quiet) for source in sources)
        for source in tqdm(sources, desc='replay', unit='episode', disable=settings.quiet):
            entries[source.name] = {'status': 'running'}
            try:
                summary = next(results)
            except BaseException as exc:
                entries[source.name] = {'status': 'interrupted' if isinstance(
                    exc, KeyboardInterrupt) else 'failed'}
                if isinstance(exc, BrokenProcessPool):
                    raise ToolError(
                        f'a --jobs worker process died while replaying {source.name} '
                        '(killed, or out of memory?); rerun it without --jobs to see why'
                    ) from None
                raise
            summaries.append(summary)
            for warning in summary.warnings:
                print(f'fidel replay: warning: episode {source.name}: {warning}',
                      file=sys.stderr)
            entries[source.name] = {k: v for k, v in asdict(summary).items()
                                    if k not in ('name', 'mean_latency_ms')}
            entries[source.name]['skip_reasons'] = summary.skip_reasons[:20]
            write_json_atomic(out_dir / MANIFEST_FILE,
                              _manifest(settings.memory, 'running', entries))
        status = 'complete'
    finally:
        if pool is not None:
            if status != 'complete':
                for worker in workers:
                    worker.terminate()
            # workers finish and exit, closing their semantic filters
            pool.shutdown(wait=True, cancel_futures=True)
        if ray_run is not None:
            ray_run.close()
        if runner is not None:
            runner.close()
        done = [n for n, e in entries.items() if e.get('status') == 'complete']
        _write_combined(out_dir, done)
        write_json_atomic(out_dir / MANIFEST_FILE, _manifest(settings.memory, status, entries))
    return _print_summaries(summaries, out_dir, labels)


def _stamp_counts(summary: EpisodeReplay) -> str:
    counts = [f'{n} {what}' for n, what in ((summary.stamps_zero, 'zero'),
                                            (summary.stamps_repeated, 'repeated'),
                                            (summary.stamps_backwards, 'backwards')) if n]
    return f', stamps {" ".join(counts)}' if counts else ''


def _print_summaries(summaries: list[EpisodeReplay], out_dir: Path,
                     labels: dict | None) -> int:
    """The per-episode summary; 1 when an episode scored no frame (with the reasons)."""
    print(f'replayed {len(summaries)} episode(s) into {out_dir}')
    for s in summaries:
        flagged = '-' if s.first_anomaly is None else s.first_anomaly
        failed = '-' if s.first_failure is None else s.first_failure
        print(f'  {s.name}: {s.frames} frames scored, {s.skipped} skipped, first anomaly '
              f'{flagged}, first failure {failed}, VLM calls {s.vlm_calls}, '
              f'{f"{s.mean_latency_ms:.1f} ms/frame" if s.frames else "no latency"}'
              f'{f", {s.without_joints} without a joint state" if s.without_joints else ""}'
              f'{f", {s.unpaired} frames in no frame set" if s.unpaired else ""}'
              f'{_stamp_counts(s)}')
        for reason in s.skip_reasons[:3]:
            print(f'    skipped {reason}')
        episode_labels = labels.get(s.name) if labels else None
        if labels and episode_labels is None:
            print(f'fidel replay: warning: the labels name no frame of episode {s.name!r}: '
                  'its plot shows no labelled span; check the episode names in --labels',
                  file=sys.stderr)
        if episode_labels is not None and len(episode_labels) and \
                int(episode_labels.frames.max()) >= s.frames_total:
            print(f'fidel replay: warning: labels give episode {s.name!r} frame '
                  f'{int(episode_labels.frames.max())}, but it has {s.frames_total} frames '
                  '(0-based)', file=sys.stderr)
    empty = [s for s in summaries if s.frames == 0]
    for s in empty:
        # frames no frame set took are not skipped frames: their warning says why
        unpaired = [w for w in s.warnings if w.startswith(UNPAIRED_WARNING)]
        reasons = '; '.join(s.skip_reasons[:3] + unpaired) or \
            'the recording holds no image frame'
        print(f'fidel replay: error: episode {s.name} scored no frame '
              f'({s.frames_total} in the recording, {s.skipped} skipped): {reasons}',
              file=sys.stderr)
    return 1 if empty else 0
