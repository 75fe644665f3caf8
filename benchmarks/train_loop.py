"""End to end: interaction steps/s of the training loop per phase, and where the time goes.

    python benchmarks/train_loop.py                                  # the quick preset
    python benchmarks/train_loop.py obs=rgb+state image_size=64 steps=3000 seed_steps=1000

Runs one real ``modem train`` (your ``key=value`` settings over ``preset=quick``; run dir in a
temporary folder) with timers wrapped around the environment step (simulation + rendering,
split when the env renders), the agent's acting (planning or the policy), model updates, BC
updates, evaluation and logging/checkpoints. Prints steps/s per phase and each part's share of
the wall time (self time: rendering is not counted in the env step; evaluation, which
plans, simulates and renders, is counted as a whole), and writes JSON.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

TIMES: dict[str, float] = defaultdict(float)
STACK: list[list] = []  # [name, start, time spent in nested timed sections]
INCLUSIVE = ("evaluation",)  # sections counted as a whole (their insides are not split)


@contextmanager
def timed(name: str):
    """Self time of each section (nested timed sections are charged to themselves), except
    inside an INCLUSIVE section, which is charged as a whole."""
    if any(frame[0] in INCLUSIVE for frame in STACK):
        yield
        return
    frame = [name, time.perf_counter(), 0.0]
    STACK.append(frame)
    try:
        yield
    finally:
        STACK.pop()
        elapsed = time.perf_counter() - frame[1]
        TIMES[name] += elapsed - frame[2]
        if STACK:
            STACK[-1][2] += elapsed


def wrap(obj, attr: str, name: str) -> None:
    fn = getattr(obj, attr)

    def wrapper(*args, **kwargs):
        with timed(name):
            return fn(*args, **kwargs)

    setattr(obj, attr, wrapper)


def main() -> None:
    from modem.config.train import resolve
    from modem.envs.rendering import FrameRenderer
    from modem.runlog import RunLog
    from modem.trainer import Trainer

    args = sys.argv[1:]
    user = ["preset=quick", "tensorboard=false", *args]
    cfg = resolve(user)
    wrap(FrameRenderer, "render", "render")
    wrap(RunLog, "log", "logging + checkpoints")
    phase_time: dict[str, float] = {}
    phase_steps: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run")
        t = trainer
        wrap(t.env, "step", "env step (simulation)")
        wrap(t.env, "reset", "env step (simulation)")
        wrap(t.agent, "act", "acting (plan / policy)")
        wrap(t.agent, "update", "model + policy updates")
        wrap(t.agent, "bc_update", "BC updates")
        wrap(t, "evaluate", "evaluation")
        wrap(t, "checkpoint", "logging + checkpoints")
        for phase in ("phase_1_pretrain_policy", "phase_2_seed", "phase_3_interact"):
            fn = getattr(t, phase)

            def run_phase(*a, fn=fn, phase=phase, **k):
                before, start = t.progress.step, time.perf_counter()
                out = fn(*a, **k)
                phase_time[phase] = time.perf_counter() - start
                phase_steps[phase] = t.progress.step - before
                return out

            setattr(t, phase, run_phase)
        start = time.perf_counter()
        t.run()
        wall = time.perf_counter() - start
    TIMES["other (buffers, sampling, Python)"] = wall - sum(TIMES.values())
    print(f"{cfg.task}, obs={cfg.obs}, {cfg.steps} steps, wall {wall:.1f} s")
    print("| phase | wall s | interaction steps | steps/s (evaluations included) |")
    print("|---|---|---|---|")
    for phase, seconds in phase_time.items():
        n = phase_steps[phase]
        print(f"| {phase} | {seconds:.1f} | {n} | {n / seconds if n else 0:.1f} |")
    print("\n| part | seconds | share |\n|---|---|---|")
    for name, seconds in sorted(TIMES.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {seconds:.1f} | {100 * seconds / wall:.0f}% |")
    out = Path("runs/benchmarks/train_loop.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"settings": user, "wall_s": wall, "parts_s": TIMES, "phase_s": phase_time,
              "phase_steps": phase_steps}  # fmt: skip
    out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
