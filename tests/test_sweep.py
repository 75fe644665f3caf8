"""`modem sweep`: expansion of Hydra sweep syntax, checks of every combination before any work,
a real two-run sweep with the joblib launcher (threads split), its layout, and continuing it;
the same through submitit (launcher=submitit-local, SLURM's code path without the queue), with
its job logs in the sweep; failed runs named in one line each with their log; the SLURM keys
the docs tell users to set."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from modem.cli import main
from modem.errors import ModemUserError
from modem.sweep import (
    _default_threads,
    _submitit_failure,
    check_same_method,
    check_same_run,
    expand,
    run_sweep,
)

TINY = [
    "task=mw-reach", "obs=state", "steps=200", "seed_steps=100", "pretrain_updates=5", "demos=2",
    "bc_updates=5", "batch_size=16", "samples=16", "elites=4", "iterations=1", "mlp_dim=32",
    "enc_dim=16", "latent_dim=8", "eval_every=100", "eval_episodes=1", "checkpoint_every=100",
    "tensorboard=false", "horizon_warmup=100", "demo_fraction_steps=200",
]  # fmt: skip


pytestmark = pytest.mark.usefixtures("demo_cache")  # conftest: demo cache per session
CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def test_expand_gives_every_combination():
    combos = expand(["task=mw-reach", "seed=1,2,3", "algo=modem,tdmpc"])
    assert len(combos) == 6
    assert ["task=mw-reach", "seed=3", "algo=tdmpc"] in combos
    assert len(expand(["seed=range(1,4)"])) == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["seed=1,2", "algo=modem,sac"], "in the sweep run seed=1 algo=sac: algo='sac'"),
        (["seed=1,2", "nope=3"], "unknown setting 'nope'"),
        (["seed=1,2", "run_dir=x"], "do not set run_dir"),
        (["seed=1,2", "jobs=0"], "jobs=0 is not allowed"),
        (["seed=1,2", "launcher=cloud"], "launcher='cloud' is not allowed"),
    ],
)
def test_bad_sweeps_fail_before_any_work(args, message, tmp_path):
    with pytest.raises(ModemUserError, match=message):
        run_sweep([*args, f"root={tmp_path}"])
    assert not any(tmp_path.iterdir())


def sweep_cli(args: list[str], cwd) -> subprocess.CompletedProcess:
    """``modem sweep`` in its own process, as a user runs it (Hydra reconfigures logging in
    the process it runs in, which would close handlers other tests left behind)."""
    return subprocess.run([sys.executable, "-m", "modem.cli", "sweep", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def test_a_local_sweep_runs_in_parallel_and_continues(tmp_path):
    (tmp_path / "demos").mkdir()  # a folder named like a setting must not confuse Hydra
    args = [*TINY, "algo=modem,tdmpc", "jobs=2", "name=s", f"root={tmp_path / 'sweeps'}"]
    first = sweep_cli(args, tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    root = tmp_path / "sweeps" / "s"
    runs = sorted(p.name for p in root.iterdir() if (p / "config.yaml").is_file())
    assert runs == ["algo=modem,task=mw-reach", "algo=tdmpc,task=mw-reach"]  # swept, and task
    for name in runs:
        cfg = OmegaConf.load(root / name / "config.yaml")
        assert cfg.threads == max(1, CORES // 2)  # cores split over 2 jobs
        assert cfg.run_dir == str(root / name)
        assert (root / name / "eval.csv").is_file() and (root / name / "checkpoint.pt").is_file()
        assert (root / name / "complete.json").is_file()
        machines = json.loads((root / name / "machine.json").read_text())["machines"]
        assert [m["threads"] for m in machines] == [max(1, CORES // 2)]  # where it ran, once
    # modem's results archived (no checkpoint) and copied back as on a machine without the
    # sweep; tdmpc as a run finished by a version without complete.json
    archive = tmp_path / "archive"
    assert main(["report", str(root), f"out={tmp_path / 'report'}", f"archive={archive}"]) == 0
    assert not list(archive.rglob("checkpoint.pt"))
    assert (archive / "s" / "algo=modem,task=mw-reach" / "machine.json").is_file()
    modem, tdmpc = root / "algo=modem,task=mw-reach", root / "algo=tdmpc,task=mw-reach"
    shutil.rmtree(modem)
    shutil.copytree(archive / "s" / modem.name, modem)
    (tdmpc / "complete.json").unlink()
    again = sweep_cli(args, tmp_path)  # the same sweep again: everything is already done
    assert again.returncode == 0, again.stderr[-3000:]
    log = again.stdout + again.stderr
    assert log.count("no checkpoint); skipped") == 1  # modem: not trained again
    assert not (modem / "checkpoint.pt").exists()
    assert log.count("already complete") == 1  # tdmpc, which records its complete.json
    assert (tdmpc / "complete.json").is_file()
    # the same name with another fixed setting maps to the same folders: refused, not continued
    other = tiny("steps=300", "algo=modem,tdmpc", "jobs=2", "name=s", f"root={root.parent}")
    refused = sweep_cli(other, tmp_path)
    assert refused.returncode != 0
    assert "2 of 2 sweep runs failed" in refused.stderr, refused.stderr[-3000:]
    pattern = r"^  algo=\w+,task=mw-reach: ModemUserError: .* holds a run with steps=200, but"
    lines = re.findall(pattern + r" this sweep sets steps=300", refused.stderr, re.MULTILINE)
    assert len(lines) == 2, refused.stderr[-3000:]


def test_a_run_folder_of_other_settings_is_refused(tmp_path):
    saved = {"task": "mw-reach", "seed": 1, "bc_noise": None, "data_dir": "/elsewhere"}
    OmegaConf.save(OmegaConf.create(saved), tmp_path / "config.yaml")
    same = {"task": "mw-reach", "seed": 1, "bc_noise": None, "data_dir": "/here", "threads": 2}
    check_same_run(tmp_path, same, {"task", "seed", "data_dir", "threads"})  # paths may differ
    check_same_run(tmp_path / "none", same, {"task"})  # no run there yet
    with pytest.raises(ModemUserError, match=r"task=mw-reach, but this sweep sets task=mw-push"):
        check_same_run(tmp_path, {**same, "task": "mw-push"}, {"task", "seed"})
    with pytest.raises(ModemUserError, match=r"bc_noise=null, .* \(bc_noise=null,0.05\)"):
        check_same_run(tmp_path, {**same, "bc_noise": 0.05}, {"bc_noise"})
    # remedies=evidence given by name, on a run made with its settings one by one: the same run
    from modem.config.train import KNOWN_REMEDIES as REMEDIES

    by_hand = {**REMEDIES["evidence"], "remedies": "anchored", "algo": "modem", "steps": 6000,
               "seed_steps": 1000, "mix_steps": 5000}  # fmt: skip
    (tmp_path / "hand").mkdir()
    OmegaConf.save(OmegaConf.create(by_hand), tmp_path / "hand" / "config.yaml")
    check_same_run(tmp_path / "hand", {"remedies": "evidence"}, {"remedies"})
    with pytest.raises(ModemUserError, match="holds a run with remedies=anchored"):
        check_same_run(tmp_path / "hand", {"remedies": "none"}, {"remedies"})


def test_a_new_seed_of_another_method_than_its_siblings_is_refused(tmp_path):
    from modem.config.train import TrainConfig, apply_preset, to_dict

    def quick(**settings):
        return apply_preset(TrainConfig(preset="quick", **settings), {"preset", *settings})

    sweep = tmp_path / "s"
    old = to_dict(quick(task="mw-reach", seed=1, updates_per_step=1))  # before the preset moved
    del old["updates_per_step"]  # and older than the setting: it counts as its default, 1
    for folder in ("seed=1,task=mw-reach", "algo=tdmpc,seed=1,task=mw-reach"):
        (sweep / folder).mkdir(parents=True)
        OmegaConf.save(OmegaConf.create(old), sweep / folder / "config.yaml")
    new = sweep / "seed=2,task=mw-reach"
    with pytest.raises(ModemUserError, match=r"seed=1,task=mw-reach of this sweep ran with "
                       r"updates_per_step=1, .* would run with updates_per_step=2"):  # fmt: skip
        check_same_method(new, quick(task="mw-reach", seed=2))
    check_same_method(new, quick(task="mw-reach", seed=2, updates_per_step=1, threads=1))
    # another grid point (the tdmpc folder is not a sibling of a modem run), another task
    check_same_method(sweep / "algo=modem,seed=2,task=mw-reach", quick(task="mw-reach"))
    check_same_method(sweep / "seed=2,task=mw-push", quick(task="mw-push"))
    check_same_method(sweep / "run", quick(task="mw-reach"))  # a sweep of no grid
    # a sibling's config.yaml cut off mid-write (empty) reads as no run, not as the defaults
    (sweep / "seed=3,task=mw-push").mkdir()
    (sweep / "seed=3,task=mw-push" / "config.yaml").write_text("")
    check_same_method(sweep / "seed=2,task=mw-push", quick(task="mw-push", algo="tdmpc"))


def test_the_config_is_written_atomically(tmp_path, monkeypatch):
    """A sweep's seeds start at once and read each other's config.yaml: it never exists half
    written (CI saw seed 2 read seed 1's as the defaults)."""
    from omegaconf import OmegaConf as Conf

    from modem.config.train import TrainConfig
    from modem.runlog import read_config, save_config

    real_save = Conf.save

    def save(config, path):
        assert not (tmp_path / "config.yaml").exists()  # written under another name first
        real_save(config, path)

    monkeypatch.setattr(Conf, "save", save)
    save_config(TrainConfig(task="mw-push", algo="tdmpc"), tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.yaml"]
    assert read_config(tmp_path).algo == "tdmpc"


def tiny(*changes: str) -> list[str]:
    """TINY with some settings changed (given twice, a setting would count as swept)."""
    keys = {c.partition("=")[0] for c in changes}
    return [*(a for a in TINY if a.partition("=")[0] not in keys), *changes]


def job_folders(root) -> list[Path]:
    """submitit's job folders of a sweep: ``<sweep>/.submitit/<job id>/``."""
    return sorted(p for p in (root / ".submitit").iterdir() if p.is_dir())


@pytest.mark.slow  # 2 tiny runs at once, then 2 jobs that find them complete: 35-45 s here
def test_a_submitit_sweep_runs_and_continues(tmp_path):
    """The SLURM code path (Hydra's submitit launcher: a pickled job per run in a process of its
    own, its result pickled back) on this machine: runs, layout, logs in the sweep, continuing."""
    (tmp_path / "demos").mkdir()
    root = tmp_path / "sweeps" / "s"
    args = tiny("algo=modem,tdmpc", "jobs=2", "name=s", f"root={root.parent}")
    args.append("launcher=submitit-local")
    first = sweep_cli(args, tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "sweeps"]  # nothing in cwd
    runs = sorted(p.name for p in root.iterdir() if (p / "config.yaml").is_file())
    assert runs == ["algo=modem,task=mw-reach", "algo=tdmpc,task=mw-reach"]
    for name in runs:
        cfg = OmegaConf.load(root / name / "config.yaml")
        assert cfg.threads == max(1, CORES // 2)  # two jobs at a time on this machine
        assert cfg.run_dir == str(root / name)
        assert (root / name / "eval.csv").is_file() and (root / name / "checkpoint.pt").is_file()
    folders = job_folders(root)
    assert len(folders) == 2 and not any("%" in f.name for f in folders)
    for folder in folders:  # one job per run: its pickles and logs
        files = {p.name.partition("_")[2] for p in folder.iterdir()}
        assert files >= {"submitted.pkl", "0_result.pkl", "0_log.out", "0_log.err"}
    assert sum("done: " in next(f.glob("*_log.out")).read_text() for f in folders) == 2

    again = sweep_cli(args, tmp_path)  # the same command: both runs are already complete
    assert again.returncode == 0, again.stderr[-3000:]
    new = [f for f in job_folders(root) if f not in folders]
    assert len(new) == 2
    logs = [next(f.glob("*_log.out")).read_text() for f in new]
    assert sum(log.count("already complete") for log in logs) == 2


@pytest.mark.parametrize("launcher", ["local", "submitit-local"])
def test_failed_runs_are_named_in_one_line_each_with_their_log(launcher, tmp_path):
    """Runs that fail at their start (an unknown task, found when the env is built) do not stop
    the others; the sweep ends with one line per failed run naming the log of its traceback."""
    args = tiny("task=mw-nope", "algo=tdmpc", "demos=0", "seed=1,2", "jobs=2", "name=f")
    result = sweep_cli([*args, f"root={tmp_path}", f"launcher={launcher}"], tmp_path)
    assert result.returncode != 0
    assert "2 of 2 sweep runs failed" in result.stderr, result.stderr[-3000:]
    lines = sorted(re.findall(r"^  (seed=\d,task=mw-nope: .*)$", result.stderr, re.MULTILINE))
    assert len(lines) == 2, result.stderr[-3000:]
    for seed, line in zip((1, 2), lines, strict=True):
        assert line.startswith(f"seed={seed},task=mw-nope: ModemUserError: unknown task")
        log = Path(re.search(r"\((?:log|traceback in) (\S+)\)$", line).group(1))
        run = tmp_path / "f" / f"seed={seed},task=mw-nope"
        expected = run / "sweep-error.txt" if launcher == "local" else tmp_path / "f" / ".submitit"
        assert log == expected or log.parent.parent == expected
        assert "Traceback (most recent call last)" in log.read_text()
        assert (run / "sweep-error.txt").is_file()


@pytest.mark.slow  # submitit waits 15 s for the result the job never wrote
def test_a_job_that_dies_is_named_with_its_log(tmp_path):
    """A submitit job that ends without a result (here past its time limit of 0 minutes: the
    local controller kills it at once) ends the sweep with one line naming its log."""
    args = tiny("algo=tdmpc", "demos=0", "name=d", "launcher=submitit-local")
    result = sweep_cli([*args, f"root={tmp_path}", "hydra.launcher.timeout_min=0"], tmp_path)
    assert result.returncode != 0
    message = result.stderr.strip().splitlines()[-1]
    assert "a sweep job ended without a result" in message, result.stderr[-3000:]
    log = Path(re.search(r"; log (\S+_log\.err)\.", message).group(1))
    assert log.parent.parent == tmp_path / "d" / ".submitit"


def test_a_submitit_failure_outside_the_run_in_one_line():
    trace = 'Traceback (most recent call last):\n  File "x.py", line 1\nOSError: disk full'
    text = (
        f"Job (task=0) failed during processing with trace:\n{'-' * 22}\n{trace}\n{'-' * 22}\n"
        "You can check full logs with 'job.stderr(0)' and 'job.stdout(0)'or at paths:\n"
        "  - /s/.submitit/7/7_0_log.err\n  - /s/.submitit/7/7_0_log.out"
    )
    line = _submitit_failure(RuntimeError(text))
    assert "\n" not in line
    assert line.startswith("a sweep job failed: OSError: disk full; log /s/.submitit/7/7_0_log.err")


def test_threads_follow_cpus_per_task_else_split_the_cores(monkeypatch):
    assert _default_threads(6) == 6  # a SLURM job's allocation (hydra.launcher.cpus_per_task)
    monkeypatch.setenv("MODEM_SWEEP_JOBS", "2")
    assert _default_threads(None) == max(1, CORES // 2)


def test_a_launcher_key_it_lacks_fails_before_any_run(tmp_path):
    args = tiny("algo=modem,tdmpc", "name=k", "launcher=submitit-local")
    result = sweep_cli([*args, f"root={tmp_path}", "hydra.launcher.partition=gpu"], tmp_path)
    assert result.returncode != 0
    assert "Key 'partition' not in 'LocalQueueConf'" in result.stderr, result.stderr[-3000:]
    assert not (tmp_path / "k").exists()


@pytest.mark.skipif(shutil.which("sbatch") is not None, reason="SLURM is installed here")
def test_slurm_without_sbatch_says_what_to_use(tmp_path):
    with pytest.raises(ModemUserError, match="use launcher=submitit-local"):
        run_sweep(["seed=1,2", "launcher=slurm", f"root={tmp_path}"])
    assert not any(tmp_path.iterdir())


def test_the_documented_slurm_command_composes():
    """Every ``hydra.launcher.*`` key of the SLURM example in docs/training.md is one of the
    installed submitit launcher's, of the type it expects (the example is there to be copied)."""
    from hydra import compose, initialize_config_module

    from modem.config.schema import register_configs

    docs = (Path(__file__).parents[1] / "docs" / "training.md").read_text()
    section = docs[docs.index("### Sweeps on a SLURM cluster") :]
    block = re.search(r"```bash\n([^`]*)```", section).group(1)
    keys = re.findall(r"(hydra\.launcher\.\w+=\S+)", block)
    names = {k.partition("=")[0].rpartition(".")[2] for k in keys}
    documented = {"partition", "gpus_per_node", "cpus_per_task", "timeout_min", "mem_gb"}
    assert names >= documented | {"account", "qos", "max_num_timeout"}
    register_configs()
    with initialize_config_module("modem.config", version_base="1.3"):
        cfg = compose("train", ["hydra/launcher=submitit_slurm", *keys], return_hydra_config=True)
    for key in keys:
        name, _, value = key.partition("=")
        assert str(OmegaConf.select(cfg, name)) == value
