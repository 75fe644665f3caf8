"""`modem sweep`: expansion of Hydra sweep syntax, checks of every combination before any work,
a real two-run sweep with the joblib launcher (threads split), its layout, and continuing it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from omegaconf import OmegaConf

from modem.errors import ModemUserError
from modem.sweep import expand, run_sweep

TINY = [
    "task=mw-reach", "obs=state", "steps=200", "seed_steps=100", "pretrain_updates=5", "demos=2",
    "bc_updates=5", "batch_size=16", "samples=16", "elites=4", "iterations=1", "mlp_dim=32",
    "enc_dim=16", "latent_dim=8", "eval_every=100", "eval_episodes=1", "checkpoint_every=100",
    "tensorboard=false", "horizon_warmup=100", "demo_fraction_steps=200",
]  # fmt: skip


pytestmark = pytest.mark.usefixtures("demo_cache")  # conftest: demo cache per session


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
    assert runs == ["algo=modem", "algo=tdmpc"]  # named by the swept setting only
    for name in runs:
        cfg = OmegaConf.load(root / name / "config.yaml")
        assert cfg.threads == max(1, (os.cpu_count() or 1) // 2)  # cores split over 2 jobs
        assert cfg.run_dir == str(root / name)
        assert (root / name / "eval.csv").is_file() and (root / name / "checkpoint.pt").is_file()
    again = sweep_cli(args, tmp_path)  # the same sweep again: everything is already done
    assert again.returncode == 0, again.stderr[-3000:]
    assert (again.stdout + again.stderr).count("already complete") == 2
