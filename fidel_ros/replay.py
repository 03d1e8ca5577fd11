"""`fidel replay`: the online pipeline over recorded episodes, frame by frame.

Replay runs exactly the pipeline the live node runs (`OnlinePipeline`); the semantic filter
is asked synchronously where the node asks it asynchronously, with the same gating (N
anomalous frames in a row, a cooldown in stream time) and the same failure latch.
"""

import argparse
import csv
from dataclasses import dataclass, field
import math
import multiprocessing
import multiprocessing.util
from pathlib import Path
import shutil
from typing import Any

import numpy as np
from tqdm import tqdm

from fidel_ros.data.bags import EpisodeSource, find_episodes
from fidel_ros.data.labels import read_labels
from fidel_ros.data.results import ResultWriter, SCORES_FILE
from fidel_ros.pipeline import FailureLatch, FrameResult, OnlinePipeline, PipelineError
from fidel_ros.plots import annotate, overlay_heatmap, plot_episode, write_heatmap_video
from fidel_ros.semantic import (filter_from_args, JudgeRequest, SemanticFilter, Verdict,
                                VlmOnlyBaseline)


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
    frames: int = 0
    skipped: int = 0
    skip_reasons: list[str] = field(default_factory=list)
    first_anomaly: int | None = None
    first_failure: int | None = None
    vlm_calls: int = 0
    mean_latency_ms: float = float('nan')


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
        'vlm_verdict': verdict.verdict if verdict else '',
        'vlm_explanation': verdict.explanation if verdict else '',
        'latency_ms': result.latency_s * 1e3,
    }


def replay_episode(pipeline: OnlinePipeline, source: EpisodeSource, out_dir: Path,
                   semantic_filter: SemanticFilter, gate: SemanticGate, task: str,
                   image_topic: str, joint_topic: str, camera: str | None,
                   all_rows: ResultWriter, video: bool = False, vlm_baseline: bool = False,
                   labels: dict | None = None, bag: bool = False,
                   progress: bool = True) -> EpisodeReplay:
    """Replay one episode; writes OUT/<episode>/scores.csv and plot.png (and the video)."""
    episode = source.open(image_topic=image_topic, joint_topic=joint_topic, camera=camera)
    episode_dir = out_dir / source.name
    episode_dir.mkdir(parents=True, exist_ok=True)
    pipeline.reset()
    gate.reset()
    latch = FailureLatch()
    summary = EpisodeReplay(source.name)
    series: dict[str, list] = {k: [] for k in ('frame', 'score', 'mean', 'threshold',
                                               'anomaly', 'failure')}
    latencies, baseline_rows = [], []
    # The paper's VLM-only baseline asks about the last five frames every fifth frame.
    baseline = VlmOnlyBaseline(semantic_filter, task, n_frames=5, query_every=5) \
        if vlm_baseline else None
    bar = tqdm(total=len(episode), desc=source.name, unit='frame', disable=not progress,
               leave=False)
    output_bag = None
    if bag:
        from fidel_ros.output_bag import OutputBag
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
                    overlay = overlay_heatmap(frame.rgb, result.heatmap)
                    verdict = semantic_filter.judge(JudgeRequest(
                        task=task, reference_rgb=pipeline.reference_frame(result.t_min),
                        current_rgb=frame.rgb, heatmap_rgb=overlay, frame_index=frame.index,
                        stamp_ns=result.stamp_ns, score=result.score))
                    gate.asked(result.stamp_ns)
                    summary.vlm_calls += 1
                    if verdict.verdict == 'failure':
                        latch.confirm(result.stamp_ns)
                elif not result.anomaly:
                    gate.ask_now(False, result.stamp_ns)
                row = _row(source.name, frame.index, result, latch.failed, verdict)
                rows.write(row)
                all_rows.write(row)
                for key, value in (('frame', frame.index), ('score', result.score),
                                   ('mean', result.mean), ('threshold', result.threshold),
                                   ('anomaly', result.anomaly), ('failure', latch.failed)):
                    series[key].append(value)
                latencies.append(result.latency_s)
                if summary.first_anomaly is None and result.anomaly:
                    summary.first_anomaly = frame.index
                if summary.first_failure is None and latch.failed:
                    summary.first_failure = frame.index
                if (video or output_bag is not None) and overlay is None:
                    overlay = overlay_heatmap(frame.rgb, result.heatmap)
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
    summary.skipped += episode.skipped
    summary.skip_reasons += list(episode.skip_reasons)
    summary.mean_latency_ms = float(np.mean(latencies) * 1e3) if latencies else math.nan
    episode_labels = labels.get(source.name) if labels else None
    plot_episode(episode_dir / 'plot.png', frames=np.array(series['frame']),
                 scores=np.array(series['score']), mean=np.array(series['mean']),
                 threshold=np.array(series['threshold']),
                 anomaly_flags=np.array(series['anomaly'], dtype=bool),
                 failure_flags=np.array(series['failure'], dtype=bool),
                 labels=episode_labels, title=source.name)
    if baseline is not None:
        with (episode_dir / 'vlm_baseline.csv').open('w', newline='') as handle:
            writer = csv.writer(handle)
            writer.writerow(['frame', 'verdict', 'ok', 'explanation'])
            writer.writerows(baseline_rows)
    return summary


def _pipeline_from_args(args: argparse.Namespace) -> OnlinePipeline:
    return OnlinePipeline.from_memory_file(
        args.memory, search=args.search, device=args.device,
        threshold_rule=args.threshold_rule, patch_fraction=args.patch_fraction,
        debounce=args.debounce, encoder_weights=args.encoder_weights)


class _RowBuffer:
    """Collects the rows a worker would have written to OUT/scores.csv."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def write(self, row: dict) -> None:
        self.rows.append(row)


# Per worker process of `--jobs`: the pipeline and the semantic filter, built on its first
# episode (an error there reaches the parent as the task's error; a Pool initializer that
# fails would be restarted for ever).
_WORKER: dict[str, Any] = {}


def _replay_in_worker(args: argparse.Namespace, source: Any) -> tuple[EpisodeReplay, list[dict]]:
    if not _WORKER:
        from fidel_ros.runtime_threads import configure
        configure(1)
        pipeline = _pipeline_from_args(args)
        semantic_filter = filter_from_args(args)
        multiprocessing.util.Finalize(None, semantic_filter.close, exitpriority=10)
        _WORKER.update(pipeline=pipeline, filter=semantic_filter, task=args.task or pipeline.task,
                       gate=SemanticGate(args.vlm_min_consecutive, args.vlm_cooldown),
                       labels=read_labels(args.labels) if args.labels else None)
    rows = _RowBuffer()
    summary = replay_episode(
        _WORKER['pipeline'], source, Path(args.output), _WORKER['filter'], _WORKER['gate'],
        _WORKER['task'], args.image_topic, args.joint_topic, args.camera, rows,
        video=args.video, vlm_baseline=args.vlm_baseline, labels=_WORKER['labels'], bag=args.bag,
        progress=False)
    return summary, rows.rows


def _replay_parallel(args: argparse.Namespace, sources: list, jobs: int) -> list[EpisodeReplay]:
    """Episodes in ``jobs`` processes of one thread each. Each episode starts from a reset
    pipeline, as in a serial run, so its rows are the same; OUT/scores.csv gets them in
    episode order. Workers are spawned, not forked: a fork of a process whose OpenMP pool is
    running can deadlock."""
    out_dir = Path(args.output)
    summaries = []
    context = multiprocessing.get_context('spawn')
    pool = context.Pool(jobs)
    try:
        with ResultWriter(out_dir / SCORES_FILE) as all_rows:
            results = pool.imap(_replay_star, [(args, source) for source in sources])
            for summary, rows in tqdm(results, total=len(sources), desc='replay',
                                      unit='episode', disable=args.quiet):
                for row in rows:
                    all_rows.write(row)
                summaries.append(summary)
        pool.close()  # workers finish and exit, closing their semantic filters
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
    return summaries


def _replay_star(task: tuple[argparse.Namespace, Any]) -> tuple[EpisodeReplay, list[dict]]:
    return _replay_in_worker(*task)


def replay_command(args: argparse.Namespace) -> int:
    sources = find_episodes(args.episodes)
    jobs = getattr(args, 'jobs', None)
    jobs = 1 if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f'--jobs must be at least 1; got {jobs}')
    if jobs > 1 and len(sources) > 1:
        Path(args.output).mkdir(parents=True, exist_ok=True)
        summaries = _replay_parallel(args, sources, min(jobs, len(sources)))
        _print_summaries(summaries, Path(args.output))
        return 0
    pipeline = OnlinePipeline.from_memory_file(
        args.memory, search=args.search, device=args.device,
        threshold_rule=args.threshold_rule, patch_fraction=args.patch_fraction,
        debounce=args.debounce, encoder_weights=args.encoder_weights)
    semantic_filter = filter_from_args(args)
    gate = SemanticGate(args.vlm_min_consecutive, args.vlm_cooldown)
    task = args.task or pipeline.task
    labels = read_labels(args.labels) if args.labels else None
    out_dir = Path(args.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = []
    with ResultWriter(out_dir / SCORES_FILE) as all_rows:
        for source in tqdm(sources, desc='replay', unit='episode', disable=args.quiet):
            summaries.append(replay_episode(
                pipeline, source, out_dir, semantic_filter, gate, task, args.image_topic,
                args.joint_topic, args.camera, all_rows, video=args.video,
                vlm_baseline=args.vlm_baseline, labels=labels, bag=args.bag,
                progress=not args.quiet))
    semantic_filter.close()
    _print_summaries(summaries, out_dir)
    return 0


def _print_summaries(summaries: list[EpisodeReplay], out_dir: Path) -> None:
    print(f'replayed {len(summaries)} episode(s) into {out_dir}')
    for s in summaries:
        flagged = '-' if s.first_anomaly is None else s.first_anomaly
        failed = '-' if s.first_failure is None else s.first_failure
        print(f'  {s.name}: {s.frames} frames scored, {s.skipped} skipped, first anomaly '
              f'{flagged}, first failure {failed}, VLM calls {s.vlm_calls}, '
              f'{s.mean_latency_ms:.1f} ms/frame')
        for reason in s.skip_reasons[:3]:
            print(f'    skipped {reason}')
