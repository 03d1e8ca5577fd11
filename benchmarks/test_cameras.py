"""The two-camera study's bookkeeping: both sides of each monitor, two monitors side by side."""

import numpy as np

from benchmarks.cameras import either, format_report, metrics
from fidel_ros.io.labels import EpisodeLabels


def _labels(anomaly, kind, onset=None, failure=True):
    frames = np.arange(len(anomaly))
    anomaly = np.array(anomaly, dtype=np.int8)
    return EpisodeLabels(frames, anomaly, anomaly.copy() if failure else np.zeros_like(anomaly),
                         kind=kind, onset=onset)


def _frames(episode, ratios, flags):
    return {(episode, i): (r, bool(f)) for i, (r, f) in enumerate(zip(ratios, flags))}


def test_metrics_count_both_sides_and_the_delay_from_the_onset():
    labels = {'a_nominal': _labels([0, 0, 0, 0], 'nominal'),
              'b_nominal': _labels([0, 0, 0, 0], 'nominal'),
              'c_drop': _labels([0, 0, 1, 1], 'drop', onset=1),
              'd_passerby': _labels([0, 1, 1, 0], 'passerby', failure=False)}
    frames = {**_frames('a_nominal', [0.1, 0.2, 1.2, 0.3], [0, 0, 1, 0]),
              **_frames('b_nominal', [0.1, 0.2, 0.3, 0.3], [0, 0, 0, 0]),
              **_frames('c_drop', [0.2, 0.5, 1.0, 3.0], [0, 0, 1, 1]),
              **_frames('d_passerby', [0.2, 3.5, 3.6, 0.1], [0, 1, 1, 0])}
    report = metrics(frames, labels)
    nominal = report['kinds']['nominal']
    assert nominal['alarmed'] == 1 and nominal['episodes'] == 2
    assert report['kinds']['drop']['delays'] == [1]  # onset 1, first alarm at 2
    assert report['anomalies_caught'] == 2 and report['anomalies'] == 2
    assert report['failed_flagged'] == 1 and report['failed'] == 1  # the passerby is benign
    # frame AUROC: every anomalous frame but the drop's first (1.0) above the nominal 1.2
    assert 0.5 < report['auroc'] < 1.0
    # the passerby's frames are negatives for the failure labels and score above the drop
    assert report['failure_auroc'] < report['auroc']


def test_two_monitors_side_by_side_alarm_where_either_does():
    a = _frames('e', [0.5, 2.0, 0.1], [0, 1, 0])
    b = _frames('e', [1.5, 0.1, 0.2], [1, 0, 0])
    joined = either(a, b)
    assert [joined[('e', i)] for i in range(3)] == [(1.5, True), (2.0, True), (0.2, False)]
    labels = {'e': _labels([0, 0, 0], 'nominal')}
    text = format_report({'a': metrics(a, labels), 'a or b': metrics(joined, labels)})
    assert '| a | ' in text and '| a or b | ' in text and '1/1' in text


def test_the_demonstrations_pace_auroc_leaves_out_the_runs_of_another_pace():
    """A camera that alarms on every slower run ranks the slower frames above the drop's:
    its frame AUROC falls, the one at the demonstrations' pace does not."""
    labels = {'a_nominal': _labels([0, 0, 0, 0], 'nominal'),
              'b_slower': _labels([0, 0, 0, 0], 'slower'),
              'c_drop': _labels([0, 0, 1, 1], 'drop', onset=2)}
    frames = {**_frames('a_nominal', [0.1, 0.2, 0.3, 0.2], [0, 0, 0, 0]),
              **_frames('b_slower', [2.0, 2.5, 3.0, 2.0], [1, 1, 1, 1]),
              **_frames('c_drop', [0.2, 0.1, 1.5, 1.6], [0, 0, 1, 1])}
    report = metrics(frames, labels)
    assert report['auroc'] == 0.6  # each drop frame above 6 of 10 negatives
    assert report['auroc_demo_pace'] == 1.0 and report['failure_auroc_demo_pace'] == 1.0
    assert '1.000 / 1.000' in format_report({'m': report})
