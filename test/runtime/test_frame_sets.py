"""Frame sets: the cameras' frames of one moment, paired by stamp within the slop; never a
frame of another moment, and every frame left out counted (docs/method.md, step 14)."""

from dataclasses import dataclass

import numpy as np
import pytest

from fidel_ros.runtime.frame_sets import FrameSetError, FrameSetPairing, paired_frame_sets

MS = 1_000_000
SLOP_S = 0.02


@dataclass
class Frame:
    stamp_ns: int
    camera: str


def _stream(camera: str, stamps_ns) -> list[Frame]:
    return [Frame(int(s), camera) for s in stamps_ns]


def test_skewed_stamps_never_pair_frames_of_different_moments():
    rng = np.random.default_rng(0)
    fixed = np.arange(100) * 33 * MS                       # 30 Hz
    wrist = fixed + 12 * MS + rng.integers(-9, 10, 100) * MS  # 3..21 ms late, jittered
    wrist = np.sort(wrist)
    pairing = FrameSetPairing(['fixed', 'wrist'], SLOP_S)
    sets = list(paired_frame_sets({'fixed': _stream('fixed', fixed),
                                   'wrist': _stream('wrist', wrist)}, SLOP_S, pairing))
    for s in sets:
        assert list(s.frames) == ['fixed', 'wrist']
        assert s.stamp_ns == s.frames['fixed'].stamp_ns
        assert abs(s.frames['wrist'].stamp_ns - s.stamp_ns) <= SLOP_S * 1e9
    # Each wrist frame is the one nearest its anchor among those within the slop.
    for s in sets:
        nearest = min(wrist, key=lambda w: (abs(int(w) - s.stamp_ns), w))
        assert s.frames['wrist'].stamp_ns == nearest
    counts = pairing.counts
    # An anchor is left out exactly when no wrist frame is within the slop of it.
    lacking = int(sum(np.abs(wrist - f).min() > SLOP_S * 1e9 for f in fixed))
    assert counts['fixed'].received == counts['wrist'].received == 100
    assert counts['fixed'].paired + counts['fixed'].unpaired == 100
    assert counts['fixed'].paired == len(sets) and counts['fixed'].unpaired == 100 - len(sets)
    assert counts['wrist'].paired + counts['wrist'].unpaired == 100
    assert lacking == 100 - len(sets) == counts['wrist'].missing > 0
    # A camera always further than the slop: nothing is paired, everything is counted.
    slow = np.arange(50) * 100 * MS                        # 10 Hz
    behind = slow + 50 * MS                                # half a period late
    far = FrameSetPairing(['fixed', 'behind'], SLOP_S)
    assert list(paired_frame_sets({'fixed': _stream('fixed', slow),
                                   'behind': _stream('behind', behind)}, SLOP_S, far)) == []
    assert (far.counts['fixed'].unpaired, far.counts['behind'].unpaired) == (50, 50)
    assert far.counts['behind'].missing == 50
    assert 'no frame of camera behind within frame_slop_s (0.02 s)' in \
        far.counts['fixed'].last_reason
    assert 'two clocks' not in far.counts['fixed'].last_reason
    # the wrist camera on sim time, the fixed one on the wall clock: said so
    sim = FrameSetPairing(['fixed', 'wrist'], SLOP_S)
    list(paired_frame_sets({'fixed': _stream('fixed', slow + 1_700_000_000 * 10**9),
                            'wrist': _stream('wrist', slow)}, SLOP_S, sim))
    assert sim.counts['fixed'].paired == 0
    assert 'the newest frame of camera wrist is 1.7e+09 s from it: are the cameras stamped ' \
        'by two clocks' in sim.counts['fixed'].last_reason


def test_frames_as_they_come_are_decided_once_nothing_nearer_can_come():
    pairing = FrameSetPairing(['fixed', 'wrist'], SLOP_S)
    assert pairing.add('fixed', 100 * MS, 'f0') == []        # the wrist may still come
    assert pairing.add('wrist', 95 * MS, 'w0') == []         # a nearer one may still come
    [made] = pairing.add('wrist', 101 * MS, 'w1')            # at or after it: decided
    assert made.frames == {'fixed': 'f0', 'wrist': 'w1'}
    assert pairing.add('wrist', 130 * MS, 'w2') == []
    assert pairing.add('fixed', 133 * MS, 'f1') == []
    [made] = pairing.finish()                                # the stream ended
    assert made.frames == {'fixed': 'f1', 'wrist': 'w2'}
    counts = pairing.counts['wrist']
    assert (counts.received, counts.paired, counts.unpaired) == (3, 2, 1)  # w0 left out


def test_a_silent_camera_bounds_what_is_held_and_counts_it():
    pairing = FrameSetPairing(['fixed', 'wrist'], SLOP_S, max_pending=4)
    decided = [pairing.add('fixed', k * 33 * MS, k) for k in range(10)]
    assert all(d == [] for d in decided)
    assert pairing.counts['fixed'].unpaired == 6 and pairing.counts['wrist'].missing == 6
    with pytest.raises(FrameSetError, match="no camera 'side'"):
        pairing.add('side', 0, None)
    with pytest.raises(FrameSetError, match='distinct names'):
        FrameSetPairing(['fixed', 'fixed'], SLOP_S)


def test_one_camera_makes_a_set_of_every_frame():
    pairing = FrameSetPairing(['camera'], SLOP_S)
    frames = _stream('camera', np.arange(5) * 100 * MS)
    sets = list(paired_frame_sets({'camera': frames}, SLOP_S, pairing))
    assert [s.frames['camera'] for s in sets] == frames
    assert pairing.counts['camera'].paired == 5 and pairing.counts['camera'].unpaired == 0
