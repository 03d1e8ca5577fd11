"""`fidel evaluate`'s two sides of the decision: detection delays per kind (frames and
seconds from the labelled onset to the first alarm at or after it) and the share of nominal
episodes that alarm, on a hand-built replay output with known onsets and alarms."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from fidel_ros.io.labels import read_labels, write_labels
from fidel_ros.io.results import MANIFEST_FILE, MANIFEST_FORMAT, ResultWriter, \
    write_json_atomic
from fidel_ros.tools.evaluate import (evaluate, evaluate_command, format_markdown,
                                      IncompleteResultsError)

T0 = 1_735_689_600 * 10**9
PERIOD = 100_000_000  # 10 Hz
N = 10

# name: (kind, onset column, first anomalous frame or None, first failure-labelled frame
#        or None, alarm frames, failure-flag frames, frames without a result row,
#        stamp offsets in ns by frame)
EPISODES = {
    # onset 3, first alarm 5: 2 frames, 0.2 s; the failure flag latches at 7
    'd1': ('drop', 3, 3, 3, [5, 6, 7, 8, 9], range(7, N), [], {}),
    # alarmed at frame 1, before the onset 4 (a false alarm inside the episode), then at 8,
    # whose stamp came 50 ms late: 4 frames, 0.45 s
    'd2': ('drop', 4, 4, 4, [1, 8, 9], range(8, N), [], {8: 50_000_000}),
    # no alarm from the onset on: missed (and its failure too)
    'd3': ('drop', 2, 2, 2, [], [], [], {}),
    # onset column -1: the first anomalous frame (6) is the onset; alarm at once
    'w1': ('wrong_target', -1, 6, 6, [6, 7], range(6, N), [], {}),
    # the onset frame 5 has no result row (a skipped frame): its stamp is interpolated
    # between frames 4 and 6; alarm at 7: 2 frames, 0.2 s; a benign episode (no failure
    # label) that flags failure
    'w2': ('wrong_target', -1, 5, None, [7], [7, 8, 9], [5], {}),
    'n1': ('nominal', -1, None, None, [], [], [], {}),
    'n2': ('nominal', -1, None, None, [3], [5], [], {}),
    'n3': ('nominal', -1, None, None, [], [], [], {}),
    's1': ('slower', -1, None, None, [0, 1], [], [], {}),
    's2': ('slower', -1, None, None, [], [], [], {}),
    # interrupted in the replay: left out with --allow-incomplete
    'x1': ('drop', 1, 1, 1, [], [], [], {}),
}


def _write_out(tmp_path: Path, with_kind: bool = True) -> tuple[Path, Path]:
    """OUT/<episode>/scores.csv through the replay's own writer, OUT/manifest.json with x1
    interrupted, and a labels CSV with kind and onset columns (or without them)."""
    out = tmp_path / 'out'
    entries = {}
    label_rows = []
    for name, (kind, onset, first_anomalous, first_failure, alarms, failures, skipped,
               offsets) in EPISODES.items():
        with ResultWriter(out / name / 'scores.csv') as writer:
            for frame in range(N):
                if frame in skipped:
                    continue
                writer.write({
                    'episode': name, 'frame': frame,
                    'stamp_ns': T0 + frame * PERIOD + offsets.get(frame, 0),
                    'score': 1.0, 'memory_step': frame, 'progress': frame / N, 'threshold': 2.0,
                    'patch_fraction': 0.0, 'anomaly_cp_time': 0, 'anomaly_cp_space': 0,
                    'anomaly_gaussian': 0, 'anomaly': int(frame in alarms),
                    'failure': int(frame in failures)})
        entries[name] = {'status': 'interrupted' if name == 'x1' else 'complete',
                         'frames_total': N}
        for frame in range(N):
            anomalous = first_anomalous is not None and frame >= first_anomalous
            failed = first_failure is not None and frame >= first_failure
            label_rows.append({'episode': name, 'frame': frame, 'anomaly': int(anomalous),
                               'failure': int(failed), 'kind': kind, 'onset': onset})
    write_json_atomic(out / MANIFEST_FILE, {'format': MANIFEST_FORMAT, 'version': 1,
                                            'status': 'interrupted', 'memory': 'm',
                                            'episodes': entries})
    labels = tmp_path / 'labels.csv'
    if with_kind:
        with labels.open('w', newline='') as handle:
            writer = csv.DictWriter(handle, ['episode', 'frame', 'anomaly', 'failure', 'kind',
                                             'onset'])
            writer.writeheader()
            writer.writerows(label_rows)
    else:
        write_labels(labels, label_rows)
    return out, labels


def test_delays_counts_and_false_alarms_per_kind(tmp_path: Path) -> None:
    out, labels = _write_out(tmp_path)
    with pytest.raises(IncompleteResultsError):
        evaluate(out, labels)
    detection = evaluate(out, labels, allow_incomplete=True)['detection']
    assert detection['grouped_by'] == 'kind' and 'x1' not in detection['episodes']
    episodes = detection['episodes']
    assert episodes['d1']['anomaly'] == {
        'onset': 3, 'alarmed': True, 'first_alarm': 5, 'first_alarm_after_onset': 5,
        'alarmed_before_onset': False, 'delay_frames': 2, 'delay_s': pytest.approx(0.2)}
    assert episodes['d2']['anomaly']['first_alarm'] == 1
    assert episodes['d2']['anomaly']['alarmed_before_onset'] is True
    assert episodes['d2']['anomaly']['delay_frames'] == 4
    assert episodes['d2']['anomaly']['delay_s'] == pytest.approx(0.45)
    assert episodes['d3']['anomaly']['delay_frames'] is None
    assert episodes['w1']['anomaly']['onset'] == 6  # onset -1: the first anomalous frame
    assert episodes['w2']['anomaly']['delay_s'] == pytest.approx(0.2)  # interpolated onset
    assert episodes['n2']['anomaly']['onset'] is None and episodes['n2']['anomaly']['alarmed']

    delays = detection['anomaly']['delays']
    assert list(delays['kinds']) == ['drop', 'wrong_target']
    drop = delays['kinds']['drop']
    assert (drop['episodes'], drop['detected'], drop['missed'],
            drop['alarmed_before_onset']) == (3, 2, 1, 1)
    assert drop['median_frames'] == pytest.approx(3.0)       # of 2 and 4
    assert drop['p90_frames'] == pytest.approx(3.8)
    assert drop['median_s'] == pytest.approx(0.325)          # of 0.2 and 0.45
    assert drop['p90_s'] == pytest.approx(0.425)
    wrong = delays['kinds']['wrong_target']
    assert (wrong['episodes'], wrong['detected'], wrong['missed'],
            wrong['alarmed_before_onset']) == (2, 2, 0, 0)
    assert (wrong['median_frames'], wrong['p90_frames']) == pytest.approx((1.0, 1.8))
    assert (wrong['median_s'], wrong['p90_s']) == pytest.approx((0.1, 0.18))
    every = delays['all']
    assert (every['episodes'], every['detected'], every['missed']) == (5, 4, 1)
    assert every['median_frames'] == pytest.approx(2.0)      # of 0, 2, 2, 4
    assert every['p90_frames'] == pytest.approx(3.4)

    false_alarms = detection['anomaly']['false_alarms']
    assert list(false_alarms['kinds']) == ['nominal', 'slower']
    nominal = false_alarms['kinds']['nominal']
    assert (nominal['hits'], nominal['n']) == (1, 3)
    assert nominal['share'] == pytest.approx(1 / 3)
    assert nominal['se'] == pytest.approx(math.sqrt(2 / 27))
    assert (false_alarms['kinds']['slower']['hits'], false_alarms['kinds']['slower']['n']) \
        == (1, 2)
    assert (false_alarms['all']['hits'], false_alarms['all']['n']) == (2, 5)

    # the latched failure flag against the failure labels
    failure = detection['failure']
    assert list(failure['delays']['kinds']) == ['drop', 'wrong_target']
    fdrop = failure['delays']['kinds']['drop']
    assert (fdrop['episodes'], fdrop['detected'], fdrop['missed']) == (3, 2, 1)
    assert (fdrop['median_frames'], fdrop['p90_frames']) == pytest.approx((4.0, 4.0))
    assert (fdrop['median_s'], fdrop['p90_s']) == pytest.approx((0.425, 0.445))
    assert failure['delays']['kinds']['wrong_target']['median_frames'] == 0.0
    flagged = {k: (s['hits'], s['n']) for k, s in failure['false_alarms']['kinds'].items()}
    assert flagged == {'nominal': (1, 3), 'slower': (0, 2), 'wrong_target': (1, 1)}


def test_markdown_titles_and_rows(tmp_path: Path) -> None:
    out, labels = _write_out(tmp_path)
    text = format_markdown(evaluate(out, labels, allow_incomplete=True))
    assert "### Detection delay, per kind (the labels' `kind` column)" in text
    assert '| drop | 3 | 2 | 1 | 1 | 3.0 | 3.8 | 0.325 | 0.425 |' in text
    assert '| all kinds | 5 | 4 | 1 | 1 | 2.0 | 3.4 |' in text
    assert '### False alarms: nominal episodes that alarm, per kind' in text
    assert '| nominal | 1/3 = 0.33 ± 0.27 |' in text
    assert '| slower | 1/2 = 0.50 ± 0.35 |' in text
    assert '### Failure detection delay, per kind' in text
    assert '### False failure flags: episodes without a labelled failure' in text
    assert '| wrong_target | 1/1 = 1.00 ± 0.00 |' in text
    assert '| d2 | drop | 10 | 6 |' in text and '| 4 | 1 | 4 (0.450 s) |' in text
    assert '| d3 | drop |' in text and '| 2 | – | missed |' in text


def test_without_kind_and_onset_columns_one_group(tmp_path: Path, capsys) -> None:
    out, labels = _write_out(tmp_path, with_kind=False)
    report = evaluate_command(out, labels, allow_incomplete=True)
    detection = report['detection']
    assert detection['grouped_by'] is None
    assert list(detection['anomaly']['delays']['kinds']) == ['all']
    every = detection['anomaly']['delays']['kinds']['all']
    # without an onset column every onset is the first anomalous frame, as given above
    assert (every['episodes'], every['detected'], every['missed'],
            every['alarmed_before_onset']) == (5, 4, 1, 1)
    assert every['median_frames'] == pytest.approx(2.0)
    shares = detection['anomaly']['false_alarms']['kinds']
    assert list(shares) == ['all'] and (shares['all']['hits'], shares['all']['n']) == (2, 5)
    printed = capsys.readouterr().out
    assert '### Detection delay\n' in printed and '| all kinds |' not in printed
    assert '| all | 2/5 = 0.40 ± 0.22 |' in printed


def test_without_failure_column(tmp_path: Path) -> None:
    out, _ = _write_out(tmp_path)
    labels = tmp_path / 'no_failure.csv'
    labels.write_text('episode,frame,anomaly\n'
                      + ''.join(f'd1,{f},{int(f >= 3)}\n' for f in range(N)))
    report = evaluate(out, labels, allow_incomplete=True)
    detection = report['detection']
    assert detection['failure'] is None and 'no failure column' in detection['failure_reason']
    assert detection['anomaly']['delays']['kinds']['all']['median_frames'] == 2.0
    assert 'Failure detection delay' not in format_markdown(report)


def test_kind_and_onset_read(tmp_path: Path) -> None:
    path = tmp_path / 'labels.csv'
    path.write_text('episode,frame,anomaly,kind,onset\na,0,0,drop,1\na,1,1,drop,1\n'
                    'b,0,0,nominal,-1\nc,0,0,,\n')
    labels = read_labels(path)
    assert (labels['a'].kind, labels['a'].onset) == ('drop', 1)
    assert (labels['b'].kind, labels['b'].onset) == ('nominal', None)
    assert (labels['c'].kind, labels['c'].onset) == (None, None)


def test_an_onset_past_the_episodes_end_is_warned_about(tmp_path: Path, capsys) -> None:
    """An onset of 99 on an episode of 10 frames (a typo for 9, or another episode's) made
    its detection 'missed' (no alarm from the onset on) without a word."""
    out, labels = _write_out(tmp_path)
    rows = list(csv.DictReader(labels.open()))
    for row in rows:
        if row['episode'] == 'd1':
            row['onset'] = '99'
    with labels.open('w', newline='') as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    report = evaluate_command(out, labels, allow_incomplete=True)
    err = capsys.readouterr().err
    assert "labels give episode 'd1' onset 99, but the episode has 10 frames" in err, err
    assert report['unmatched']['onsets_out_of_range'] == {
        'd1': {'onset': 99, 'episode_frames': 10}}
    assert report['detection']['episodes']['d1']['anomaly']['first_alarm_after_onset'] is None


@pytest.mark.parametrize('entry', ['complete', None, ['complete', 10]])
def test_a_manifest_entry_that_is_not_an_object_is_one_line(tmp_path: Path, capsys,
                                                            entry) -> None:
    """A hand-edited manifest whose episode entry was 'complete' rather than an object was
    a traceback: AttributeError: 'str' object has no attribute 'get'."""
    import json
    from fidel_ros.tools.cli import main
    out, labels = _write_out(tmp_path)
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    manifest['episodes']['d1'] = entry
    (out / MANIFEST_FILE).write_text(json.dumps(manifest))
    assert main(['evaluate', str(out), '--labels', str(labels), '--allow-incomplete']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and "the entry of episode 'd1' is" in err, err
    assert str(out / MANIFEST_FILE) in err and 'rerun fidel replay' in err
