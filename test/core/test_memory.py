"""Tests of the memory (fidel_ros.core.memory.memory, memory_build, memory_file, split): split,
alignment, statistics, file format and its errors."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from fidel_ros.core.memory.memory import Memory
from fidel_ros.core.memory.statistics import (align_to_steps, build_memory, default_steps,
                                              JOINT_STD_FLOOR_REL,
                                              MemoryBuildError, step_to_frame)
from fidel_ros.core.memory.file import (FORMAT_VERSION, load_memory, MemoryFileError,
                                        MemoryNotFoundError, MemoryVersionError, save_memory,
                                        tensors_checksum)


def grouped_samples(n_frames: int, steps: int) -> list[list[int]]:
    """Frames of one episode that feed each step: by progress, or the nearest one."""
    by_step = [[] for _ in range(steps)]
    for i, t in enumerate(align_to_steps(n_frames, steps)):
        by_step[t].append(i)
    nearest = step_to_frame(n_frames, steps)
    return [frames or [int(nearest[t])] for t, frames in enumerate(by_step)]


def tiny_memory(seed: int = 0, steps: int = 5, with_joints: bool = True) -> Memory:
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    lengths = (6, 9, 4)
    feats = [torch.randn(n, 4, 3, generator=gen) for n in lengths]
    joints = [rng.normal(size=(n, 2)) for n in lengths] if with_joints else [None] * 3
    refs = [rng.integers(0, 255, (24, 32, 3), dtype=np.uint8) for _ in range(steps)]
    return build_memory(feats, joints, refs, {'name': 'random-resnet', 'grid': [2, 2]}, (2, 2),
                        steps, metadata={'task': 'put the cube in the bowl', 'seed': seed})


@pytest.mark.parametrize('n_frames, steps', [(10, 10), (37, 10), (100, 7), (5, 9), (1, 4),
                                             (8, 1)])
def test_alignment_monotone_and_covering(n_frames, steps):
    aligned = align_to_steps(n_frames, steps)
    assert aligned.shape == (n_frames,) and aligned.dtype == np.int64
    assert np.all(np.diff(aligned) >= 0)
    assert aligned[0] == 0 and aligned.max() <= steps - 1
    if n_frames > 1:
        assert aligned[-1] == steps - 1
    if n_frames >= steps:
        assert set(aligned.tolist()) == set(range(steps))
    nearest = step_to_frame(n_frames, steps)
    assert nearest.shape == (steps,) and np.all(np.diff(nearest) >= 0)
    assert nearest[0] == 0 and nearest[-1] == (n_frames - 1 if steps > 1 else 0)
    with pytest.raises(MemoryBuildError):
        align_to_steps(0, steps)


def test_default_steps():
    assert default_steps([10, 30, 20]) == 20
    assert default_steps([400, 500, 600]) == 300
    assert default_steps([400, 500, 600], cap=50) == 50
    with pytest.raises(MemoryBuildError):
        default_steps([])


@pytest.mark.parametrize('pool', [0, 1, 2])
def test_mean_and_std_match_numpy(pool):
    gen = torch.Generator().manual_seed(pool)
    lengths, steps = (7, 12, 4), 6
    feats = [torch.randn(n, 6, 5, generator=gen) * 3 + 1 for n in lengths]
    memory = build_memory(iter(feats), None, None, {'name': 'x'}, (2, 3), steps,
                          std_floor_rel=0.0, pool_steps=pool, typical_floor=False)
    samples = [[] for _ in range(steps)]
    for f, n in zip(feats, lengths):
        for t, frames in enumerate(grouped_samples(n, steps)):
            samples[t].extend(f[frames].double().numpy())
    for t in range(steps):
        pooled = np.concatenate([np.stack(samples[u]) for u in
                                 range(max(0, t - pool), min(steps, t + pool + 1))])
        np.testing.assert_allclose(memory.mean[t].numpy(), pooled.mean(0), rtol=1e-5,
                                   atol=1e-5)
        np.testing.assert_allclose(memory.std[t].numpy(), pooled.std(0), rtol=1e-4, atol=1e-5)
    assert memory.mean.dtype == torch.float32 and memory.mean.shape == (steps, 6, 5)
    assert memory.joint_mean is None and memory.reference_frames == []


def test_no_step_is_surer_than_a_typical_step_of_the_task():
    """Where every demonstration is identical (a fixed home pose: the first steps), the
    spread of each feature and joint is its median over the steps, not zero."""
    gen = torch.Generator().manual_seed(1)
    feats = [torch.randn(8, 4, 3, generator=gen) for _ in range(5)]
    joints = [np.random.default_rng(i).normal(size=(8, 2)) for i in range(5)]
    for f, q in zip(feats, joints):
        f[:2] = 1.0   # the first frames identical in every demonstration
        q[:2] = 0.5
    memory = build_memory(feats, joints, None, {'name': 'x'}, (2, 2), 4, std_floor_rel=0.0,
                          joint_std_floor_rel=0.0, pool_steps=0)
    raw = build_memory(feats, joints, None, {'name': 'x'}, (2, 2), 4, std_floor_rel=0.0,
                       joint_std_floor_rel=0.0, pool_steps=0, typical_floor=False)
    assert float(raw.std[0].max()) < 1e-5 and float(raw.joint_std[0].max()) <= 1e-4
    torch.testing.assert_close(memory.std[0], raw.std.median(dim=0).values)
    torch.testing.assert_close(memory.joint_std[0], raw.joint_std.median(dim=0).values)
    assert (memory.std >= raw.std).all() and (memory.joint_std >= raw.joint_std).all()
    torch.testing.assert_close(memory.std[3], torch.maximum(raw.std[3],
                                                            raw.std.median(dim=0).values))


def test_std_floor_relative_to_each_feature():
    gen = torch.Generator().manual_seed(0)
    feats = [torch.randn(8, 4, 3, generator=gen) for _ in range(3)]
    for f in feats:
        f[:, 2, :] = 5.0  # a static background patch: zero std there
        f[:, :, 1] *= 10.0  # a feature with a larger overall scale
    memory = build_memory(feats, [None] * 3, None, {'name': 'x'}, (2, 2), 4,
                          std_floor_rel=0.1, pool_steps=0)
    everything = torch.cat(feats).reshape(-1, 3).double().numpy()
    floor = 0.1 * everything.std(0)
    np.testing.assert_allclose(memory.std[:, 2, :].numpy(), np.broadcast_to(floor, (4, 3)),
                               rtol=1e-5)
    assert (memory.std >= torch.from_numpy(floor).float() * (1 - 1e-6)).all()
    unfloored = build_memory(feats, [None] * 3, None, {'name': 'x'}, (2, 2), 4,
                             std_floor_rel=0.0, pool_steps=0)
    assert float(unfloored.std[:, 2, :].max()) == pytest.approx(1e-6)  # absolute epsilon


def test_a_joint_every_demonstration_holds_alike_is_floored_at_a_fifth_of_its_motion():
    """A joint that every demonstration holds within a hair through the task (a shoulder
    the arm barely moves) gets at least a fifth of its spread over the task as its std, so
    a run that holds it a little otherwise is a few sigma out, not dozens; a joint that
    moves keeps its measured spread where that is larger."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 20)
    joints = []
    for _ in range(6):
        held = -0.49 + 0.1 * t + rng.normal(0.0, 1e-4, t.size)   # alike in every run
        moving = np.sin(3 * t) + rng.normal(0.0, 0.2, t.size)     # differs between runs
        joints.append(np.stack([held, moving], axis=1))
    feats = [torch.zeros(20, 1, 2) for _ in joints]
    memory = build_memory(feats, joints, None, {'name': 'x'}, (1, 1), 20, pool_steps=0)
    raw = build_memory(feats, joints, None, {'name': 'x'}, (1, 1), 20, pool_steps=0,
                       joint_std_floor_rel=0.0, typical_floor=False)
    overall = np.concatenate(joints).std(0)
    assert JOINT_STD_FLOOR_REL == 0.2 and memory.metadata['joint_std_floor_rel'] == 0.2
    np.testing.assert_allclose(memory.joint_std[:, 0].numpy(), 0.2 * overall[0], rtol=1e-4)
    assert float(raw.joint_std[:, 0].max()) < 0.2 * overall[0] / 5
    # a run 0.025 rad off the held joint: within a few of its sigmas, not dozens
    assert 0.025 / float(memory.joint_std[:, 0].min()) < 5
    assert (memory.joint_std[:, 1] >= raw.joint_std[:, 1]).all()
    assert float(memory.joint_std[:, 1].max()) > 0.2 * overall[1]
    with pytest.raises(MemoryBuildError, match='joint_std_floor_rel'):
        build_memory(feats, joints, None, {'name': 'x'}, (1, 1), 10, joint_std_floor_rel=-1)


def test_joint_statistics():
    rng = np.random.default_rng(1)
    gen = torch.Generator().manual_seed(1)
    lengths, steps = (5, 8, 6), 4
    feats = [torch.randn(n, 1, 2, generator=gen) for n in lengths]
    joints = [rng.normal(size=(5, 3)), None, rng.normal(size=(6, 3))]
    memory = build_memory(feats, joints, None, {'name': 'x'}, (1, 1), steps,
                          std_floor_rel=0.0, joint_std_floor_rel=0.0, pool_steps=0,
                          typical_floor=False)
    assert memory.joint_mean.shape == (steps, 3) and memory.joint_dim == 3
    assert memory.metadata['n_joint_episodes'] == 2
    for t in range(steps):
        rows = np.concatenate([joints[i][grouped_samples(lengths[i], steps)[t]]
                               for i in (0, 2)])
        np.testing.assert_allclose(memory.joint_mean[t].numpy(), rows.mean(0), rtol=1e-5,
                                   atol=1e-6)
        np.testing.assert_allclose(memory.joint_std[t].numpy(),
                                   np.maximum(rows.std(0), 1e-4), rtol=1e-4, atol=1e-6)
    with pytest.raises(MemoryBuildError, match='joint states of episode'):
        build_memory(feats, [rng.normal(size=(4, 3)), None, None], None, {}, (1, 1), steps)


def test_reference_frames_one_per_step():
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:300, 0:400]
    frames = [np.stack([xx * 0.5 + k, yy * 0.7, np.full_like(xx, 40 * k)], -1).astype(np.uint8)
              for k in range(5)]
    feats = [torch.randn(5, 1, 2)]
    memory = build_memory(feats, [None], frames, {'name': 'x'}, (1, 1), 3)
    assert len(memory.reference_frames) == 3
    first, last = memory.reference_frame(0), memory.reference_frame(2)
    assert first.shape == (240, 320, 3) and first.dtype == np.uint8
    assert abs(float(first[..., 2].mean()) - 0.0) < 3
    assert abs(float(last[..., 2].mean()) - 160.0) < 3  # subsampled: frame 4 at step 2
    from_callable = build_memory(feats, [None], lambda t: frames[t], {'name': 'x'}, (1, 1), 3)
    assert abs(float(from_callable.reference_frame(2)[..., 2].mean()) - 80.0) < 3
    with pytest.raises(IndexError):
        memory.reference_frame(3)
    with pytest.raises(MemoryBuildError, match='uint8'):
        build_memory(feats, [None], [rng.normal(size=(4, 4, 3))] * 3, {}, (1, 1), 3)


def test_build_refuses_inconsistent_input():
    feats = [torch.randn(5, 4, 3), torch.randn(5, 4, 2)]
    with pytest.raises(MemoryBuildError, match='episode 1'):
        build_memory(feats, [None, None], None, {}, (2, 2), 3)
    with pytest.raises(MemoryBuildError, match='grid'):
        build_memory(feats[:1], [None], None, {}, (3, 2), 3)
    with pytest.raises(MemoryBuildError, match='no joint entry for episode 0'):
        build_memory(feats[:1], [], None, {}, (2, 2), 3)
    with pytest.raises(MemoryBuildError, match='more joint entries'):
        build_memory(feats[:1], [None, None], None, {}, (2, 2), 3)
    with pytest.raises(MemoryBuildError, match='no memory episodes'):
        build_memory([], [], None, {}, (2, 2), 3)


def test_round_trip_is_exact(tmp_path):
    memory = tiny_memory()
    memory.calibration = {'h_time': np.array([1.25]), 'mu': np.linspace(0, 1, 5),
                          'mask': np.array([True, False, True, True]),
                          'counts': np.arange(6, dtype=np.int32).reshape(2, 3)}
    memory.calibration_meta = {'alpha': 0.1, 'rule': 'cp-space', 'n_b': 3}
    memory.first.reduction = {'mean': torch.randn(7), 'components': torch.randn(7, 3)}
    path = save_memory(memory, tmp_path / 'sub' / 'demo.safetensors')
    assert path.exists() and sorted(p.name for p in path.parent.iterdir()) == [path.name]

    loaded = load_memory(path)
    for name in ('mean', 'std', 'joint_mean', 'joint_std'):
        assert torch.equal(getattr(loaded, name), getattr(memory, name)), name
    assert loaded.reference_frames == memory.reference_frames
    assert loaded.metadata == memory.metadata
    assert loaded.calibration_meta == memory.calibration_meta
    assert loaded.calibration.keys() == memory.calibration.keys()
    for key, value in memory.calibration.items():
        assert loaded.calibration[key].dtype == value.dtype
        np.testing.assert_array_equal(loaded.calibration[key], value)
    assert all(torch.equal(loaded.reduction[k], v) for k, v in memory.reduction.items())
    assert loaded.steps == 5 and loaded.n_patches == 4 and loaded.feature_dim == 3
    assert loaded.grid == (2, 2) and loaded.task == 'put the cube in the bowl'
    assert loaded.encoder_config == {'name': 'random-resnet', 'grid': [2, 2]}
    assert loaded.metadata['versions']['torch'] == torch.__version__
    np.testing.assert_array_equal(loaded.reference_frame(1), memory.reference_frame(1))

    no_joints = tiny_memory(with_joints=False)
    save_memory(no_joints, tmp_path / 'nj.safetensors')
    assert load_memory(tmp_path / 'nj.safetensors').joint_mean is None


def rewrite(src, dst, tensors=None, header=None, version=None, rehash=True):
    """Copy a memory file, changing its tensors, JSON header or version.

    rehash: store the checksum of the changed contents (a consistent file with bad values,
    as a buggy writer would make), so that the value checks behind the checksum are tested.
    """
    with safe_open(str(src), framework='pt') as handle:
        meta = dict(handle.metadata())
        data = {k: handle.get_tensor(k) for k in handle.keys()}
    data.update(tensors or {})
    if header is not None:
        meta['fidel'] = json.dumps(header(json.loads(meta['fidel'])))
    if version is not None:
        meta['format_version'] = version
    if rehash:
        meta['sha256'] = tensors_checksum(data, meta['fidel'])
    save_file(data, str(dst), metadata=meta)
    return dst


def test_missing_and_corrupt_files_are_refused(tmp_path):
    with pytest.raises(MemoryNotFoundError, match='build-memory') as info:
        load_memory(tmp_path / 'nothing.safetensors')
    assert isinstance(info.value, FileNotFoundError)

    path = save_memory(tiny_memory(), tmp_path / 'good.safetensors')
    data = path.read_bytes()
    truncated = tmp_path / 'truncated.safetensors'
    truncated.write_bytes(data[:len(data) // 2])
    with pytest.raises(MemoryFileError, match='truncated'):
        load_memory(truncated)
    garbage = tmp_path / 'garbage.safetensors'
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(MemoryFileError, match='not a fidel memory'):
        load_memory(garbage)
    with pytest.raises(MemoryFileError, match='not a file'):
        load_memory(tmp_path)

    other = tmp_path / 'weights.safetensors'
    save_file({'weight': torch.zeros(3)}, str(other), metadata={'format': 'pt'})
    with pytest.raises(MemoryFileError, match="safetensors file but not a fidel memory"):
        load_memory(other)


def test_other_version_is_refused(tmp_path):
    path = save_memory(tiny_memory(), tmp_path / 'good.safetensors')
    old = rewrite(path, tmp_path / 'v2.safetensors', version=str(FORMAT_VERSION + 1))
    with pytest.raises(MemoryVersionError) as info:
        load_memory(old)
    message = str(info.value)
    assert f'version {FORMAT_VERSION + 1}' in message
    assert f'versions 1 and {FORMAT_VERSION}' in message
    assert 'fidel build-memory' in message


def test_inconsistent_contents_are_refused(tmp_path):
    path = save_memory(tiny_memory(), tmp_path / 'good.safetensors')

    def set_steps(header):
        header['metadata']['steps'] = 6
        return header

    with pytest.raises(MemoryFileError, match='shape'):
        load_memory(rewrite(path, tmp_path / 'steps.safetensors', header=set_steps))
    with pytest.raises(MemoryFileError, match='shape'):
        load_memory(rewrite(path, tmp_path / 'std.safetensors',
                            tensors={'std': torch.ones(5, 4, 2)}))
    with pytest.raises(MemoryFileError, match='float32'):
        load_memory(rewrite(path, tmp_path / 'dtype.safetensors',
                            tensors={'mean': torch.zeros(5, 4, 3, dtype=torch.float64)}))
    bad = torch.zeros(5, 4, 3)
    bad[0, 0, 0] = float('nan')
    with pytest.raises(MemoryFileError, match='NaN'):
        load_memory(rewrite(path, tmp_path / 'nan.safetensors', tensors={'mean': bad}))
    with pytest.raises(MemoryFileError, match='floored'):
        load_memory(rewrite(path, tmp_path / 'zero.safetensors',
                            tensors={'std': torch.zeros(5, 4, 3)}))
    with pytest.raises(MemoryFileError, match='offsets'):
        load_memory(rewrite(path, tmp_path / 'off.safetensors',
                            tensors={'reference_offsets': torch.tensor([0, 5, 3],
                                                                       dtype=torch.int64)}))
    with pytest.raises(MemoryFileError, match='JSON'):
        load_memory(rewrite(path, tmp_path / 'json.safetensors', header=lambda h: 'oops'))


def test_save_refuses_unserialisable_content(tmp_path):
    memory = tiny_memory()
    memory.calibration = {'names': np.array(['a', 'b'])}
    with pytest.raises(MemoryFileError, match='names'):
        save_memory(memory, tmp_path / 'm.safetensors')
    memory = tiny_memory()
    memory.metadata['bad'] = float('nan')
    with pytest.raises(MemoryFileError, match='JSON'):
        save_memory(memory, tmp_path / 'm.safetensors')
    assert not list(tmp_path.iterdir())


def test_memory_from_encoder_features_with_pca(tmp_path):
    from fidel_ros.core.encoders.backbones import build_encoder, encoder_from_config
    from fidel_ros.core.encoders.pca import PCAReducer

    rng = np.random.default_rng(3)
    encoder = build_encoder('random-resnet', seed=2)
    episodes = [[rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(n)]
                for n in (4, 6)]
    raw = [encoder.encode(frames) for frames in episodes]
    reducer = PCAReducer.fit(raw, n_components=5)
    encoder.set_reducer(reducer)
    memory = build_memory((reducer.transform(f) for f in raw), None, episodes[0],
                          encoder.config, encoder.grid, steps=4,
                          reduction_state=reducer.to_state(), metadata={'task': 'stack'})
    loaded = load_memory(save_memory(memory, tmp_path / 'm.safetensors'))
    rebuilt = encoder_from_config(loaded.encoder_config, reduction_state=loaded.reduction)
    query = rebuilt.encode_one(episodes[1][0])
    assert query.shape == (loaded.n_patches, loaded.feature_dim) == (16, 5)
    torch.testing.assert_close(query, encoder.encode_one(episodes[1][0]))


def test_build_memory_fits_pca_and_reduces_queries(tmp_path):
    gen = torch.Generator().manual_seed(4)
    basis = torch.randn(3, 8, generator=gen)
    feats = [torch.randn(n, 4, 3, generator=gen) @ basis + 0.01 * torch.randn(n, 4, 8)
             for n in (6, 5)]
    config = {'name': 'x', 'feature_dim': 8, 'reduction': None}
    memory = build_memory(feats, None, None, config, (2, 2), 3, pca_dims=3)
    assert memory.feature_dim == 3 and memory.first.metadata['feature_dim'] == 3
    assert memory.encoder_config['reduction'] == {'method': 'pca', 'input_dim': 8,
                                                  'components': 3}
    assert memory.encoder_config['feature_dim'] == 3
    loaded = load_memory(save_memory(memory, tmp_path / 'pca.safetensors'))
    query = feats[0][:2]
    reduced = loaded.reduce(query)
    assert reduced.shape == (2, 4, 3)
    # Three components hold almost all of the variance of rank-3 data.
    back = reduced @ loaded.reduction['components'].T + loaded.reduction['mean']
    assert float((back - query).abs().max()) < 0.1
    assert torch.equal(tiny_memory().reduce(query), query)

    @dataclasses.dataclass
    class Encoded:
        features: torch.Tensor
        name: str

    episode = loaded.reduce(Encoded(query, 'ep'))
    assert episode.name == 'ep' and torch.equal(episode.features, reduced)
    with pytest.raises(MemoryBuildError, match='already reduced'):
        build_memory(feats, None, None, memory.encoder_config, (2, 2), 3, pca_dims=3)
    with pytest.raises(MemoryBuildError, match='PCA'):
        build_memory(feats, None, None, config, (2, 2), 3, pca_dims=9)
