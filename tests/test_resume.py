"""A resumed run is the run you would have had: runs killed at several moments (phase
boundaries included) end with exactly the evaluation steps and train rows of a run never killed.

A kill is simulated in-process: right after the N-th checkpoint or evaluation has been written,
an exception that nothing catches (a BaseException, as SIGKILL leaves no chance to clean up)
ends the run; what is on disk then is what a SIGKILL at that moment leaves. The run is then
continued as a sweep does: ``resume`` when a checkpoint exists, else a fresh start."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from modem.config.train import TrainConfig
from modem.entry import resume_run, train
from modem.runner import Runner
from tiny import Killed

TASK = "gym:ModemTestPointReach-v0"  # registered by conftest: 20 interaction steps an episode
# eval every 40 steps, checkpoint every 80: some evaluations are not followed by a checkpoint
RUN = dict(
    task=TASK, obs="state", demos=2, demo_source="scripted", steps=160, seed_steps=40,
    pretrain_updates=5, bc_updates=10, batch_size=8, samples=8, elites=2, iterations=1,
    mlp_dim=16, enc_dim=8, latent_dim=4, horizon=2, eval_every=40, eval_episodes=1,
    eval_parallel=1, checkpoint_every=80, tensorboard=False, horizon_warmup=40,
    demo_fraction_steps=100, threads=1,
)  # fmt: skip


@pytest.fixture(scope="module")
def point_demos(point_state_demos) -> str:
    return point_state_demos  # conftest: two state-only PointReach demos


@pytest.fixture(autouse=True)
def _threads(keep_torch_threads):
    """The runs here use threads=1 (conftest.keep_torch_threads restores the count)."""


def rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def eval_steps(run: Path) -> list[tuple[int, str]]:
    return [(int(r["step"]), r["phase"]) for r in rows(run / "eval.csv")]


def train_rows(run: Path) -> list[tuple[int, str]]:
    return [(int(float(r["step"])), r["phase"]) for r in rows(run / "train.csv")]


def kill_after(monkeypatch, kind: str, n: int) -> None:
    """Raise Killed right after the ``n``-th ``kind`` (checkpoint | evaluation) is written."""
    count = {"n": 0}
    method = "checkpoint" if kind == "checkpoint" else "evaluate_agent"
    original = getattr(Runner, method)

    def wrapped(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        count["n"] += 1
        if count["n"] == n:
            raise Killed(f"after {kind} {n}")
        return result

    monkeypatch.setattr(Runner, method, wrapped)


def continue_run(cfg: TrainConfig) -> None:
    """What re-running a sweep does for one run (modem.sweep._job)."""
    run = Path(cfg.run_dir)
    if (run / "checkpoint.pt").exists():
        resume_run(run, log=lambda _: None)
    else:
        train(cfg, log=lambda _: None)


@pytest.fixture(scope="module")
def uninterrupted(point_demos, tmp_path_factory) -> dict[str, tuple]:
    """Reference logs of runs never killed, per algo."""
    out = {}
    for algo in ("modem", "tdmpc"):
        cfg = config(point_demos, tmp_path_factory.mktemp(f"ref-{algo}"), algo)
        run = train(cfg, log=lambda _: None)
        out[algo] = (eval_steps(run), train_rows(run))
    return out


def config(point_demos: str, run: Path, algo: str) -> TrainConfig:
    cfg = TrainConfig(**RUN, demo_dir=point_demos, run_dir=str(run / "r"))
    return replace(cfg, algo=algo, demos=0) if algo == "tdmpc" else cfg


def test_the_reference_run_evaluates_at_every_boundary(uninterrupted):
    evals, _ = uninterrupted["modem"]
    assert evals == [(0, "bc"), (40, "seed"), (80, "interact"), (120, "interact"),
                     (160, "interact")]  # fmt: skip
    evals, _ = uninterrupted["tdmpc"]
    assert evals == [(40, "seed"), (80, "interact"), (120, "interact"), (160, "interact")]


# In the modem run: evaluation 1 = phase 1 (BC, step 0), then checkpoint 1; checkpoint 2 ends
# seeding (step 40); evaluation 2 = the end of phase 2 (step 40), then checkpoint 3; evaluation 3
# at step 80 is followed by checkpoint 4; evaluation 4 at step 120 by none (checkpoint_every=80);
# evaluation 5 at the last step 160, then the closing checkpoint.
@pytest.mark.parametrize(
    ("algo", "kind", "n"),
    [
        ("modem", "evaluation", 1),  # in phase 1, before its checkpoint: starts again
        ("modem", "checkpoint", 2),  # end of seeding, before phase 2's pretraining
        ("modem", "evaluation", 2),  # phase 2's evaluation, before its checkpoint
        ("modem", "evaluation", 4),  # mid phase 3: an evaluation after the last checkpoint
        ("modem", "evaluation", 5),  # the last evaluation, before the run is marked complete
        ("tdmpc", "evaluation", 1),  # no phase 1: phase 2's evaluation, before its checkpoint
    ],
)
def test_a_killed_run_ends_with_the_logs_of_an_uninterrupted_run(
    algo, kind, n, point_demos, uninterrupted, tmp_path, monkeypatch
):
    cfg = config(point_demos, tmp_path, algo)
    with monkeypatch.context() as m:
        kill_after(m, kind, n)
        with pytest.raises(Killed):
            train(cfg, log=lambda _: None)
    continue_run(cfg)
    run = Path(cfg.run_dir)
    assert (eval_steps(run), train_rows(run)) == uninterrupted[algo]
    continue_run(cfg)  # a complete run: nothing changes
    assert (eval_steps(run), train_rows(run)) == uninterrupted[algo]


def test_killed_twice_in_a_row(point_demos, uninterrupted, tmp_path, monkeypatch):
    cfg = config(point_demos, tmp_path, "modem")
    with monkeypatch.context() as m:
        kill_after(m, "evaluation", 2)
        with pytest.raises(Killed):
            train(cfg, log=lambda _: None)
    with monkeypatch.context() as m:
        kill_after(m, "checkpoint", 2)  # the resumed run's 2nd checkpoint: after step 80
        with pytest.raises(Killed):
            continue_run(cfg)
    continue_run(cfg)
    assert (eval_steps(Path(cfg.run_dir)), train_rows(Path(cfg.run_dir))) == uninterrupted["modem"]


def test_wall_seconds_go_on_across_a_resume(point_demos, tmp_path, monkeypatch):
    """eval.csv's wall_s counts the run's time over its processes: a resumed run goes on from
    the wall seconds its checkpoint saved (here set to 10,000, as after a long first process),
    not from 0."""
    cfg = config(point_demos, tmp_path, "modem")
    with monkeypatch.context() as m:
        kill_after(m, "evaluation", 4)  # at step 120, in phase 3
        with pytest.raises(Killed):
            train(cfg, log=lambda _: None)
    path = Path(cfg.run_dir) / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    saved_at = state["progress"]["step"]
    assert 0 < saved_at < 120 and state["progress"]["wall_s"] > 0
    state["progress"]["wall_s"] = 10_000.0
    torch.save(state, path)
    continue_run(cfg)
    walls = [(int(r["step"]), float(r["wall_s"])) for r in rows(Path(cfg.run_dir) / "eval.csv")]
    assert [w < 10_000 for s, w in walls if s <= saved_at] == [True, True]  # as they were
    later = [w for s, w in walls if s > saved_at]
    assert len(later) == 3 and 10_000 < later[0] <= later[-1] < 10_000 + 600
    assert torch.load(path, weights_only=True)["progress"]["wall_s"] >= later[-1]
