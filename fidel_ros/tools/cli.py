"""The `fidel` command: offline tools around the monitor.

    fidel build-memory DEMOS... -o MEMORY     encode, split, build statistics, calibrate
    fidel replay EPISODES... --memory MEMORY -o OUT
    fidel evaluate OUT --labels LABELS.csv
    fidel bench                               per-stage latency and throughput
    fidel sim -o OUT                          labelled episodes from a simulator
    fidel demo                                the whole system on simulated episodes

Heavy modules are imported inside each command so that `fidel --help` answers at once.
Errors the user can fix are printed as one line (set FIDEL_DEBUG=1 for the traceback).
"""

import argparse
import os
import sys

from fidel_ros.core.choices import (ALIGNMENTS, DEFAULT_ALIGNMENT, DEFAULT_RULE, DEFAULT_SEARCH,
                                    SEARCHES, THRESHOLD_RULES)
from fidel_ros.core.settings import add_threads_argument, arg_type, set_threads


def _add_build_memory(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'build-memory', help='build a memory of demonstrations and calibrate its thresholds',
        description='Encode demonstration episodes, split them into memory and calibration '
                    'halves, build the per-step patch statistics and calibrate the conformal '
                    'thresholds on the held-out half. DEMOS are ROS 2 bags (directory, .mcap '
                    'or .db3), folders of bags, or LeRobot dataset directories.')
    p.add_argument('demos', nargs='+', metavar='DEMOS', help='demonstration recordings')
    p.add_argument('-o', '--output', required=True, metavar='MEMORY',
                   help='memory file to write (.safetensors)')
    p.add_argument('--image-topic', default='/camera/image_raw',
                   help='image topic in the bags (default: %(default)s)')
    p.add_argument('--joint-topic', default='/joint_states',
                   help='joint-state topic in the bags (default: %(default)s)')
    p.add_argument('--camera', default=None,
                   help='LeRobot camera key (default: the first video feature); the memory '
                        'remembers it')
    _add_lerobot_selection(p)
    p.add_argument('--encoder', default='efficientnet-lite0',
                   help='patch encoder (default: %(default)s; also resnet18, dinov2-small, '
                        'dinov2-base)')
    p.add_argument('--encoder-weights', default=None, metavar='PATH',
                   help='local directory with the encoder weights (hub encoders only)')
    p.add_argument('--steps', type=int, default=None,
                   help='memory steps T (default: median demo length, capped at 300)')
    p.add_argument('--alpha', type=float, default=0.1,
                   help='false-alarm rate per nominal episode (default: %(default)s)')
    p.add_argument('--patch-fraction', type=float, default=0.05,
                   help='fraction of patches above their bound that flags a frame under '
                        'CP-time+space (default: %(default)s)')
    p.add_argument('--mask', default=None, metavar='PNG',
                   help='patch mask image, white = watched (same size as the camera frames)')
    p.add_argument('--seed', type=int, default=0, help='seed of the split (default: 0)')
    p.add_argument('--task', default=None,
                   help='task description, for the semantic filter (default: the LeRobot '
                        "dataset's task text, else none)")
    p.add_argument('--domain', default=None, metavar='STEP',
                   help='preprocessing before the encoder, on the memory and on every query '
                        'frame, that brings compressed and raw frames into one domain: '
                        'blur:SIGMA or jpeg:QUALITY (see docs/benchmarks.md, "Compressed '
                        'video against raw frames"; default: none)')
    p.add_argument('--search', choices=list(SEARCHES), default=DEFAULT_SEARCH,
                   help='temporal alignment the thresholds are calibrated for (default: '
                        '%(default)s); the monitor and replay then use it')
    p.add_argument('--alignment', choices=list(ALIGNMENTS), default=DEFAULT_ALIGNMENT,
                   help='how demonstrations are aligned onto the memory steps: dtw to the '
                        'medoid demonstration (on joint states when present) or uniform '
                        'time scaling (progress) (default: %(default)s)')
    p.add_argument('--pca', type=int, default=None, metavar='DIMS',
                   help='reduce patch features to DIMS by PCA fitted on the memory half')
    p.add_argument('--device', default='auto', help='cpu, cuda or auto (default: auto)')
    add_threads_argument(p)
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=_run_build_memory)


def _add_lerobot_selection(p: argparse.ArgumentParser) -> None:
    p.add_argument('--episodes', dest='episode_selection', default=None, metavar='LIST',
                   help='LeRobot episode indices to use, e.g. 0-9,12 (default: all)')
    p.add_argument('--state-key', default='observation.state', metavar='KEY',
                   help='LeRobot feature holding the joint states (default: %(default)s)')


def _threads(args: argparse.Namespace) -> None:
    """Threads (``--threads``) and denormal flushing, before any encoder exists."""
    set_threads(getattr(args, 'threads', None))


def _run_build_memory(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.tools.build import build_memory_command
    return build_memory_command(args)


def _add_replay(sub: argparse._SubParsersAction) -> None:
    from fidel_ros.semantic import add_vlm_arguments
    p = sub.add_parser(
        'replay', help='run the online pipeline over recorded episodes',
        description='Run the same pipeline as the live monitor over recordings. Writes '
                    'OUT/<episode>/scores.csv and plot.png per episode, OUT/scores.csv for '
                    'all of them, and on request heatmap videos and a bag of the output '
                    'topics.')
    p.add_argument('episodes', nargs='+', metavar='EPISODES', help='recordings to replay')
    p.add_argument('--memory', required=True, help='memory file from fidel build-memory')
    p.add_argument('-o', '--output', required=True, metavar='OUT', help='output folder')
    p.add_argument('--image-topic', default=None,
                   help="image topic in the bags (default: the memory's, else "
                        '/camera/image_raw; another one is refused without --force-camera)')
    p.add_argument('--joint-topic', default='/joint_states',
                   help='joint-state topic in the bags (default: %(default)s)')
    p.add_argument('--camera', default=None,
                   help="LeRobot camera key (default: the memory's; another one is refused "
                        'without --force-camera)')
    p.add_argument('--force-camera', action='store_true',
                   help='score a camera key or image topic other than the memory was built '
                        'from (with a warning)')
    _add_lerobot_selection(p)
    p.add_argument('--search', choices=list(SEARCHES), default=None,
                   help='temporal alignment (default: the one the memory was calibrated '
                        'with; another one is refused)')
    p.add_argument('--threshold-rule', default=DEFAULT_RULE, choices=list(THRESHOLD_RULES),
                   help='rule behind the anomaly column (default: %(default)s)')
    p.add_argument('--patch-fraction', type=arg_type('patch_fraction'), default=None,
                   help='override the calibrated patch fraction, in [0, 1)')
    p.add_argument('--debounce', type=arg_type('debounce'), default=1,
                   help='consecutive anomalous frames before the anomaly is raised')
    p.add_argument('--labels', default=None, help='labels CSV, to draw labelled spans')
    p.add_argument('--video', action='store_true', help='write a heatmap video per episode')
    p.add_argument('--bag', action='store_true',
                   help="write a bag of the node's output topics per episode")
    p.add_argument('--vlm-baseline', action='store_true',
                   help='also run the VLM-only baseline (last five frames, no detector)')
    p.add_argument('--encoder-weights', default=None, metavar='PATH',
                   help='local directory with the encoder weights (hub encoders only)')
    p.add_argument('--device', default='auto', help='cpu, cuda or auto (default: auto)')
    add_threads_argument(p)
    p.add_argument('--jobs', type=int, default=1, metavar='N',
                   help='score episodes in N processes of one thread each; the results are '
                        'those of a serial run (default: %(default)s)')
    p.add_argument('--ray', default=None, metavar='ADDRESS', dest='ray_address',
                   help="score episodes as Ray tasks: 'local' starts Ray on this machine "
                        "(--jobs CPUs, default all), else a cluster's address ('auto', "
                        'ray://HOST:10001) whose nodes read EPISODES and --memory at the same '
                        'paths; needs pip install -r requirements/ray.txt')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    add_vlm_arguments(p)
    p.set_defaults(func=_run_replay)


def _vlm_settings(args: argparse.Namespace) -> dict:
    """The --vlm-* flags as semantic-filter settings (node parameter names)."""
    return {'backend': args.vlm, 'url': args.vlm_url, 'model': args.vlm_model,
            'timeout': args.vlm_timeout, 'on_error': args.vlm_on_error,
            'max_new_tokens': args.vlm_max_tokens, 'device': args.vlm_device,
            'fixed_verdict': args.vlm_fixed_verdict, 'fixed_delay': args.vlm_fixed_delay,
            'response_format': args.vlm_response_format, 'clip_frames': args.vlm_clip_frames}


def _run_replay(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.tools.replay import replay
    return replay(
        args.episodes, args.memory, args.output, search=args.search,
        threshold_rule=args.threshold_rule, patch_fraction=args.patch_fraction,
        debounce=args.debounce, device=args.device, encoder_weights=args.encoder_weights,
        image_topic=args.image_topic, joint_topic=args.joint_topic, camera=args.camera,
        force_camera=args.force_camera, episode_selection=args.episode_selection,
        state_key=args.state_key, task=args.task, labels=args.labels, video=args.video,
        bag=args.bag, vlm_baseline=args.vlm_baseline, vlm=_vlm_settings(args),
        vlm_min_consecutive=args.vlm_min_consecutive, vlm_cooldown_s=args.vlm_cooldown,
        jobs=args.jobs, ray_address=args.ray_address, quiet=args.quiet)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'evaluate', help="score replay results against labels (the paper's protocol)",
        description='AUROC and F1 at the optimal threshold of the raw score; TPR, TNR, '
                    'balanced and weighted accuracy per threshold rule; the same end to end '
                    'against failure labels; overall and per episode.')
    p.add_argument('results', metavar='OUT', help='output folder of fidel replay (or a CSV)')
    p.add_argument('--labels', required=True, help='labels CSV: episode,frame,anomaly,failure')
    p.add_argument('--json', default=None, metavar='FILE',
                   help='also write the report as JSON (default: OUT/evaluation.json)')
    p.add_argument('--allow-incomplete', action='store_true',
                   help='evaluate the complete episodes of an interrupted replay, leaving '
                        'the incomplete ones out (default: refuse)')
    p.set_defaults(func=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    from fidel_ros.tools.evaluate import evaluate_command
    return evaluate_command(args)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'bench', help='per-stage latency and throughput at given sizes',
        description='Measure encoder, cost and Sinkhorn latency per frame on this machine, '
                    'for the full and tracked alignments, and the published reference '
                    '(exact EMD in a Python loop over memory steps).')
    p.add_argument('--steps', type=int, nargs='+', default=[100, 300], help='memory steps T')
    p.add_argument('--patches', type=int, nargs='+', default=[196], help='patches P')
    p.add_argument('--features', type=int, nargs='+', default=[128], help='feature dims F')
    p.add_argument('--search', nargs='+', default=list(SEARCHES), choices=list(SEARCHES))
    p.add_argument('--frames', type=int, default=20, help='frames timed per setting')
    p.add_argument('--encoder', nargs='*', default=['efficientnet-lite0'],
                   help='encoders to time (none: skip)')
    p.add_argument('--runtime', nargs='+', default=['auto'],
                   choices=['auto', 'torch', 'onnxruntime'],
                   help='encoder runtimes to time (default: %(default)s)')
    p.add_argument('--random-weights', action='store_true',
                   help='time resnet18 / dinov2-* with random weights built from their '
                        'configs (for machines without their weights)')
    p.add_argument('--reference', action='store_true',
                   help='also time the published way (ot.emd2 in a loop over t)')
    add_threads_argument(p)
    p.add_argument('--device', default='cpu', help='cpu or cuda')
    p.add_argument('--json', default=None, metavar='FILE', help='write results as JSON')
    p.set_defaults(func=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.tools.bench import bench_command
    return bench_command(args)


def _add_sim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'sim', help='labelled episodes from a simulator (Meta-World on MuJoCo)',
        description='Render nominal demonstrations and test episodes with injected anomalies '
                    'as ROS 2 bags, with labels.csv. Needs the sim extra (make setup installs '
                    'it).')
    try:
        from fidel_ros.sim.generate import add_sim_arguments
    except ImportError as error:  # the simulator is an optional extra
        reason = str(error)
        p.set_defaults(func=lambda args: _missing_sim(reason))
        return
    add_sim_arguments(p)
    p.set_defaults(func=_run_sim)


def _missing_sim(reason: str) -> int:
    print(f'fidel sim: the simulator is not installed ({reason}); install the sim extra: '
          'pip install -r requirements/sim.txt', file=sys.stderr)
    return 2


def _run_sim(args: argparse.Namespace) -> int:
    from fidel_ros.sim.generate import run_sim
    return run_sim(args)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'demo', help='the whole system on simulated episodes, end to end',
        description='Generate (or reuse) simulated scenarios, build a memory, start the '
                    'monitor, the stop bridge and a stand-in robot, play a nominal and a '
                    'failure episode through them, then replay and evaluate all test '
                    'episodes offline.')
    p.add_argument('-o', '--output', default='demo_out', help='output folder (default: '
                   '%(default)s)')
    p.add_argument('--small', action='store_true', help='a reduced run (as CI does)')
    p.add_argument('--scenes', choices=['metaworld', 'toy'], default='metaworld',
                   help='simulator behind the scenarios (default: %(default)s)')
    p.add_argument('--seed', type=int, default=0)
    p.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.tools.demo import demo_command
    return demo_command(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='fidel',
        description='FIDeL failure monitor: offline tools. Build a memory of expert '
                    'demonstrations, replay recordings through the monitor, evaluate '
                    'against labels, benchmark, simulate.')
    from fidel_ros import __version__
    parser.add_argument('--version', action='version', version=f'fidel_ros {__version__}')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for add in (_add_build_memory, _add_replay, _add_evaluate, _add_bench, _add_sim,
                _add_demo):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f'fidel {args.command}: interrupted', file=sys.stderr)
        return 130
    except (ValueError, OSError) as error:
        if os.environ.get('FIDEL_DEBUG'):
            raise
        print(f'fidel {args.command}: error: {error}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
