"""The failure latch, and the file that keeps it across a restart of the monitor.

An e-stop stays pressed until someone releases it; so does a latched failure, until
``~/reset``. A monitor that crashed or was killed while latched (and was respawned) would
otherwise come back with ``~/failure`` false, and a controller that stops the robot while it
is true would let the robot go on. With a file, the latch is written when it rises, removed
when it is reset, and read when the monitor starts: a restarted monitor says failure from
its first message, with the reason it latched before. A deliberate stop (Ctrl-C, SIGTERM,
shutdown) removes it: starting the monitor again is then someone's act, as a reset is.
"""

from __future__ import annotations

import contextlib
from datetime import datetime, timezone
import json
import os
from pathlib import Path
from typing import Mapping

# The "format" field of every latch file (a JSON object).
LATCH_FORMAT = 'fidel-failure-latch/1'
# The failure_latch_file parameter's value that picks default_latch_path.
AUTO = 'auto'


def default_latch_path(node_name: str, environ: Mapping[str, str] = os.environ) -> Path:
    """Where a monitor named ``node_name`` (fully qualified: /robot/fidel) keeps its latch:
    ``$ROS_HOME/fidel/domain_<ROS_DOMAIN_ID>/<name>.failure_latch.json``, ROS_HOME defaulting
    to ~/.ros as ROS itself does (its logs are there), the domain to 0, the name's slashes as
    dots (robot.fidel): monitors of one name on other domains are other robots."""
    home = environ.get('ROS_HOME') or str(Path.home() / '.ros')
    domain = environ.get('ROS_DOMAIN_ID', '').strip() or '0'
    name = node_name.strip('/').replace('/', '.') or 'fidel'
    return Path(home).expanduser() / 'fidel' / f'domain_{domain}' / f'{name}.failure_latch.json'


def latch_path(setting: str, node_name: str,
               environ: Mapping[str, str] = os.environ) -> Path | None:
    """The file of the failure_latch_file setting: ``auto``, a path, or '' (None: off)."""
    if not setting:
        return None
    if setting == AUTO:
        return default_latch_path(node_name, environ)
    return Path(setting).expanduser()


class FailureLatch:
    """The e-stop convention: once a failure is confirmed it stays until reset; with a
    ``path``, across a restart too (see the module's docstring).

    The file is written atomically on the rising edge and removed on reset. A file that
    cannot be written or removed leaves ``file_error`` saying so (the latch itself holds in
    this process either way); the caller reports it.
    """

    def __init__(self, path: Path | None = None, node_name: str = '') -> None:
        self.failed = False
        self.onset_stamp_ns: int | None = None
        self.reason = ''   # why it is set
        self.path = path
        self.node_name = node_name
        self.file_error = ''  # the last write or removal that failed, '' after one succeeds

    def restore(self) -> bool:
        """Latch if the file says a failure was latched before this process; True if so.
        A file that is there but unreadable latches too (it may record a failure)."""
        if self.path is None or not (self.path.exists() or self.path.is_symlink()):
            return False
        try:
            record = json.loads(self.path.read_text())
            if not isinstance(record, dict) or record.get('format') != LATCH_FORMAT:
                raise ValueError(f"not a latch file (no \"format\": \"{LATCH_FORMAT}\")")
            reason, when = str(record['reason']), str(record['latched_at'])
            stamp = record.get('stamp_ns')
            self.onset_stamp_ns = int(stamp) if isinstance(stamp, int) else None
            self.reason = f'latched before this monitor started, at {when}: {reason}'
        except (OSError, ValueError, KeyError, TypeError) as error:
            self.reason = (f'the latch file {self.path} is there but cannot be read ({error}): '
                           'a failure may have latched before this monitor started')
        self.failed = True
        return True

    def check_writable(self) -> str:
        """'' if the file's folder exists (made if need be) and is writable, else why not:
        said at start-up, so that a latch that could not be kept is known before one rises."""
        if self.path is None:
            return ''
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            return f'the latch file {self.path} cannot be written ({error})'
        if not os.access(self.path.parent, os.W_OK):
            return f'the latch file {self.path} cannot be written (its folder is read-only)'
        return ''

    def confirm(self, stamp_ns: int, reason: str = '') -> bool:
        """Latch a confirmed failure; returns True on the rising edge only."""
        if self.failed:
            return False
        self.failed = True
        self.onset_stamp_ns = stamp_ns
        self.reason = reason
        self._write()
        return True

    def reset(self) -> None:
        self.failed = False
        self.onset_stamp_ns = None
        self.reason = ''
        self.remove_file()

    def forget_file(self) -> None:
        """The process stops deliberately: the file is removed, and not written again should
        the latch rise while it stops (the latch stays as it is in this process)."""
        self.remove_file()
        self.path = None

    def remove_file(self) -> None:
        if self.path is None:
            return
        try:
            self.path.unlink()
        except (FileNotFoundError, NotADirectoryError):
            pass  # not there: nothing to remove
        except OSError as error:
            self.file_error = (f'could not remove the latch file {self.path} ({error}): a '
                               'restarted monitor will start latched')
            return
        self.file_error = ''

    def _write(self) -> None:
        if self.path is None:
            return
        record = {'format': LATCH_FORMAT, 'reason': self.reason,
                  'stamp_ns': self.onset_stamp_ns, 'node': self.node_name,
                  'latched_at': datetime.now(timezone.utc).isoformat(timespec='seconds')}
        temporary = self.path.with_name(f'.{self.path.name}.{os.getpid()}.tmp')
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(temporary, 'w') as stream:
                json.dump(record, stream)
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(temporary, self.path)
            self.file_error = ''
        except OSError as error:
            with contextlib.suppress(OSError):
                temporary.unlink(missing_ok=True)
            self.file_error = (f'could not write the latch file {self.path} ({error}): a '
                               'restarted monitor would not know the failure latched')
