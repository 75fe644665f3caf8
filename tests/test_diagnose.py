"""``modem diagnose`` and ``modem eval plan=false`` on a tiny MoDem run: the keys and finite
numbers of the diagnosis, zero drift of the phase-1 model against itself, demo observation
stacking, and the errors for runs and paths the diagnosis cannot read."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from modem.cli import main
from modem.config.train import TrainConfig
from modem.demos.format import DemoEpisode, DemoSet
from modem.diagnose import demo_observations, diagnose, latent_drift
from modem.entry import evaluate_checkpoint, train
from modem.errors import ModemUserError
from modem.runlog import load_checkpoint, save_config
from tiny import TINY_RUN

KEYS = {
    "step", "horizon", "demo_steps", "demo_states", "bc_error", "bc_error_phase1",
    "latent_drift", "planner_demo", "planner_rollouts", "q_demo", "q_planned", "q_policy",
    "q_bc", "q_demo_above_planned", "reward_demo", "reward_planned", "rollout_success",
    "rollout_return", "rollout_states",
}  # fmt: skip
STATS = {
    "value_std", "value_range", "elite_value_std", "elite_from_policy", "chosen_from_policy",
    "score_max",
}  # fmt: skip


pytestmark = pytest.mark.usefixtures("demo_cache")  # conftest: demo cache per session


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """One tiny MoDem run (300 steps), shared by the tests of this module."""
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MODEM_CACHE", str(tmp_path_factory.getbasetemp() / "modem-cache"))
        return train(TrainConfig(**TINY_RUN, run_dir=str(tmp_path_factory.mktemp("diag") / "r")))


@pytest.fixture(scope="module")
def phase_1_checkpoint(run) -> Path:
    """The run's checkpoint with the current model replaced by the frozen phase-1 model: the
    agent as it was right after phase 1."""
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["bc_model"] is not None
    state["model"] = state["bc_model"]
    path = run / "phase1.pt"
    torch.save(state, path)
    return path


def _numbers(result: dict) -> list[float]:
    out = []
    for value in result.values():
        if isinstance(value, dict):
            out += _numbers(value)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out.append(float(value))
    return out


def test_diagnosis_of_a_modem_run(run):
    lines: list[str] = []
    result = diagnose(run, states=50, episodes=1, log=lines.append)
    assert set(result) >= KEYS
    assert set(result["planner_demo"]) == STATS == set(result["planner_rollouts"])
    assert all(math.isfinite(x) for x in _numbers(result))
    assert result["step"] == 300 and result["demo_steps"] == 200 and result["demo_states"] == 50
    assert result["rollout_states"] == 100  # one episode of mw-reach
    assert result["bc_error_phase1"] is not None and result["latent_drift"] is not None
    assert 0 <= result["q_demo_above_planned"] <= 1 and 0 <= result["rollout_success"] <= 1
    stats = result["planner_demo"]
    assert 1 / TINY_RUN["elites"] - 1e-6 <= stats["score_max"] <= 1 + 1e-6
    saved = json.loads((run / "diagnose-300.json").read_text())
    assert saved == json.loads(json.dumps(result))
    table = "\n".join(lines)
    assert "BC action error" in table and "demo-latent drift" in table and "Q(demo)" in table


def test_the_rollouts_are_the_planners_where_validation_deployed_the_bc_policy(run, tmp_path):
    """A validated run (handover_validation) whose evaluation acts with the BC policy: the
    diagnosis's rollouts still plan (they are the planner's statistics), as ``modem eval
    controller=planner`` does."""
    from dataclasses import replace

    from modem.runlog import read_config

    validated = tmp_path / "validated"
    cfg = replace(read_config(run), run_dir=str(validated), handover_validation=2,
                  mix_steps=200, bc_centre_std=0.0)  # fmt: skip
    save_config(cfg, validated)
    state = load_checkpoint(run / "checkpoint.pt")
    state.pop("handover_gate", None)  # nothing validated yet: evaluation acts with BC
    torch.save(state, validated / "checkpoint.pt")
    result = diagnose(validated, states=10, episodes=1, log=lambda _: None)
    assert result["rollout_states"] == 100  # one planned episode of mw-reach
    assert set(result["planner_rollouts"]) == STATS


def test_latent_drift_of_the_phase_1_model_against_itself_is_zero(run, phase_1_checkpoint):
    z = torch.randn(10, 8)
    assert latent_drift(z, z) == 0.0
    assert latent_drift(2 * z, z) == pytest.approx(1.0)
    result = diagnose(phase_1_checkpoint, states=20, episodes=0, log=lambda _: None)
    assert result["latent_drift"] == 0.0
    assert result["bc_error"] == result["bc_error_phase1"]
    assert result["q_bc"] == result["q_policy"]  # the BC action is the policy's action
    assert result["planner_rollouts"] == {} and result["rollout_success"] is None


def test_a_checkpoint_without_a_phase_1_model_says_so(run):
    state = load_checkpoint(run / "checkpoint.pt")
    del state["bc_model"]  # as in checkpoints from before issue 11
    torch.save(state, run / "old.pt")
    lines: list[str] = []
    result = diagnose(run / "old.pt", states=10, episodes=0, log=lines.append)
    assert result["latent_drift"] is None and result["bc_error_phase1"] is None
    assert result["q_bc"] is None and math.isfinite(result["bc_error"])
    assert "n/a (no phase-1 model in this checkpoint)" in "\n".join(lines)


def test_policy_only_evaluation_after_phase_1_repeats_the_bc_evaluation(run, phase_1_checkpoint):
    with (run / "eval.csv").open() as f:
        bc_row = next(r for r in csv.DictReader(f) if r["phase"] == "bc")
    result = evaluate_checkpoint(phase_1_checkpoint, episodes=1, plan=False, log=lambda _: None)
    assert 0 <= result["success"] <= 1
    assert result["success"] == float(bc_row["success"])
    assert result["return"] == pytest.approx(float(bc_row["return"]), rel=1e-5)


def test_evaluation_with_action_noise_adds_it_to_every_action(run, capsys, monkeypatch):
    import modem.runner

    changes = []
    real = modem.runner.policy_noise

    def spy(actions, std):
        noisy = real(actions, std)
        changes.append(np.abs(noisy - actions))
        return noisy

    monkeypatch.setattr(modem.runner, "policy_noise", spy)
    assert not evaluate_checkpoint(run, episodes=1, plan=False, log=lambda _: None)["noise"]
    assert not changes  # noise=0: the actions as the policy gives them
    noisy = evaluate_checkpoint(run, episodes=1, plan=False, noise=0.3, log=lambda _: None)
    assert noisy["noise"] == 0.3 and len(changes) > 1  # one call per step of the episode
    moved = np.concatenate(changes)
    assert moved.max() <= 0.3 + 1e-6 and moved.mean() > 0.05  # clipped at 0.3, not zero
    assert main(["eval", f"checkpoint={run}", "episodes=1", "plan=false", "noise=0.05"]) == 0
    assert "action noise 0.05" in capsys.readouterr().out
    assert main(["eval", f"checkpoint={run}", "noise=2"]) == 2
    assert "noise=2.0 is not allowed" in capsys.readouterr().err


def test_evaluation_on_the_layouts_of_training_episodes(run, capsys, monkeypatch):
    from modem.envs import ModemEnv
    from modem.runner import eval_episode_seed, train_episode_seed

    seeds: list[int] = []
    real = ModemEnv.reset

    def spy(self, *args, **kwargs):
        seeds.append(kwargs.get("seed"))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(ModemEnv, "reset", spy)
    seed = TINY_RUN.get("seed", TrainConfig.seed)
    evaluate_checkpoint(run, episodes=2, plan=False, log=lambda _: None)
    assert seeds == [eval_episode_seed(seed, j) for j in range(2)]  # as the run evaluated
    seeds.clear()
    result = evaluate_checkpoint(
        run, episodes=2, plan=False, layouts="training", first=3, log=lambda _: None
    )
    assert seeds == [train_episode_seed(seed, i) for i in (3, 4)]  # training episodes 3 and 4
    assert result["layouts"] == "training"
    assert main(["eval", f"checkpoint={run}", "episodes=1", "plan=false", "layouts=training"]) == 0
    assert "layouts of training episodes 0-0" in capsys.readouterr().out
    assert main(["eval", f"checkpoint={run}", "layouts=train"]) == 2
    assert "layouts='train' is not allowed" in capsys.readouterr().err
    assert main(["eval", f"checkpoint={run}", "first=3"]) == 2  # first without layouts=training
    assert main(["eval", f"checkpoint={run}", "layouts=training", "first=-1"]) == 2
    assert "first=-1 is not allowed" in capsys.readouterr().err
    assert main(["eval", f"checkpoint={run}", "controller=bc"]) == 2  # no handover in this run
    assert "controller=bc chooses a controller of the handover" in capsys.readouterr().err


def test_cli_eval_policy_only_and_diagnose(run, capsys):
    assert main(["eval", f"checkpoint={run}", "episodes=1", "plan=false"]) == 0
    assert "policy only" in capsys.readouterr().out
    assert main(["diagnose", f"checkpoint={run / 'checkpoint.pt'}", "states=10", "episodes=0"]) == 0
    out = capsys.readouterr().out
    assert "planner statistics" in out and "diagnose-300.json" in out


def test_diagnose_refuses_what_it_cannot_read(tmp_path, capsys):
    with pytest.raises(ModemUserError, match="no run directory or checkpoint"):
        diagnose(tmp_path / "missing")
    with pytest.raises(ModemUserError, match="not a run directory"):
        diagnose(tmp_path)
    save_config(TrainConfig(**{**TINY_RUN, "algo": "bc"}), tmp_path / "bc")
    with pytest.raises(ModemUserError, match="algo=bc"):
        diagnose(tmp_path / "bc")
    save_config(TrainConfig(**{**TINY_RUN, "algo": "tdmpc", "demos": 0}), tmp_path / "td")
    with pytest.raises(ModemUserError, match="demos=0"):
        diagnose(tmp_path / "td")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    save_config(TrainConfig(**TINY_RUN), tmp_path)
    with pytest.raises(ModemUserError, match="cannot be read"):
        diagnose(tmp_path / "junk.pt")
    assert main(["diagnose"]) == 2
    assert main(["diagnose", f"checkpoint={tmp_path / 'missing'}"]) == 2
    assert main(["diagnose", "checkpoint=x", "states=many"]) == 2
    err = capsys.readouterr().err
    assert "usage: modem diagnose" in err and "bad value for states" in err


def _episode(frames: np.ndarray, steps: int) -> DemoEpisode:
    return DemoEpisode(
        frames=frames,
        proprio=np.arange(steps + 1, dtype=np.float32)[:, None],
        states=10 + np.arange(steps + 1, dtype=np.float32)[:, None],
        actions=np.zeros((steps, 2), dtype=np.float32),
        rewards=np.zeros(steps, dtype=np.float32),
        success=np.zeros(steps, dtype=bool),
    )


def test_demo_observations_stack_frames_as_the_buffer_does():
    steps = 3
    frames = np.broadcast_to(
        np.arange(steps + 1, dtype=np.uint8)[:, None, None, None], (4, 3, 2, 2)
    )
    demos = DemoSet("t", "s", "scripted", 2, "cam", 2, [_episode(frames.copy(), steps)])
    rgb, state, actions = demo_observations(demos, "rgb+state", frame_stack=2)
    assert rgb.shape == (3, 6, 2, 2) and actions.shape == (3, 2)
    assert [list(o[::3, 0, 0]) for o in rgb] == [[0, 0], [0, 1], [1, 2]]  # oldest first
    assert list(state[:, 0]) == [0, 1, 2]  # proprio for rgb+state, o_T left out
    rgb, state, _ = demo_observations(demos, "state", frame_stack=2)
    assert rgb is None and list(state[:, 0]) == [10, 11, 12]  # the full state
