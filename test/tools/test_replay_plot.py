"""The per-episode plot of `fidel replay` says why: which channel crossed
the band at each alarm (scores.csv's `channel`), and the first alarm's frame and heatmap
beside the memory's reference frame at the aligned step."""

import numpy as np

from fidel_ros.core.detection.heatmap import calibrated_overlay
from fidel_ros.io.episodes import open_episode
from fidel_ros.io.results import read_results
from fidel_ros.runtime.pipeline import OnlinePipeline
from fidel_ros.tools import replay as replay_module
from fidel_ros.tools.replay_settings import ReplaySettings
from ros_helpers import demo_episode, with_anomaly, write_bag


def test_the_plot_shows_the_channel_and_the_first_alarm(small_memory_path, toy_scenarios,
                                                        tmp_path, monkeypatch):
    frames, joints = demo_episode(small_memory_path, toy_scenarios / 'demos')
    onset = len(frames) // 2
    runs = tmp_path / 'runs'
    # the image goes wrong from the onset; or the arm does while the image looks nominal
    write_bag(runs / 'visual', frames[:onset] + [with_anomaly(f) for f in frames[onset:]],
              joints=joints)
    write_bag(runs / 'joint', frames,
              joints=joints[:onset] + [j + 3.0 for j in joints[onset:]])
    drawn = {}
    plot = replay_module.plot_episode

    def spy(path, **kwargs):
        drawn[path.parent.name.strip('.').replace('.partial', '')] = kwargs
        return plot(path, **kwargs)

    monkeypatch.setattr(replay_module, 'plot_episode', spy)
    out = tmp_path / 'out'
    settings = ReplaySettings(memory=str(small_memory_path), output=str(out), device='cpu',
                              quiet=True)
    assert replay_module.replay([runs], settings) == 0
    pipeline = OnlinePipeline.from_memory_file(str(small_memory_path), device='cpu')
    for name in ('visual', 'joint'):
        assert (out / name / 'plot.png').stat().st_size > 10_000
        rows = read_results(out / name / 'scores.csv')
        flagged = rows['anomaly_cp_fused'] == 1
        # the channel is named on exactly the frames the rule flags
        assert flagged.any() and all(c for c in rows['channel'][flagged])
        assert not any(c for c in rows['channel'][~flagged])
        first = int(np.flatnonzero(rows['anomaly'] == 1)[0])
        assert rows['frame'][first] >= onset
        assert rows['channel'][first] == name, list(rows['channel'])
        kwargs = drawn[name]
        assert kwargs['rule'] == 'cp_fused' and list(kwargs['channels']) == list(rows['channel'])
        alarm = kwargs['first_alarm']
        assert (alarm.frame, alarm.step, alarm.channel) == (rows['frame'][first],
                                                            rows['memory_step'][first], name)
        frame = [f for f in open_episode(runs / name)][alarm.frame]
        np.testing.assert_array_equal(alarm.image, frame.rgb)
        np.testing.assert_array_equal(alarm.reference,
                                      pipeline.memory.reference_frame(alarm.step))
        assert alarm.overlay.shape == frame.rgb.shape
        assert not np.array_equal(alarm.overlay, frame.rgb)
    # the heatmap at the first alarm is the calibrated overlay of that frame (a check of
    # the visual episode, whose frame and heatmap are recomputed here)
    alarm = drawn['visual']['first_alarm']
    pipeline.reset()
    for f in open_episode(runs / 'visual'):
        result = pipeline.process(f.rgb, f.joints, f.stamp_ns)
        if f.index == alarm.frame:
            expected = calibrated_overlay(f.rgb, result.heatmap.reshape(-1),
                                          pipeline.thresholds.first, result.memory_step,
                                          pipeline.memory.grid)
            np.testing.assert_array_equal(alarm.overlay, expected)
            break
