"""The `fidel` command: offline tools around the monitor.

    fidel build-memory DEMOS... -o MEMORY     encode, build statistics, calibrate (cross-fitted)
    fidel calibrate MEMORY RUNS... -o OUT     the bands recalibrated on the policy's own runs
    fidel replay EPISODES... --memory MEMORY -o OUT
    fidel evaluate OUT --labels LABELS.csv
    fidel bench                               per-stage latency and throughput
    fidel sim -o OUT                          labelled episodes from a simulator
    fidel demo                                the whole system on simulated episodes

This module only parses: each command is a typed Python function that it forwards the
options to (fidel_ros.tools.build.build_memory, tools.calibrate.calibrate_memory,
tools.evaluate.evaluate_command,
tools.bench.bench, tools.demo.demo, sim.generate.simulate). Those modules are imported
inside each command (torch, the simulator) so that `fidel --help` answers at once.
Errors the user can fix (a FidelError, or an OSError such as a missing file) are printed as
one line, `fidel COMMAND: error: MESSAGE`, exit status 2 (FIDEL_DEBUG=1: the traceback); a
stop by SIGINT or SIGTERM is one line too, exit status 128 + the signal's number.
"""

import argparse
import os
from pathlib import Path
import signal
import sys
from typing import Any, Callable, TYPE_CHECKING

from fidel_ros import __version__
from fidel_ros.core.choices import (ALIGNMENTS, DEFAULT_ALIGNMENT, DEFAULT_ALPHA, DEFAULT_FOLDS,
                                    DEFAULT_IMAGE_TOPIC, DEFAULT_JOINT_TOPIC,
                                    DEFAULT_PATCH_FRACTION)
from fidel_ros.core.device import DEFAULT_DEVICE, DEVICE_HELP
from fidel_ros.runtime.settings import Setting, SETTING, SETTINGS, set_threads, SettingError
from fidel_ros.errors import FidelError

if TYPE_CHECKING:  # the module reads bags: `fidel --help` does without it
    from fidel_ros.tools.replay_settings import ReplaySettings


def arg_type(name: str) -> Callable[[str], Any]:
    """An argparse `type=` that applies the setting's check, the node's (argparse then prints
    one line)."""
    setting = SETTING[name]

    def parse(text: str) -> Any:
        try:
            return setting.check(text)
        except SettingError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
    parse.__name__ = setting.kind.__name__  # argparse names the type in its message
    return parse


def _whole_number(low: int, high: int | None, says: str) -> Callable[[str], int]:
    """An argparse type: a whole number from ``low`` to ``high`` (None: no limit), else an
    error saying the value is not ``says``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f'{text!r} is not {says}')
        return value
    return parse


# `fidel bench --cameras`; its sizes and counts (0 divided by zero, a negative size made a
# negative tensor: tracebacks)
_camera_count = _whole_number(1, 8, 'a number of cameras from 1 to 8')
_positive = _whole_number(1, None, 'a whole number >= 1')


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--threads', type=arg_type('torch_threads'), default=None, metavar='N',
                        help='torch CPU threads (default: 1 on machines with <= 4 cores, '
                             'else half the cores, at most 8)')


def setting_help(setting: Setting) -> str:
    """An option's help: the setting's description, and its default unless it says it."""
    text = setting.description.removesuffix('.')
    if setting.unset is not None and setting.default == setting.unset[0]:
        return f'{text} (default: {setting.unset[1]})'
    if setting.default == '' or setting.required:
        return text
    return f'{text} (default: %(default)s)'


def add_setting_options(parser: argparse.ArgumentParser) -> None:
    """The options of the settings table's rows that have one (fidel_ros.runtime.settings):
    dest its field, default and check the node's; the VLM's in a group of their own."""
    vlm = parser.add_argument_group('semantic filter (VLM)')
    for setting in SETTINGS:
        if not setting.option:
            continue
        options: dict[str, Any] = {
            'dest': setting.field,
            'help': argparse.SUPPRESS if setting.hidden else setting_help(setting)}
        group = vlm if setting.name.startswith('vlm.') or setting.name == 'task_description' \
            else parser
        if setting.kind is bool:  # a flag that turns on what is off by default
            assert setting.default is False, setting.name
            group.add_argument(setting.option, action='store_true', **options)
            continue
        options['metavar'] = setting.metavar
        if setting.required:
            options['required'] = True
        else:
            options['default'] = setting.default
        if setting.choices:
            options['choices'] = setting.choices
        else:
            options['type'] = arg_type(setting.name) if setting.range or setting.unset \
                else setting.kind
        group.add_argument(setting.option, **options)


def _add_build_memory(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'build-memory', help='build a memory of demonstrations and calibrate its thresholds',
        description='Encode demonstration episodes, build the per-step patch statistics '
                    'from all of them and calibrate the conformal thresholds by cross-fitting: '
                    'each fold of demonstrations is scored by the memory of the others. DEMOS '
                    'are ROS 2 bags (directory, .mcap or .db3), folders of bags, or LeRobot '
                    'dataset directories.')
    p.add_argument('demos', nargs='+', metavar='DEMOS', help='demonstration recordings')
    p.add_argument('-o', '--output', required=True, metavar='MEMORY',
                   help='memory file to write (.safetensors); an existing one needs --force')
    p.add_argument('--force', action='store_true',
                   help='replace an existing memory file at MEMORY')
    p.add_argument('--image-topic', action='append', default=[], metavar='[NAME=]TOPIC',
                   help='image topic of a camera in the bags, repeated for several cameras, '
                        'each named NAME or after its topic (/wrist/image_raw: wrist); the '
                        f'first anchors the frame sets (default: one, {DEFAULT_IMAGE_TOPIC})')
    p.add_argument('--joint-topic', default=DEFAULT_JOINT_TOPIC,
                   help='joint-state topic in the bags, or several comma-separated (drivers '
                        'publishing apart, merged joint by joint; default: %(default)s)')
    p.add_argument('--camera', action='append', default=[], metavar='[NAME=]KEY',
                   help='LeRobot camera key, repeated for several cameras, each named NAME '
                        'or after its key (observation.images.wrist: wrist; default: one, '
                        'the first video feature); the memory remembers them')
    _add_frame_slop(p)
    _add_lerobot_selection(p)
    p.add_argument('--encoder', default='efficientnet-lite0',
                   help='patch encoder (default: %(default)s; also resnet18, dinov2-small, '
                        'dinov2-base)')
    p.add_argument('--encoder-weights', default=None, metavar='PATH',
                   help='local directory with the encoder weights (hub encoders only)')
    p.add_argument('--steps', type=int, default=None,
                   help='memory steps T (default: median demo length, capped at 300)')
    p.add_argument('--alpha', type=float, default=DEFAULT_ALPHA,
                   help='false-alarm rate per nominal episode (default: %(default)s)')
    p.add_argument('--patch-fraction', type=float, default=DEFAULT_PATCH_FRACTION,
                   help='fraction of patches above their bound that flags a frame under '
                        'CP-time+space (default: %(default)s)')
    p.add_argument('--mask', default=None, metavar='PNG',
                   help='patch mask image, white = watched (same size as the camera frames)')
    p.add_argument('--folds', type=int, default=DEFAULT_FOLDS,
                   help='calibration folds: each fold of the demonstrations is scored by the '
                        'memory of the others (default: %(default)s, or one per '
                        'demonstration when there are fewer)')
    p.add_argument('--delta', type=float, default=None,
                   help='training-conditional guarantee: with probability 1 - DELTA over the '
                        'demonstrations, the false-alarm rate is at most alpha (needs more '
                        'demonstrations; default: none, a guarantee on average)')
    p.add_argument('--seed', type=int, default=0,
                   help='seed of the fold assignment (default: 0)')
    p.add_argument('--task', default=None,
                   help='task description, for the semantic filter (default: the LeRobot '
                        "dataset's task text, else none)")
    p.add_argument('--domain', default=None, metavar='STEP',
                   help='preprocessing before the encoder, on the memory and on every query '
                        'frame, that brings compressed and raw frames into one domain: '
                        'blur:SIGMA or jpeg:QUALITY (see docs/benchmarks.md, "Compressed '
                        'video against raw frames"; default: none)')
    p.add_argument('--alignment', choices=list(ALIGNMENTS), default=DEFAULT_ALIGNMENT,
                   help='how demonstrations are aligned onto the memory steps: dtw to the '
                        'medoid demonstration (on joint states when present) or uniform '
                        'time scaling (progress) (default: %(default)s)')
    p.add_argument('--pca', type=int, default=None, metavar='DIMS',
                   help='reduce patch features to DIMS by PCA fitted on the demonstrations')
    p.add_argument('--device', default=DEFAULT_DEVICE,
                   help=f'{DEVICE_HELP} (default: %(default)s)')
    add_threads_argument(p)
    p.add_argument('--joint-slop-s', type=arg_type('joint_slop_s'),
                   default=SETTING['joint_slop_s'].default,
                   help="each frame's joint state must be within this many seconds of it, "
                        "as the node pairs them (its joint_slop_s); a demonstration with a "
                        'frame further from every joint state is refused (default: '
                        '%(default)s)')
    p.add_argument('--joints', nargs='+', default=None, metavar='NAME',
                   help='the joints the memory watches, by name (default: every joint the '
                        "demonstrations' joint states name); leave out what the policy does "
                        'not move (a head, wheels, another arm): the node and replay then '
                        'take these from each joint state')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=_run_build_memory)


def _add_frame_slop(p: argparse.ArgumentParser) -> None:
    p.add_argument('--frame-slop-s', type=arg_type('frame_slop_s'),
                   default=SETTING['frame_slop_s'].default,
                   help=setting_help(SETTING['frame_slop_s']))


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
    from fidel_ros.io.lerobot import parse_episode_selection
    from fidel_ros.tools.build import build_memory
    report = build_memory(
        args.demos, args.output, image_topic=args.image_topic, joint_topic=args.joint_topic,
        camera=args.camera, frame_slop_s=args.frame_slop_s, joint_slop_s=args.joint_slop_s,
        episodes=parse_episode_selection(args.episode_selection),
        state_key=args.state_key, encoder=args.encoder, encoder_weights=args.encoder_weights,
        steps=args.steps, alpha=args.alpha, patch_fraction=args.patch_fraction,
        mask=args.mask, seed=args.seed, task=args.task, domain=args.domain,
        alignment=args.alignment, pca=args.pca, device=args.device,
        force=args.force, folds=args.folds, delta=args.delta, joints=args.joints,
        progress=not args.quiet)
    print(report.text())
    return 0


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'calibrate', help="recalibrate a memory's bands on successful runs of the policy",
        description="Score successful runs of the deployed policy against a memory, exactly "
                    "as the node scores frames, and write the memory with every band "
                    "calibrated on them (split conformal: the memory and its per-step "
                    "models stay the demonstrations'). A new run of that policy then alarms "
                    "with probability at most alpha. RUNS are ROS 2 bags, folders of bags or "
                    "LeRobot dataset directories, all successful.")
    p.add_argument('memory', metavar='MEMORY', help='memory file built by fidel build-memory')
    p.add_argument('runs', nargs='+', metavar='RUNS', help='successful runs of the policy')
    p.add_argument('-o', '--output', required=True, metavar='OUT',
                   help='memory file to write; an existing one (MEMORY too) needs --force')
    p.add_argument('--force', action='store_true', help='replace an existing file at OUT')
    p.add_argument('--alpha', type=float, default=None,
                   help="false-alarm rate per run of the policy (default: the memory's)")
    p.add_argument('--delta', type=float, default=None,
                   help='training-conditional guarantee: with probability 1 - DELTA over the '
                        'runs, the false-alarm rate is at most alpha (needs more runs)')
    p.add_argument('--labels', default=None, metavar='CSV',
                   help='labels of the runs (episode,frame,anomaly,failure): a run with an '
                        'anomalous or failing frame is refused')
    p.add_argument('--image-topic', action='append', default=[], metavar='[NAME=]TOPIC',
                   help="image topic of a camera of the memory in the bags, NAME=TOPIC "
                        "(repeated) or, for a memory of one camera, TOPIC (default: the "
                        "memory's; another one is refused without --force-camera)")
    p.add_argument('--joint-topic', default=None,
                   help="joint-state topic in the bags, or several comma-separated (default: "
                        "the memory's)")
    p.add_argument('--camera', action='append', default=[], metavar='[NAME=]KEY',
                   help="LeRobot camera key of a camera of the memory, as --image-topic "
                        "(default: the memory's; another one is refused without "
                        '--force-camera)')
    p.add_argument('--force-camera', action='store_true',
                   help='read a camera key or image topic other than the memory was built '
                        'from: the same camera recorded under another name (with a warning; '
                        'its frames must still have the size and kind of the memory\'s)')
    p.add_argument('--accept-wide-band', action='store_true',
                   help="write the memory even when the runs' band is more than 5 times the "
                        "demonstrations' (refused by default: runs of another task, scene or "
                        'camera, or failed ones, give a monitor that sees almost no failure)')
    _add_frame_slop(p)
    _add_lerobot_selection(p)
    p.add_argument('--joint-slop-s', type=arg_type('joint_slop_s'),
                   default=SETTING['joint_slop_s'].default,
                   help=setting_help(SETTING['joint_slop_s']))
    p.add_argument('--encoder-weights', default=None, metavar='PATH',
                   help='the encoder weights the memory was built with, if not packaged')
    p.add_argument('--device', default=DEFAULT_DEVICE,
                   help=f'{DEVICE_HELP} (default: %(default)s)')
    add_threads_argument(p)
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=_run_calibrate)


def _run_calibrate(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.io.lerobot import parse_episode_selection
    from fidel_ros.tools.calibrate import calibrate_memory
    report = calibrate_memory(
        args.memory, args.runs, args.output, alpha=args.alpha, delta=args.delta,
        labels=args.labels, image_topic=args.image_topic, joint_topic=args.joint_topic,
        camera=args.camera, episodes=parse_episode_selection(args.episode_selection),
        state_key=args.state_key, joint_slop_s=args.joint_slop_s,
        frame_slop_s=args.frame_slop_s,
        encoder_weights=args.encoder_weights, device=args.device, force=args.force,
        force_camera=args.force_camera, accept_wide_band=args.accept_wide_band,
        progress=not args.quiet)
    print(report.text())
    return 0


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'replay', help='run the online pipeline over recorded episodes',
        description='Run the same pipeline as the live monitor over recordings. Writes '
                    'OUT/<episode>/scores.csv and plot.png per episode, OUT/scores.csv for '
                    'all of them, and on request heatmap videos and a bag of the output '
                    'topics.')
    p.add_argument('episodes', nargs='+', metavar='EPISODES', help='recordings to replay')
    p.add_argument('-o', '--output', required=True, metavar='OUT', help='output folder')
    add_setting_options(p)  # the node's settings that replay offers
    p.add_argument('--image-topic', action='append', default=[], metavar='[NAME=]TOPIC',
                   help="image topic of a camera of the memory in the bags, NAME=TOPIC "
                        "(repeated) or, for a memory of one camera, TOPIC (default: the "
                        f"memory's, else {DEFAULT_IMAGE_TOPIC}, or its /compressed twin when "
                        'a bag holds only that; another camera is refused without '
                        '--force-camera)')
    p.add_argument('--joint-topic', default=DEFAULT_JOINT_TOPIC,
                   help='joint-state topic in the bags, or several comma-separated (drivers '
                        'publishing apart, merged joint by joint; default: %(default)s)')
    p.add_argument('--camera', action='append', default=[], metavar='[NAME=]KEY',
                   help="LeRobot camera key of a camera of the memory, as --image-topic "
                        "(default: the memory's; another one is refused without "
                        '--force-camera)')
    p.add_argument('--force-camera', action='store_true',
                   help='score a camera key or image topic other than the memory was built '
                        'from (with a warning)')
    _add_lerobot_selection(p)
    p.add_argument('--labels', default=None, help='labels CSV, to draw labelled spans')
    p.add_argument('--video', action='store_true', help='write a heatmap video per episode')
    p.add_argument('--bag', action='store_true',
                   help="write a bag of the node's output topics per episode")
    p.add_argument('--vlm-baseline', action='store_true',
                   help='also run the VLM-only baseline (last five frames, no detector)')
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
    p.set_defaults(func=_run_replay)


def _run_replay(args: argparse.Namespace) -> int:
    from fidel_ros.io.results import OutputLock
    # replay() takes this lock itself; taking it here first refuses a second run into the
    # same OUT before the seconds of importing torch (tens of seconds on a loaded machine)
    with OutputLock(args.output):
        return _replay_command(args)


def _replay_command(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.tools.replay import replay
    return replay(args.episodes, replay_settings(args), jobs=args.jobs,
                  ray_address=args.ray_address, episode_selection=args.episode_selection,
                  state_key=args.state_key)


def replay_settings(args: argparse.Namespace) -> 'ReplaySettings':
    """`fidel replay`'s options as its typed settings (each option's dest is its field)."""
    from fidel_ros.tools.replay_settings import replay_fields, ReplaySettings
    values: dict[str, Any] = {}
    for name in replay_fields():
        value = getattr(args, name)
        values[name] = tuple(value) if isinstance(value, list) else value
    return ReplaySettings(**values)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'evaluate', help="score replay results against labels (the paper's protocol)",
        description='AUROC and F1 at the optimal threshold of the raw score; TPR, TNR, '
                    'balanced and weighted accuracy per threshold rule; the same end to end '
                    'against failure labels; overall and per episode. Beside them, per '
                    'episode kind: detection delays from the labelled onset to the first '
                    'alarm (median and 90th percentile, frames and seconds; detected, '
                    'missed, alarmed before onset) and the share of nominal episodes that '
                    'alarm; the same for the latched failure flag.')
    p.add_argument('results', metavar='OUT', help='output folder of fidel replay (or a CSV)')
    p.add_argument('--labels', required=True,
                   help='labels CSV: episode,frame,anomaly[,failure][,kind][,onset] (kind and '
                        'onset as fidel sim writes them: per episode)')
    p.add_argument('--json', default=None, metavar='FILE',
                   help='also write the report as JSON (default: OUT/evaluation.json)')
    p.add_argument('--allow-incomplete', action='store_true',
                   help='evaluate the complete episodes of an interrupted replay, leaving '
                        'the incomplete ones out (default: refuse)')
    p.set_defaults(func=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    from fidel_ros.tools.evaluate import evaluate_command
    evaluate_command(args.results, args.labels, json_path=args.json,
                     allow_incomplete=args.allow_incomplete)
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'bench', help='per-stage latency and throughput at given sizes',
        description='Measure encoder, cost and Sinkhorn latency per frame on this machine, '
                    'for the filter, and the published reference (exact EMD in a Python '
                    'loop over memory steps).')
    p.add_argument('--steps', type=_positive, nargs='+', default=[100, 300],
                   help='memory steps T')
    p.add_argument('--patches', type=_positive, nargs='+', default=[196], help='patches P')
    p.add_argument('--features', type=_positive, nargs='+', default=[128],
                   help='feature dims F')
    p.add_argument('--frames', type=_positive, default=20, help='frames timed per setting')
    p.add_argument('--encoder', nargs='*', default=['efficientnet-lite0'],
                   help='encoders to time (--encoder with no name: skip them)')
    p.add_argument('--runtime', nargs='+', default=['auto'],
                   choices=['auto', 'torch', 'onnxruntime'],
                   help='encoder runtimes to time (default: %(default)s)')
    p.add_argument('--random-weights', action='store_true',
                   help='time resnet18 / dinov2-* with random weights built from their '
                        'configs (for machines without their weights)')
    p.add_argument('--reference', action='store_true',
                   help='also time the published way (ot.emd2 in a loop over t)')
    p.add_argument('--cameras', type=_camera_count, nargs='+', default=[], metavar='N',
                   help='also time a frame set of N cameras end to end (the first encoder, '
                        'one call for the set, then the filter and a transport per camera), '
                        'p50 and p95 ms per frame set, e.g. --cameras 1 2')
    add_threads_argument(p)
    p.add_argument('--device', default='cpu', help=f'{DEVICE_HELP} (default: %(default)s)')
    p.add_argument('--json', default=None, metavar='FILE', help='write results as JSON')
    p.set_defaults(func=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    _threads(args)
    from fidel_ros.tools.bench import bench
    bench(steps=args.steps, patches=args.patches, features=args.features,
          frames=args.frames, encoders=args.encoder or (),
          runtimes=args.runtime, random_weights=args.random_weights,
          reference=args.reference, device=args.device, cameras=args.cameras,
          json_path=args.json)
    return 0


def _add_sim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        'sim', help='labelled episodes from a simulator (Meta-World on MuJoCo)',
        description='Render nominal demonstrations and test episodes with injected anomalies '
                    'as ROS 2 bags, with labels.csv. Needs the sim extra (make setup installs '
                    'it).')
    try:
        from fidel_ros.sim import generate
        from fidel_ros.sim.anomalies import ANOMALIES
    except ImportError as error:  # the simulator is an optional extra
        reason = str(error)
        p.set_defaults(func=lambda args: _missing_sim(reason))
        return
    p.add_argument('-o', '--out', type=Path, default=Path('scenarios'),
                   help='output folder (default: %(default)s); rerunning resumes')
    p.add_argument('--task', default=generate.DEFAULT_TASK,
                   help='Meta-World v3 task with a scripted expert (default: %(default)s)')
    p.add_argument('--demos', type=int, default=generate.DEFAULT_DEMOS,
                   help='nominal demonstrations (default: %(default)s)')
    p.add_argument('--tests', type=int, default=generate.DEFAULT_TESTS,
                   help='test episodes, cycling nominal and each kind (default: %(default)s)')
    p.add_argument('--seed', type=int, default=0, help='random seed (default: 0)')
    p.add_argument('--size', default=str(generate.DEFAULT_SIZE),
                   help='image size N or WxH (default: %(default)s)')
    p.add_argument('--kinds', default=','.join(generate.DEFAULT_KINDS),
                   help=f'comma-separated anomaly kinds, or all; known: '
                        f'{", ".join(ANOMALIES)} (default: %(default)s)')
    p.add_argument('--max-steps', type=int, default=generate.DEFAULT_MAX_STEPS,
                   help='longest nominal episode in control steps (default: %(default)s)')
    p.add_argument('--rate', type=float, default=generate.DEFAULT_RATE_HZ,
                   help='stamp rate in Hz (default: %(default)s)')
    p.add_argument('--steps-per-frame', type=int, default=1, metavar='K',
                   help='control steps between two frames: the expert acts at every step, '
                        'the camera sees every K-th (2 at --rate 10: the arm moves twice as '
                        'far between frames; default: %(default)s)')
    p.add_argument('--counts', default=None, metavar='KIND=N,...',
                   help='test episodes per kind instead of --tests, e.g. '
                        'nominal=20,slower=24,drop=5')
    p.add_argument('--time-cap', type=float, default=generate.DEFAULT_TIME_CAP,
                   help='anomalous episodes whose task fails run to this many times their '
                        'nominal length (default: %(default)s)')
    p.add_argument('--cameras', default='fixed', metavar='fixed[,wrist,behind]',
                   help='the views each frame holds, each on its own image topic at the '
                        "frame's stamp: fixed (/camera/image_raw, always), wrist (the "
                        "gripper's camera: the fingers and what is under them, "
                        '/wrist/image_raw), behind (behind the hand, /behind/image_raw); '
                        'two cameras: --cameras fixed,wrist (default: %(default)s)')
    p.add_argument('--antialias', action='store_true',
                   help='4x multisampling (about 3x slower rendering)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    p.add_argument('--list-kinds', action='store_true', help='print the anomaly kinds and exit')
    p.set_defaults(func=_run_sim)


def _missing_sim(reason: str) -> int:
    print(f'fidel sim: the simulator is not installed ({reason}); install the sim extra: '
          'pip install -r requirements/sim.txt', file=sys.stderr)
    return 2


def _run_sim(args: argparse.Namespace) -> int:
    from fidel_ros.sim.generate import print_kinds, simulate
    if args.list_kinds:
        print_kinds()
        return 0
    simulate(args.out, task=args.task, demos=args.demos, tests=args.tests, seed=args.seed,
             size=args.size, kinds=args.kinds, max_steps=args.max_steps, rate=args.rate,
             time_cap=args.time_cap, antialias=args.antialias,
             steps_per_frame=args.steps_per_frame, counts=args.counts,
             cameras=args.cameras, progress=not args.no_progress)
    return 0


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
    from fidel_ros.tools.demo import demo
    return demo(args.output, small=args.small, scenes=args.scenes, seed=args.seed)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='fidel',
        description='FIDeL failure monitor: offline tools. Build a memory of expert '
                    'demonstrations, replay recordings through the monitor, evaluate '
                    'against labels, benchmark, simulate.')
    parser.add_argument('--version', action='version', version=f'fidel_ros {__version__}')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for add in (_add_build_memory, _add_calibrate, _add_replay, _add_evaluate, _add_bench,
                _add_sim, _add_demo):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as stop:  # tools.signals.Interrupted says which signal
        signum = int(getattr(stop, 'signum', signal.SIGINT))
        print(f'fidel {args.command}: stopped by {signal.Signals(signum).name}',
              file=sys.stderr)
        return 128 + signum
    except (FidelError, OSError) as error:
        if os.environ.get('FIDEL_DEBUG'):
            raise
        print(f'fidel {args.command}: error: {error}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
