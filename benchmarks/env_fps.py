"""Environment benchmark: per task, dims, episode length, reward type, rendered frames/s and
interaction steps/s with and without rendering.

    python benchmarks/env_fps.py                      # the paper's 21 tasks
    python benchmarks/env_fps.py --tasks mw-assembly walker-run --frames 10

Prints a Markdown table and writes JSON (default runs/benchmarks/env_fps.json). Frames/s is the
median over 3 blocks of --frames renders of the current state (simulation excluded).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from modem.envs import PAPER_TASKS, make_env


def frames_per_s(env, frames: int) -> float:
    """The median frames/s of 3 blocks of ``frames`` renders of the current state."""
    rates = []
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(frames):
            env.core.render()
        rates.append(frames / (time.perf_counter() - start))
    return statistics.median(rates)


def steps_per_s(env, steps: int) -> float:
    env.reset()
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        *_, truncated, _ = env.step(action)
        if truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def bench_task(task: str, frames: int, steps: int) -> dict:
    row: dict = {"task": task}
    start = time.perf_counter()
    env = make_env(task, obs="state")
    row["build_s"] = time.perf_counter() - start
    spec = env.task_spec
    row.update(
        action_dim=spec.action_dim,
        state_dim=spec.state_dim,
        episode_length=spec.episode_length,
        reward=spec.reward_type,
        steps_per_s_state=steps_per_s(env, steps),
    )
    env.close()
    for size in (64, 224):
        for quality in ("fast", "reference"):
            env = make_env(task, image_size=size, render_quality=quality)
            env.reset()
            row["proprio_dim"] = env.task_spec.state_dim
            row[f"fps_{size}_{quality}"] = frames_per_s(env, frames)
            if quality == ("fast" if size < 128 else "reference"):  # the default ("auto")
                row[f"steps_per_s_rgb_{size}"] = steps_per_s(env, max(frames, 10))
            env.close()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_tasks = [t for tasks in PAPER_TASKS.values() for t in tasks]
    parser.add_argument("--tasks", nargs="+", default=default_tasks)
    parser.add_argument("--frames", type=int, default=20, help="renders per timing block")
    parser.add_argument("--steps", type=int, default=200, help="interaction steps, state only")
    parser.add_argument("--out", default="runs/benchmarks/env_fps.json")
    args = parser.parse_args()

    rows = []
    header = (
        "| task | action | proprio | state | episode | reward | fps 64 fast | fps 64 ref "
        "| fps 224 fast | fps 224 ref | steps/s state | steps/s 64 | steps/s 224 |"
    )
    print(header)
    print("|" + "---|" * 13)
    for task in args.tasks:
        r = bench_task(task, args.frames, args.steps)
        rows.append(r)
        print(
            f"| {task} | {r['action_dim']} | {r['proprio_dim']} | {r['state_dim']} "
            f"| {r['episode_length']} | {r['reward']} | {r['fps_64_fast']:.0f} "
            f"| {r['fps_64_reference']:.0f} | {r['fps_224_fast']:.0f} "
            f"| {r['fps_224_reference']:.0f} | {r['steps_per_s_state']:.0f} "
            f"| {r['steps_per_s_rgb_64']:.0f} | {r['steps_per_s_rgb_224']:.0f} |",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "frames_per_block": args.frames,
    }
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"\nwritten {out}")


if __name__ == "__main__":
    main()
