"""Device mistakes caught without a GPU (issue 50): short image runs (all three phases,
evaluation, checkpoint, a kill and a resume, ``modem eval``) with the agent on the CPU while
torch's default device is ``meta``. A tensor our code makes without an explicit device then
lands on ``meta``, and the first operation mixing it with the agent's tensors (or reading its
value) fails, as it would mix CPU and CUDA tensors on a GPU. And a checkpoint that was saved on
a GPU (its tensors tagged ``cuda:0``, its generator state a CUDA one) resumes and evaluates on
the CPU."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from modem.config.train import TrainConfig
from modem.entry import evaluate_checkpoint, resume_run, train
from modem.runlog import load_checkpoint
from modem.runner import Runner
from tiny import IMAGE_RUN, Killed, rows

RUN = IMAGE_RUN


@pytest.fixture(scope="module")
def image_demos(point_reach_demos, tmp_path_factory) -> str:
    return str(point_reach_demos(tmp_path_factory.mktemp("demos") / "p32.hdf5", 2, 32))


@pytest.fixture
def meta_default(keep_torch_threads):
    """torch's default device is ``meta`` inside the test (threads=1 runs: conftest restores
    the thread count)."""
    torch.set_default_device("meta")
    try:
        yield
    finally:
        torch.set_default_device(None)


def kill_after_checkpoint(monkeypatch, n: int) -> None:
    """Raise Killed right after the ``n``-th checkpoint is written (a SIGKILL then)."""
    count = {"n": 0}
    original = Runner.checkpoint

    def checkpoint(self):
        original(self)
        count["n"] += 1
        if count["n"] == n:
            raise Killed(f"after checkpoint {n}")

    monkeypatch.setattr(Runner, "checkpoint", checkpoint)


def killed_run(image_demos: str, run: Path, monkeypatch, **settings) -> Path:
    """A run killed after its second checkpoint (seeding done, before the pretraining)."""
    cfg = TrainConfig(**{**RUN, **settings}, demo_dir=image_demos, run_dir=str(run))
    with monkeypatch.context() as patch:
        kill_after_checkpoint(patch, 2)
        with pytest.raises(Killed):
            train(cfg, log=lambda _: None)
    return run


def test_the_trap_catches_a_tensor_made_without_a_device(meta_default):
    on_cpu = torch.ones(2, device="cpu")
    with pytest.raises(RuntimeError, match="meta"):
        on_cpu + torch.zeros(2)  # the mistake the trap is for
    with pytest.raises(RuntimeError, match="meta"):
        float(torch.zeros(()))


@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"precision": "bf16"},
        {"num_envs": 2},
        {"remedies": "anchored", "ibrl": True},
        pytest.param({"compile": True}, marks=pytest.mark.slow),  # ~2 min compiling on a CPU
    ],
    ids=lambda s: ",".join(f"{k}={v}" for k, v in s.items()) or "default",
)
def test_train_kill_resume_and_eval_make_every_tensor_on_a_device(
    settings, image_demos, tmp_path, monkeypatch, meta_default
):
    run = killed_run(image_demos, tmp_path / "r", monkeypatch, **settings)
    resume_run(run, log=lambda _: None)
    assert [(int(r["step"]), r["phase"]) for r in rows(run / "eval.csv")] == [
        (0, "bc"), (40, "seed"), (80, "interact")]  # fmt: skip
    assert evaluate_checkpoint(run, episodes=1)["episodes"] == 1


def test_a_replay_gathering_on_the_device_makes_every_tensor_there(
    image_demos, tmp_path, monkeypatch, meta_default
):
    cpu = torch.device("cpu")  # the device copy replay_device=cuda uses, on the CPU
    monkeypatch.setattr("modem.trainer.replay_storage", lambda *_: (cpu, "device copy"))
    run = killed_run(image_demos, tmp_path / "r", monkeypatch)
    resume_run(run, log=lambda _: None)
    assert int(rows(run / "eval.csv")[-1]["step"]) == 80


def test_a_checkpoint_saved_on_a_gpu_resumes_and_evaluates_on_the_cpu(
    image_demos, tmp_path, monkeypatch, meta_default
):
    run = killed_run(image_demos, tmp_path / "r", monkeypatch)
    path = run / "checkpoint.pt"
    state = load_checkpoint(path)
    # what a CUDA run saves: its generators' states (a CUDA generator's is 16 bytes)
    state.update(rng_device="cuda", agent_rng=torch.zeros(16, dtype=torch.uint8, device="cpu"),
                 cuda_rng=torch.zeros(16, dtype=torch.uint8, device="cpu"))  # fmt: skip
    with monkeypatch.context() as patch:  # every tensor tagged as torch.save tags a GPU's
        patch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
        torch.save(state, path)
    with pytest.raises(RuntimeError, match="CUDA"):  # the file holds GPU tensors ...
        torch.load(path, weights_only=True)
    lines: list[str] = []
    resume_run(run, log=lines.append)  # ... which load_checkpoint maps to the CPU
    assert any("checkpoint saved on cuda, resumed on cpu" in line for line in lines)
    assert int(rows(run / "eval.csv")[-1]["step"]) == 80
    assert evaluate_checkpoint(run, episodes=1)["step"] == 80
