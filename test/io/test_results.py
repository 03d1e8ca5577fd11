"""A result file is either complete or marked incomplete, whenever an interrupt lands."""

import shutil
import sys

from fidel_ros.io.results import PARTIAL_SUFFIX, RESULT_COLUMNS, ResultWriter

HEADER = ','.join(RESULT_COLUMNS) + '\n'


class _Signal(BaseException):
    """What a signal handler raises (replay's Interrupted is a KeyboardInterrupt)."""


def _interrupted_at(n: int, make) -> bool:
    """Call ``make()`` and raise _Signal before its ``n``-th bytecode (counted over every
    Python frame it runs), as a signal handler does between two bytecodes; False when
    ``make()`` finished before that."""
    count = 0

    def trace(frame, event, arg):
        nonlocal count
        frame.f_trace_opcodes = True
        if event == 'opcode':
            count += 1
            if count == n:
                raise _Signal()
        return trace

    sys.settrace(trace)
    try:
        make()
    finally:
        sys.settrace(None)
    return False


def test_the_partial_file_has_its_header_whenever_it_exists(tmp_path):
    """An interrupt before every bytecode of ``ResultWriter(path)``: the partial file is
    there with its header, or not there (the final name never is). The file is read while
    the interrupt is still being handled, before anything could flush it."""
    folder = tmp_path / 'ep'
    path = folder / 'scores.csv'
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    writers = []
    interrupts = 0
    for n in range(1, 100_000):
        shutil.rmtree(folder, ignore_errors=True)
        try:
            _interrupted_at(n, lambda: writers.append(ResultWriter(path)))
        except _Signal:
            interrupts += 1
            assert not path.exists()
            if partial.exists():
                assert partial.read_text() == HEADER, f'interrupt before bytecode {n}'
            continue
        break  # made without an interrupt: every bytecode was tried
    assert interrupts > 10
    writer = writers[-1]
    assert partial.read_text() == HEADER
    writer.write({'episode': 'ep', 'frame': 0, 'stamp_ns': 0, 'score': 0.1, 'memory_step': 0,
                  'progress': 0.0, 'threshold': 0.5, 'patch_fraction': 0.0,
                  'anomaly_cp_time': 0, 'anomaly_cp_space': 0, 'anomaly_gaussian': 0,
                  'anomaly': 0, 'failure': 0})
    writer.close()
    assert path.read_text().startswith(HEADER) and not partial.exists()
    assert sorted(p.name for p in folder.iterdir()) == ['scores.csv']
