"""`fidel replay`: the online pipeline over recorded episodes, frame by frame.

Replay runs exactly the pipeline the live node runs (`OnlinePipeline`); the semantic filter
is asked synchronously where the node asks it asynchronously, with the same gating (N
anomalous frames in a row, a cooldown in stream time) and the same failure latch.

Results are never half-written: each episode is written into OUT/.<episode>.partial/ and
swapped into OUT/<episode>/ when it is complete (replacing an earlier run's folder whole,
plots and videos included); OUT/manifest.json says which episodes are complete. SIGINT
and SIGTERM stop the run between two statements, flush what was written and mark it.
"""

import argparse
from collections import deque
import csv
from dataclasses import asdict, dataclass, field
import math
import multiprocessing
import multiprocessing.util
import os
from pathlib import Path
import shutil
import signal
import sys
import threading
import time

import numpy as np
from tqdm import tqdm

from fidel_ros.errors import ToolError
from fidel_ros.io.episodes import EpisodeSource, find_episodes
from fidel_ros.io.labels import read_labels
from fidel_ros.io.lerobot import parse_episode_selection
from fidel_ros.io.results import (MANIFEST_FORMAT, MANIFEST_FILE, RESULT_COLUMNS,
                                  ResultWriter, SCORES_FILE, write_json_atomic)
from fidel_ros.io.storage import episode_storage, resolve_input, storage_mismatch
from fidel_ros.runtime.pipeline import FailureLatch, FrameResult, OnlinePipeline, PipelineError
from fidel_ros.core.heatmap import calibrated_overlay
from fidel_ros.tools.plots import annotate, plot_episode, write_heatmap_video
from fidel_ros.semantic import JudgeRequest, SemanticFilter, Verdict, VlmOnlyBaseline
from fidel_ros.tools.cli import filter_from_args  # until replay takes typed settings
from fidel_ros.core.settings import set_threads


@dataclass
class SemanticGate:
    """When to ask the VLM about an anomalous frame, in stream time (like VlmWorker)."""

    min_consecutive: int = 1
    cooldown_s: float = 5.0
    _consecutive: int = 0
    _ready_at_ns: int | None = None

    def ask_now(self, anomaly: bool, stamp_ns: int) -> bool:
        self._consecutive = self._consecutive + 1 if anomaly else 0
        if self._consecutive < self.min_consecutive:
            return False
        return self._ready_at_ns is None or stamp_ns >= self._ready_at_ns

    def asked(self, stamp_ns: int) -> None:
        self._ready_at_ns = stamp_ns + int(self.cooldown_s * 1e9)

    def reset(self) -> None:
        self._consecutive = 0
        self._ready_at_ns = None


@dataclass
class EpisodeReplay:
    name: str
    frames: int = 0            # frames scored
    frames_total: int = 0      # image frames in the recording
    skipped: int = 0
    skip_reasons: list[str] = field(default_factory=list)
    first_anomaly: int | None = None
    first_failure: int | None = None
    vlm_calls: int = 0
    mean_latency_ms: float = float('nan')
    status: str = 'complete'


def staging_dir(out_dir: Path, name: str) -> Path:
    """Where an episode is written until it is complete: a hidden sibling of its final
    folder (names of LeRobot episodes hold their dataset: OUT/<dataset>/.<episode>.partial)."""
    final = out_dir / name
    return final.parent / f'.{final.name}.partial'


def publish_episode(staging: Path, final: Path) -> None:
    """Move a complete episode folder to its final name, replacing an older one whole."""
    old = final.with_name(f'.{final.name}.old')
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging, final)
    if old.exists():
        shutil.rmtree(old)


def _video_size(rgb: np.ndarray, min_width: int = 320) -> np.ndarray:
    """Small camera frames are enlarged (nearest neighbour) so the caption fits."""
    factor = max(1, math.ceil(min_width / rgb.shape[1]))
    return np.repeat(np.repeat(rgb, factor, axis=0), factor, axis=1) if factor > 1 else rgb


def _row(episode: str, index: int, result: FrameResult, failure: bool,
         verdict: Verdict | None) -> dict:
    return {
        'episode': episode, 'frame': index, 'stamp_ns': result.stamp_ns,
        'score': result.score, 't_min': result.t_min, 'progress': result.progress,
        'threshold': result.threshold, 'patch_fraction': result.patch_fraction,
        'anomaly_cp_time': result.anomaly_cp_time, 'anomaly_cp_space': result.anomaly_cp_space,
        'anomaly_gaussian': result.anomaly_gaussian, 'anomaly': result.anomaly,
        'failure': failure, 'anomaly_global_quantile': result.anomaly_global_quantile,
        'mean': result.mean, 'joint_score': result.joint_score,
        'transport_cost': result.transport_cost, 'rule': result.rule,
        'phase_spread': result.phase_spread, 'regress': result.regress,
        'anomaly_cp_fused': result.anomaly_cp_fused,
        'vlm_verdict': verdict.verdict if verdict else '',
        'vlm_explanation': verdict.explanation if verdict else '',
        'vlm_difference': verdict.difference if verdict else '',
        'latency_ms': result.latency_s * 1e3,
    }


def replay_episode(pipeline: OnlinePipeline, source: EpisodeSource, out_dir: Path,
                   semantic_filter: SemanticFilter, gate: SemanticGate, task: str,
                   image_topic: str, joint_topic: str, camera: str | None,
                   video: bool = False, vlm_baseline: bool = False,
                   labels: dict | None = None, bag: bool = False,
                   progress: bool = True) -> EpisodeReplay:
    """Replay one episode; writes OUT/<episode>/scores.csv and plot.png (and the video).

    Everything is written to a staging folder first and moved to OUT/<episode>/ only once
    the episode is complete: an interrupted episode leaves the earlier results untouched.
    """
    episode = source.open(image_topic=image_topic, joint_topic=joint_topic, camera=camera)
    episode_dir = staging_dir(out_dir, source.name)
    if episode_dir.exists():
        shutil.rmtree(episode_dir)
    episode_dir.mkdir(parents=True)
    pipeline.reset()
    gate.reset()
    latch = FailureLatch()
    summary = EpisodeReplay(source.name)
    series: dict[str, list] = {k: [] for k in ('frame', 'score', 'threshold',
                                               'anomaly', 'failure')}
    latencies, baseline_rows = [], []
    recent: deque[np.ndarray] = deque(maxlen=4)  # scored frames before the current one
    # The paper's VLM-only baseline asks about the last five frames every fifth frame.
    baseline = VlmOnlyBaseline(semantic_filter, task, n_frames=5, query_every=5) \
        if vlm_baseline else None
    bar = tqdm(total=len(episode), desc=source.name, unit='frame', disable=not progress,
               leave=False)
    output_bag = None
    if bag:
        from fidel_ros.io.output_bag import OutputBag
        bag_path = episode_dir / 'output_bag'
        if bag_path.exists():
            shutil.rmtree(bag_path)
        output_bag = OutputBag(bag_path)

    def scored_frames():
        """Score the episode frame by frame; yields the captioned heatmap overlays."""
        with ResultWriter(episode_dir / SCORES_FILE) as rows:
            for frame in episode:
                bar.update(1)
                try:
                    result = pipeline.process(frame.rgb, frame.joints, frame.stamp_ns)
                except PipelineError as error:
                    summary.skipped += 1
                    summary.skip_reasons.append(f'frame {frame.index}: {error}')
                    continue
                verdict = None
                overlay = None
                if result.anomaly and not latch.failed and gate.ask_now(True, result.stamp_ns):
                    overlay = calibrated_overlay(frame.rgb, result.heatmap, pipeline.thresholds,
                                                 result.t_min, pipeline.memory.grid)
                    verdict = semantic_filter.judge(JudgeRequest(
                        task=task, reference_rgb=pipeline.reference_frame(result.t_min),
                        current_rgb=frame.rgb, heatmap_rgb=overlay, frame_index=frame.index,
                        stamp_ns=result.stamp_ns, score=result.score,
                        recent_rgb=tuple(recent)))
                    gate.asked(result.stamp_ns)
                    summary.vlm_calls += 1
                    if verdict.verdict == 'failure':
                        latch.confirm(result.stamp_ns)
                elif not result.anomaly:
                    gate.ask_now(False, result.stamp_ns)
                recent.append(frame.rgb)
                rows.write(_row(source.name, frame.index, result, latch.failed, verdict))
                for key, value in (('frame', frame.index), ('score', result.score),
                                   ('threshold', result.threshold),
                                   ('anomaly', result.anomaly), ('failure', latch.failed)):
                    series[key].append(value)
                latencies.append(result.latency_s)
                if summary.first_anomaly is None and result.anomaly:
                    summary.first_anomaly = frame.index
                if summary.first_failure is None and latch.failed:
                    summary.first_failure = frame.index
                if (video or output_bag is not None) and overlay is None:
                    overlay = calibrated_overlay(frame.rgb, result.heatmap, pipeline.thresholds,
                                                 result.t_min, pipeline.memory.grid)
                if video:
                    caption = (f'#{frame.index} {result.score:.2f}/{result.threshold:.2f}'
                               f'{" ANOMALY" if result.anomaly else ""}'
                               f'{" FAILURE" if latch.failed else ""}')
                    yield annotate(_video_size(overlay), caption)
                if output_bag is not None:
                    output_bag.write(result, latch.failed, overlay, frame.frame_id or 'camera')
                if baseline is not None:
                    answer = baseline.push(frame.rgb)
                    if answer is not None:
                        baseline_rows.append((frame.index, answer.verdict, answer.ok,
                                              answer.explanation))

    # Streamed: the video encoder pulls frames as they are scored, nothing is held.
    if video and len(episode):
        write_heatmap_video(episode_dir / 'heatmap.mp4', scored_frames(), fps=10)
    else:
        for _ in scored_frames():
            pass
    bar.close()
    if output_bag is not None:
        output_bag.close()
    summary.frames = len(series['frame'])
    summary.frames_total = len(episode)
    summary.skipped += episode.skipped
    summary.skip_reasons += list(episode.skip_reasons)
    summary.mean_latency_ms = float(np.mean(latencies) * 1e3) if latencies else math.nan
    episode_labels = labels.get(source.name) if labels else None
    plot_episode(episode_dir / 'plot.png', frames=np.array(series['frame']),
                 scores=np.array(series['score']), threshold=np.array(series['threshold']),
                 anomaly_flags=np.array(series['anomaly'], dtype=bool),
                 failure_flags=np.array(series['failure'], dtype=bool),
                 labels=episode_labels, title=source.name)
    if baseline is not None:
        with (episode_dir / 'vlm_baseline.csv').open('w', newline='') as handle:
            writer = csv.writer(handle)
            writer.writerow(['frame', 'verdict', 'ok', 'explanation'])
            writer.writerows(baseline_rows)
    publish_episode(episode_dir, out_dir / source.name)
    return summary


def _input_notes(pipeline: OnlinePipeline, sources: list[EpisodeSource], image_topic: str,
                 joint_topic: str, camera: str | None) -> list[str]:
    """Warnings about episodes stored unlike the memory's demonstrations (once each)."""
    memory_storage = pipeline.memory.metadata.get('source_storage')
    domain = pipeline.encoder.config.get('domain')
    notes: list[str] = []
    for source in sources:
        episode = source.open(image_topic=image_topic, joint_topic=joint_topic, camera=camera)
        note = storage_mismatch(memory_storage, episode_storage(episode), domain)
        if note is not None and f'warning: {note}' not in notes:
            notes.append(f'warning: {note}')
    return notes


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or SIGINT) arrived; `signum` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame) -> None:
    raise Interrupted(signum)


class _StopSignals:
    """Turn SIGINT and SIGTERM into Interrupted in the main thread while the run lasts."""

    def __enter__(self) -> '_StopSignals':
        self.saved = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self.saved[signum] = signal.signal(signum, _raise_interrupted)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self.saved.items():
            signal.signal(signum, handler)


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


def _manifest(args: argparse.Namespace, status: str, entries: dict[str, dict]) -> dict:
    return {'format': MANIFEST_FORMAT, 'version': 1, 'status': status,
            'memory': str(args.memory), 'updated': time.strftime('%Y-%m-%dT%H:%M:%S%z'),
            'episodes': entries}


def replay_command(args: argparse.Namespace) -> int:
    with _StopSignals():
        try:
            return _replay(args)
        except Interrupted as stop:
            print(f'fidel replay: stopped by {signal.Signals(stop.signum).name}: complete '
                  f'episodes are kept, the others are marked incomplete in '
                  f'{Path(args.output) / MANIFEST_FILE}', file=sys.stderr)
            return 128 + stop.signum


def _pipeline_from_args(args: argparse.Namespace) -> OnlinePipeline:
    return OnlinePipeline.from_memory_file(
        args.memory, search=args.search, device=args.device,
        threshold_rule=args.threshold_rule, patch_fraction=args.patch_fraction,
        debounce=args.debounce, encoder_weights=args.encoder_weights)


class _Runner:
    """What replays episodes in one process: the pipeline, the semantic filter and the gate,
    built once; every episode starts from a reset pipeline, so an episode's rows are the
    same whichever process replays it."""

    def __init__(self, args: argparse.Namespace, image_topic: str, camera: str | None,
                 pipeline: OnlinePipeline | None = None) -> None:
        self.args, self.image_topic, self.camera = args, image_topic, camera
        self.filter = filter_from_args(args)  # a bad VLM setting fails before the encoder
        try:
            self.pipeline = pipeline or _pipeline_from_args(args)
        except BaseException:
            self.filter.close()
            raise
        self.gate = SemanticGate(args.vlm_min_consecutive, args.vlm_cooldown)
        self.task = args.task or self.pipeline.task
        self.labels = read_labels(args.labels) if args.labels else None

    def replay(self, source: EpisodeSource, progress: bool) -> EpisodeReplay:
        args = self.args
        return replay_episode(
            self.pipeline, source, Path(args.output), self.filter, self.gate, self.task,
            self.image_topic, args.joint_topic, self.camera, video=args.video,
            vlm_baseline=args.vlm_baseline, labels=self.labels, bag=args.bag,
            progress=progress)

    def close(self) -> None:
        if self.filter is not None:
            self.filter.close()
            self.filter = None


# The runner of a `--jobs` worker process, built on its first episode (an error there
# reaches the parent as that episode's error; a Pool initializer that fails would be
# restarted for ever).
_WORKER: dict[str, _Runner] = {}


def _replay_in_worker(task: tuple[argparse.Namespace, str, str | None, EpisodeSource]
                      ) -> EpisodeReplay:
    args, image_topic, camera, source = task
    if not _WORKER:
        set_threads(1)
        runner = _Runner(args, image_topic, camera)
        multiprocessing.util.Finalize(None, runner.close, exitpriority=10)
        _WORKER['runner'] = runner
    return _WORKER['runner'].replay(source, progress=False)


def _replay(args: argparse.Namespace) -> int:
    sources = find_episodes(args.episodes, state_key=args.state_key,
                            episodes=parse_episode_selection(args.episode_selection))
    jobs = int(getattr(args, 'jobs', 1))
    if jobs < 1:
        raise ToolError(f'--jobs must be at least 1; got {jobs}')
    jobs = min(jobs, max(len(sources), 1))
    runner = _Runner(args, args.image_topic, args.camera)
    try:
        image_topic, camera, notes = resolve_input(runner.pipeline.memory.metadata,
                                                   args.image_topic, args.camera,
                                                   args.force_camera)
        runner.image_topic, runner.camera = image_topic, camera
        notes += _input_notes(runner.pipeline, sources, image_topic, args.joint_topic, camera)
    except BaseException:
        runner.close()
        raise
    for note in notes:
        print(note, file=sys.stderr)
    labels = runner.labels
    out_dir = Path(args.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    entries: dict[str, dict] = {s.name: {'status': 'pending'} for s in sources}
    write_json_atomic(out_dir / MANIFEST_FILE, _manifest(args, 'running', entries))
    summaries: list[EpisodeReplay] = []
    status = 'interrupted'
    pool = None
    try:
        if jobs > 1:
            # Workers are spawned, not forked: a fork of a process whose OpenMP pool is
            # running can deadlock. Each runs one thread; results come back in order.
            runner.close()
            pool = multiprocessing.get_context('spawn').Pool(jobs)
            results = pool.imap(_replay_in_worker,
                                [(args, image_topic, camera, source) for source in sources])
        else:
            results = (runner.replay(source, progress=not args.quiet) for source in sources)
        for source in tqdm(sources, desc='replay', unit='episode', disable=args.quiet):
            entries[source.name] = {'status': 'running'}
            try:
                summary = next(results)
            except BaseException as exc:
                entries[source.name] = {'status': 'interrupted' if isinstance(
                    exc, KeyboardInterrupt) else 'failed'}
                raise
            summaries.append(summary)
            entries[source.name] = {k: v for k, v in asdict(summary).items()
                                    if k not in ('name', 'mean_latency_ms')}
            entries[source.name]['skip_reasons'] = summary.skip_reasons[:20]
            write_json_atomic(out_dir / MANIFEST_FILE, _manifest(args, 'running', entries))
        status = 'complete'
    finally:
        if pool is not None:
            if status == 'complete':
                pool.close()  # workers finish and exit, closing their semantic filters
            else:
                pool.terminate()
            pool.join()
        runner.close()
        done = [n for n, e in entries.items() if e.get('status') == 'complete']
        _write_combined(out_dir, done)
        write_json_atomic(out_dir / MANIFEST_FILE, _manifest(args, status, entries))
    return _print_summaries(summaries, out_dir, labels)


def _print_summaries(summaries: list[EpisodeReplay], out_dir: Path,
                     labels: dict | None) -> int:
    """The per-episode summary; 1 when an episode scored no frame (with the reasons)."""
    print(f'replayed {len(summaries)} episode(s) into {out_dir}')
    for s in summaries:
        flagged = '-' if s.first_anomaly is None else s.first_anomaly
        failed = '-' if s.first_failure is None else s.first_failure
        print(f'  {s.name}: {s.frames} frames scored, {s.skipped} skipped, first anomaly '
              f'{flagged}, first failure {failed}, VLM calls {s.vlm_calls}, '
              f'{s.mean_latency_ms:.1f} ms/frame')
        for reason in s.skip_reasons[:3]:
            print(f'    skipped {reason}')
        episode_labels = labels.get(s.name) if labels else None
        if episode_labels is not None and len(episode_labels) and \
                int(episode_labels.frames.max()) >= s.frames_total:
            print(f'fidel replay: warning: labels give episode {s.name!r} frame '
                  f'{int(episode_labels.frames.max())}, but it has {s.frames_total} frames '
                  '(0-based)', file=sys.stderr)
    empty = [s for s in summaries if s.frames == 0]
    for s in empty:
        reasons = '; '.join(s.skip_reasons[:3]) or 'the recording holds no image frame'
        print(f'fidel replay: error: episode {s.name} scored no frame '
              f'({s.frames_total} in the recording, {s.skipped} skipped): {reasons}',
              file=sys.stderr)
    return 1 if empty else 0
