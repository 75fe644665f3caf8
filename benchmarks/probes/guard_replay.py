"""Replay a zero-cost guard on remedies=anchored over runs whose training is anchored's.

The guard (``handover_guard=W``, ``remedies=anchored-guard``; built, measured and retired on
2026-12-24, docs/studies/2026-12-24-record-guard.md): evaluation acts as anchored's except that
it acts with the frozen BC policy while the planner's last W training episodes succeeded no
more often than the BC controller's last W (ties, and no episode yet on either side: BC).

The guard changes evaluation only: where it holds, evaluation acts with the frozen BC policy,
whose evaluation is the run's BC level exactly (evaluation episodes are the same layouts every
time, and the BC policy is frozen and noise-free); where it does not, evaluation is anchored's.
The guard's record is the training episodes, logged in train.csv (``bc_episode``: which
controller acted each), so it is replayed by feeding them to a ``Guard`` in order.

- A ``remedies=anchored`` run (``mix_unit=episode``, no validation): anchored's evaluation is the
  run's own, so the replay is exact.
- A keep=best run (``handover_validation``; its training is anchored's too): anchored's
  evaluation is estimated as p(step) x validation_planner + (1 - p) x BC, as
  ``validation_replay.py --anchored-estimate`` does ("estimated"); evaluations without a
  validation are left out.

    python benchmarks/probes/guard_replay.py docs/results/runs/quick-utd2 --window 10
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict, deque
from pathlib import Path
from statistics import mean

from omegaconf import OmegaConf

from modem.agent.planner import linear_schedule
from modem.runlog import CsvLog
from run_logs import found_runs, log_parser


class Guard:
    """The rule as it was built (modem/agent/handover.py ``RecordGuard`` until it was retired):
    each controller's last ``window`` training successes; it holds unless the planner's mean is
    above the BC controller's."""

    def __init__(self, window: int) -> None:
        self.planner: deque[float] = deque(maxlen=window)
        self.bc: deque[float] = deque(maxlen=window)

    def record_training(self, *, bc: bool, success: bool) -> None:
        (self.bc if bc else self.planner).append(float(success))

    def holds(self) -> bool:
        if not self.planner or not self.bc:
            return True
        return sum(self.planner) / len(self.planner) <= sum(self.bc) / len(self.bc) + 1e-9


def replay_run(run: Path, window: int) -> tuple[str, str, dict[int, tuple[float, float, float]]]:
    """(task, how, {step: (anchored, guarded, BC)}) of one run; how = exact | estimated.
    ValueError where the run's training is not anchored's or its log has no controller."""
    cfg = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"))
    if int(cfg.get("handover_guard") or 0) > 0:
        raise ValueError("it ran the guard itself: its evaluation is not anchored's")
    if not cfg.get("mix_steps") or cfg.get("mix_unit") != "episode":
        raise ValueError("its training is not anchored's (mix_steps > 0, mix_unit=episode)")
    episodes = [r for r in CsvLog(run / "train.csv").rows()
                if r.get("phase") == "interact" and r.get("episode_success")]  # fmt: skip
    if not episodes or not episodes[0].get("bc_episode"):
        raise ValueError("train.csv does not say which controller acted each episode")
    evals = CsvLog(run / "eval.csv").rows()
    bc = float(evals[0]["success"])
    validated = int(cfg.get("handover_validation") or 0) > 0
    start = int(cfg["seed_steps"] if cfg.get("mix_start") is None else cfg["mix_start"])
    guard, fed, out = Guard(window), 0, {}
    for row in evals:
        step = int(float(row["step"]))
        while fed < len(episodes) and int(float(episodes[fed]["step"])) <= step:
            e = episodes[fed]
            guard.record_training(bc=float(e["bc_episode"]) == 1.0,
                                  success=float(e["episode_success"]) == 1.0)  # fmt: skip
            fed += 1
        if row["phase"] != "interact" or not validated:
            anchored = float(row["success"])
        elif row.get("validation_planner") not in (None, "", "nan"):
            p = linear_schedule(0.0, 1.0, int(cfg["mix_steps"]), step - start)  # the clock's
            anchored = p * float(row["validation_planner"]) + (1 - p) * bc
        else:
            continue  # not validated here: anchored's evaluation is not estimated
        guarded = bc if row["phase"] == "interact" and guard.holds() else anchored
        out[step] = (anchored, guarded, bc)
    return str(cfg["task"]), "estimated" if validated else "exact", out


def main(argv: list[str] | None = None) -> int:
    parser = log_parser(__doc__, window=10, window_help="the guard's W (training episodes a side)")
    parser.add_argument(
        "--min-seeds", type=int, default=3,
        help="tasks with fewer seeds are tabled, not counted in the lowest",
    )  # fmt: skip
    args = parser.parse_args(argv)
    found = found_runs(args.runs)
    if not found:
        return 2
    per_task: dict[str, dict[int, list[tuple[float, float, float]]]] = defaultdict(
        lambda: defaultdict(list)
    )
    hows = set()
    for run in found:
        try:
            task, how, values = replay_run(run, args.window)
        except ValueError as exc:
            print(f"{run}: skipped ({exc})")
            continue
        hows.add(how)
        for step, v in values.items():
            per_task[task][step].append(v)
    if not per_task:
        print("no run to replay", file=sys.stderr)
        return 2
    steps = sorted({s for t in per_task.values() for s in t})
    print(f"guard W={args.window}; anchored {'/'.join(sorted(hows))}; cells: anchored / guarded")
    print("| task | seeds | BC | " + " | ".join(str(s) for s in steps) + " |")
    print("|---|---|---|" + "---|" * len(steps))
    lowest: dict[str, tuple[float, float]] = {}
    for task in sorted(per_task):
        cells, worst = [], [math.inf, math.inf]
        seeds = max(len(v) for v in per_task[task].values())
        bc = mean(x[2] for v in per_task[task].values() for x in v)
        for s in steps:
            v = per_task[task].get(s)
            if not v:
                cells.append("")
                continue
            a, g = mean(x[0] for x in v), mean(x[1] for x in v)
            cells.append(f"{a:.2f} / {g:.2f}")
            worst = [min(worst[0], a - bc), min(worst[1], g - bc)]
        if seeds >= args.min_seeds:
            lowest[task] = (worst[0], worst[1])
        print(f"| {task} | {seeds} | {bc:.2f} | " + " | ".join(cells) + " |")
    for s in steps:
        tasks = [t for t in per_task if s in per_task[t]]
        a = mean(mean(x[0] for x in per_task[t][s]) for t in tasks)
        g = mean(mean(x[1] for x in per_task[t][s]) for t in tasks)
        print(f"mean over {len(tasks)} tasks at {s}: anchored {a:.3f}, guarded {g:.3f}")
    if lowest:
        for k, name in enumerate(("anchored", "guarded")):
            task = min(lowest, key=lambda t: lowest[t][k])
            below = sum(v[k] < -0.05 - 1e-9 for v in lowest.values())
            print(f"{name}: lowest {args.min_seeds}+-seed mean - BC {lowest[task][k]:+.3f} "
                  f"({task}); tasks more than 0.05 below BC: {below} of {len(lowest)}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
