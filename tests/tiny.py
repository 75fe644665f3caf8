"""A tiny MoDem run (state input, 300 steps, one thread) for the tests that need a real run
directory; tests/test_trainer.py keeps its own (it predates this and runs at the default
thread count). And what several test files use: reading a run's CSV logs, a stand-in for
SIGKILL, and a `modem train` subprocess to kill."""

from __future__ import annotations

import csv
import subprocess
import sys
import time
from pathlib import Path

TINY_RUN = dict(
    task="mw-reach", obs="state", steps=300, seed_steps=100, pretrain_updates=10, demos=2,
    bc_updates=20, batch_size=16, samples=16, elites=4, iterations=1, mlp_dim=32, enc_dim=16,
    latent_dim=8, eval_every=100, eval_episodes=1, checkpoint_every=100, tensorboard=False,
    horizon_warmup=100, demo_fraction_steps=200, threads=1,
)  # fmt: skip


# PointReach (conftest's gym: task) on 32 px frames and state, three phases in ~80 steps
IMAGE_RUN = dict(
    task="gym:ModemTestPointReach-v0", obs="rgb+state", image_size=32, num_channels=4,
    demos=2, demo_source="scripted", steps=80, seed_steps=40, pretrain_updates=5,
    bc_updates=10, batch_size=8, samples=8, elites=2, iterations=1, mlp_dim=16, enc_dim=8,
    latent_dim=4, horizon=2, eval_every=40, eval_episodes=1, eval_parallel=1,
    checkpoint_every=40, tensorboard=False, horizon_warmup=40, demo_fraction_steps=60,
    threads=1,
)  # fmt: skip


class Killed(BaseException):
    """Stands in for SIGKILL in the resume tests: not an Exception, so no handler in the code
    under test runs."""


def rows(path: Path) -> list[dict[str, str]]:
    """The rows of a run's CSV log (train.csv, eval.csv)."""
    with path.open() as f:
        return list(csv.DictReader(f))


def train_until_evaluated(
    run: Path, settings: list[str], env: dict[str, str], step: int, timeout: float
) -> subprocess.Popen:
    """``modem train <settings> run_dir=<run>`` in a subprocess, returned (still running, so
    the caller can kill it) once its eval.csv holds an evaluation at ``step`` or later."""
    cmd = [sys.executable, "-m", "modem.cli", "train", *settings, f"run_dir={run}"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        evals = run / "eval.csv"
        if evals.exists() and any(int(r["step"]) >= step for r in rows(evals)):
            break
        time.sleep(0.1)
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    return proc


def finished_run_evals(run: Path, settings: list[str]) -> list[dict[str, str]]:
    """The eval.csv rows of ``modem train <settings> run_dir=<run>`` run to its end in a
    subprocess: what a killed, stopped or failed run must end with once resumed."""
    cmd = [sys.executable, "-m", "modem.cli", "train", *settings, f"run_dir={run}"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return rows(run / "eval.csv")
