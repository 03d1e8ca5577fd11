"""The paper's evaluation protocol on replay results against per-frame labels.

- Raw score against anomaly labels: AUROC, and F1 at the optimal threshold (the best F1
  over the thresholds of the precision-recall curve; frames with ``score >= threshold``
  are positive).
- Each threshold rule column (anomaly_cp_time, anomaly_cp_space, anomaly_gaussian,
  anomaly_global_quantile, anomaly) against anomaly labels (the columns of rules the
  replay did not decide, empty without ``fidel replay --compare-rules``, are left out),
  and the end-to-end
  ``failure`` column against failure labels: TPR, TNR, balanced accuracy
  (TPR + TNR) / 2 and weighted accuracy beta * TPR + (1 - beta) * TNR, where beta is the
  share of normal (label 0) frames. Weighting TPR by the share of normal frames
  compensates for anomalies being rare; this is our reading of the paper's definition.
- All overall and per episode. A metric that is undefined (one class only, no frames) is
  None with a reason. Label and result rows that do not match are counted and listed.
- Both sides of the decision, per episode kind (the labels' ``kind`` column; without it
  one group, ``all``), in ``report['detection']``:

  - ``anomaly``: the active rule's decision (the ``anomaly`` column, debounced) on the
    anomalous episodes (those with a frame labelled anomaly=1): how many were detected (an
    alarm at or after the onset), missed (none from the onset on) and alarmed before the
    onset (a false alarm inside an anomalous episode; its delay is still measured from the
    onset), and the detection delay from the onset to the first alarm at or after it,
    median and 90th percentile (linear interpolation) over the detected episodes, in
    frames and in seconds (``stamp_ns`` of that alarm minus ``stamp_ns`` of the onset
    frame). The onset is the labels' ``onset`` column where it gives one (>= 0), else the
    first frame labelled anomaly=1. On the nominal episodes (no frame labelled anomalous:
    ``nominal`` and the nominal kinds such as ``slower``): the share that alarm at all,
    with its binomial standard error.
  - ``failure`` (with a failure column): the same for the latched ``failure`` flag against
    the failure labels (onset: the first frame labelled failure=1); its other side is the
    share of episodes without a labelled failure that flag one.

  Alarms are read from every result row of a labelled episode (a row without a label
  still stopped the robot).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
import sys
from typing import Any

import numpy as np
from sklearn.metrics import confusion_matrix, precision_recall_curve, roc_auc_score

from fidel_ros.errors import ToolError
from fidel_ros.io.labels import EpisodeLabels, read_labels
from fidel_ros.io.results import (EVALUATION_FILE, incomplete_episodes, read_manifest,
                                  ResultsError, RULE_COLUMNS, read_results)

MAX_EXAMPLES = 20
# The group of every episode when the labels have no kind column; of an episode whose kind
# is empty when they have one.
ALL_KINDS = 'all'
NO_KIND = '(no kind)'


def _score_metrics(scores: np.ndarray, labels: np.ndarray) -> dict[str, Any]:
    finite = np.isfinite(scores)
    out: dict[str, Any] = {'auroc': None, 'f1': None, 'f1_threshold': None,
                           'n_frames': int(finite.sum()), 'n_nan': int((~finite).sum()),
                           'reasons': {}}
    y, s = labels[finite], scores[finite]
    if y.size == 0:
        out['reasons']['auroc'] = out['reasons']['f1'] = 'no frames with a finite score'
        return out
    if np.unique(y).size < 2:
        which = 'anomalous' if y[0] == 1 else 'normal'
        out['reasons']['auroc'] = f'all {y.size} frames are {which}: AUROC needs both classes'
    else:
        out['auroc'] = float(roc_auc_score(y, s))
    if not y.any():
        out['reasons']['f1'] = 'no anomalous frame: F1 is undefined'
        return out
    precision, recall, thresholds = precision_recall_curve(y, s)
    precision, recall = precision[:-1], recall[:-1]  # the last point has no threshold
    denom = precision + recall
    f1 = np.divide(2 * precision * recall, denom, out=np.zeros_like(denom), where=denom > 0)
    best = int(np.argmax(f1))
    out['f1'] = float(f1[best])
    out['f1_threshold'] = float(thresholds[best])
    return out


def _rule_metrics(predicted: np.ndarray, labels: np.ndarray) -> dict[str, Any]:
    tn, fp, fn, tp = (int(v) for v in confusion_matrix(labels, predicted, labels=[0, 1])
                      .ravel())
    out: dict[str, Any] = {'tp': tp, 'fp': fp, 'tn': tn, 'fn': fn, 'tpr': None, 'tnr': None,
                           'balanced_accuracy': None, 'weighted_accuracy': None,
                           'beta': None, 'reasons': {}}
    n = tp + fp + tn + fn
    if n == 0:
        for key in ('tpr', 'tnr', 'balanced_accuracy', 'weighted_accuracy'):
            out['reasons'][key] = 'no frames'
        return out
    positives, negatives = tp + fn, tn + fp
    out['beta'] = negatives / n
    if positives:
        out['tpr'] = tp / positives
    else:
        out['reasons']['tpr'] = 'no positive frame in the labels'
    if negatives:
        out['tnr'] = tn / negatives
    else:
        out['reasons']['tnr'] = 'no negative frame in the labels'
    if out['tpr'] is not None and out['tnr'] is not None:
        out['balanced_accuracy'] = (out['tpr'] + out['tnr']) / 2
        out['weighted_accuracy'] = out['beta'] * out['tpr'] + (1 - out['beta']) * out['tnr']
    else:
        reason = 'needs both positive and negative frames'
        out['reasons']['balanced_accuracy'] = out['reasons']['weighted_accuracy'] = reason
    return out


def _section(rows: dict[str, np.ndarray], anomaly: np.ndarray,
             failure: np.ndarray | None) -> dict[str, Any]:
    section: dict[str, Any] = {
        'n_frames': int(anomaly.size),
        'n_anomalous': int(anomaly.sum()),
        'n_failure': None if failure is None else int(failure.sum()),
        'score': _score_metrics(rows['score'].astype(np.float64), anomaly),
        'rules': {},
        'failure': None,
    }
    for rule in RULE_COLUMNS:
        if rule in rows and _decided(rows[rule]):
            section['rules'][rule] = _rule_metrics(_as_flags(rows[rule]), anomaly)
    if failure is None:
        section['failure_reason'] = 'the labels have no failure column'
    else:
        section['failure'] = _rule_metrics(_as_flags(rows['failure']), failure)
    return section


def _decided(values: np.ndarray) -> bool:
    """Whether a rule column holds a decision on every frame (a rule the replay did not
    decide is empty: read as NaN)."""
    return not np.isnan(np.asarray(values, dtype=np.float64)).any()


def _as_flags(values: np.ndarray) -> np.ndarray:
    flags = np.asarray(values, dtype=np.float64)
    return np.where(np.isfinite(flags), flags, 0).astype(np.int64)


def _match(results: dict[str, np.ndarray], labels: dict[str, EpisodeLabels]
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, Any]]:
    """Indices of result rows with labels, their labels, and what did not match."""
    episodes = results['episode']
    frames = results['frame']
    has_failure = all(lab.failure is not None for lab in labels.values())
    lookup: dict[tuple[str, int], tuple[int, int]] = {}
    for name, lab in labels.items():
        fail = lab.failure if lab.failure is not None else np.zeros_like(lab.anomaly)
        for frame, a, f in zip(lab.frames.tolist(), lab.anomaly.tolist(), fail.tolist()):
            lookup[(name, frame)] = (a, f)
    rows, anomaly, failure = [], [], []
    unlabelled: list[list[Any]] = []
    seen: set[tuple[str, int]] = set()
    for i, (name, frame) in enumerate(zip(episodes.tolist(), frames.tolist())):
        key = (str(name), int(frame))
        if key in seen:
            raise ResultsError(f'results hold episode {key[0]!r} frame {key[1]} twice')
        seen.add(key)
        if key in lookup:
            rows.append(i)
            anomaly.append(lookup[key][0])
            failure.append(lookup[key][1])
        else:
            unlabelled.append([key[0], key[1]])
    result_episodes = {str(e) for e in episodes.tolist()}
    missing_episodes = sorted(set(labels) - result_episodes)
    label_only = [[name, frame] for (name, frame) in lookup
                  if name in result_episodes and (name, frame) not in seen]
    label_only.sort()
    unmatched = {
        'label_episodes_without_results': missing_episodes,
        'result_episodes_without_labels': sorted(result_episodes - set(labels)),
        'label_frames_without_results': {
            'count': len(label_only), 'examples': label_only[:MAX_EXAMPLES],
            'all': label_only,
            'note': 'labelled frames of replayed episodes with no result row (frame out of '
                    'range, or a skipped frame)'},
        'result_frames_without_labels': {
            'count': len(unlabelled), 'examples': unlabelled[:MAX_EXAMPLES]},
    }
    return (np.array(rows, dtype=np.int64), np.array(anomaly, dtype=np.int64),
            np.array(failure, dtype=np.int64) if has_failure else None, unmatched)


class IncompleteResultsError(ToolError, ResultsError):
    """A replay output folder holds episodes that were not replayed to the end."""


def check_complete(results: str | Path, allow_incomplete: bool = False
                   ) -> tuple[list[str] | None, dict[str, str], dict | None]:
    """(episodes to read or None for all, incomplete episode -> status, manifest).

    A replay output folder's manifest lists every episode and whether it was replayed to the
    end; incomplete ones are refused unless `allow_incomplete`, and then left out.
    """
    path = Path(results)
    manifest = read_manifest(path) if path.is_dir() else None
    if manifest is None:
        return None, {}, None
    incomplete = incomplete_episodes(manifest)
    if incomplete and not allow_incomplete:
        listed = ', '.join(f'{name} ({status})' for name, status in
                           sorted(incomplete.items())[:5])
        more = f' and {len(incomplete) - 5} more' if len(incomplete) > 5 else ''
        raise IncompleteResultsError(
            f'{path} holds incomplete replay results: {listed}{more}; rerun fidel replay '
            'into it, or pass --allow-incomplete to evaluate only the complete episodes')
    complete = [name for name in manifest['episodes'] if name not in incomplete]
    if not complete:
        raise IncompleteResultsError(f'{path} holds no complete episode ({len(incomplete)} '
                                     'incomplete); rerun fidel replay into it')
    return (complete if incomplete else None), incomplete, manifest


def _check_row_counts(results: str | Path, columns: dict[str, np.ndarray], manifest: dict,
                      incomplete: dict[str, str]) -> None:
    """Refuse results that hold another number of rows for a complete episode than its
    manifest entry scored (a scores.csv cut at a line, rows deleted or added)."""
    names, counts = np.unique(columns['episode'].astype(str), return_counts=True)
    rows = dict(zip(names.tolist(), counts.tolist()))
    for name, entry in manifest['episodes'].items():
        scored = entry.get('frames')
        if name in incomplete or not isinstance(scored, int) or rows.get(name, 0) == scored:
            continue
        raise IncompleteResultsError(
            f'{results}: the results hold {rows.get(name, 0)} row(s) of episode {name!r}, '
            f'its manifest entry says {scored} scored frame(s): the scores file is cut '
            'short or edited; rerun fidel replay into it')


def _episode_lengths(columns: dict[str, np.ndarray], manifest: dict | None) -> dict[str, int]:
    """Frames per replayed episode: from the manifest, else one past the last result row."""
    lengths: dict[str, int] = {}
    if manifest is not None:
        for name, entry in manifest['episodes'].items():
            if isinstance(entry.get('frames_total'), int):
                lengths[name] = entry['frames_total']
    for name, frame in zip(columns['episode'].tolist(), columns['frame'].tolist()):
        if str(name) not in lengths or (manifest is None and frame >= lengths[str(name)]):
            lengths[str(name)] = max(lengths.get(str(name), 0), int(frame) + 1)
    return lengths


def _stamp_at(frames: np.ndarray, stamps: np.ndarray, frame: int) -> float | None:
    """stamp_ns of ``frame``: its row's, else interpolated linearly between the rows around
    it (a frame without a row); None outside the rows or without stamps."""
    hit = np.flatnonzero(frames == frame)
    if hit.size:
        value = float(stamps[hit[0]])
        return value if math.isfinite(value) else None
    known = np.isfinite(stamps)
    f, t = frames[known], stamps[known]
    if f.size < 2 or frame < f[0] or frame > f[-1]:
        return None
    return float(np.interp(frame, f, t))


def _alarm_timing(frames: np.ndarray, stamps: np.ndarray, flags: np.ndarray,
                  onset: int | None) -> dict[str, Any]:
    """One episode's alarms (rows sorted by frame) against its onset (None: no onset)."""
    alarms = np.flatnonzero(flags == 1)
    first = int(frames[alarms[0]]) if alarms.size else None
    out: dict[str, Any] = {'onset': onset, 'alarmed': first is not None, 'first_alarm': first,
                           'first_alarm_after_onset': None, 'alarmed_before_onset': None,
                           'delay_frames': None, 'delay_s': None}
    if onset is None:
        return out
    after = alarms[frames[alarms] >= onset]
    out['alarmed_before_onset'] = first is not None and first < onset
    if after.size:
        row = int(after[0])
        out['first_alarm_after_onset'] = int(frames[row])
        out['delay_frames'] = int(frames[row]) - onset
        start, stamp = _stamp_at(frames, stamps, onset), float(stamps[row])
        if start is not None and math.isfinite(stamp):
            out['delay_s'] = (stamp - start) / 1e9
    return out


def share(hits: int, n: int) -> dict[str, Any]:
    """hits / n with its binomial standard error sqrt(p (1 - p) / n) (None: n = 0)."""
    p = hits / n if n else None
    return {'hits': int(hits), 'n': int(n), 'share': p,
            'se': math.sqrt(p * (1.0 - p) / n) if p is not None else None}


def format_share(s: dict[str, Any]) -> str:
    """'3/50 = 0.06 ± 0.03'."""
    if not s['n']:
        return '–'
    return f"{s['hits']}/{s['n']} = {s['share']:.2f} ± {s['se']:.2f}"


def _delay_summary(timings: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts and delay percentiles of a group of episodes with an onset."""
    frames = [t['delay_frames'] for t in timings if t['delay_frames'] is not None]
    seconds = [t['delay_s'] for t in timings if t['delay_s'] is not None]
    out: dict[str, Any] = {
        'episodes': len(timings), 'detected': len(frames), 'missed': len(timings) - len(frames),
        'alarmed_before_onset': sum(bool(t['alarmed_before_onset']) for t in timings)}
    for key, q in (('median', 50), ('p90', 90)):
        out[f'{key}_frames'] = float(np.percentile(frames, q)) if frames else None
        out[f'{key}_s'] = float(np.percentile(seconds, q)) if seconds else None
    out['detected_without_seconds'] = len(frames) - len(seconds)
    return out


def _kind_order(kind: str) -> tuple[bool, str]:
    return kind != 'nominal', kind


def _side(timings: dict[str, dict[str, Any]], kinds: dict[str, str],
          flags: str, labels: str) -> dict[str, Any]:
    """Per kind and over all: delays of the episodes with an onset, the share of the others
    that alarm."""
    with_onset: dict[str, list[dict[str, Any]]] = {}
    without: dict[str, list[bool]] = {}
    for name, t in timings.items():
        if t['onset'] is not None:
            with_onset.setdefault(kinds[name], []).append(t)
        else:
            without.setdefault(kinds[name], []).append(t['alarmed'])
    everyone = [t for group in with_onset.values() for t in group]
    alarmed = [a for group in without.values() for a in group]
    return {
        'flags': flags, 'labels': labels,
        'delays': {'kinds': {k: _delay_summary(with_onset[k])
                             for k in sorted(with_onset, key=_kind_order)},
                   'all': _delay_summary(everyone)},
        'false_alarms': {'kinds': {k: share(sum(without[k]), len(without[k]))
                                   for k in sorted(without, key=_kind_order)},
                         'all': share(sum(alarmed), len(alarmed))},
    }


def _detection(columns: dict[str, np.ndarray], labels: dict[str, EpisodeLabels]
               ) -> dict[str, Any]:
    """Both sides of the decision per kind: detection delays on the episodes with an onset,
    the share of the others that alarm; for the anomaly and for the failure labels."""
    names = columns['episode'].astype(str)
    rows: dict[str, list[int]] = {}
    for i, name in enumerate(names.tolist()):
        if name in labels:
            rows.setdefault(name, []).append(i)
    has_kind = any(lab.kind is not None for lab in labels.values())
    has_failure = all(lab.failure is not None for lab in labels.values())
    stamp_all = np.asarray(columns['stamp_ns'], dtype=np.float64)
    alarm_all = _as_flags(columns['anomaly'])
    failure_all = _as_flags(columns['failure'])
    kinds: dict[str, str] = {}
    episodes: dict[str, Any] = {}
    anomaly: dict[str, dict[str, Any]] = {}
    failure: dict[str, dict[str, Any]] = {}
    for name in sorted(rows):
        lab = labels[name]
        index = np.array(rows[name], dtype=np.int64)
        index = index[np.argsort(columns['frame'][index], kind='stable')]
        frames = np.asarray(columns['frame'][index], dtype=np.int64)
        stamps = stamp_all[index]
        kinds[name] = (lab.kind or NO_KIND) if has_kind else ALL_KINDS
        onset = None
        if lab.anomaly.any():
            onset = lab.onset if lab.onset is not None else \
                int(lab.frames[np.flatnonzero(lab.anomaly == 1)[0]])
        anomaly[name] = _alarm_timing(frames, stamps, alarm_all[index], onset)
        episodes[name] = {'kind': kinds[name], 'rows': int(index.size),
                          'anomaly': anomaly[name], 'failure': None}
        if has_failure:
            assert lab.failure is not None
            hits = np.flatnonzero(lab.failure == 1)
            failure_onset = int(lab.frames[hits[0]]) if hits.size else None
            failure[name] = _alarm_timing(frames, stamps, failure_all[index], failure_onset)
            episodes[name]['failure'] = failure[name]
    return {
        'grouped_by': 'kind' if has_kind else None,
        'anomaly': _side(anomaly, kinds, 'anomaly', 'anomaly'),
        'failure': _side(failure, kinds, 'failure', 'failure') if has_failure else None,
        'failure_reason': None if has_failure else 'the labels have no failure column',
        'episodes': episodes,
    }


def evaluate(results: str | Path, labels: str | Path, *,
             allow_incomplete: bool = False) -> dict[str, Any]:
    """Evaluate a replay output folder (or scores.csv) against a labels CSV."""
    episodes, incomplete, manifest = check_complete(results, allow_incomplete)
    columns = read_results(results, episodes)
    if manifest is not None:
        _check_row_counts(results, columns, manifest, incomplete)
    label_map = read_labels(labels)
    if incomplete:
        label_map = {k: v for k, v in label_map.items() if k not in incomplete}
    index, anomaly, failure, unmatched = _match(columns, label_map)
    lengths = _episode_lengths(columns, manifest)
    out_of_range = [[name, frame] for name, frame in
                    unmatched['label_frames_without_results']['all']
                    if name in lengths and frame >= lengths[name]]
    del unmatched['label_frames_without_results']['all']
    unmatched['label_frames_out_of_range'] = {
        'count': len(out_of_range), 'examples': out_of_range[:MAX_EXAMPLES],
        'episode_frames': {name: lengths[name] for name, _ in out_of_range}}
    # an onset past the end makes a detected episode 'missed' (no alarm from the onset on)
    unmatched['onsets_out_of_range'] = {
        name: {'onset': lab.onset, 'episode_frames': lengths[name]}
        for name, lab in sorted(label_map.items())
        if lab.onset is not None and lab.anomaly.any() and name in lengths
        and lab.onset >= lengths[name]}
    unmatched['incomplete_episodes_left_out'] = incomplete
    if index.size == 0:
        raise ResultsError(
            f'no result row matches a label row: results episodes '
            f'{unmatched["result_episodes_without_labels"][:5]}, label episodes '
            f'{unmatched["label_episodes_without_results"][:5]}; episode names must agree')
    matched = {name: values[index] for name, values in columns.items()}
    report: dict[str, Any] = {
        'results': str(results),
        'labels': str(labels),
        'n_result_rows': int(columns['episode'].size),
        'n_matched': int(index.size),
        'unmatched': unmatched,
        'overall': _section(matched, anomaly, failure),
        'detection': _detection(columns, label_map),
        'episodes': {},
    }
    names = matched['episode'].astype(str)
    for name in sorted(set(names.tolist())):
        mask = names == name
        rows = {key: values[mask] for key, values in matched.items()}
        report['episodes'][name] = _section(rows, anomaly[mask],
                                            None if failure is None else failure[mask])
    return report


def _fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return '–'
    return f'{value:.3f}'


def _text(value: Any) -> str:
    return '–' if value is None else str(value)


def _delay_text(timing: dict[str, Any]) -> str:
    """An episode's delay: 'N frames (S s)', 'missed', or '–' without an onset."""
    if timing.get('onset') is None:
        return '–'
    if timing['delay_frames'] is None:
        return 'missed'
    seconds = '' if timing['delay_s'] is None else f" ({timing['delay_s']:.3f} s)"
    return f"{timing['delay_frames']}{seconds}"


def _frames(value: float | None) -> str:
    return '–' if value is None else f'{value:.1f}'


def _delay_rows(delays: dict[str, Any]) -> list[str]:
    rows = list(delays['kinds'].items())
    if len(rows) > 1:
        rows.append(('all kinds', delays['all']))
    lines = ['| kind | episodes | detected | missed | alarmed before onset | median frames | '
             'p90 frames | median s | p90 s |', '|---|---|---|---|---|---|---|---|---|']
    for kind, d in rows:
        lines.append(f"| {kind} | {d['episodes']} | {d['detected']} | {d['missed']} | "
                     f"{d['alarmed_before_onset']} | {_frames(d['median_frames'])} | "
                     f"{_frames(d['p90_frames'])} | {_fmt(d['median_s'])} | "
                     f"{_fmt(d['p90_s'])} |")
    return lines


def _share_rows(false_alarms: dict[str, Any], what: str) -> list[str]:
    rows = list(false_alarms['kinds'].items())
    if len(rows) > 1:
        rows.append(('all kinds', false_alarms['all']))
    lines = [f'| kind | {what} |', '|---|---|']
    lines += [f'| {kind} | {format_share(s)} |' for kind, s in rows]
    return lines


def _detection_markdown(detection: dict[str, Any] | None) -> list[str]:
    """Both sides of the decision per kind: delays, then the false-alarm shares."""
    if not detection:
        return []
    by = ", per kind (the labels' `kind` column)" if detection['grouped_by'] else ''
    sides = [('anomaly', 'alarm', "the `anomaly` column, the active rule's debounced decision",
              'Detection delay', 'anomalous episodes (a frame labelled anomaly=1)',
              'False alarms: nominal episodes that alarm',
              'nominal episodes (no frame labelled anomalous)', 'alarmed')]
    if detection.get('failure') is not None:
        sides.append(('failure', 'failure flag', 'the `failure` column, the latched failure',
                      'Failure detection delay', 'failed episodes (a frame labelled failure=1)',
                      'False failure flags: episodes without a labelled failure that flag one',
                      'episodes with no frame labelled failure', 'flagged failure'))
    lines: list[str] = []
    for key, event, column, delay_title, which, share_title, negatives, verb in sides:
        side = detection[key]
        article = 'an' if event[0] in 'aeiou' else 'a'
        lines += ['', f'### {delay_title}{by}', '',
                  f'On {which}; the {event} is {column}. Delay: frames, and seconds from '
                  f'`stamp_ns`, from the labelled onset to the first {event} at or after it; '
                  'median and 90th percentile over the detected episodes. Missed: no '
                  f'{event} from the onset on. Alarmed before onset: also {article} {event} '
                  'earlier than the onset (a false alarm inside the episode; the delay is still '
                  'measured from the onset).', '']
        lines += _delay_rows(side['delays']) if side['delays']['kinds'] else \
            [f'No {which.split(" (")[0]}.']
        lines += ['', f'### {share_title}{by}', '',
                  f'Of the {negatives}: the share that {verb}, ± its standard error.', '']
        lines += _share_rows(side['false_alarms'], verb) if side['false_alarms']['kinds'] \
            else [f'No {negatives.split(" (")[0]}.']
    return lines


def format_markdown(report: dict[str, Any]) -> str:
    """The report as markdown tables: overall, per rule, per episode, unmatched rows."""
    overall = report['overall']
    score = overall['score']
    lines = [
        '## Evaluation',
        '',
        f"{report['n_matched']} labelled frames evaluated ({overall['n_anomalous']} "
        f"anomalous, {overall['n_failure'] if overall['n_failure'] is not None else '?'} "
        'failure).',
        '',
        '| raw score | AUROC | F1 (optimal) | threshold |',
        '|---|---|---|---|',
        f"| overall | {_fmt(score['auroc'])} | {_fmt(score['f1'])} | "
        f"{_fmt(score['f1_threshold'])} |",
        '',
        '| rule | labels | TPR | TNR | balanced acc. | weighted acc. |',
        '|---|---|---|---|---|---|',
    ]
    rules = list(overall['rules'].items())
    if overall['failure'] is not None:
        rules.append(('failure', overall['failure']))
    for rule, m in rules:
        target = 'failure' if rule == 'failure' else 'anomaly'
        lines.append(f"| {rule} | {target} | {_fmt(m['tpr'])} | {_fmt(m['tnr'])} | "
                     f"{_fmt(m['balanced_accuracy'])} | {_fmt(m['weighted_accuracy'])} |")
    lines += _detection_markdown(report.get('detection'))
    lines += ['', '| episode | kind | frames | anomalous | AUROC | F1 | anomaly TPR | '
              'anomaly TNR | failure TPR | failure TNR | onset | first alarm | delay |',
              '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    timings = (report.get('detection') or {}).get('episodes', {})
    for name, section in report['episodes'].items():
        rule = section['rules'].get('anomaly', {})
        fail = section['failure'] or {}
        timing = timings.get(name, {})
        alarm = timing.get('anomaly') or {}
        lines.append(
            f"| {name} | {timing.get('kind', '–')} | {section['n_frames']} | "
            f"{section['n_anomalous']} | "
            f"{_fmt(section['score']['auroc'])} | {_fmt(section['score']['f1'])} | "
            f"{_fmt(rule.get('tpr'))} | {_fmt(rule.get('tnr'))} | "
            f"{_fmt(fail.get('tpr'))} | {_fmt(fail.get('tnr'))} | "
            f"{_text(alarm.get('onset'))} | {_text(alarm.get('first_alarm'))} | "
            f"{_delay_text(alarm)} |")
    un = report['unmatched']
    problems = [
        ('incomplete episodes left out', len(un.get('incomplete_episodes_left_out', {})),
         sorted(un.get('incomplete_episodes_left_out', {}))[:5]),
        ('labelled frames out of an episode\'s range',
         un.get('label_frames_out_of_range', {}).get('count', 0),
         un.get('label_frames_out_of_range', {}).get('examples', [])[:5]),
        ('labelled episodes without results', len(un['label_episodes_without_results']),
         un['label_episodes_without_results'][:5]),
        ('replayed episodes without labels', len(un['result_episodes_without_labels']),
         un['result_episodes_without_labels'][:5]),
        ('labelled frames without a result row', un['label_frames_without_results']['count'],
         un['label_frames_without_results']['examples'][:5]),
        ('result rows without a label', un['result_frames_without_labels']['count'],
         un['result_frames_without_labels']['examples'][:5]),
    ]
    if any(count for _, count, _ in problems):
        lines += ['', '### Unmatched rows (not evaluated)', '']
        for what, count, examples in problems:
            if count:
                lines.append(f'- {what}: {count} (e.g. {examples})')
    lines.append('')
    return '\n'.join(lines)


def evaluate_command(results: str | Path, labels: str | Path, *,
                     json_path: str | Path | None = None,
                     allow_incomplete: bool = False) -> dict[str, Any]:
    """`fidel evaluate`: evaluate, print the warnings and the tables, and write the report
    as JSON (default: OUT/evaluation.json, beside a CSV given instead); returns the report."""
    report = evaluate(results, labels, allow_incomplete=allow_incomplete)
    un = report['unmatched']
    if un['incomplete_episodes_left_out']:
        names = ', '.join(f'{k} ({v})' for k, v in
                          sorted(un['incomplete_episodes_left_out'].items()))
        print(f'fidel evaluate: WARNING: incomplete episodes left out: {names}',
              file=sys.stderr)
    for name, late in un['onsets_out_of_range'].items():
        print(f'fidel evaluate: warning: labels give episode {name!r} onset {late["onset"]}, '
              f'but the episode has {late["episode_frames"]} frames (0-based): its detection '
              'is counted as missed; check the labels file\'s onset column', file=sys.stderr)
    rng = un['label_frames_out_of_range']
    for name, frame in rng['examples'][:5]:
        print(f'fidel evaluate: warning: labels give episode {name!r} frame {frame}, but '
              f'the episode has {rng["episode_frames"][name]} frames (0-based); check the '
              'labels file', file=sys.stderr)
    if rng['count'] > 5:
        print(f'fidel evaluate: warning: {rng["count"] - 5} more labelled frames out of '
              'range', file=sys.stderr)
    print(format_markdown(report))
    results = Path(results)
    target = Path(json_path) if json_path else (
        results / EVALUATION_FILE if results.is_dir() else
        results.with_name(EVALUATION_FILE))
    target.parent.mkdir(parents=True, exist_ok=True)  # as build-memory and replay do
    target.write_text(json.dumps(report, indent=2) + '\n')
    print(f'report written to {target}')
    return report
