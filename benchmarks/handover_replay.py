"""What evaluation would have acted with if the evidence rule had chosen its controller, replayed
over finished runs (issue 11, docs/results.md section 5: "train on the clock, deploy by the
evidence", ``handover_training=clock``).

    python benchmarks/handover_replay.py RUN_DIR... [--window 20] [--min-episodes 5] [--windowed]
        [--threshold 0.5]

For runs whose handover draws one controller per episode (``mix_unit=episode``, e.g.
``remedies=anchored``), feeds each run's phase-3 training episodes, in order, to
:class:`modem.agent.handover.EvidenceHandover` (every BC episode kept, as
``handover_bc_all=true``; ``--windowed``: its last ``--window`` only), and at each evaluation
step takes the rule's P(the planner is better). Where P > 0.5 the replayed evaluation is the
run's own; otherwise it is the run's BC level. The BC level is exact: the frozen BC policy
evaluates to the same value at every step (same episode seeds, the same noise-free actions).
The run's own value is the planner's alone only where the run's clock had handed over fully
(P(planner) = 1: at the last evaluation of a run whose schedule spans the rest of it); before
that its evaluation episodes were split between the two controllers by the clock, where the
rule would have evaluated the planner alone. So the last step is exact, earlier steps are not
(a mix of the two is too kind where the planner is the worse one, too harsh where it is the
better). What the replay does not give: the training
episodes are the run's own, made under its rule; with ``remedies=guarded`` the planner's share
is kept in [0.2, 0.8] and the BC noise fixed at 0.05, so a real run's training data differ;
``remedies=vetted`` trains as the bundle does (``handover_explore=0``, the windowed evidence:
``--windowed``), so over the bundle's runs the replay is that rule on the same training rule,
with the run's own random draws. Prints each run, then per task the mean over its seeds (steps
every seed reached).

``--bc-level``: another rule instead, not built into the agent: the planner evaluates where the
success rate of its last ``--window`` training episodes (at least ``--min-episodes``) is above
the BC policy's evaluated success (the run's phase-1 evaluation); "P" is then that rate.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from modem.agent.handover import EvidenceHandover
from modem.report import bc_acted
from modem.runlog import CsvLog
from run_logs import found_runs, log_parser


class EvidenceRule:
    """The agent's rule (:class:`EvidenceHandover`) fed train.csv rows: the planner
    evaluates where P(its mean return is the higher one) > 0.5 (the agent's rule), or
    > ``threshold`` (``--threshold``: a more cautious deployment, not built into the agent)."""

    def __init__(self, rule: EvidenceHandover, threshold: float = 0.5) -> None:
        self.rule, self.threshold = rule, threshold

    def record(self, row: dict) -> None:
        self.rule.record(bc=bool(bc_acted(row)), episode_return=float(row["episode_return"]))

    def decide(self) -> tuple[float | None, bool]:
        """(P, whether the planner evaluates)."""
        p = self.rule.p_better()
        return p, p is not None and p > self.threshold


class BcLevelRule:
    """``--bc-level``: the planner evaluates where the success rate of its last ``window``
    training episodes (at least ``min_episodes``) is above ``bc``, the BC policy's evaluated
    success; that rate is what the replay prints in P's place."""

    def __init__(self, window: int, min_episodes: int, bc: float) -> None:
        self.window, self.min_episodes, self.bc = window, min_episodes, bc
        self.planner: list[float] = []

    def record(self, row: dict) -> None:
        if not bc_acted(row):
            success = float(row.get("episode_success") or 0.0)
            self.planner = [*self.planner, success][-self.window :]

    def decide(self) -> tuple[float | None, bool]:
        """(the planner's success rate, whether the planner evaluates)."""
        if len(self.planner) < self.min_episodes:
            return None, False
        rate = float(np.mean(self.planner))
        return rate, rate > self.bc


def replay(run: Path, make_rule: Callable[[float], EvidenceRule | BcLevelRule]
           ) -> tuple[float, dict] | None:  # fmt: skip
    """(BC level, {eval step: (P or None, the run's evaluation, the replayed one)}), or None
    for a run without per-episode controller logs; ``make_rule(BC level)`` gives the rule."""
    episodes = [r for r in CsvLog(run / "train.csv").rows()
                if r.get("phase") == "interact" and r.get("episode_return") not in (None, "")
                and bc_acted(r) is not None]  # fmt: skip
    evals = CsvLog(run / "eval.csv").rows()
    bc = [float(r["success"]) for r in evals if r["phase"] == "bc"]
    if not episodes or not bc:
        return None
    rule = make_rule(bc[0])
    out: dict[int, tuple] = {}
    i = 0
    for row in evals:
        step = int(float(row["step"]))
        if row["phase"] != "interact":
            continue
        while i < len(episodes) and int(float(episodes[i]["step"])) <= step:
            rule.record(episodes[i])
            i += 1
        p, planner = rule.decide()
        own = float(row["success"])
        out[step] = (p, own, own if planner else bc[0])
    return bc[0], out


def main(argv: list[str] | None = None) -> int:
    parser = log_parser(__doc__, window=20, window_help="episodes per controller")
    parser.add_argument("--min-episodes", type=int, default=5, help="before this: BC evaluates")
    parser.add_argument("--windowed", action="store_true", help="BC side: its last --window")
    parser.add_argument(
        "--bc-level",
        action="store_true",
        help="rule: the planner's training success vs BC's evaluated level",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=0.5,
        help="the planner evaluates where P > this (0.5: the agent's rule)",
    )
    args = parser.parse_args(argv)
    if args.window < 1 or args.min_episodes < 2:
        parser.error("use --window >= 1 and --min-episodes >= 2")
    if not 0.0 <= args.threshold < 1.0:
        parser.error("use --threshold in [0, 1)")
    found = found_runs(args.runs)
    if not found:
        return 2
    by_task: dict[str, list[tuple[float, dict[int, tuple]]]] = defaultdict(list)
    for run in found:

        def make_rule(bc: float) -> EvidenceRule | BcLevelRule:
            if args.bc_level:
                return BcLevelRule(args.window, args.min_episodes, bc)
            return EvidenceRule(EvidenceHandover(window=args.window,
                                                 min_episodes=args.min_episodes,
                                                 keep_all_bc=not args.windowed),
                                args.threshold)  # fmt: skip

        result = replay(run, make_rule)
        if result is None:
            print(f"{run}: no per-episode controller log (mix_unit=episode runs only)")
            continue
        bc, steps = result
        cells = " ".join(
            f"{s // 1000}K {'-' if p is None else f'{p:.2f}'} {own:.2f}->{new:.2f}"
            for s, (p, own, new) in steps.items()
        )
        print(f"{run.name}: BC {bc:.2f} | step P(planner better) own->replayed: {cells}")
        task = run.name.split("task=")[-1] if "task=" in run.name else run.name
        by_task[task].append(result)
    print("\nper task, mean over seeds: BC, lowest replayed - BC, replayed / own at the last step")
    for task, results in sorted(by_task.items()):
        common = sorted(set.intersection(*(set(steps) for _, steps in results)))
        if not common:
            continue
        bc = float(np.mean([b for b, _ in results]))
        replayed = [float(np.mean([steps[s][2] for _, steps in results])) for s in common]
        own = float(np.mean([steps[common[-1]][1] for _, steps in results]))
        print(f"{task} ({len(results)} seeds): BC {bc:.2f}, lowest {min(replayed) - bc:+.2f}, "
              f"{common[-1]}: {replayed[-1]:.2f} / {own:.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
