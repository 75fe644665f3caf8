"""One writer per run and writes that fail cleanly (issue 51): a second training process on a
live run directory is refused; a write that fails (a file-size limit stands in for a full
disk) stops the run in one line, leaves no temporary file, keeps the last good checkpoint and
logs consistent with it, and a resume then ends with the evaluations of an uninterrupted run."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from modem.config.train import TrainConfig
from modem.entry import resume_run, train
from modem.errors import ModemUserError
from modem.runlog import run_lock
from tiny import TINY_RUN, finished_run_evals, rows

HOLD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from modem.runlog import run_lock
    with run_lock(Path(sys.argv[1])):
        print("held", flush=True)
        time.sleep(60)
""")


def test_a_second_writer_is_refused_and_a_dead_holders_lock_taken_over(tmp_path):
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        cfg = TrainConfig(**TINY_RUN, run_dir=str(run))
        with pytest.raises(ModemUserError, match=rf"being written by another training process "
                           rf"\(host .*, pid {holder.pid}, since "):  # fmt: skip
            train(cfg, log=lambda _: None)
        assert not (run / "config.yaml").exists()  # refused before it wrote anything
        (run / "config.yaml").write_text("task: mw-reach\n")
        with pytest.raises(ModemUserError, match=f"pid {holder.pid}"):
            resume_run(run, log=lambda _: None)
    finally:
        holder.kill()  # SIGKILL: the OS releases its lock
        holder.wait()
    with run_lock(run):  # a stale lock file: taken over
        assert f"pid {holder.pid}" not in (run / "lock").read_text()
    with run_lock(run):  # and released again at the end of the context
        pass


# a training run in a subprocess whose writes fail from the ``nth`` write of ``target`` on: a
# file-size limit (RLIMIT_FSIZE, EFBIG) set just before it, as a disk that is full from then on
FAIL_AT = textwrap.dedent("""
    import resource, signal, sys
    from pathlib import Path
    import modem.runlog as runlog
    import modem.runner as runner
    from modem.cli import main

    target, nth = sys.argv[1], int(sys.argv[2])
    calls = [0]

    def limit(size):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, resource.RLIM_INFINITY))

    if target == "checkpoint":
        save = runlog.save_checkpoint

        def failing_save(path, state):
            calls[0] += 1
            if calls[0] == nth:
                limit(64 * 1024)  # below a checkpoint's size, above the CSVs'
            return save(path, state)

        runner.save_checkpoint = failing_save
    else:
        write = runlog.CsvLog.write

        def failing_write(self, row):
            if self.path.name == "eval.csv":
                calls[0] += 1
                if calls[0] == nth:
                    limit(self.path.stat().st_size + 10)  # the row fits only in part
            return write(self, row)

        runlog.CsvLog.write = failing_write
    sys.exit(main(["train", *sys.argv[3:]]))
""")
SETTINGS = [f"{k}={v}" for k, v in TINY_RUN.items()]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> list[dict[str, str]]:
    return finished_run_evals(tmp_path_factory.mktemp("whole") / "run", SETTINGS)


@pytest.mark.parametrize("target, nth", [("checkpoint", 3), ("eval", 3)])
def test_a_write_that_fails_stops_cleanly_and_the_resume_ends_exact(
    tmp_path, uninterrupted, target, nth
):
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-c", FAIL_AT, target, str(nth), *SETTINGS,
                           f"run_dir={run}"], capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    error = proc.stderr.strip().splitlines()[-1]
    assert error.startswith("modem: error: could not write ") and "[Errno 27]" in error
    assert ("checkpoint.pt" if target == "checkpoint" else "eval.csv") in error
    assert f"resume={run}" in error and "free there" in error
    assert not list(run.glob("*.tmp"))  # no temporary file left
    evals = rows(run / "eval.csv")  # whole rows only, each one an uninterrupted run's
    assert all(r["success"] != "" for r in evals)
    assert [r["step"] for r in evals] == [r["step"] for r in uninterrupted[: len(evals)]]
    resume_run(run, log=lambda _: None)
    keys = ("step", "phase", "success", "return", "interaction_steps")
    assert [{k: r[k] for k in keys} for r in rows(run / "eval.csv")] == [
        {k: r[k] for k in keys} for r in uninterrupted
    ]


def test_the_replays_frames_file_reserves_its_blocks_or_fails_at_once(tmp_path, monkeypatch):
    """A disk too small for an image run's replay fails when the frames file is made (ENOSPC
    from posix_fallocate), not with SIGBUS when a page of its memory map is first written."""
    import errno
    import os

    from modem.agent.buffer import BufferSpec, EpisodeBuffer

    spec = BufferSpec(capacity=40, episode_length=10, action_dim=2, state_dim=None,
                      image_size=8, frames_path=str(tmp_path / "frames.npy"))  # fmt: skip
    buffer = EpisodeBuffer(spec)
    assert (tmp_path / "frames.npy").stat().st_blocks * 512 >= buffer.frames.nbytes
    del buffer

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(OSError, match="No space left"):
        EpisodeBuffer(BufferSpec(**{**vars(spec), "frames_path": str(tmp_path / "f2.npy")}))
