"""Replay on the device (issue 50): a buffer gathering its batches from a copy of its arrays
on a device (``DeviceCopy``; what ``replay_device=cuda`` uses, here on the CPU) gives the same
batches as the host arrays for one seed, also after a checkpoint and a resume with the other
storage; a run trains and resumes alike with either; ``replay_device`` chooses by the GPU's
free memory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modem.agent.buffer import (
    DEVICE_REPLAY_MARGIN,
    BufferSpec,
    EpisodeBuffer,
    replay_storage,
    sample_mixed,
    storage_bytes,
)
from modem.config.train import TrainConfig, check
from modem.entry import resume_run, train
from modem.errors import ModemUserError
from modem.runner import Runner
from tiny import IMAGE_RUN, Killed, rows

T, S = 12, 8
CPU = torch.device("cpu")
GiB = 2**30


def spec(episodes: int, frames_path: str | None = None) -> BufferSpec:
    return BufferSpec(capacity=episodes * T, episode_length=T, action_dim=2, state_dim=3,
                      image_size=S, horizon=3, frames_path=frames_path)  # fmt: skip


def random_episode(rng: np.random.Generator):
    return (rng.integers(0, 256, (T + 1, 3, S, S), dtype=np.uint8),
            rng.standard_normal((T + 1, 3), dtype=np.float32),
            rng.uniform(-1, 1, (T, 2)).astype(np.float32),
            rng.standard_normal(T).astype(np.float32))  # fmt: skip


def filled(buffer: EpisodeBuffer, episodes: int, seed: int) -> EpisodeBuffer:
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        buffer.add_episode(*random_episode(rng))
    return buffer


def batches(replay: EpisodeBuffer, demos: EpisodeBuffer, seed: int, count: int = 4) -> list:
    """``count`` mixed batches (and their indices) drawn with a generator of ``seed``, each
    followed by a priority update from the same stream."""
    rng = np.random.default_rng(seed)
    out = []
    for horizon in [None] * (count - 1) + [1]:
        batch, idx = sample_mixed(replay, demos, 10, 0.3, rng, CPU, horizon)
        out.append((batch, idx))
        demos.update_priorities(idx["demos"], rng.uniform(0, 2, len(idx["demos"])))
        replay.update_priorities(idx["replay"], rng.uniform(0, 2, len(idx["replay"])))
    return out


def assert_same(ours: list, theirs: list) -> None:
    for (batch_a, idx_a), (batch_b, idx_b) in zip(ours, theirs, strict=True):
        assert idx_a.keys() == idx_b.keys()
        for key in idx_a:
            np.testing.assert_array_equal(idx_a[key], idx_b[key])
        for name in ("rgb", "state", "action", "reward", "weight"):
            a, b = getattr(batch_a, name), getattr(batch_b, name)
            assert a.shape == b.shape and a.device == b.device and torch.equal(a, b), name


def buffers(tmp_path: Path, storage: torch.device | None, tag: str, reopen: bool = False):
    """A replay with disk-backed frames (as the trainer's) and a demo buffer in RAM."""
    replay = EpisodeBuffer(spec(6, str(tmp_path / f"{tag}.npy")), reopen=reopen, storage=storage)
    return replay, EpisodeBuffer(spec(2), storage=storage)


def test_device_copy_and_host_arrays_give_the_same_batches_and_after_a_resume(tmp_path):
    host, host_demos = buffers(tmp_path, None, "host")
    device, device_demos = buffers(tmp_path, CPU, "device")
    for replay, demos in ((host, host_demos), (device, device_demos)):
        filled(replay, 5, seed=1)
        filled(demos, 2, seed=2)
    assert device.device_copy is not None and host.device_copy is None
    assert_same(batches(device, device_demos, 7), batches(host, host_demos, 7))

    # checkpoint both; resume each with the other's storage (its frames file reopened)
    saved = {tag: (r.state_dict(), d.state_dict()) for tag, r, d in
             (("host", host, host_demos), ("device", device, device_demos))}  # fmt: skip
    host.flush()
    device.flush()
    resumed = {}
    for tag, storage in (("host", CPU), ("device", None)):  # host-saved -> device copy, ...
        replay, demos = buffers(tmp_path, storage, tag, reopen=True)
        replay.load_state_dict(saved[tag][0])
        demos.load_state_dict(saved[tag][1])
        resumed[tag] = (replay, demos)
    after = batches(*resumed["host"], 8)
    assert_same(batches(*resumed["device"], 8), after)
    assert_same(batches(host, host_demos, 8), after)  # as if never checkpointed


def test_storage_bytes_counts_every_array_at_capacity():
    buffer = EpisodeBuffer(spec(3))
    arrays = (buffer.frames, buffer.states, buffer.actions, buffer.rewards)
    assert storage_bytes(buffer.spec) == sum(a.nbytes for a in arrays)


def test_replay_device_chooses_the_gpu_when_the_replay_fits(monkeypatch):
    gpu = torch.device("cuda")
    free = 40 * GiB
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (free, 80 * GiB))
    assert replay_storage("auto", gpu, 15 * GiB)[0] == gpu
    storage, line = replay_storage("auto", gpu, free - DEVICE_REPLAY_MARGIN + 1)
    assert storage is None and "page-locked" in line
    assert replay_storage("cuda", gpu, free - 1)[0] == gpu  # asked for: taken without margin
    with pytest.raises(ModemUserError, match=r"needs 41\.00 GiB"):
        replay_storage("cuda", gpu, free + GiB)
    assert replay_storage("cpu", gpu, GiB)[0] is None
    assert replay_storage("auto", CPU, GiB) == (None, "replay: 1.00 GiB in host memory (the "
                                                      "agent is on the cpu)")  # fmt: skip
    with pytest.raises(ModemUserError, match="needs the agent on a GPU"):
        replay_storage("cuda", CPU, GiB)
    with pytest.raises(ModemUserError, match="replay_device='gpu' is not allowed"):
        check(TrainConfig(replay_device="gpu"))


# -- whole runs: PointReach at 32 px (conftest), three phases, a kill and a resume -----------
RUN = {**IMAGE_RUN, "steps": 100}
TIMINGS = ("steps_per_s", "wall_s")


@pytest.fixture(scope="module")
def image_demos(point_reach_demos, tmp_path_factory) -> str:
    return str(point_reach_demos(tmp_path_factory.mktemp("demos") / "p32.hdf5", 2, 32))


def use_device_copy(monkeypatch) -> None:
    """The trainer's buffers gather from a device copy (on the CPU: what cuda would use)."""
    monkeypatch.setattr("modem.trainer.replay_storage",
                        lambda *_: (CPU, "replay: a device copy on the cpu"))  # fmt: skip


def logs(run: Path) -> tuple[list, list]:
    """eval.csv and train.csv without their timing columns."""
    return tuple([{k: v for k, v in r.items() if k not in TIMINGS} for r in rows(run / name)]
                 for name in ("eval.csv", "train.csv"))  # fmt: skip


def test_a_run_trains_and_resumes_the_same_with_either_storage(
    image_demos, tmp_path, monkeypatch, keep_torch_threads
):
    def config(name: str) -> TrainConfig:
        return TrainConfig(**RUN, demo_dir=image_demos, run_dir=str(tmp_path / name))

    host = train(config("host"), log=lambda _: None)
    with monkeypatch.context() as patch:
        use_device_copy(patch)
        lines: list[str] = []
        device = train(config("device"), log=lines.append)
    assert "replay: a device copy on the cpu" in lines
    assert logs(device) == logs(host)

    # killed after its third checkpoint on the host arrays, resumed with the device copy
    killed = Path(config("killed").run_dir)
    with monkeypatch.context() as patch:
        original = Runner.checkpoint
        count = {"n": 0}

        def checkpoint(self):
            original(self)
            count["n"] += 1
            if count["n"] == 3:
                raise Killed("after checkpoint 3")

        patch.setattr(Runner, "checkpoint", checkpoint)
        with pytest.raises(Killed):
            train(config("killed"), log=lambda _: None)
    with monkeypatch.context() as patch:
        use_device_copy(patch)
        resume_run(killed, log=lambda _: None)
    assert logs(killed) == logs(host)
