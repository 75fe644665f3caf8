"""What overlapping the next episodes' reset with the learner's updates could save at most.

    python benchmarks/reset_share.py                       # mw-assembly and adroit-door, 64 px
    python benchmarks/reset_share.py mw-reach --size 224

Issue 13, item 2: the only work of the next episode that keeps the data exactly the
synchronous loop's is its reset and first render (they do not depend on the policy; the first
action does). This times ``reset`` and ``step`` of a task's env in this process and prints the
reset's share of one episode's env time, the most such an overlap could remove from it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("tasks", nargs="*", default=["mw-assembly", "adroit-door"])
    parser.add_argument("--size", type=int, default=64, help="image size (default 64)")
    parser.add_argument("--resets", type=int, default=5)
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()

    from modem.envs import make_env

    print("| task | reset ms | step ms | episode length | reset share of an episode |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        env = make_env(task, obs="rgb+state", image_size=args.size)
        env.reset(seed=0)  # the first reset builds the renderer
        start = time.perf_counter()
        for i in range(args.resets):
            env.reset(seed=i + 1)
        reset = (time.perf_counter() - start) / args.resets
        action = np.zeros(env.action_space.shape, np.float32)
        start = time.perf_counter()
        for _ in range(args.steps):
            env.step(action)
        step = (time.perf_counter() - start) / args.steps
        length = env.task_spec.episode_length
        share = reset / (reset + length * step)
        print(f"| {task} | {reset * 1e3:.1f} | {step * 1e3:.1f} | {length} | {share:.3f} |")
        env.close()


if __name__ == "__main__":
    main()
