"""Episodic replay with prioritised sampling (REFERENCE.md, Prioritised replay).

- Frames are stored once each (uint8, 3 x S x S; optionally in a disk-backed ``np.memmap``);
  frame stacks are rebuilt at sample time, clamped at the episode's first frame.
- Priorities live in a sum tree: O(log N) updates and sampling, vectorised over the batch.
- A batch holds only what one update needs: uint8 frames [H+1, B, 3*k, S, S] (no float copy),
  a view of each sample's H+k distinct frames (:mod:`modem.agent.frames`), gathered once each.
- Where batches are gathered (issue 50): from the host arrays (the default; on a GPU run
  through a page-locked buffer, so the copy is asynchronous), or from a copy of the arrays in
  the agent's device memory (:class:`DeviceCopy`: index, gather and stack there, nothing but
  the indices crosses). The host arrays stay the record either way (checkpoints, the memmap),
  so a run resumes exactly with either, and both give the same batches.
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from modem.agent.frames import frame_stack_base, frame_stack_view
from modem.agent.losses import Batch
from modem.errors import ModemUserError

GiB = 2**30
# GPU memory a device replay leaves free for the model, optimisers, target, a batch's
# activations and the planner (batch 256 at 224 px: a few GB; kept generous)
DEVICE_REPLAY_MARGIN = 10 * GiB
COPY_CHUNK = 4096  # frames per host -> device copy when a device copy is (re)filled


class SumTree:
    """Binary sum tree over ``capacity`` leaves (float64), batched updates and prefix search."""

    def __init__(self, capacity: int) -> None:
        self.size = 1
        while self.size < capacity:
            self.size *= 2
        self.tree = np.zeros(2 * self.size, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def leaves(self, idx: np.ndarray) -> np.ndarray:
        return self.tree[self.size + np.asarray(idx)]

    def update(self, idx: np.ndarray, values: np.ndarray) -> None:
        idx = np.asarray(idx, dtype=np.int64) + self.size
        self.tree[idx] = values
        while idx[0] > 1:  # recompute parents from their children, level by level
            idx = np.unique(idx // 2)
            self.tree[idx] = self.tree[2 * idx] + self.tree[2 * idx + 1]

    def find(self, values: np.ndarray) -> np.ndarray:
        """Leaf index of each prefix-sum value in [0, total); never a zero-priority leaf."""
        values = np.asarray(values, dtype=np.float64).copy()
        idx = np.ones(values.shape, dtype=np.int64)
        while idx[0] < self.size:
            left = 2 * idx
            go_right = (values >= self.tree[left]) & (self.tree[left + 1] > 0)
            values = np.where(go_right, values - self.tree[left], values)
            idx = np.where(go_right, left + 1, left)
        return idx - self.size


@dataclass(frozen=True)
class BufferSpec:
    """What one buffer stores."""

    capacity: int  # interaction steps (transitions) it can hold
    episode_length: int
    action_dim: int
    state_dim: int | None  # proprio (or full state) size; None = no state input
    image_size: int | None  # None = no frames
    frame_stack: int = 2
    horizon: int = 5
    alpha: float = 0.6
    beta: float = 0.4
    eps: float = 1e-6
    frames_path: str | None = None  # disk-backed frames (np.memmap) instead of RAM


def reserve(path: Path) -> None:
    """Allocate a new frames file's blocks now (``posix_fallocate``), so that a disk too small
    for the run's replay fails here with ENOSPC (an OSError) instead of killing the process
    later with SIGBUS when a page of the memory map is first written. Where the filesystem
    cannot (EOPNOTSUPP, or no ``posix_fallocate``), nothing is reserved."""
    if not hasattr(os, "posix_fallocate"):
        return
    fd = os.open(path, os.O_RDWR)
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise
    finally:
        os.close(fd)


def storage_bytes(spec: BufferSpec) -> int:
    """Bytes of a buffer's arrays (frames, states, actions, rewards) at full capacity."""
    t = spec.episode_length
    episodes = max(1, -(-spec.capacity // t))
    frame = 3 * spec.image_size**2 if spec.image_size else 0
    state = 4 * spec.state_dim if spec.state_dim else 0
    return episodes * ((t + 1) * (frame + state) + t * 4 * (spec.action_dim + 1))


def replay_storage(
    setting: str, device: torch.device, needed: int
) -> tuple[torch.device | None, str]:
    """Where the replay gathers its batches (``replay_device``): the agent's GPU (a
    :class:`DeviceCopy` there) or None (the host arrays), and the line saying so. ``auto``
    takes the GPU when the agent is on one and ``needed`` bytes fit in its free memory with
    ``DEVICE_REPLAY_MARGIN`` to spare."""
    size = f"{needed / GiB:.2f} GiB"
    if setting == "cpu":
        return None, f"replay: {size} in host memory (replay_device=cpu)"
    if device.type != "cuda":
        if setting == "cuda":
            raise ModemUserError(f"replay_device=cuda needs the agent on a GPU (it is on "
                                 f"{device}); use replay_device=auto or cpu")  # fmt: skip
        return None, f"replay: {size} in host memory (the agent is on the {device.type})"
    free, _ = torch.cuda.mem_get_info(device)
    room = f"{free / GiB:.1f} GiB free on the GPU"
    if setting == "cuda" and needed > free:
        raise ModemUserError(f"replay_device=cuda: the replay needs {size}, {room}; use "
                             "replay_device=auto or cpu")  # fmt: skip
    if setting == "cuda" or needed + DEVICE_REPLAY_MARGIN <= free:
        return device, f"replay: {size} in GPU memory ({room}; replay_device={setting})"
    return None, (f"replay: {size} in host memory, batches copied from page-locked memory "
                  f"({room}, {DEVICE_REPLAY_MARGIN / GiB:.0f} GiB kept for the rest; "
                  "replay_device=auto)")  # fmt: skip


class DeviceCopy:
    """A buffer's arrays as tensors on ``device``, written beside the host arrays (which stay
    the record), so batches are indexed, gathered and stacked there."""

    def __init__(self, buffer: EpisodeBuffer, device: torch.device) -> None:
        def like(array: np.ndarray | None) -> torch.Tensor | None:
            if array is None:
                return None
            dtype = torch.from_numpy(array[:0]).dtype
            return torch.zeros(array.shape, dtype=dtype, device=device)

        self.device = device
        self.frames = like(buffer.frames)
        self.states = like(buffer.states)
        self.actions = like(buffer.actions)
        self.rewards = like(buffer.rewards)

    def write(self, buffer: EpisodeBuffer, frames: slice, steps: slice) -> None:
        """Copy the host arrays' ``frames`` rows (frames, states) and ``steps`` rows (actions,
        rewards), in chunks of ``COPY_CHUNK`` frames."""
        pairs = [
            (self.frames, buffer.frames, frames),
            (self.states, buffer.states, frames),
            (self.actions, buffer.actions, steps),
            (self.rewards, buffer.rewards, steps),
        ]
        for target, source, rows in pairs:
            if target is None or source is None:
                continue
            for start in range(rows.start, rows.stop, COPY_CHUNK):
                chunk = slice(start, min(start + COPY_CHUNK, rows.stop))
                target[chunk] = torch.from_numpy(np.ascontiguousarray(source[chunk])).to(
                    self.device
                )

    def rows(self, array: torch.Tensor, idx: np.ndarray) -> torch.Tensor:
        """``array``'s rows at ``idx`` (any shape; the result has idx's shape in front)."""
        flat = torch.from_numpy(idx.reshape(-1)).to(self.device)
        return array.index_select(0, flat).view(*idx.shape, *array.shape[1:])


class PinnedStaging:
    """Page-locked host buffers (one per batch shape) that the host path gathers frames into,
    so their copy to the GPU is asynchronous; a buffer is reused once its last copy is done."""

    def __init__(self) -> None:
        self.buffers: dict[tuple[int, ...], tuple[torch.Tensor, torch.cuda.Event]] = {}

    def to_device(self, source: np.ndarray, rows: np.ndarray, device: torch.device) -> torch.Tensor:
        """``source[rows]`` on ``device``, gathered into page-locked memory and copied from it
        without blocking."""
        shape = (len(rows), *source.shape[1:])
        if shape in self.buffers:
            staging, copied = self.buffers[shape]
            copied.synchronize()
        else:
            staging = torch.empty(shape, dtype=torch.uint8, device="cpu", pin_memory=True)
        np.take(source, rows, axis=0, out=staging.numpy())
        out = staging.to(device, non_blocking=True)
        copied = torch.cuda.Event()
        copied.record()
        self.buffers[shape] = (staging, copied)
        return out


class EpisodeBuffer:
    """Fixed-length episodes; transition i of episode e has global index e*T + t."""

    def __init__(
        self, spec: BufferSpec, *, reopen: bool = False, storage: torch.device | None = None
    ) -> None:
        """``reopen``: continue a disk-backed frame file instead of starting a new one.
        ``storage``: gather batches from a :class:`DeviceCopy` on this device (None: from the
        host arrays)."""
        self.spec = spec
        t = spec.episode_length
        self.max_episodes = max(1, -(-spec.capacity // t))
        steps = self.max_episodes * t
        frames = self.max_episodes * (t + 1)
        self.frames: np.ndarray | None = None
        if spec.image_size:
            shape = (frames, 3, spec.image_size, spec.image_size)
            path = Path(spec.frames_path) if spec.frames_path else None
            if path is not None and reopen and path.exists():
                self.frames = np.load(path, mmap_mode="r+")
                if self.frames.shape != shape:
                    raise ValueError(
                        f"{path} holds frames of shape {self.frames.shape}, not {shape}"
                    )
            elif path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                self.frames = np.lib.format.open_memmap(
                    path, mode="w+", dtype=np.uint8, shape=shape
                )
                reserve(path)
            else:
                self.frames = np.zeros(shape, dtype=np.uint8)
        self.states = (
            np.zeros((frames, spec.state_dim), dtype=np.float32) if spec.state_dim else None
        )
        self.actions = np.zeros((steps, spec.action_dim), dtype=np.float32)
        self.rewards = np.zeros(steps, dtype=np.float32)
        self.tree = SumTree(steps)
        self.num_episodes = 0
        self.device_copy = None if storage is None else DeviceCopy(self, storage)
        self.staging: PinnedStaging | None = None  # made at the first host gather for a GPU

    def __len__(self) -> int:
        return self.num_episodes * self.spec.episode_length

    @property
    def full(self) -> bool:
        return self.num_episodes >= self.max_episodes

    def add_episode(
        self,
        frames: np.ndarray | None,
        states: np.ndarray | None,
        actions: np.ndarray,
        rewards: np.ndarray,
    ) -> None:
        """One episode: frames uint8 (T+1, 3, S, S), states (T+1, Q), actions (T, A),
        rewards (T,). New starts get the current maximum priority; the last H cannot start."""
        t = self.spec.episode_length
        if actions.shape != (t, self.spec.action_dim):
            raise ValueError(f"actions shape {actions.shape}, expected {(t, self.spec.action_dim)}")
        if self.full:
            raise ValueError(f"buffer full ({self.max_episodes} episodes)")
        e = self.num_episodes
        if self.frames is not None:
            if frames is None:
                raise ValueError("this buffer stores frames; got none")
            self.frames[e * (t + 1) : (e + 1) * (t + 1)] = frames
        if self.states is not None:
            if states is None:
                raise ValueError("this buffer stores states; got none")
            self.states[e * (t + 1) : (e + 1) * (t + 1)] = states
        self.actions[e * t : (e + 1) * t] = actions
        self.rewards[e * t : (e + 1) * t] = rewards
        priorities = np.full(t, self.max_priority() ** self.spec.alpha)
        priorities[t - self.spec.horizon :] = 0.0  # the last H steps cannot start a sample
        self.tree.update(np.arange(e * t, (e + 1) * t), priorities)
        self.num_episodes += 1
        if self.device_copy is not None:
            self.device_copy.write(self, slice(e * (t + 1), (e + 1) * (t + 1)),
                                   slice(e * t, (e + 1) * t))  # fmt: skip

    # -- checkpointing ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, object]:
        """Everything but disk-backed frames (those stay in their file; see ``flush``)."""
        n = self.num_episodes
        t = self.spec.episode_length
        state: dict[str, object] = {
            "num_episodes": n,
            "actions": torch.from_numpy(self.actions[: n * t].copy()),
            "rewards": torch.from_numpy(self.rewards[: n * t].copy()),
            "tree": torch.from_numpy(self.tree.tree.copy()),
        }
        if self.states is not None:
            state["states"] = torch.from_numpy(self.states[: n * (t + 1)].copy())
        if self.frames is not None and not isinstance(self.frames, np.memmap):
            state["frames"] = torch.from_numpy(self.frames[: n * (t + 1)].copy())
        return state

    def load_state_dict(self, state: dict[str, object]) -> None:
        n = int(state["num_episodes"])
        t = self.spec.episode_length
        self.actions[: n * t] = state["actions"].numpy()
        self.rewards[: n * t] = state["rewards"].numpy()
        self.tree.tree[:] = state["tree"].numpy()
        if self.states is not None:
            self.states[: n * (t + 1)] = state["states"].numpy()
        if "frames" in state and self.frames is not None:
            self.frames[: n * (t + 1)] = state["frames"].numpy()
        self.num_episodes = n
        if self.device_copy is not None:  # frames from the checkpoint or the reopened file
            self.device_copy.write(self, slice(0, n * (t + 1)), slice(0, n * t))

    def flush(self) -> None:
        if isinstance(self.frames, np.memmap):
            self.frames.flush()

    def max_priority(self) -> float:
        """The current maximum priority (1 for an empty buffer), given to new data."""
        if len(self) == 0:
            return 1.0
        return float(self.tree.leaves(np.arange(len(self))).max()) ** (1.0 / self.spec.alpha)

    def sample_indices(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` start indices drawn (with replacement) with probability P(i) = p_i^alpha /
        sum_j p_j^alpha, and importance weights (N P(i))^-beta divided by their max."""
        total = self.tree.total
        if total <= 0:
            raise ValueError("the buffer has no sample-able transitions yet")
        idx = self.tree.find(rng.random(n) * total)
        probs = self.tree.leaves(idx) / total
        weights = (len(self) * probs) ** (-self.spec.beta)
        return idx, (weights / weights.max()).astype(np.float32)

    def update_priorities(self, idx: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of sampled starts (the TD-error priority, + eps)."""
        priorities = np.asarray(priorities, dtype=np.float64) + self.spec.eps
        self.tree.update(idx, priorities**self.spec.alpha)

    def gather(
        self, idx: np.ndarray, weights: np.ndarray, device: torch.device, horizon: int | None = None
    ) -> Batch:
        """The sub-trajectories starting at ``idx`` as a :class:`Batch` on ``device``, of
        ``horizon`` steps (default the buffer's H; BC needs only 1)."""
        t = self.spec.episode_length
        h = self.spec.horizon if horizon is None else min(horizon, self.spec.horizon)
        episode, step = np.divmod(idx, t)
        first_frame = episode * (t + 1)
        frame_idx = first_frame[None] + step[None] + np.arange(h + 1)[:, None]  # (H+1, B)
        step_idx = idx[None] + np.arange(h)[:, None]  # (H, B)
        rgb = None
        if self.frames is not None:  # the H+k distinct frames of each sample, stacked as a view
            k = self.spec.frame_stack
            window = first_frame[:, None] + step[:, None] + np.arange(1 - k, h + 1)[None]
            window = np.maximum(window, first_frame[:, None])  # (B, H+k), clamped at the start
            rgb = frame_stack_view(self._frames(window, device), k)
        copy = self.device_copy
        if copy is not None:  # the arrays are on the device: only the indices cross
            return Batch(
                rgb=rgb,
                state=None if copy.states is None else copy.rows(copy.states, frame_idx),
                action=copy.rows(copy.actions, step_idx),
                reward=copy.rows(copy.rewards, step_idx),
                weight=torch.from_numpy(weights).to(copy.device),
            )
        state = None
        if self.states is not None:
            state = torch.from_numpy(self.states[frame_idx]).to(device)
        return Batch(
            rgb=rgb,
            state=state,
            action=torch.from_numpy(self.actions[step_idx]).to(device),
            reward=torch.from_numpy(self.rewards[step_idx]).to(device),
            weight=torch.from_numpy(weights).to(device),
        )

    def _frames(self, window: np.ndarray, device: torch.device) -> torch.Tensor:
        """The frames at ``window`` (B, F) as one contiguous (B, F, 3, S, S) uint8 tensor on
        ``device`` (the device copy's, or gathered on the host; through page-locked memory for
        a GPU)."""
        assert self.frames is not None
        if self.device_copy is not None:
            assert self.device_copy.frames is not None
            return self.device_copy.rows(self.device_copy.frames, window)
        b, f = window.shape
        if torch.device(device).type == "cuda":
            self.staging = self.staging or PinnedStaging()
            frames_t = self.staging.to_device(self.frames, window.reshape(-1), device)
            return frames_t.view(b, f, *self.frames.shape[1:])
        frames = self.frames[window.reshape(-1)].reshape(b, f, *self.frames.shape[1:])
        return torch.from_numpy(np.ascontiguousarray(frames)).to(device)


def concat_batches(parts: list[Batch]) -> Batch:
    """Concatenate batches along the batch dimension (demo part first). One part is returned as
    it is; frame-stack views (:func:`~modem.agent.frames.frame_stack_view`) stay views of their
    concatenated distinct frames."""
    parts = [p for p in parts if p.action.shape[1] > 0]
    if len(parts) == 1:
        return parts[0]

    def cat(name: str, dim: int) -> torch.Tensor | None:
        values = [getattr(p, name) for p in parts]
        if values[0] is None:
            return None
        if name == "rgb":
            bases = [frame_stack_base(v) for v in values]
            shapes = {None if b is None else (b[0].shape[1:], b[1]) for b in bases}
            if len(shapes) == 1 and None not in shapes:  # one layout: concatenate the frames
                frames = torch.cat([b[0] for b in bases], dim=0)  # type: ignore[index]
                k = bases[0][1]  # type: ignore[index]
                return frame_stack_view(frames, k)[: values[0].shape[0]]
        return torch.cat(values, dim=dim)

    return Batch(
        rgb=cat("rgb", 1),
        state=cat("state", 1),
        action=cat("action", 1),
        reward=cat("reward", 1),
        weight=cat("weight", 0),
    )


def stack_indices(steps: int, frame_stack: int) -> np.ndarray:
    """Frame indices (steps, k) of the stacked observations o_0..o_{steps-1} of one episode:
    frames t-k+1..t, oldest first, clamped at the episode's first frame (as ``gather``)."""
    return np.clip(np.arange(steps)[:, None] + np.arange(1 - frame_stack, 1)[None], 0, None)


def sample_mixed(
    replay: EpisodeBuffer | None,
    demos: EpisodeBuffer | None,
    batch_size: int,
    demo_fraction: float,
    rng: np.random.Generator,
    device: torch.device,
    horizon: int | None = None,
) -> tuple[Batch, dict[str, np.ndarray]]:
    """A batch of ``round(demo_fraction * batch_size)`` demo samples followed by replay
    samples, each part with its own importance weights, of ``horizon`` steps (default the
    buffers' H). Returns the batch and the sampled indices per buffer (for priority updates,
    in batch order)."""
    n_demo = round(demo_fraction * batch_size) if demos is not None else 0
    if replay is None or len(replay) == 0:
        n_demo = batch_size
    parts, indices = [], {}
    if n_demo > 0:
        assert demos is not None
        idx, w = demos.sample_indices(n_demo, rng)
        parts.append(demos.gather(idx, w, device, horizon))
        indices["demos"] = idx
    if batch_size - n_demo > 0:
        assert replay is not None
        idx, w = replay.sample_indices(batch_size - n_demo, rng)
        parts.append(replay.gather(idx, w, device, horizon))
        indices["replay"] = idx
    return concat_batches(parts), indices
