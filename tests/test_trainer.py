"""The trainer end to end at tiny sizes: every algo, run directory contents, config errors,
non-finite losses, evaluation of a checkpoint, and resume after SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import replace

import pytest
import torch

from modem.cli import main
from modem.config.train import TrainConfig, apply_preset, check, phases
from modem.entry import evaluate_checkpoint, train
from modem.errors import ModemUserError
from modem.trainer import Trainer
from tiny import rows, train_until_evaluated

TINY = dict(
    task="mw-reach", obs="state", steps=300, seed_steps=100, pretrain_updates=10, demos=2,
    bc_updates=20, batch_size=16, samples=16, elites=4, iterations=1, mlp_dim=32, enc_dim=16,
    latent_dim=8, eval_every=100, eval_episodes=1, checkpoint_every=100, tensorboard=False,
    horizon_warmup=100, demo_fraction_steps=200,
)  # fmt: skip


pytestmark = pytest.mark.usefixtures("demo_cache")  # conftest: demo cache per session


@pytest.mark.parametrize("algo", ["modem", "tdmpc", "tdmpc-demos", "bc"])
def test_each_algo_runs_and_writes_its_run_directory(algo, tmp_path):
    demos = 0 if algo == "tdmpc" else 2
    run = train(TrainConfig(**{**TINY, "demos": demos}, algo=algo, run_dir=str(tmp_path / "r")))
    for name in ("config.yaml", "eval.csv", "train.csv", "checkpoint.pt", "eval.png"):
        assert (run / name).is_file(), name
    evals = rows(run / "eval.csv")
    assert {"step", "env_step", "phase", "success", "return"} <= set(evals[0])
    if algo == "bc":
        assert [e["phase"] for e in evals] == ["bc"]
    else:
        steps = [int(e["step"]) for e in evals]
        assert steps == sorted(steps) and steps[-1] == 300  # the last eval is at the end
        assert len(set(steps)) == len(steps)  # no second evaluation at the same step
        assert int(evals[-1]["env_step"]) == 2 * int(evals[-1]["step"])
        # phase 1 ends with an evaluation of the BC policy alone, the level to beat
        bc_rows = [e for e in evals if e["phase"] == "bc"]
        if algo == "modem":
            assert len(bc_rows) == 1 and bc_rows[0] is evals[0] and evals[0]["step"] == "0"
        else:
            assert bc_rows == []
        train_rows = rows(run / "train.csv")
        assert any(r["phase"] == "interact" and r["value_loss"] for r in train_rows)


def test_phase_switches_follow_the_algo():
    assert phases(TrainConfig(algo="modem")) == phases(TrainConfig())
    p = phases(TrainConfig(algo="modem"))
    assert p.bc_pretrain and p.bc_seeding and p.oversample and not p.demos_in_replay
    p = phases(TrainConfig(algo="tdmpc-demos"))
    assert not (p.bc_pretrain or p.bc_seeding or p.oversample) and p.demos_in_replay
    p = phases(TrainConfig(algo="tdmpc", demos=0))
    assert not (p.bc_pretrain or p.bc_seeding or p.oversample or p.demos_in_replay)
    p = phases(TrainConfig(algo="modem", oversample=False))
    assert p.bc_pretrain and p.demos_in_replay
    p = phases(TrainConfig(algo="modem", bc_pretrain=False))  # the paper's 8 combinations
    assert p.bc_pretrain and p.bc_seeding and not p.bc_init  # BC trained, only to seed with
    p = phases(TrainConfig(algo="modem", bc_pretrain=False, bc_seeding=False))
    assert not (p.bc_pretrain or p.bc_seeding or p.bc_init)


def test_bc_seeding_without_bc_init_starts_the_agent_afresh_after_seeding(tmp_path):
    from tqdm import tqdm

    cfg = TrainConfig(**{**TINY, "pretrain_updates": 0}, bc_pretrain=False, bc_seeding=True)
    trainer = Trainer(cfg, tmp_path / "r")
    fresh = {k: v.clone() for k, v in trainer.agent.model.state_dict().items()}
    trainer.phase_1_pretrain_policy()
    bc = {k: v.clone() for k, v in trainer.agent.model.policy.state_dict().items()}
    assert any(not torch.equal(v, fresh[f"policy.{k}"]) for k, v in bc.items())  # BC trained
    with tqdm(disable=True) as bar:
        trainer.phase_2_seed(bar)
    after = trainer.agent.model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in fresh.items())  # the initial weights again
    assert trainer.progress.step == cfg.seed_steps


def test_demo_fraction_schedules(tmp_path):
    cfg = TrainConfig(**TINY, run_dir=str(tmp_path / "r"))
    trainer = Trainer(cfg, tmp_path / "r")
    assert trainer.demo_fraction(0) == pytest.approx(0.5)  # Meta-World: 0.5 -> 0.25
    assert trainer.demo_fraction(100) == pytest.approx(0.375)
    assert trainer.demo_fraction(10_000) == pytest.approx(0.25)
    const = Trainer(TrainConfig(**TINY, oversample_schedule="constant"), tmp_path / "c")
    assert const.demo_fraction(0) == const.demo_fraction(10_000) == 0.25


def test_updates_per_step_multiplies_phase_3_updates_only(tmp_path, monkeypatch):
    at: list[int] = []  # the step each update's demo share is read at
    original = Trainer.demo_fraction
    monkeypatch.setattr(Trainer, "demo_fraction", lambda self, s: at.append(s) or original(self, s))
    run = train(TrainConfig(**TINY, updates_per_step=3, run_dir=str(tmp_path / "r")))
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    interact = TINY["steps"] - TINY["seed_steps"]
    assert state["agent_updates"] == TINY["pretrain_updates"] + 3 * interact
    phase_3 = [s for s in at if s >= TINY["seed_steps"]]
    # three updates per interaction step, each at its own step (plus one log read per episode)
    assert all(phase_3.count(s) >= 3 for s in range(TINY["seed_steps"], TINY["steps"]))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"algo": "sac"}, "algo='sac' is not allowed"),
        ({"updates_per_step": 0}, "updates_per_step=0 is not allowed"),
        ({"updates_per_step": 2, "algo": "bc"}, "updates_per_step=2 sets phase 3's"),
        ({"algo": "modem", "demos": 0}, "MoDem learns from demonstrations: give demos >= 1"),
        ({"elites": 64, "samples": 16}, "elites=64 must not exceed samples=16"),
        ({"steps": 0}, "steps=0 is not allowed"),
        ({"demo_fraction_start": 1.5}, "demo_fraction_start=1.5"),
        ({"preset": "huge"}, "preset='huge' is not allowed"),
        ({"video": True, "obs": "state"}, "video=true needs image observations"),
    ],
)
def test_bad_config_values_fail_before_any_work(changes, message):
    with pytest.raises(ModemUserError, match=message):
        cfg = apply_preset(TrainConfig(**{**TINY, **changes}), set(changes))
        check(cfg)
        phases(cfg)


def test_cli_config_errors_exit_2(capsys):
    assert main(["train", "algo=sac"]) == 2
    assert main(["train", "stepz=10"]) == 2
    assert main(["train", "steps=many"]) == 2
    err = capsys.readouterr().err
    assert "algo='sac'" in err and "unknown setting 'stepz'" in err and "bad value for steps" in err


def test_quick_preset_keeps_explicit_overrides():
    cfg = apply_preset(TrainConfig(preset="quick", steps=123), {"steps", "preset"})
    assert cfg.steps == 123 and cfg.obs == "state" and cfg.samples == 128
    assert cfg.task == "mw-door-unlock" and cfg.remedies == "validated-best"  # the README job
    assert cfg.handover_validation == 20 and cfg.handover_validation_keep == "best"
    assert cfg.updates_per_step == 2


def test_the_visual_quick_preset_is_the_quick_method_on_64_px_frames():
    from modem.config.train import resolve

    cfg = resolve(["preset=quick-rgb"])
    assert (cfg.obs, cfg.image_size, cfg.steps, cfg.samples) == ("rgb+state", 64, 20000, 128)
    assert cfg.remedies == "validated-best" and cfg.handover_validation_cost == "lean"
    assert cfg.task == "mw-coffee-push"
    assert (cfg.updates_per_step, cfg.batch_size, cfg.bc_batch_size, cfg.num_envs) == (
        1,
        32,
        128,
        2,
    )
    assert (cfg.eval_every, cfg.eval_episodes, cfg.mix_steps) == (2000, 10, 19000)
    paper = resolve(["preset=quick-rgb", "remedies=none"])  # the paper's MoDem at its sizes
    assert paper.handover_validation == 0 and not paper.ibrl and paper.updates_per_step == 1
    assert resolve(["preset=quick-rgb", "image_size=84"]).image_size == 84  # yours win
    with pytest.raises(ModemUserError, match="bc_batch_size=0 is not allowed"):
        check(TrainConfig(bc_batch_size=0))


def test_quick_preset_validates_on_every_suite_by_success_or_by_return():
    from modem.agent.build import build_agent  # noqa: F401  (the metric is chosen there)

    def quick(task, **settings):
        settings = {"task": task, **settings}
        check(cfg := apply_preset(TrainConfig(preset="quick", **settings), {"preset", *settings}))
        return cfg

    for task in ("adroit-door", "walker-run", "gym:MyEnv-v0"):
        cfg = quick(task)
        assert cfg.remedies == "validated-best" and cfg.handover_validation == 20
        assert cfg.updates_per_step == 2


def test_quick_preset_updates_twice_per_step_only_with_a_remedies_bundle():
    def quick(**settings):
        check(cfg := apply_preset(TrainConfig(preset="quick", **settings), {"preset", *settings}))
        return cfg.updates_per_step

    assert quick() == quick(remedies="validated-best") == quick(remedies="anchored") == 2
    assert quick(remedies="none") == 1  # the paper's algorithm at the preset's sizes
    for algo in ("tdmpc", "tdmpc-demos", "bc"):  # the baselines stay the baselines
        assert quick(algo=algo) == 1
    assert quick(updates_per_step=1) == 1 and quick(remedies="none", updates_per_step=3) == 3
    paper = apply_preset(TrainConfig(remedies="anchored"), {"remedies"})
    assert paper.updates_per_step == 1  # preset=paper adds nothing to a bundle


def test_existing_run_dir_is_not_overwritten(tmp_path):
    run = train(TrainConfig(**TINY, algo="bc", run_dir=str(tmp_path / "r")))
    with pytest.raises(ModemUserError, match="already holds a run"):
        train(TrainConfig(**TINY, algo="bc", run_dir=str(run)))


def test_non_finite_loss_stops_with_a_message_and_saves(tmp_path, monkeypatch):
    from modem.agent.agent import TDMPCAgent

    def broken(self, batch, **_):
        return torch.zeros(batch.weight.shape[0]).numpy(), {"value_loss": float("nan")}

    monkeypatch.setattr(TDMPCAgent, "update", broken)
    with pytest.raises(ModemUserError, match="non-finite value_loss") as info:
        train(TrainConfig(**TINY, run_dir=str(tmp_path / "r")))
    assert (tmp_path / "r" / "checkpoint-nonfinite.pt").is_file()
    assert "checkpoint-nonfinite.pt" in str(info.value)


def test_evaluate_a_checkpoint(tmp_path):
    run = train(TrainConfig(**{**TINY, "demos": 0}, algo="tdmpc", run_dir=str(tmp_path / "r")))
    result = evaluate_checkpoint(run, episodes=2)
    assert result["episodes"] == 2 and 0 <= result["success"] <= 1
    assert result["step"] == 300
    assert main(["eval", f"checkpoint={run / 'checkpoint.pt'}", "episodes=1"]) == 0


def test_resume_after_sigkill(tmp_path, demo_cache):
    run = tmp_path / "run"
    args = [f"{k}={v}" for k, v in {**TINY, "steps": 500, "checkpoint_every": 100}.items()]
    env = {**os.environ, "MODEM_CACHE": str(demo_cache)}
    proc = train_until_evaluated(run, args, env, step=300, timeout=240)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    out = subprocess.run(
        [sys.executable, "-m", "modem.cli", "train", f"resume={run}"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resuming" in out.stdout and "redone" in out.stdout
    evals = rows(run / "eval.csv")
    steps = [int(r["step"]) for r in evals]
    assert steps == sorted(steps) and steps[-1] == 500
    assert len(steps) == len(set(zip(steps, [r["phase"] for r in evals], strict=True)))


def test_image_run_with_disk_backed_frames_and_resume_of_a_finished_run(
    tmp_path, point_reach_demos
):
    from modem.entry import resume_run

    # on PointReach (conftest), not mw-reach: MuJoCo's CPU rendering took most of this test
    demos = point_reach_demos(tmp_path / "demos.hdf5", n=2, image_size=32)
    point_reach = {"task": "gym:ModemTestPointReach-v0", "obs": "rgb+state", "steps": 200}
    cfg = TrainConfig(**{**TINY, **point_reach, "eval_episodes": 1}, demo_dir=str(demos),
                      demo_source="scripted", image_size=32, num_channels=4, video=True,
                      run_dir=str(tmp_path / "r"))  # fmt: skip
    run = train(cfg)
    frames = run / "replay_frames.npy"
    assert frames.is_file() and frames.stat().st_size > 100 * 3 * 32 * 32
    videos = sorted(p.name for p in (run / "videos").iterdir())  # one per evaluation
    assert videos == ["eval-0000000-bc.mp4", "eval-0000100-seed.mp4", "eval-0000200-interact.mp4"]
    before = rows(run / "eval.csv")
    resume_run(run)  # reopens the frame file; the run is complete, so nothing changes
    assert rows(run / "eval.csv") == before


def test_tensorboard_events_are_written(tmp_path):
    run = train(
        TrainConfig(**{**TINY, "tensorboard": True}, algo="bc", run_dir=str(tmp_path / "r"))
    )
    assert list((run / "tb").glob("events.out.tfevents.*"))


def test_confidence_intervals():
    from modem.runner import summarize

    s = summarize("success", [1, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    assert s["success"] == 0.1 and 0 <= s["success_ci_low"] < 0.1 < s["success_ci_high"] < 0.5
    for n in (5, 10, 20, 50):  # exact bounds at 0 and 1 (no "-0.00" in a printed interval)
        assert summarize("success", [0.0] * n)["success_ci_low"] == 0.0
        assert summarize("success", [1.0] * n)["success_ci_high"] == 1.0
        assert f"{summarize('success', [0.0] * n)['success_ci_low']:.2f}" == "0.00"
    r = summarize("return", [1.0, 3.0])
    assert r["return"] == 2.0 and r["return_ci_low"] < 2.0 < r["return_ci_high"]


def test_side_by_side_evaluation_equals_one_episode_at_a_time(tmp_path):
    """The BC policy is deterministic: batched evaluation over parallel envs must give exactly
    the episodes of sequential evaluation (same seeds, same order)."""
    from modem.runner import eval_episodes, make_eval_envs

    cfg = TrainConfig(**{**TINY, "eval_episodes": 5}, algo="bc", run_dir=str(tmp_path / "r"))
    trainer = Trainer(cfg, tmp_path / "r")
    trainer.phase_1_pretrain_policy()
    results = {}
    for parallel in (1, 3):
        envs = make_eval_envs(replace(cfg, eval_parallel=parallel))
        assert len(envs) == parallel
        results[parallel] = eval_episodes(trainer.agent, envs, cfg, 0, 5, plan=False)[:2]
    assert results[1] == results[3] and len(results[1][0]) == 5
    planned = eval_episodes(trainer.agent, make_eval_envs(cfg), cfg, 0, 5, plan=True)
    assert len(planned[0]) == 5 and all(s in (0.0, 1.0) for s in planned[0])


def test_phase_1_draws_its_bc_batches_of_bc_batch_size(tmp_path, monkeypatch):
    import modem.trainer
    from modem.trainer import Trainer

    sizes: list[int] = []
    real = modem.trainer.sample_mixed

    def recording(replay, demos, batch_size, *args, **kwargs):
        sizes.append(batch_size)
        return real(replay, demos, batch_size, *args, **kwargs)

    trainer = Trainer(TrainConfig(**{**TINY, "bc_updates": 3}, bc_batch_size=7), tmp_path / "r",
                      log=lambda _: None)  # fmt: skip
    monkeypatch.setattr(modem.trainer, "sample_mixed", recording)
    trainer.phase_1_pretrain_policy()
    assert sizes == [7, 7, 7] and trainer.cfg.batch_size != 7
