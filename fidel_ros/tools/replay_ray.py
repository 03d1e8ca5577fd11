"""`fidel replay --ray ADDRESS`: episodes as Ray tasks, for datasets beyond one machine.

Each episode is one task (one CPU, one thread) that runs the `--jobs` worker function into
a scratch folder on its node and returns the episode's summary and folder (a tar) to the
driver, which publishes it into OUT as a serial run does: OUT is only on the driver's
disk. Every node must have fidel_ros installed and read the episodes, the memory and the
labels at the same paths as the driver (shared storage, or a local instance).

The run owns its Ray connection: 'local' starts an instance on this machine, any other
address joins a running cluster ('auto', 'ray://HOST:10001'); both end with the run, so a
run's workers (and the runner each builds once) never serve another run.
"""

from __future__ import annotations

import atexit
from dataclasses import replace
import io
import logging
import os
from pathlib import Path
import shutil
import signal
import socket
import tarfile
import tempfile
import threading
from typing import Any, Callable, Iterator, Sequence

from fidel_ros.errors import ToolError
from fidel_ros.io.results import publish_episode, staging_dir
from fidel_ros.tools.replay_settings import EpisodeReplay, ReplayTask

LOCAL = 'local'
INSTALL_HINT = 'pip install -r requirements/ray.txt'
NODE_HINT = ('every node needs fidel_ros and ray installed, and the episodes and the memory '
             'at the paths the driver was given')


class RayReplayError(ToolError, ValueError):
    """Ray is missing, or the cluster cannot be reached; the message says how to fix it."""


def _import_ray() -> Any:
    try:
        import ray  # an optional extra, and slow to import: only for --ray
    except ImportError as error:
        raise RayReplayError(f'--ray needs the ray package ({error}): {INSTALL_HINT}') from None
    return ray


# This process's scratch folder when it is a Ray worker: the runner it builds on its first
# episode keeps its output folder, so every episode it replays lands here.
_SCRATCH: list[Path] = []


def _scratch(root: str) -> Path:
    """This worker's scratch folder, in the run's scratch root (``root``, which the driver
    made and removes when the run ends: Ray ends its workers without their exit handlers,
    so a folder only a worker knew of outlived the run). On another machine than the
    driver's, the root is made there, and the worker removes its own folder on a normal
    exit."""
    if not _SCRATCH:
        folder = Path(root) / f'worker-{os.getpid()}'
        folder.mkdir(parents=True, exist_ok=True)
        _SCRATCH.append(folder)
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
    return _SCRATCH[0]


def _pack(folder: Path) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode='w') as tar:
        tar.add(folder, arcname='.')
    return buffer.getvalue()


def _unpack(archive: bytes, folder: Path) -> None:
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter='data')


def _replay_on_node(replay_one: Callable[[ReplayTask], EpisodeReplay],
                    task: ReplayTask, scratch_root: str) -> tuple[EpisodeReplay, bytes]:
    """A Ray task: one episode replayed into this node's scratch folder, sent back whole."""
    settings, cameras, source = task
    scratch = _scratch(scratch_root)
    summary = replay_one((replace(settings, output=str(scratch)), cameras, source))
    folder = scratch / source.name
    try:
        return summary, _pack(folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _check_reachable(address: str) -> None:
    """An address HOST:PORT (or ray://HOST:PORT) where nothing answers fails at once: Ray
    would retry it for ever."""
    host, colon, port = address.removeprefix('ray://').rpartition(':')
    if not colon or not port.isdigit():
        return  # 'auto', or Ray says what is wrong with it
    try:
        socket.create_connection((host.strip('[]'), int(port)), timeout=5).close()
    except OSError as error:
        raise RayReplayError(f'--ray {address}: nothing answers at {host}:{port} ({error}); '
                             'start the cluster (ray start --head) or give its address') from None


def _first_line(error: BaseException) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


class RayReplay:
    """A Ray connection for one replay: `imap` is the counterpart of `Pool.imap` that also
    brings each episode's folder back into OUT; `close` cancels what is still running and
    ends the connection (and a local instance)."""

    def __init__(self, address: str, num_cpus: int | None = None) -> None:
        self.ray = _import_ray()
        if self.ray.is_initialized():
            raise RayReplayError('--ray: Ray is already initialized in this process; a replay '
                                 'connects on its own (call ray.shutdown() first)')
        options: dict[str, Any] = {'log_to_driver': False, 'logging_level': logging.ERROR}
        if address == LOCAL:
            options.update(address=LOCAL, num_cpus=num_cpus, include_dashboard=False)
        else:
            _check_reachable(address)
            options.update(address=address)
        # ray.init replaces the SIGTERM (and its core worker the SIGINT) handler: the run's
        # own handlers are put back, so that a signal still marks the manifest.
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            handlers = {n: signal.getsignal(n) for n in (signal.SIGINT, signal.SIGTERM)}
        try:
            self.ray.init(**options)
        except (ConnectionError, RuntimeError, ValueError) as error:
            raise RayReplayError(f'--ray {address}: cannot start or reach Ray '
                                 f'({_first_line(error)}); give "local", "auto" or '
                                 'ray://HOST:10001') from None
        finally:
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
        self._pending: list[Any] = []
        # the workers' scratch folders (on this machine): removed by close()
        self._scratch_root = tempfile.mkdtemp(prefix='fidel-replay-ray-')

    def imap(self, replay_one: Callable[[ReplayTask], EpisodeReplay],
             tasks: Sequence[ReplayTask]) -> Iterator[EpisodeReplay]:
        """Submit every episode now; yield their summaries in order, each once its folder
        is published in OUT (the task's settings.output)."""
        remote = self.ray.remote(num_cpus=1)(_replay_on_node)
        self._pending = [remote.remote(replay_one, task, self._scratch_root) for task in tasks]
        return self._collect(tasks)

    def _collect(self, tasks: Sequence[ReplayTask]) -> Iterator[EpisodeReplay]:
        for task in tasks:
            settings, source = task[0], task[2]
            try:
                summary, archive = self._get(self._pending[0])
            except self.ray.exceptions.RayError as error:
                cause = getattr(error, 'cause', None)
                if isinstance(cause, Exception) and \
                        not isinstance(cause, self.ray.exceptions.RayError):
                    # the episode's own error (an unreadable episode, say), as a serial run
                    # raises it, rather than the remote traceback
                    raise cause from error
                raise RayReplayError(f'episode {source.name}: its Ray task failed '
                                     f'({_first_line(cause or error)}); {NODE_HINT}') from error
            self._pending.pop(0)
            out_dir = Path(settings.output)
            staging = staging_dir(out_dir, source.name)
            _unpack(archive, staging)
            publish_episode(staging, out_dir / source.name)
            yield summary

    def _get(self, ref: Any) -> Any:
        """ray.get, with SIGINT and SIGTERM only noted while Ray waits and then handed to
        the handlers of the run: one raised inside Ray's wait comes out as a bare
        KeyboardInterrupt, which no longer says which signal stopped the run."""
        caught: list[int] = []
        saved: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            saved = {n: signal.signal(n, lambda signum, frame: caught.append(signum))
                     for n in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not caught and not self.ray.wait([ref], timeout=0.1)[0]:
                pass
        finally:
            for signum, handler in saved.items():
                signal.signal(signum, handler)
        if caught:
            handler = saved[caught[0]]
            if callable(handler):
                handler(caught[0], None)  # the run's handler raises Interrupted
            else:
                signal.raise_signal(caught[0])  # the default action
        return self.ray.get(ref)

    def close(self) -> None:
        """Cancel the episodes not yet collected and disconnect (stopping a local instance)."""
        for ref in self._pending:
            self.ray.cancel(ref, force=True)
        self._pending = []
        if self.ray.is_initialized():
            self.ray.shutdown()
        shutil.rmtree(self._scratch_root, ignore_errors=True)
