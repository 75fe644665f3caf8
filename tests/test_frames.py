"""Issue 48's faster image update computes what the update computed before it.

The old computation is spelled out here: frame stacks gathered one stacked observation at a
time (12 frames per sample at H=5, k=2), shifted with ``random_shift`` on the flattened stacks,
and the conv encoder run on a whole batch at once.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modem.agent import world_model
from modem.agent.agent import TDMPCAgent
from modem.agent.augment import random_shift, random_shift_steps
from modem.agent.buffer import BufferSpec, EpisodeBuffer, sample_mixed
from modem.agent.frames import frame_stack_base, frame_stack_view

T, H, S = 12, 5, 32


def make_buffer(k: int, seed: int) -> EpisodeBuffer:
    spec = BufferSpec(capacity=3 * T, episode_length=T, action_dim=2, state_dim=3, image_size=S,
                      frame_stack=k, horizon=H)  # fmt: skip
    buf = EpisodeBuffer(spec)
    rng = np.random.default_rng(seed)
    for _ in range(3):
        buf.add_episode(rng.integers(0, 256, (T + 1, 3, S, S), dtype=np.uint8),
                        rng.standard_normal((T + 1, 3), dtype=np.float32),
                        rng.uniform(-1, 1, (T, 2)).astype(np.float32),
                        rng.standard_normal(T).astype(np.float32))  # fmt: skip
    return buf


def old_stacks(buf: EpisodeBuffer, idx: np.ndarray, h: int) -> torch.Tensor:
    """The stacks as gathered before issue 48: every observation's k frames copied."""
    t, k = buf.spec.episode_length, buf.spec.frame_stack
    episode, step = np.divmod(idx, t)
    first = episode * (t + 1)
    frame_idx = first[None] + step[None] + np.arange(h + 1)[:, None]  # (H+1, B)
    offsets = np.arange(k - 1, -1, -1)
    stack_idx = np.maximum(frame_idx[..., None] - offsets, first[None, :, None])
    frames = buf.frames[stack_idx.reshape(-1)]
    return torch.from_numpy(frames.reshape(*frame_idx.shape, 3 * k, S, S).copy())


def test_frame_stack_view_round_trip_and_plain_tensors():
    frames = torch.randint(0, 256, (4, 7, 3, 8, 8), dtype=torch.uint8)
    view = frame_stack_view(frames, 2)
    assert view.shape == (6, 4, 6, 8, 8)
    assert torch.equal(view[2, 1], torch.cat([frames[1, 2], frames[1, 3]]))
    base, k = frame_stack_base(view)
    assert k == 2 and base.data_ptr() == frames.data_ptr() and torch.equal(base, frames)
    assert frame_stack_base(view[:1])[0].shape == frames.shape  # a leading slice: same frames
    assert frame_stack_base(view.contiguous()) is None
    assert frame_stack_base(torch.zeros(6, 4, 6, 8, 8)) is None
    with pytest.raises(ValueError, match="contiguous"):
        frame_stack_view(frames.transpose(0, 1), 2)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_gather_equals_the_old_stacking(k):
    buf = make_buffer(k, seed=k)
    idx = np.array([0, 1, 5, T, T + 3, 2 * T + T - H - 1])  # starts at and near episode starts
    w = np.ones(len(idx), np.float32)
    for h in (H, 1):
        batch = buf.gather(idx, w, torch.device("cpu"), horizon=h)
        assert frame_stack_base(batch.rgb) is not None  # a view of 7 frames a sample, not 12
        assert torch.equal(batch.rgb, old_stacks(buf, idx, h))


def test_mixed_batches_stay_views_and_equal_the_old_concatenation():
    demos, replay = make_buffer(2, seed=0), make_buffer(2, seed=1)
    rng = np.random.default_rng(0)
    batch, indices = sample_mixed(replay, demos, 8, 0.25, rng, torch.device("cpu"))
    assert frame_stack_base(batch.rgb) is not None
    old = torch.cat([old_stacks(demos, indices["demos"], H),
                     old_stacks(replay, indices["replay"], H)], dim=1)  # fmt: skip
    assert torch.equal(batch.rgb, old)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_shift_of_a_view_equals_the_old_shift_draw_for_draw(k):
    frames = torch.randint(0, 256, (5, H + k, 3, S, S), dtype=torch.uint8)
    view = frame_stack_view(frames, k)
    for steps in (None, 1):  # the update shifts all H+1 observations, BC only o_0
        rgb = view if steps is None else view[:steps]
        g_new, g_old = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
        new = random_shift_steps(rgb, 3, g_new)
        old = random_shift(rgb.contiguous().flatten(0, 1), 3, g_old).view(rgb.shape)
        assert torch.equal(new, old)
        assert new[0].is_contiguous(memory_format=torch.channels_last)
        assert torch.equal(g_new.get_state(), g_old.get_state())  # the same draws were taken
    assert torch.equal(random_shift_steps(view.contiguous(), 3, torch.Generator().manual_seed(4)),
                       random_shift(view.contiguous().flatten(0, 1), 3,
                                    torch.Generator().manual_seed(4)).view(view.shape))  # fmt: skip


def updated(batch, chunk: int | None, monkeypatch) -> tuple[TDMPCAgent, np.ndarray, dict]:
    """An agent of seed 0 after one update on ``batch``, its encoder in chunks of ``chunk``
    images (None: whole batches, as before issue 48)."""
    monkeypatch.setattr(world_model, "CHUNK_PIXELS", (chunk or 1024) * S * S)
    agent = TDMPCAgent(action_dim=2, image_channels=6, image_size=S, state_dim=3, seed=0)
    torch.manual_seed(7)  # the TD target's and the policy loss's noise (the global generator)
    priorities, logs = agent.update(batch)
    return agent, priorities, logs


@pytest.mark.parametrize("chunk", [None, 4])
def test_one_update_equals_the_old_computation(chunk, monkeypatch):
    """One update at a fixed seed, the new path (frame-stack views, the shift of distinct
    frames, the encoder in chunks of ``chunk`` images) against the old one (copied stacks,
    ``random_shift`` on them, the encoder on the whole batch): bit-identical without chunks;
    with chunks the forward pass (losses, priorities) is still bit-identical and only the
    summation order of the convolutions' weight gradients over the chunks differs."""
    torch.set_num_threads(1)
    buf = make_buffer(2, seed=5)
    batch, _ = sample_mixed(buf, None, 6, 0.0, np.random.default_rng(1), torch.device("cpu"))
    old_batch = batch._replace(rgb=batch.rgb.contiguous())
    assert frame_stack_base(batch.rgb) is not None and frame_stack_base(old_batch.rgb) is None
    old, old_prio, old_logs = updated(old_batch, None, monkeypatch)
    new, new_prio, new_logs = updated(batch, chunk, monkeypatch)
    assert np.array_equal(new_prio, old_prio) and new_logs == old_logs
    assert torch.equal(new.generator.get_state(), old.generator.get_state())
    for (name, p_new), p_old in zip(new.model.named_parameters(), old.model.parameters(),
                                    strict=True):  # fmt: skip
        if chunk is None:
            assert torch.equal(p_new, p_old) and torch.equal(p_new.grad, p_old.grad), name
        else:  # float rounding: gradients to 1e-5 of their largest entry; one Adam step of
            # lr 3e-4 magnifies that for near-zero gradients, to < 1e-5 here
            scale = float(p_old.grad.abs().max())
            torch.testing.assert_close(p_new.grad, p_old.grad, rtol=0, atol=1e-5 * scale)
            torch.testing.assert_close(p_new, p_old, rtol=0, atol=1e-5, msg=name)
