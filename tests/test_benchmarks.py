"""Smoke test of every benchmark script at tiny sizes: it runs, prints its table and writes its
JSON. (The benchmarks themselves are measurements and never run in the test suite.)"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
PROBES = BENCH / "probes"  # one-off probes and replays of archived runs
TINY_TRAIN = ["task=mw-reach", "steps=150", "seed_steps=100", "pretrain_updates=5", "demos=1",
              "bc_updates=5", "batch_size=16", "samples=16", "elites=4", "iterations=1",
              "mlp_dim=32", "enc_dim=16", "latent_dim=8", "eval_every=100", "eval_episodes=1",
              "checkpoint_every=100", "handover_validation=2"]  # fmt: skip
# (handover_validation=2: the quick preset's validation, on 2 episodes instead of its 20)

AGENT_ARGS = ["--sizes", "0", "--repeats", "1", "--batch", "16", "--precision", "fp32"]
# conftest's numpy-rendered env (20-step episodes), imported by the workers as a user's module
NUM_ENVS_ARGS = ["task=gym:conftest:ModemTestPointReach-v0", "obs=rgb+state", "image_size=24",
                 "num_channels=4", "algo=tdmpc", "demos=0", "steps=80", "seed_steps=40",
                 "pretrain_updates=5", "samples=16", "elites=4", "iterations=1", "mlp_dim=32",
                 "enc_dim=16", "latent_dim=8"]  # fmt: skip
RESET_ARGS = ["mw-reach", "--size", "16", "--resets", "1", "--steps", "2"]
SPEED_ARGS = ["--baseline", "HEAD", "--sizes", "0", "--rounds", "1", "--repeats", "1",
              "--batch", "16", "--threads", "1"]  # fmt: skip


def in_process(script: str, args: list[str], capsys) -> subprocess.CompletedProcess:
    """A probe's ``main(args)`` run in this process, as ``subprocess.run`` would give it (exit
    code, stdout, stderr), without an interpreter start and torch import per call."""
    import importlib

    sys.path.insert(0, str(PROBES))
    try:
        module = importlib.import_module(Path(script).stem)
        capsys.readouterr()
        try:
            code = module.main(args)
        except SystemExit as stop:  # argparse's errors
            code = stop.code if isinstance(stop.code, int) else 1
    finally:
        sys.path.remove(str(PROBES))
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out.out, out.err)


@pytest.mark.parametrize(
    ("script", "args", "table"),
    [
        ("env_fps.py", ["--tasks", "mw-reach", "--frames", "2", "--steps", "10"], "| task |"),
        ("demo_collection.py", ["--tasks", "mw-reach", "--sizes", "32", "--n", "1"], "mw-reach"),
        ("agent_speed.py", AGENT_ARGS, "| state |"),
        ("replay_memory.py", ["--steps", "1000", "--sizes", "32", "--repeats", "2"], "| 32 |"),
        ("train_loop.py", TINY_TRAIN, "| part | seconds | share |"),
        ("speed_vs_commit.py", SPEED_ARGS, "| state | update |"),
        ("probes/phase3_drift_probe.py", [*TINY_TRAIN, "updates=10"], "| encoder frozen, policy"),
        ("num_envs.py", NUM_ENVS_ARGS, "| seeding | 40 |"),
        ("reset_share.py", RESET_ARGS, "| mw-reach |"),
        ("profile_agent.py", ["--sizes", "0", "--repeats", "1", "--threads", "1"], "| state |"),
        ("render_fps.py", ["--task", "mw-reach", "--size", "16", "--frames", "2"], '"renderer"'),
    ],
)
def test_benchmark_runs_at_tiny_size(script, args, table, tmp_path):
    out = tmp_path / "result.json"
    extra = {
        "env_fps.py": ["--out", str(out)],
        "demo_collection.py": ["--out", str(tmp_path / "demos"), "--json", str(out)],
        "agent_speed.py": ["--out", str(out)],
        "replay_memory.py": ["--out", str(out), "--dir", str(tmp_path)],
        "train_loop.py": [],
        "speed_vs_commit.py": [],
        "probes/phase3_drift_probe.py": [],
        "num_envs.py": [],
        "reset_share.py": [],
        "profile_agent.py": [],
        "render_fps.py": ["--out", str(out)],
    }[script]
    env = {**os.environ, "MODEM_CACHE": str(tmp_path / "cache")}
    if script == "num_envs.py":
        env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, str(BENCH / script), *args, *extra], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert table in proc.stdout
    if script in (
        "speed_vs_commit.py",
        "probes/phase3_drift_probe.py",
        "reset_share.py",
        "profile_agent.py",
    ):  # they print a table only
        return
    if script in ("train_loop.py", "num_envs.py"):
        out = tmp_path / "runs" / "benchmarks" / script.replace(".py", ".json")
    assert json.loads(out.read_text())


GPU_CHECK_PARTS = ("machine", "speed_fp32", "speed_bf16", "render_gpu", "render_cpu", "run",
                   "compiled_fp32", "compiled_bf16")  # fmt: skip


def gpu_check_dry_run(out: Path, parts: tuple[str, ...], timeout: float):
    """``GPU_CHECK_DRY_RUN=1 bash benchmarks/gpu_check.sh out`` with these parts."""
    env = {**os.environ, "GPU_CHECK_DRY_RUN": "1", "GPU_CHECK_PARTS": " ".join(parts),
           "PYTHON": sys.executable, "MODEM_CACHE": str(out / "cache")}  # fmt: skip
    return subprocess.run(["bash", str(BENCH / "gpu_check.sh"), str(out)], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def parts_status(out: Path) -> dict[str, str]:
    lines = (out / "parts.tsv").read_text().splitlines()
    return {line.split("\t")[0]: line.split("\t")[1] for line in lines}


def test_gpu_check_runs_the_parts_asked_for_each_in_its_own_process(tmp_path):
    proc = gpu_check_dry_run(tmp_path, ("machine", "render_cpu"), timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert parts_status(tmp_path) == {"machine": "ok", "render_cpu": "ok"}
    assert json.loads((tmp_path / "render_cpu.json").read_text())["frames_per_s"] > 0
    assert "== speed_fp32" not in proc.stdout and (tmp_path / "gpu_check.txt").is_file()


@pytest.mark.slow
def test_gpu_check_dry_run_runs_every_part_on_the_cpu(tmp_path):
    proc = gpu_check_dry_run(tmp_path, GPU_CHECK_PARTS, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert parts_status(tmp_path) == dict.fromkeys(GPU_CHECK_PARTS, "ok")
    for part in ("speed_fp32", "speed_bf16", "compiled_fp32", "compiled_bf16"):
        assert json.loads((tmp_path / f"{part}.json").read_text())["rows"], part
    assert "| interact |" in proc.stdout  # phase 3 reached: its steps/s
    assert "[modem train] peak GPU memory" in proc.stdout


def test_controller_episodes_prints_a_table_per_run(tmp_path, capsys):
    run = tmp_path / "sweep" / "seed=1"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("task: mw-reach\n")
    (run / "eval.csv").write_text("step,phase,success\n0,bc,0.5\n")
    (run / "train.csv").write_text("step,phase,episode_success,bc_episode\n"
                                   "100,interact,1.0,1.0\n200,interact,0.0,0.0\n")  # fmt: skip
    script = "controller_episodes.py"
    proc = in_process(script, [str(tmp_path / "sweep"), "--window", "1000"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| 0-200 | 1.00 (1) | 0.00 (1) |" in proc.stdout
    empty = in_process(script, [str(tmp_path / "none")], capsys)
    assert empty.returncode == 2 and "no run directory" in empty.stderr


def test_value_trace_reads_q_back_from_the_policy_loss_and_marks_impossible_values(
    tmp_path, capsys
):
    run = tmp_path / "sweep" / "seed=1,task=adroit-door"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("task: adroit-door\nhorizon: 1\nbc_weight: 10.0\n")
    (run / "eval.csv").write_text("step,phase,success\n0,bc,0.5\n1000,interact,0.25\n")
    # horizon 1: the policy loss sums rho^0 + rho^1 = 1.5 times the mean Q
    (run / "train.csv").write_text(
        "step,phase,value_loss,policy_q_loss,value_mean,target_mean\n"
        "500,pretrain,9.0,99.0,,\n"  # phase 2 rows are left out
        "1000,interact,1.0,15.0,-20.0,-21.0\n"  # Q -10
        "1500,interact,3.0,-3.0,-2.0,-1.0\n"  # Q +2: above what -1/0 rewards allow
    )
    script = "value_trace.py"
    proc = in_process(script, [str(tmp_path / "sweep"), "--window", "1000"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "values allowed: [-100, 0]" in proc.stdout
    assert "| 0-1000 | 1.0 | -10.0 | -20.0 | -21.0 | 0.25 |" in proc.stdout
    assert "| 1000-2000 | 3.0 | 2.0 ! | -2.0 | -1.0 | 0.25 |" in proc.stdout


def validated_run(tmp_path: Path, eval_csv: str) -> Path:
    """A finished handover_validation=20 run of mw-reach in tmp_path/sweep with this eval.csv."""
    run = tmp_path / "sweep" / "seed=1,task=mw-reach"
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("task: mw-reach\nhandover_validation: 20\n")
    (run / "eval.csv").write_text(eval_csv)
    return run


def test_validation_bias_averages_the_deployed_validation_minus_the_evaluation(tmp_path, capsys):
    run = validated_run(
        tmp_path,
        "step,phase,success,validation_bc,validation_planner,deployed_planner,deployed_validation\n"
        "0,bc,0.35,,,,\n"
        "1000,interact,0.30,0.40,0.45,0.0,nan\n"  # BC deployed: not counted
        "2000,interact,0.60,0.40,0.90,1.0,0.90\n"  # kept: +0.30, the current one +0.30
        "3000,interact,0.70,0.40,0.50,1.0,0.90\n",  # still 2K's: +0.20; the current -0.20
    )
    script = "validation_bias.py"
    proc = in_process(script, [str(tmp_path / "sweep")], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| 1 | 2 | +0.250 | +0.050 |" in proc.stdout
    proc = in_process(script, [str(run), "--after", "2000"], capsys)
    assert "| 1 | 1 | +0.200 | -0.200 |" in proc.stdout
    empty = in_process(script, [str(tmp_path / "none")], capsys)
    assert empty.returncode == 2 and "no run directory" in empty.stderr


def test_validation_replay_keeps_bc_where_the_test_does_not_put_the_planner_ahead(tmp_path, capsys):
    run = validated_run(
        tmp_path,
        "step,phase,success,validation_bc,validation_planner,deployed_planner\n"
        "0,bc,0.35,,,\n"
        "1000,interact,0.20,0.40,0.45,1.0\n"  # one success more: p = 0.5, BC at 0.2
        "2000,interact,0.80,0.40,0.90,1.0\n"  # p = 0.001: the planner at any level
        "3000,interact,0.35,0.40,0.30,0.0\n",  # the run kept BC: its level at every one
    )
    script = "validation_replay.py"
    proc = in_process(script, [str(tmp_path / "sweep"), "--alpha", "1", "0.2"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1000 validation planner 0.45 / BC 0.40 p 0.500" in proc.stdout
    assert "replayed at alpha 1:0.20 0.2:0.35" in proc.stdout  # the test keeps BC's 0.35
    assert "replayed at alpha 1:0.80 0.2:0.80" in proc.stdout
    assert "1: 1 / 1 / 0 | +0.100, -0.15" in proc.stdout  # 1K fell 0.15 below BC
    assert "0.2: 0 / 0 / 0 | +0.150, +0.00" in proc.stdout
    # --keep best: 2K's planner (0.90 in validation) stays deployed at 3K, with 2K's value
    proc = in_process(script, [str(run), "--alpha", "0.2", "--keep", "best"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "own 0.35 (BC) | replayed at alpha 0.2:0.80" in proc.stdout  # 3K
    assert "0.2: 0 / 0 / 0 | +0.300, +0.00 | 0.800 / 0.350" in proc.stdout
    # --by-task: modem report's tables over the curves replayed at that level
    proc = in_process(script, [str(run), "--alpha", "1", "--by-task", "0.2"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    by_task = proc.stdout.split("replayed at alpha 0.2, 1 runs")[1]
    assert "| mw-reach | modem | 1000 | 1 | 0.35 |" in by_task  # the plain rule's 0.20 kept BC
    assert "| mw-reach | modem | 2000 | 1 | 0.8 |" in by_task
    # head start: BC 0.35, right after phase 2 0.35, lowest 0 below BC (at 1K), end 0.35
    head_start = "| mw-reach | modem | 1 | 0.35 | 0.35 | 0.35 | 0.35 | 0 | 1000 | 3000 | 0.35 |"
    assert head_start in by_task
    bad = in_process(script, [str(run), "--alpha", "0"], capsys)
    assert bad.returncode == 2 and "--alpha values in (0, 1]" in bad.stderr
    # --bc-episodes: the BC policy's validation on 100 layouts, here 0.10 (its 20 said 0.40):
    # 1K's planner (0.45) is now ahead at 0.2 (p 0.0007), 3K's (0.30, p 0.03) too, where the
    # run kept BC: unknown
    wide = {"episodes": 100, "layouts": "validation", "success": 0.10, "return": -95.0}
    (run / "validation-bc-100.json").write_text(json.dumps(wide))
    proc = in_process(script, [str(run), "--alpha", "0.2", "--bc-episodes", "100"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1000 validation planner 0.45 / BC 0.10 p 0.001" in proc.stdout
    assert "replayed at alpha 0.2:0.20" in proc.stdout and "alpha 0.2:?" in proc.stdout
    assert "0.2: 1 / 1 / 1 | +0.150, -0.15" in proc.stdout  # 1K, 2K known; 3K unknown
    args = [str(run), "--alpha", "0.2", "--bc-episodes", "100", "--by-task", "0.2"]
    proc = in_process(script, args, capsys)
    assert "alpha 0.2: no run is known at this level" in proc.stdout  # 3K is unknown there
    (run / "validation-bc-100.json").unlink()  # and no checkpoint to measure it on
    proc = in_process(script, [str(run), "--bc-episodes", "100"], capsys)
    assert proc.returncode == 2 and "no validation-bc-100.json and no checkpoint" in proc.stdout
    assert "no validation columns" not in proc.stdout  # one reason, the right one


def test_validation_power_is_the_rule_applied_to_binomial_counts(tmp_path):
    sys.path.insert(0, str(PROBES))
    try:
        from validation_power import deploy_probability
    finally:
        sys.path.remove(str(PROBES))
    # the plain rule with equal rates: P(more successes) = (1 - P(tie)) / 2; one episode a side
    # at 0.5: the planner succeeds and BC does not, 1/4
    assert deploy_probability(0.5, 0.5, 1, 1.0) == pytest.approx(0.25)
    tie = sum(math.comb(4, k) ** 2 for k in range(5)) / 2**8
    assert deploy_probability(0.5, 0.5, 4, 1.0) == pytest.approx((1 - tie) / 2)
    # 4 episodes a side: Fisher's one-sided p <= 0.2 only for 4 against 0 (p = 1/70), 4
    # against 1 and 3 against 0 (5/70 each); 3 against 1 is 17/70, 2 against 0 is 15/70
    assert deploy_probability(0.5, 0.5, 4, 0.2) == pytest.approx((1 + 4 + 4) / 256)
    assert deploy_probability(0.3, 0.0, 4, 1.0) == 0.0  # a planner that never succeeds
    # one planner episode, two BC episodes: the planner's success against BC's 0 or 1 of 2
    assert deploy_probability(0.5, 0.5, 1, 1.0, bc_episodes=2) == pytest.approx(0.5 * 0.75)
    proc = subprocess.run([sys.executable, str(PROBES / "validation_power.py"), "--episodes", "4",
                           "--alpha", "1", "0.2", "--pairs", "0.5:0.5"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"| 4 / 4 | 0.50 | 0.50 | {(1 - tie) / 2:.2f} / +0.000 | 0.04 / +0.000 |" in proc.stdout


@pytest.mark.parametrize("reference", [None, "."], ids=["missing", "not-a-checkout"])
def test_reference_speed_without_reference_exits_2(reference, tmp_path):
    args = [] if reference is None else ["--reference", str(tmp_path / reference)]
    proc = subprocess.run([sys.executable, str(BENCH / "reference_speed.py"), *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "--reference PATH" in proc.stderr and "git clone" in proc.stderr


def test_reference_speed_runs_at_tiny_size(tmp_path):
    """Needs a checkout of facebookresearch/modem at $MODEM_REFERENCE (skipped otherwise)."""
    reference = os.environ.get("MODEM_REFERENCE")
    if not reference or not any((Path(reference) / d / "algorithm" / "tdmpc.py").is_file()
                                for d in (".", "src")):  # fmt: skip
        pytest.skip("set MODEM_REFERENCE to a checkout of facebookresearch/modem")
    out = tmp_path / "result.json"
    args = ["--reference", reference, "--sizes", "32", "--batch", "8", "--repeats", "1",
            "--threads", "1", "--out", str(out)]  # fmt: skip
    proc = subprocess.run([sys.executable, str(BENCH / "reference_speed.py"), *args],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| 32 * | update |" in proc.stdout
    result = json.loads(out.read_text())
    params = result["sizes"][0]["params"]
    assert params["reference"] == params["ours"]  # the same networks on both sides


def test_the_anchored_estimate_mixes_the_planners_validation_by_the_clock(tmp_path):
    """validation_replay --anchored-estimate: remedies=anchored's expected evaluation from a
    keep=best run trained alike, p(step) x the planner's validation + (1 - p) x the BC level."""
    sys.path.insert(0, str(PROBES))
    try:
        from validation_replay import Validated, anchored_estimate
    finally:
        sys.path.remove(str(PROBES))
    evals = [dict(step=s, count=c, own=0.0, deployed=None) for s, c in
             [(1000, 10), (3000, 16), (5000, 20)]]  # fmt: skip
    run = Validated(tmp_path, "mw-reach", 1, 5000, 100, 20, 0.4, 8, evals, [], [],
                    {"seed_steps": 1000, "mix_steps": 4000, "steps": 5000})  # fmt: skip
    estimate = anchored_estimate(run)
    assert list(estimate.steps) == [1000, 3000, 5000] and estimate.bc_value == 0.4
    # p = 0 at 1000 (the BC level), 0.5 at 3000, 1 at 5000 (the planner's validation)
    assert estimate.values == pytest.approx([0.4, 0.5 * 0.8 + 0.5 * 0.4, 1.0])


def test_guard_replay_holds_bc_until_the_planners_training_record_is_ahead(tmp_path, capsys):
    """guard_replay.py replays remedies=anchored-guard's rule over an anchored run: the BC level
    where the guard holds, the run's own evaluation where it does not; over a keep=best run,
    anchored's evaluation is estimated from the planner's validation."""
    anchored = tmp_path / "sweep" / "seed=1,task=mw-reach"
    anchored.mkdir(parents=True)
    config = "task: mw-reach\nseed_steps: 1000\nmix_steps: 3000\nmix_unit: episode\n"
    (anchored / "config.yaml").write_text(config)
    (anchored / "eval.csv").write_text(
        "step,phase,success\n0,bc,0.40\n1000,seed,0.40\n"
        "2000,interact,0.20\n"  # the planner's record 0/1 against BC's 1/2: held, 0.40
        "3000,interact,0.70\n"  # 2/3 against 1/2: released, the run's own 0.70
    )
    episodes = [(1500, 1, 1), (1600, 0, 1), (1900, 0, 0), (2500, 1, 0), (2900, 1, 0)]
    (anchored / "train.csv").write_text(
        "step,phase,episode_success,bc_episode\n500,seed,1.0,\n"
        + "".join(f"{s},interact,{float(ok)},{float(bc)}\n" for s, ok, bc in episodes)
    )
    script = "guard_replay.py"
    proc = in_process(script, [str(tmp_path / "sweep"), "--min-seeds", "1"], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "anchored exact" in proc.stdout
    assert "| mw-reach | 1 | 0.40 | 0.40 / 0.40 | 0.40 / 0.40 | 0.20 / 0.40 | 0.70 / 0.70 |" in (
        proc.stdout
    )
    assert "anchored: lowest 1+-seed mean - BC -0.200 (mw-reach)" in proc.stdout
    assert "guarded: lowest 1+-seed mean - BC +0.000 (mw-reach)" in proc.stdout
    # the same run as a keep=best run: at 3000, p = 2/3, anchored = 2/3 x 0.85 + 1/3 x 0.40
    (anchored / "config.yaml").write_text(config + "handover_validation: 20\n")
    (anchored / "eval.csv").write_text(
        "step,phase,success,validation_planner\n0,bc,0.40,\n1000,seed,0.40,\n"
        "2000,interact,0.40,\n3000,interact,0.40,0.85\n"
    )
    proc = in_process(script, [str(anchored)], capsys)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "anchored estimated" in proc.stdout and "| 0.70 / 0.70 |" in proc.stdout
    assert "0.40 / 0.40 | 0.70" in proc.stdout  # 2000 is not validated: left out


def test_paired_anchored_evaluates_as_an_anchored_run_does(tmp_path, point_state_demos,
                                                           monkeypatch):  # fmt: skip
    """paired_anchored.py: a validated run's second evaluation, acting as remedies=anchored's,
    gives a real anchored run's evaluations to the digit (the two train alike, draw for draw;
    PointReach's dense returns differ from episode to episode), and the validated run itself
    trains and evaluates as without it; ``export`` makes them a run folder modem report reads."""
    import csv

    from modem.config.train import TrainConfig, apply_preset
    from modem.entry import train
    from modem.report import read_run
    from modem.trainer import Trainer
    from tiny import TINY_RUN

    monkeypatch.syspath_prepend(str(PROBES))
    import paired_anchored

    point = dict(task="gym:ModemTestPointReach-v0", demo_dir=point_state_demos,
                 demo_source="scripted", steps=160, seed_steps=40, eval_every=40,
                 eval_episodes=2, checkpoint_every=40, horizon_warmup=40,
                 demo_fraction_steps=120)  # fmt: skip

    def run(name: str, paired: bool = False, **settings) -> Path:
        cfg = TrainConfig(**{**TINY_RUN, **point, **settings}, run_dir=str(tmp_path / name))
        with monkeypatch.context() as patch:
            if paired:
                patch.setattr(Trainer, "evaluate", paired_anchored.evaluate_both)
            return train(apply_preset(cfg, set(settings)), frozenset(settings),
                         log=lambda _: None)  # fmt: skip

    def rows(path: Path, *skip: str) -> list[dict[str, str]]:
        with path.open() as f:
            return [{k: v for k, v in r.items() if k not in skip} for r in csv.DictReader(f)]

    def evals(path: Path) -> list[tuple[float, ...]]:
        return [(float(r["step"]), float(r["success"]), float(r["return"]))
                for r in rows(path) if r["phase"] != "bc"]  # fmt: skip

    validated = {"remedies": "validated-best", "handover_validation": 2,
                 "handover_validation_cost": "full"}  # fmt: skip
    anchored, plain = run("anchored", remedies="anchored"), run("plain", **validated)
    paired = run("sweep/paired", paired=True, **validated)
    shadow = evals(paired / paired_anchored.ANCHORED_LOG)
    assert len(shadow) == 4 and len({r[2] for r in shadow}) > 1
    assert shadow == evals(anchored / "eval.csv")
    timing = ("steps_per_s", "wall_s")
    assert rows(paired / "train.csv", *timing) == rows(plain / "train.csv", *timing)
    assert rows(paired / "eval.csv", *timing) == rows(plain / "eval.csv", *timing)
    assert paired_anchored.export(tmp_path / "sweep", tmp_path / "out") == 0
    read = read_run(tmp_path / "out" / "paired", x="interaction")
    assert read is not None and read.config["remedies"] == "anchored"
    assert list(read.steps) == [r[0] for r in shadow]  # its budget: training alone
    column = 2 if read.metric == "return" else 1  # a gym: task is judged by its return
    assert list(read.values) == [r[column] for r in shadow]
    bc = next(r for r in rows(paired / "eval.csv") if r["phase"] == "bc")
    assert read.bc_value == float(bc[read.metric])
    assert "(benchmarks/probes/paired_anchored.py)" in (tmp_path / "out" / "paired" /
                                                         "paired.txt").read_text()  # fmt: skip
