"""Progress in a log file (issue 12): plain lines at every tenth of the run and at least every
``every_s`` seconds, never a carriage return; a tqdm bar only on a terminal."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys

import pytest

from modem.progress import PlainProgress, format_duration, progress_bar, write_line
from tiny import TINY_RUN


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def steps_of(text: str) -> list[int]:
    return [int(m) for m in re.findall(r"^progress: step (\d+)/", text, flags=re.M)]


def test_lines_at_every_tenth_without_carriage_returns():
    out, clock = io.StringIO(), FakeClock()
    with PlainProgress(1000, file=out, clock=clock) as bar:
        bar.set_postfix(phase="seed")  # before any step: no line
        for _ in range(40):  # 25 steps per second, 25 per update
            clock.now += 1.0
            bar.update(25)
            if bar.n == 500:
                bar.set_postfix(phase="interact", success="0.45")
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    assert steps_of(text) == [100 * k for k in range(1, 11)]
    lines = text.splitlines()
    assert lines[0] == "progress: step 100/1000 (10%), phase seed, 25.0 steps/s, ETA 36s"
    assert lines[5] == (
        "progress: step 600/1000 (60%), phase interact, success 0.45, 25.0 steps/s, ETA 16s"
    )
    assert lines[-1].endswith("(100%), phase interact, success 0.45, 25.0 steps/s, done")


def test_a_line_at_least_every_every_s_seconds():
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(10_000, file=out, every_s=60, clock=clock)
    for _ in range(6):  # 1 step per 30 s: far from the next tenth
        clock.now += 30
        bar.update(1)
    assert steps_of(out.getvalue()) == [2, 4, 6]
    bar.close()  # the last line was at the last step: no repeat
    assert steps_of(out.getvalue()) == [2, 4, 6]


def test_a_resumed_run_counts_from_where_it_was():
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(1000, initial=450, file=out, clock=clock)
    clock.now += 10
    bar.update(100)  # into the 50% tenth: one line, rate over the steps of this process only
    bar.update(20)  # same tenth: none
    clock.now += 10
    bar.close()  # a closing line at the step where it stopped; the speed since the last line
    assert out.getvalue().splitlines() == [
        "progress: step 550/1000 (55%), 10.0 steps/s, ETA 45s",
        "progress: step 570/1000 (57%), 2.0 steps/s, ETA 3m35s",
    ]


def test_speed_and_eta_follow_the_current_phase():
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(1000, file=out, clock=clock)
    for steps_per_s in (100, 100, 10, 10):  # fast seeding, then slow learning
        clock.now += 100 / steps_per_s
        bar.update(100)
    assert (
        out.getvalue().splitlines()[-1] == "progress: step 400/1000 (40%), 10.0 steps/s, ETA 1m00s"
    )


def test_a_new_phase_starts_the_speed_afresh():
    """Phase 2's model pretraining moves no step: the first line of phase 3 shows phase 3's
    speed, not one diluted by the pretraining's minutes (a 64 px run printed 0.4 steps/s and an
    ETA of 3h37m at 0.8 steps/s)."""
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(1000, file=out, clock=clock)
    bar.set_postfix(phase="seed")
    for _ in range(2):
        clock.now += 1.0
        bar.update(100)  # seeding: 100 steps/s
    clock.now += 600  # pretraining: no step, and no line (nothing calls the bar)
    bar.set_postfix(phase="interact", success="0.55")  # no line: the speed starts here
    bar.set_postfix(phase="interact", success="0.60")  # the same phase: nothing restarts
    clock.now += 100
    bar.update(100)
    assert out.getvalue().splitlines()[-2:] == [
        "progress: step 200/1000 (20%), phase seed, 100.0 steps/s, ETA 8s",
        "progress: step 300/1000 (30%), phase interact, success 0.60, 1.0 steps/s, ETA 11m40s",
    ]


def test_a_line_at_the_same_step_repeats_the_last_speed():
    """After an evaluation longer than ``every_s`` the new success is printed at the step of
    the line before: that line's speed and ETA hold, not "0.0 steps/s, ETA ?" (a 64 px run's
    log had one after every evaluation); the next line's speed is the interaction's again."""
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(1000, file=out, clock=clock)
    bar.set_postfix(phase="interact", success="0.10")
    clock.now += 50.0
    bar.update(100)  # 2 steps/s: a line (a new tenth)
    clock.now += 90.0  # an evaluation: no step
    bar.set_postfix(phase="interact", success="0.60")  # 90 s > every_s: a line
    clock.now += 50.0
    bar.update(100)
    assert out.getvalue().splitlines() == [
        "progress: step 100/1000 (10%), phase interact, success 0.10, 2.0 steps/s, ETA 7m30s",
        "progress: step 100/1000 (10%), phase interact, success 0.60, 2.0 steps/s, ETA 7m30s",
        "progress: step 200/1000 (20%), phase interact, success 0.60, 2.0 steps/s, ETA 6m40s",
    ]


def test_progress_bar_is_tqdm_only_on_a_terminal():
    from tqdm import tqdm

    plain = progress_bar(100, 10, file=io.StringIO())
    assert isinstance(plain, PlainProgress) and plain.n == 10
    terminal = Terminal()
    with progress_bar(100, 10, file=terminal) as bar:
        assert isinstance(bar, tqdm) and bar.n == 10
        bar.update(5)
    assert "\r" in terminal.getvalue()  # what a terminal gets, and a log file must not


def test_write_line_prints_plain_lines_off_a_terminal(capsys):
    write_line("eval at step 100")
    assert capsys.readouterr().out == "eval at step 100\n"


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(0.4, "0s"), (42, "42s"), (185, "3m05s"), (7620, "2h07m"), (float("nan"), "?")],
)
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text


@pytest.mark.usefixtures("demo_cache")
def test_train_piped_to_a_file_has_progress_lines_and_no_carriage_return(tmp_path):
    """``modem train ... > log.txt 2>&1``: the log reads line by line."""
    settings = [f"{k}={v}" for k, v in TINY_RUN.items()]
    exe = os.path.join(os.path.dirname(sys.executable), "modem")
    proc = subprocess.run(
        [exe, "train", *settings, f"run_dir={tmp_path / 'r'}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    log = proc.stdout
    assert proc.returncode == 0, log[-2000:]
    assert "\r" not in log
    assert steps_of(log) == [100, 200, 300]  # a line per episode here: each passes a tenth
    # stdout (flushed) and stderr interleave in the order they were written
    order = [line.split(":")[0].split(" (")[0] for line in log.splitlines()]
    assert order.index("progress") < order.index("eval at step 100") < order.index("phase 3")
    assert order[-1] == "done"


def test_steps_counted_at_once_right_after_a_line_keep_the_last_speed():
    """num_envs > 1: a batch's steps are counted together after its updates; when they arrive
    a moment after an evaluation's line the speed is that line's, not steps / microseconds (a
    64 px run printed 45998165.4 steps/s)."""
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(1000, file=out, clock=clock)
    bar.set_postfix(phase="interact", success="0.10")
    clock.now += 100.0
    bar.update(100)  # 1 step/s
    clock.now += 90.0
    bar.set_postfix(phase="interact", success="0.60")  # the evaluation's line
    clock.now += 1e-5
    bar.update(100)  # the next batch, counted at once
    assert out.getvalue().splitlines()[-1].endswith("success 0.60, 1.0 steps/s, ETA 13m20s")


def test_steps_counted_at_once_before_any_speed_show_none():
    """The same in the first line of a phase, where no line has a speed yet (a resumed 64 px
    run with two environment workers printed 28930983.9 steps/s, ETA 0s): "?", not steps /
    microseconds."""
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(20000, 11800, file=out, clock=clock)
    clock.now += 100.0
    bar.set_postfix(phase="interact", success="0.50")  # the phase starts: no speed yet
    clock.now += 7e-6
    bar.update(200)  # a batch counted at once, a moment later
    assert out.getvalue().splitlines()[-1].endswith("success 0.50, ? steps/s, ETA ?")


def test_the_progress_line_shows_the_score_the_task_is_judged_by():
    """Success on tasks whose episodes report it; the mean return elsewhere (DMControl and
    most gym: tasks), where success is always 0."""
    from types import SimpleNamespace

    from modem.runner import Progress, Runner

    done = Progress(last_success=0.0, last_return=26.4)
    for task, score in (("mw-door-unlock", {"success": "0.00"}),
                        ("quadruped-run", {"return": "26.4"})):  # fmt: skip
        runner = SimpleNamespace(cfg=SimpleNamespace(task=task), progress=done)
        assert Runner.score_postfix(runner) == score
