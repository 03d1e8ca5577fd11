"""Labels and results CSVs, and the evaluation protocol on a hand-checkable case."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fidel_ros.io.labels import LabelsError, read_labels, write_labels
from fidel_ros.io.results import (BASE_COLUMNS, RESULT_COLUMNS, ResultsError, ResultWriter,
                                  read_results)
from fidel_ros.tools.evaluate import evaluate, evaluate_command, format_markdown


def _row(episode: str, frame: int, score: float, cp_time: int, failure: int) -> dict:
    return {'episode': episode, 'frame': frame, 'stamp_ns': 1000 * frame, 'score': score,
            'memory_step': frame, 'progress': frame / 3, 'threshold': 0.5, 'patch_fraction': 0.0,
            'anomaly_cp_time': cp_time, 'anomaly_cp_space': 0, 'anomaly_gaussian': 1,
            'anomaly': cp_time, 'failure': failure, 'latency_ms': 3.5}


def _write_case(tmp_path: Path) -> tuple[Path, Path]:
    out = tmp_path / 'out'
    rows_a = [_row('a', i, s, c, f) for i, (s, c, f) in
              enumerate(zip([0.1, 0.4, 0.35, 0.8], [0, 1, 1, 1], [0, 0, 0, 1]))]
    rows_b = [_row('b', i, s, c, f) for i, (s, c, f) in
              enumerate(zip([0.2, 0.3, 0.1, 0.25, 0.9], [0, 0, 1, 0, 1], [0, 1, 0, 0, 1]))]
    for name, rows in (('a', rows_a), ('b', rows_b)):
        with ResultWriter(out / name / 'scores.csv') as writer:
            for row in rows:
                writer.write(row)
    labels = [('a', 0, 0, 0), ('a', 1, 0, 0), ('a', 2, 1, 0), ('a', 3, 1, 1)]
    labels += [('b', i, 0, 0) for i in range(4)]        # b frame 4 has no label
    labels += [('b', 7, 1, 1), ('c', 0, 0, 0)]          # out of range; episode not replayed
    return out, write_labels(tmp_path / 'labels.csv', labels)


def test_hand_checked_metrics(tmp_path: Path) -> None:
    out, labels = _write_case(tmp_path)
    report = evaluate(out, labels)
    assert report['n_matched'] == 8 and report['n_result_rows'] == 9
    overall = report['overall']
    # positives 0.35, 0.8 against 6 negatives: 0.8 beats all, 0.35 loses to 0.4 only
    assert overall['score']['auroc'] == pytest.approx(11 / 12)
    # best F1 at score >= 0.35: precision 2/3, recall 1
    assert overall['score']['f1'] == pytest.approx(0.8)
    assert overall['score']['f1_threshold'] == pytest.approx(0.35)
    cp = overall['rules']['anomaly_cp_time']
    assert (cp['tp'], cp['fn'], cp['fp'], cp['tn']) == (2, 0, 2, 4)
    assert cp['tpr'] == 1.0 and cp['tnr'] == pytest.approx(4 / 6)
    assert cp['balanced_accuracy'] == pytest.approx((1 + 4 / 6) / 2)
    assert cp['weighted_accuracy'] == pytest.approx(0.75 * 1 + 0.25 * 4 / 6)
    gauss = overall['rules']['anomaly_gaussian']
    assert gauss['tpr'] == 1.0 and gauss['tnr'] == 0.0
    failure = overall['failure']
    assert failure['tpr'] == 1.0 and failure['tnr'] == pytest.approx(6 / 7)
    assert failure['weighted_accuracy'] == pytest.approx(7 / 8 + 1 / 8 * 6 / 7)
    # per episode; b has no anomalous frame, so some metrics are undefined, with reasons
    a, b = report['episodes']['a'], report['episodes']['b']
    assert a['score']['auroc'] == pytest.approx(0.75)
    assert b['score']['auroc'] is None and 'both classes' in b['score']['reasons']['auroc']
    assert b['rules']['anomaly']['tpr'] is None and b['rules']['anomaly']['tnr'] == 0.75
    assert b['rules']['anomaly']['balanced_accuracy'] is None
    # unmatched rows are reported, not dropped silently
    un = report['unmatched']
    assert un['label_episodes_without_results'] == ['c']
    assert un['label_frames_without_results']['examples'] == [['b', 7]]
    assert un['result_frames_without_labels']['examples'] == [['b', 4]]
    text = format_markdown(report)
    assert '| anomaly_cp_time | anomaly | 1.000 | 0.667 | 0.833 | 0.917 |' in text
    assert 'result rows without a label: 1' in text


def test_evaluate_command_writes_json(tmp_path: Path, capsys) -> None:
    out, labels = _write_case(tmp_path)
    report = evaluate_command(out, labels)
    saved = json.loads((out / 'evaluation.json').read_text())
    assert saved == json.loads(json.dumps(report))
    assert saved['overall']['score']['auroc'] == pytest.approx(11 / 12)
    assert '| raw score |' in capsys.readouterr().out


def test_json_into_a_new_folder_is_written(tmp_path: Path, capsys) -> None:
    """--json reports/new/e.json printed the whole report, then failed on the missing
    folder with [Errno 2] and exit status 2, the JSON unwritten."""
    out, labels = _write_case(tmp_path)
    target = tmp_path / 'reports' / 'new' / 'e.json'
    report = evaluate_command(out, labels, json_path=target)
    assert json.loads(target.read_text()) == json.loads(json.dumps(report))


def test_no_matching_rows_is_an_error(tmp_path: Path) -> None:
    out, _ = _write_case(tmp_path)
    labels = write_labels(tmp_path / 'other.csv', [('zzz', 0, 0, 0)])
    with pytest.raises(ValueError, match='episode names must agree'):
        evaluate(out, labels)


def test_results_round_trip(tmp_path: Path) -> None:
    path = tmp_path / 'scores.csv'
    with ResultWriter(path) as writer:
        writer.write({**_row('ep', 0, 0.25, 1, 0), 'joint_score': float('nan'),
                      'vlm_verdict': 'benign', 'vlm_explanation': 'a hand, "moving", ok'})
        writer.write(_row('ep', 1, 1.5, 0, 1))
    assert path.read_text().splitlines()[0] == ','.join(RESULT_COLUMNS)
    columns = read_results(path)
    assert RESULT_COLUMNS[:len(BASE_COLUMNS)] == BASE_COLUMNS
    assert columns['frame'].dtype == np.int64 and list(columns['failure']) == [0, 1]
    np.testing.assert_allclose(columns['score'], [0.25, 1.5])
    assert math.isnan(columns['joint_score'][0])
    assert math.isnan(columns['transport_cost_mean'][1])
    assert columns['vlm_explanation'][0] == 'a hand, "moving", ok'
    with ResultWriter(tmp_path / 'x.csv') as writer:
        with pytest.raises(ResultsError, match="no value for 'stamp_ns'"):
            writer.write({'episode': 'e', 'frame': 0})
    (tmp_path / 'bad.csv').write_text('episode,frame\ne,0\n')
    with pytest.raises(ResultsError, match='missing column'):
        read_results(tmp_path / 'bad.csv')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(FileNotFoundError, match='no scores.csv'):
        read_results(tmp_path / 'empty')


def test_a_scores_file_cut_mid_row_is_refused(tmp_path: Path, capsys) -> None:
    """A scores.csv cut short (a copy, a full disk) was evaluated: the fields missing from
    its last row read as empty, a frame without a score or a decision."""
    out, labels = _write_case(tmp_path)
    path = out / 'b' / 'scores.csv'
    text = path.read_text()
    path.write_text(text[:text.rindex('\n', 0, len(text) - 1) + 12])  # last row cut
    with pytest.raises(ResultsError, match=r'scores.csv:6: 4 fields where the header has \d+'):
        read_results(path)
    with pytest.raises(ResultsError, match='cut short'):
        evaluate(out, labels)


def test_results_with_fewer_rows_than_the_manifest_scored_are_refused(tmp_path: Path) -> None:
    """OUT/scores.csv cut at a line boundary (rows of a complete episode lost) was evaluated
    as if whole, the lost frames only listed as labelled frames without a result row."""
    from fidel_ros.io.results import MANIFEST_FILE, MANIFEST_FORMAT, write_json_atomic
    out, labels = _write_case(tmp_path)
    entries = {'a': {'status': 'complete', 'frames': 4, 'frames_total': 4},
               'b': {'status': 'complete', 'frames': 5, 'frames_total': 5}}
    write_json_atomic(out / MANIFEST_FILE, {'format': MANIFEST_FORMAT, 'version': 1,
                                            'status': 'complete', 'episodes': entries})
    evaluate(out, labels)  # whole: fine
    path = out / 'b' / 'scores.csv'
    path.write_text(''.join(path.read_text().splitlines(True)[:-2]))  # two rows lost
    with pytest.raises(ResultsError, match="3 row.s. of episode 'b', its manifest entry "
                                           "says 5 scored"):
        evaluate(out, labels)


@pytest.mark.parametrize('text, message', [
    ('episode,frame\na,0\n', 'missing column.*anomaly'),
    ('episode,frame,anomaly,failure\na,0,0,0\na,1,2,0\n', ':3: column .anomaly. must be 0 or 1'),
    ('episode,frame,anomaly,failure\na,0,0,yes\n', ':2: column .failure.'),
    ('episode,frame,anomaly\na,x,0\n', ':2: frame must be'),
    ('episode,frame,anomaly\na,-1,0\n', ':2: frame must be >= 0'),
    ('episode,frame,anomaly\na,0,0\na,0,1\n', ':3: .*already labelled on line 2'),
    ('episode,frame,anomaly\n', 'no label rows'),
    # kind and onset are per episode
    ('episode,frame,anomaly,kind\na,0,0,drop\na,1,1,knock\n',
     ":3: episode 'a' has kind 'knock' here but 'drop' on line 2"),
    ('episode,frame,anomaly,onset\na,0,0,1\na,1,1,2\n', ':3: .*onset 2 here but 1'),
    ('episode,frame,anomaly,onset\na,0,0,x\n', ":2: column 'onset' must be a frame index"),
])
def test_labels_validation(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / 'labels.csv'
    path.write_text(text)
    with pytest.raises(LabelsError, match=message):
        read_labels(path)


def test_labels_read_sorted_and_failure_optional(tmp_path: Path) -> None:
    path = tmp_path / 'labels.csv'
    path.write_text('episode,frame,anomaly,note\nb,2,1,x\nb,0,0,\na,0,1,\n')
    labels = read_labels(path)
    assert sorted(labels) == ['a', 'b']
    assert list(labels['b'].frames) == [0, 2] and list(labels['b'].anomaly) == [0, 1]
    assert labels['b'].failure is None
    with pytest.raises(FileNotFoundError):
        read_labels(tmp_path / 'missing.csv')
