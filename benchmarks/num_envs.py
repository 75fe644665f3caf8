"""num_envs=1 against num_envs=2: interaction steps/s of seeding, evaluation and phase 3.

    python benchmarks/num_envs.py                          # mw-assembly, rgb+state, 64 px
    python benchmarks/num_envs.py task=mw-reach obs=state  # any `modem train` settings on top

For each num_envs (1, then 2), one MoDem run in a temporary folder: the quick preset's planner
and networks with a small batch and one torch thread (the settings below; yours win), one
scripted demo, 2 seeding episodes, 2 phase-3 episodes. Timed separately: the seeding episodes
(phase 2, the BC policy + noise, without the pretraining updates), the evaluations (the BC
policy's after phase 1, and the planner's after phase 2: ``eval_episodes`` episodes,
``eval_parallel`` side by side, in this process or spread over the workers) and phase 3
(planning with noise, env steps, one update per step; evaluations excluded). Prints steps/s
per num_envs and the ratios 2 : 1, the CPU time per interaction step of all the run's
processes (this one and its workers: what the steps cost whatever else runs on the machine),
and writes runs/benchmarks/num_envs.json. Worker start-up (once per run) is not in the
timings. Then the peak resident memory of this process and of each worker (a simulator, a
renderer and the env's observation buffers; workers import neither torch nor the agent).
"""

from __future__ import annotations

import json
import os
import resource
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

SETTINGS = [
    "preset=quick", "task=mw-assembly", "obs=rgb+state", "image_size=64", "demos=1",
    "bc_updates=20", "steps=400", "seed_steps=200", "pretrain_updates=10", "batch_size=16",
    "eval_episodes=2", "eval_parallel=2", "eval_every=1000", "checkpoint_every=1000",
    "tensorboard=false", "remedies=none", "threads=1",
]  # fmt: skip


def cpu_seconds(pids: list[int]) -> float:
    """CPU time (user + system, all threads) of this process and of ``pids`` (Linux /proc)."""
    total = time.process_time()
    tick = os.sysconf("SC_CLK_TCK")
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def peak_rss_mb(pid: int) -> float:
    """Peak resident memory (VmHWM) of a process, MB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def measure(overrides: list[str], num_envs: int) -> dict[str, float]:
    """Seconds, CPU seconds and interaction steps of each timed part of one run."""
    from modem.config.train import resolve
    from modem.progress import progress_bar
    from modem.trainer import Trainer

    cfg = resolve([*overrides, f"num_envs={num_envs}"])
    seconds: dict[str, float] = defaultdict(float)
    cpu: dict[str, float] = defaultdict(float)
    steps: dict[str, int] = defaultdict(int)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", log=lambda _: None)
        try:
            collect = trainer.run_episodes if num_envs > 1 else trainer.run_episode
            evaluate = trainer.evaluate_agent
            phase = {"now": "seeding"}

            def clock() -> tuple[float, float]:
                pids = trainer.workers.pids if trainer.workers is not None else []
                return time.perf_counter(), cpu_seconds(pids)

            def charge(key: str, start: tuple[float, float]) -> None:
                now = clock()
                seconds[key] += now[0] - start[0]
                cpu[key] += now[1] - start[1]

            def timed_collect(*args, **kwargs):
                before, start = trainer.progress.step, clock()
                out = collect(*args, **kwargs)
                if phase["now"] == "seeding":
                    charge("seeding", start)
                    steps["seeding"] += trainer.progress.step - before
                return out

            def timed_evaluate(agent, step, name, **kwargs):
                start = clock()
                out = evaluate(agent, step, name, **kwargs)
                if name in ("bc", "seed"):  # after phase 1 and after phase 2
                    key = "evaluation, BC policy" if name == "bc" else "evaluation, planning"
                    charge(key, start)
                    steps[key] += cfg.eval_episodes * trainer.env.task_spec.episode_length
                else:  # in phase 3 (with eval_every below steps): not phase 3's own time
                    charge("phase 3 evaluations", start)
                return out

            setattr(trainer, "run_episodes" if num_envs > 1 else "run_episode", timed_collect)
            trainer.evaluate_agent = timed_evaluate
            trainer.phase_1_pretrain_policy()
            with progress_bar(cfg.steps, 0) as bar:
                trainer.phase_2_seed(bar)
                phase["now"] = "interact"
                start, before = clock(), trainer.progress.step
                trainer.phase_3_interact(bar)
                charge("phase 3", start)
                seconds["phase 3"] -= seconds.pop("phase 3 evaluations", 0.0)
                cpu["phase 3"] -= cpu.pop("phase 3 evaluations", 0.0)
                steps["phase 3"] = trainer.progress.step - before
            if trainer.workers is not None:  # each worker: a simulator and a renderer
                worker_rss = [peak_rss_mb(pid) for pid in trainer.workers.pids]
                extra = {"worker peak RSS MB": max(worker_rss)}
            else:
                extra = {}
        finally:
            trainer.close()
    return (
        {f"{k} s": v for k, v in seconds.items()}
        | {f"{k} cpu": v for k, v in cpu.items()}
        | {f"{k} steps": v for k, v in steps.items()}
        | extra
    )


def main() -> None:
    overrides = [*SETTINGS, *sys.argv[1:]]
    results = {n: measure(overrides, n) for n in (1, 2)}
    parts = [k[: -len(" s")] for k in results[1] if k.endswith(" s")]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"settings: {' '.join(overrides)}")
    print(f"{cores} cores, load average {load:.1f} at the end")
    print("| part | steps | num_envs=1 steps/s | num_envs=2 steps/s | 2 : 1 "
          "| CPU ms per step, 1 | CPU ms per step, 2 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    table = {}
    for part in parts:
        n_steps = results[1][f"{part} steps"]
        rate, cpu = {}, {}
        for n in (1, 2):
            rate[n] = results[n][f"{part} steps"] / max(results[n][f"{part} s"], 1e-9)
            cpu[n] = 1000 * results[n][f"{part} cpu"] / max(results[n][f"{part} steps"], 1)
        table[part] = {"steps": n_steps, "steps_per_s": rate, "ratio": rate[2] / rate[1],
                       "cpu_ms_per_step": cpu}  # fmt: skip
        print(f"| {part} | {n_steps} | {rate[1]:.1f} | {rate[2]:.1f} | {rate[2] / rate[1]:.2f} "
              f"| {cpu[1]:.0f} | {cpu[2]:.0f} |")  # fmt: skip
    this_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"peak RSS: this process {this_mb:.0f} MB (both runs); each environment worker "
        f"{results[2]['worker peak RSS MB']:.0f} MB at most (num_envs=2)"
    )
    out = Path("runs/benchmarks/num_envs.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"settings": overrides, "cores": cores, "load_average": load,
                               "raw": results, "table": table}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
