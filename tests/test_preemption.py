"""Preemption (issue 51): a cluster's stop signal makes the run checkpoint at the end of its
episode and exit with 128 + the signal's number; the resumed run ends with the evaluations of
an uninterrupted one."""

from __future__ import annotations

import os
import signal

import pytest

from modem.entry import resume_run
from modem.runlog import load_checkpoint
from tiny import TINY_RUN, finished_run_evals, rows, train_until_evaluated

SETTINGS = [f"{k}={v}" for k, v in TINY_RUN.items()]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> list[dict[str, str]]:
    return finished_run_evals(tmp_path_factory.mktemp("whole") / "run", SETTINGS)


@pytest.mark.parametrize("name, after", [("SIGTERM", 100), ("SIGUSR1", 200)])
def test_a_signalled_run_checkpoints_stops_and_resumes_exact(tmp_path, uninterrupted, name, after):
    """A cluster's stop signal (SIGTERM; SIGUSR1 / SIGUSR2 sent ahead of a time limit): the run
    finishes its episode, checkpoints, exits with 128 + the signal's number, and the resumed
    run ends with the evaluations of an uninterrupted one."""
    run = tmp_path / "run"
    proc = train_until_evaluated(run, SETTINGS, dict(os.environ), step=after, timeout=240)
    signum = getattr(signal, name)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 128 + signum, err.decode()[-2000:]
    line = err.decode().strip().splitlines()[-1]
    assert line.startswith(f"modem: stopped by {name} at step ") and f"resume={run}" in line
    stopped_at = int(line.split(" at step ")[1].split(",")[0])
    assert load_checkpoint(run / "checkpoint.pt")["progress"]["step"] == stopped_at
    resume_run(run, log=lambda _: None)
    keys = ("step", "phase", "success", "return", "interaction_steps")
    assert [{k: r[k] for k in keys} for r in rows(run / "eval.csv")] == [
        {k: r[k] for k in keys} for r in uninterrupted
    ]
