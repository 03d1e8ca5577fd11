"""Score plot, alarm frames and heatmap video."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image as PILImage

from fidel_ros.io.labels import EpisodeLabels
from fidel_ros.core.choices import THRESHOLD_RULES
from fidel_ros.tools.plots import annotate, plot_episode, STATISTIC_LABELS, write_heatmap_video


def test_plot_episode_writes_png(tmp_path: Path) -> None:
    n = 60
    frames = np.arange(n)
    scores = 1.0 + 0.1 * np.sin(frames / 5.0)
    scores[35:45] += 1.5
    mean = np.full(n, 1.0)
    threshold = np.full(n, 1.6)
    flags = scores > threshold
    failure = np.zeros(n, bool)
    failure[40:] = True
    labels = EpisodeLabels(frames=frames, anomaly=(frames >= 34).astype(np.int8),
                           failure=(frames >= 38).astype(np.int8))
    path = plot_episode(tmp_path / 'ep' / 'plot.png', frames, scores, mean, threshold, flags,
                        failure, labels=labels, title='episode ep',
                        score_label=STATISTIC_LABELS['cp_fused'])
    image = np.asarray(PILImage.open(path).convert('RGB'))
    assert image.shape[0] > 200 and image.shape[1] > 600
    # some red-shaded failure region and the orange anomaly shading are drawn
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50
    with pytest.raises(ValueError, match='differ in length'):
        plot_episode(tmp_path / 'bad.png', frames[:-1], scores)


def test_every_rule_names_its_statistic() -> None:
    assert set(STATISTIC_LABELS) == set(THRESHOLD_RULES)
    assert STATISTIC_LABELS['cp_fused'] != STATISTIC_LABELS['gaussian'] == 'score $D_A$'


def test_heatmap_video_round_trip(tmp_path: Path) -> None:
    frames = [np.full((31, 45, 3), 30 * i, np.uint8) for i in range(6)]
    path = write_heatmap_video(tmp_path / 'v.mp4', iter(frames), fps=10,
                               captions=[f'score {i}' for i in range(6)])
    with av.open(str(path)) as container:
        decoded = [f.to_ndarray(format='rgb24') for f in container.decode(video=0)]
    assert len(decoded) == 6 and decoded[0].shape == (32, 46, 3)
    # below the caption band the grey level of each frame survives coding
    for i, image in enumerate(decoded):
        assert abs(float(image[20:, :44].mean()) - 30 * i) < 4
    with pytest.raises(ValueError, match='no frames'):
        write_heatmap_video(tmp_path / 'empty.mp4', [])


def test_annotate_draws_text() -> None:
    rgb = np.full((50, 80, 3), 200, np.uint8)
    out = annotate(rgb, 'D=1.23')
    assert (out[:3] == 0).any() and (out[:12] > 150).sum() > 20
    np.testing.assert_array_equal(out[20:], rgb[20:])


def test_the_plot_data_marks_the_channel_at_each_alarm_and_names_the_statistic(
        tmp_path: Path) -> None:
    from fidel_ros.tools.plots import AlarmFrame, episode_plot_data
    n = 50
    frames = np.arange(n)
    scores = np.ones(n)
    flags = np.zeros(n, bool)
    flags[10:15] = flags[30:34] = True
    channels = [''] * n
    for i in range(10, 15):
        channels[i] = 'joint' if i == 10 else 'visual'
    for i in range(30, 34):
        channels[i] = 'regress'
    image = np.full((20, 30, 3), 90, np.uint8)
    alarm = AlarmFrame(10, 4, 'joint', image, image // 2, image // 3)
    data = episode_plot_data(frames, scores, threshold=np.full(n, 2.0), anomaly_flags=flags,
                             rule='cp_fused', channels=channels, first_alarm=alarm)
    assert data.statistic == STATISTIC_LABELS['cp_fused'] == 'CP-fused statistic'
    assert data.alarms == ((10.0, 'joint'), (30.0, 'regress'))
    assert episode_plot_data(frames, scores, rule='gaussian').statistic == 'score $D_A$'
    with pytest.raises(ValueError, match='differ in length'):
        episode_plot_data(frames, scores, anomaly_flags=flags, channels=channels[:-1])
    plain = plot_episode(tmp_path / 'plain.png', frames, scores, anomaly_flags=flags,
                         rule='cp_fused', channels=channels)
    full = plot_episode(tmp_path / 'full.png', frames, scores, anomaly_flags=flags,
                        rule='cp_fused', channels=channels, first_alarm=alarm)
    # the first alarm's images go under the curve
    assert PILImage.open(full).height > PILImage.open(plain).height


def test_the_channel_that_crossed_the_band(small_memory_path: Path) -> None:
    """cp_fused's statistic is its largest channel over its scale: a frame far off in the
    image, in the joints or in how far the alignment went back is named by that channel."""
    from types import SimpleNamespace

    from fidel_ros.runtime.channels import crossing_channel, frame_channels, leading_channel
    from fidel_ros.runtime.pipeline import OnlinePipeline
    pipeline = OnlinePipeline.from_memory_file(str(small_memory_path), device='cpu')
    thresholds = pipeline.thresholds
    models = thresholds.first  # one camera: its per-step models
    assert {'time', 'joint', 'regress'} <= set(thresholds.fused_scales)
    t = 5
    place = 'place' in thresholds.fused_scales
    nominal = dict(rule='cp_fused', transport_cost=float(models.time_mean[t]), memory_step=t,
                   heatmap=models.space_mean[t].astype(np.float32),
                   joint_score=float(models.joint_mean[t]), regress=0.0,
                   place_score=float(models.place_mean[t]) if place else float('nan'),
                   anomaly_cp_fused=True)
    far = {'visual': dict(transport_cost=float(models.time_mean[t]
                                               + 50 * models.time_rho[t])),
           'joint': dict(joint_score=float(models.joint_mean[t]
                                           + 50 * models.joint_rho[t])),
           'regress': dict(regress=float(thresholds.steps))}
    if place:
        far['place'] = dict(place_score=float(models.place_mean[t]
                                              + 50 * models.place_rho[t]))
    for name, change in far.items():
        frame = SimpleNamespace(**{**nominal, **change})
        assert leading_channel(thresholds, 'cp_fused', frame) == name
        assert crossing_channel(thresholds, frame) == name
        assert frame_channels(thresholds, frame)[name] > 10
    # no joint state: the joint channel is left out, as the fused statistic leaves it out
    lacking = SimpleNamespace(**{**nominal, 'joint_score': float('nan'), 'regress': 3.0})
    assert leading_channel(thresholds, 'cp_fused', lacking) == 'regress'
    # a frame the rule does not flag crossed nothing; the other rules watch the image
    assert crossing_channel(thresholds, SimpleNamespace(**{**nominal,
                                                           'anomaly_cp_fused': False})) == ''
    assert leading_channel(thresholds, 'cp_space', lacking) == 'patches'
    assert leading_channel(thresholds, 'cp_time', lacking) == 'visual'
