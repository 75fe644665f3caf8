"""Sum tree, prioritised episodic replay, frame-stack rebuild and demo/replay mixing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modem.agent.buffer import BufferSpec, EpisodeBuffer, SumTree, sample_mixed

T, H = 10, 3


def test_sum_tree_totals_and_sampling_proportions():
    tree = SumTree(6)
    tree.update(np.arange(6), np.array([1.0, 0.0, 3.0, 0.0, 2.0, 4.0]))
    assert tree.total == 10.0
    tree.update(np.array([0, 5]), np.array([2.0, 1.0]))
    assert tree.total == 8.0
    rng = np.random.default_rng(0)
    idx = tree.find(rng.random(200_000) * tree.total)
    freq = np.bincount(idx, minlength=6) / len(idx)
    np.testing.assert_allclose(freq, [2 / 8, 0, 3 / 8, 0, 2 / 8, 1 / 8], atol=0.005)
    # boundary values never land on zero-priority leaves
    assert set(tree.find(np.array([2.0, 5.0, 0.0, 7.999999]))) <= {0, 2, 4, 5}


def make_buffer(capacity=4 * T, image_size=8, frames_path=None) -> EpisodeBuffer:
    return EpisodeBuffer(
        BufferSpec(
            capacity=capacity, episode_length=T, action_dim=2, state_dim=3,
            image_size=image_size, frame_stack=2, horizon=H, frames_path=frames_path,
        )
    )  # fmt: skip


def episode(e: int, image_size=8):
    """Frame f of episode e is filled with value 10*e + f; states/actions/rewards encode t."""
    frames = np.stack(
        [np.full((3, image_size, image_size), 10 * e + f, np.uint8) for f in range(T + 1)]
    )
    states = np.tile(np.arange(T + 1, dtype=np.float32)[:, None], (1, 3)) + 100 * e
    actions = np.tile(np.arange(T, dtype=np.float32)[:, None], (1, 2)) / T
    rewards = np.arange(T, dtype=np.float32) + 100 * e
    return frames, states, actions, rewards


def test_last_h_steps_never_start_a_sample_and_new_data_gets_max_priority():
    buf = make_buffer()
    buf.add_episode(*episode(0))
    idx, _ = buf.sample_indices(5000, np.random.default_rng(0))
    assert idx.max() < T - H
    buf.update_priorities(np.array([0]), np.array([5.0]))
    assert buf.max_priority() == pytest.approx(5.0 + 1e-6)
    buf.add_episode(*episode(1))
    np.testing.assert_allclose(buf.tree.leaves(np.arange(T, 2 * T - H)), (5.0 + 1e-6) ** 0.6)


def test_sampling_follows_priorities_and_importance_weights():
    buf = make_buffer()
    buf.add_episode(*episode(0))
    starts = np.arange(T - H)
    prios = np.arange(1, T - H + 1, dtype=np.float64)
    buf.update_priorities(starts, prios)
    idx, w = buf.sample_indices(100_000, np.random.default_rng(1))
    p = (prios + 1e-6) ** 0.6
    p /= p.sum()
    freq = np.bincount(idx, minlength=T - H) / len(idx)
    np.testing.assert_allclose(freq, p, atol=0.005)
    expected = (len(buf) * p[idx]) ** -0.4
    np.testing.assert_allclose(w, expected / expected.max(), rtol=1e-5)


def test_gather_rebuilds_frame_stacks_clamped_at_the_episode_start():
    buf = make_buffer()
    buf.add_episode(*episode(0))
    buf.add_episode(*episode(1))
    idx = np.array([0, T + 2])  # episode 0 step 0, episode 1 step 2
    batch = buf.gather(idx, np.ones(2, np.float32), torch.device("cpu"))
    assert batch.rgb.shape == (H + 1, 2, 6, 8, 8) and batch.rgb.dtype == torch.uint8
    # stack = (previous frame, current frame); at an episode start both are the first frame
    first = batch.rgb[:, :, ::3, 0, 0]  # (H+1, B, 2) values of each stacked frame
    assert first[0, 0].tolist() == [0, 0] and first[1, 0].tolist() == [0, 1]
    assert first[0, 1].tolist() == [11, 12] and first[3, 1].tolist() == [14, 15]
    assert batch.state[:, 1, 0].tolist() == [102, 103, 104, 105]  # o_t .. o_{t+H}
    assert batch.reward[:, 1].tolist() == [102, 103, 104]  # r_t .. r_{t+H-1}
    assert batch.action.shape == (H, 2, 2)
    short = buf.gather(idx, np.ones(2, np.float32), torch.device("cpu"), horizon=1)  # for BC
    assert short.rgb.shape == (2, 2, 6, 8, 8) and short.action.shape == (1, 2, 2)
    assert torch.equal(short.rgb, batch.rgb[:2]) and torch.equal(short.action, batch.action[:1])


def test_mixed_batches_follow_the_oversampling_ratio():
    demos, replay = make_buffer(), make_buffer()
    demos.add_episode(*episode(0))
    replay.add_episode(*episode(5))
    rng = np.random.default_rng(0)
    for fraction, n_demo in [(0.75, 192), (0.5, 128), (0.25, 64)]:
        batch, idx = sample_mixed(replay, demos, 256, fraction, rng, torch.device("cpu"))
        assert len(idx["demos"]) == n_demo and len(idx["replay"]) == 256 - n_demo
        from_demo = batch.reward[0] < 100  # demo episode rewards < 100, replay >= 500
        assert int(from_demo.sum()) == n_demo and bool(from_demo[:n_demo].all())
        assert batch.weight.shape == (256,) and batch.weight.max() <= 1
    batch, idx = sample_mixed(make_buffer(), demos, 32, 0.25, rng, torch.device("cpu"))
    assert len(idx["demos"]) == 32 and "replay" not in idx  # empty replay: demos only
    batch, idx = sample_mixed(replay, None, 32, 0.75, rng, torch.device("cpu"))
    assert len(idx["replay"]) == 32  # no demos (plain TD-MPC)


def test_state_only_buffer_and_disk_backed_frames(tmp_path):
    buf = EpisodeBuffer(BufferSpec(capacity=2 * T, episode_length=T, action_dim=2, state_dim=3,
                                   image_size=None, horizon=H))  # fmt: skip
    frames, states, actions, rewards = episode(0)
    buf.add_episode(None, states, actions, rewards)
    batch = buf.gather(np.array([1]), np.ones(1, np.float32), torch.device("cpu"))
    assert batch.rgb is None and batch.state.shape == (H + 1, 1, 3)
    disk = make_buffer(frames_path=str(tmp_path / "frames.npy"))
    disk.add_episode(frames, states, actions, rewards)
    assert isinstance(disk.frames, np.memmap) and (tmp_path / "frames.npy").stat().st_size > 0
    assert int(disk.gather(np.array([3]), np.ones(1, np.float32), "cpu").rgb[0, 0, 3, 0, 0]) == 3


def test_input_checks():
    buf = make_buffer(capacity=T)
    with pytest.raises(ValueError, match="actions shape"):
        buf.add_episode(*episode(0)[:2], np.zeros((T - 1, 2)), np.zeros(T - 1))
    buf.add_episode(*episode(0))
    with pytest.raises(ValueError, match="buffer full"):
        buf.add_episode(*episode(1))
    with pytest.raises(ValueError, match="no sample-able"):
        make_buffer().sample_indices(4, np.random.default_rng(0))
