"""What evaluation would have acted with under another level of deploy-by-validation's test,
replayed over finished ``handover_validation`` runs (issue 11, docs/results.md section 5).

    python benchmarks/validation_replay.py RUN_DIR... [--alpha 1 0.3 0.2 0.1 0.05]
        [--bc-episodes M] [--keep best] [--by-task ALPHA]

Each evaluation after phase 1 of a validated run (``remedies=validated``) holds its validation:
the planner's and the frozen BC policy's success over the same N layouts
(``validation_planner``, ``validation_bc``). For each ``--alpha`` the replay applies
:class:`modem.agent.handover.ValidationHandover`'s rule at that level to those two numbers.
Where the rule keeps the BC policy, the replayed evaluation is the run's BC level, exactly (the
frozen BC policy on the same evaluation seeds, noise-free: the value it has at every step, as
the run's own BC evaluations show); where it deploys the planner and the run did too, the
run's own evaluation; where it deploys the planner and the run kept BC (a rule looser than the
run's), the value is unknown and shown as ``?``. Training does not depend on the rule (it
keeps the clock), and evaluation draws from random streams of its own, so nothing else
changes (runs made before 2026-12-21, whose evaluation's planner episodes drew from training's
stream, would have trained alike in distribution at another level, not draw for draw: there a
replayed evaluation is a fair draw of what the level gives). Prints each run, then per
level: evaluations below the BC level, more than 0.10 below, the mean and lowest of (replayed
- BC), and the mean at each run's last evaluation.

``--bc-episodes M`` replays ``handover_validation_bc=M``: the frozen BC policy's one validation
on M layouts (the first N of them the run's own) instead of N. It is read from
``<run>/validation-bc-<M>.json``, or measured from the run's checkpoint (``modem eval
layouts=validation controller=bc episodes=M``: the frozen BC policy is the same at every
checkpoint) and written there. The planner's side stays the run's N.

``--keep best`` replays ``handover_validation_keep=best`` over runs made with ``last``: at
each evaluation the kept planner is the one of the evaluation with the best validation so far
among those the test puts ahead (a newer one at least as high replaces it), and its value is
the run's own evaluation at the step it was kept (unknown where the run kept BC there). That
is an approximation: the kept planner evaluated later on the same seeds is the same planner,
but another draw of its planning noise.

``--by-task ALPHA`` then prints, for the level ALPHA, ``modem report``'s per-task tables over
the replayed curves (mean over seeds with 95% bootstrap CIs per step, and the head-start
table: the BC level, right after phase 2, the lowest mean against BC, the end): the runs as
they would read had they run at that level. A run with an unknown replayed evaluation at that
level is left out, and named.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from modem.agent.handover import ValidationHandover
from modem.report import (
    HEAD_START_COLUMNS,
    head_start_table,
    markdown,
    read_run,
    task_table,
)
from modem.runlog import CsvLog, read_config
from run_logs import found_runs


def bc_validation(run: Path, episodes: int) -> tuple[float, float] | None:
    """The frozen BC policy's (success, return) over ``episodes`` validation layouts: from
    ``validation-bc-<episodes>.json`` in the run, else measured on its checkpoint and saved
    there; None for a run with neither."""
    saved = run / f"validation-bc-{episodes}.json"
    if not saved.is_file():
        if not (run / "checkpoint.pt").is_file():
            return None
        from modem.entry import evaluate_checkpoint

        result = evaluate_checkpoint(run, episodes, layouts="validation", controller="bc")
        saved.write_text(json.dumps(result, indent=1) + "\n")
    result = json.loads(saved.read_text())
    if int(result["episodes"]) != episodes or result.get("layouts") != "validation":
        raise SystemExit(f"{saved} is not {episodes} validation episodes of the BC policy")
    return float(result["success"]), float(result["return"])


class NotReplayable(Exception):
    """A run the replay cannot read (the reason is the message)."""


def replay(
    run: Path, alphas: list[float], bc_episodes: int | None = None, keep: str = "last"
) -> tuple[float, list[dict]]:
    """(BC level, one dict per validated evaluation: step, the two validations, p, the run's
    own evaluation and deployment, and the replayed evaluation per level, None = unknown).
    Raises NotReplayable for a run without validations (or without the BC side asked for)."""
    rows = CsvLog(run / "eval.csv").rows()
    bc_rows = [r for r in rows if r.get("phase") == "bc"]
    validated = [r for r in rows if r.get("validation_planner") not in (None, "")]
    if not bc_rows or not validated:
        raise NotReplayable("no validation columns in eval.csv (handover_validation runs only)")
    bc_level = float(bc_rows[0]["success"])
    saved = read_config(run)
    episodes = saved.handover_validation
    if saved.handover_validation_keep != "last":
        raise NotReplayable("a keep=best run: its evaluations are the kept planner's")
    bc_side = None
    if bc_episodes is not None:
        bc_side = bc_validation(run, bc_episodes)
        if bc_side is None:
            missing = f"validation-bc-{bc_episodes}.json"
            raise NotReplayable(f"no {missing} and no checkpoint to measure it")
    out = []
    for r in validated:
        val = (float(r["validation_planner"]), float(r["validation_bc"]))
        if bc_side is not None:
            val = (val[0], bc_side[0])
        own, own_planner = float(r["success"]), float(r["deployed_planner"]) == 1.0
        measured = ValidationHandover(episodes=episodes, planner=(val[0], 0.0), bc=(val[1], 0.0),
                                      bc_episodes=bc_episodes)  # fmt: skip
        cell = {"step": int(float(r["step"])), "val": val, "own": own, "own_planner": own_planner,
                "p": measured.p_value()}  # fmt: skip
        for alpha in alphas:
            if not replace(measured, alpha=alpha).planner_better():
                cell[alpha] = bc_level
            else:
                cell[alpha] = own if own_planner else None
        out.append(cell)
    if keep == "best":
        for alpha in alphas:
            rule = ValidationHandover(episodes=episodes, alpha=alpha, keep="best",
                                      bc_episodes=bc_episodes)  # fmt: skip
            kept = None  # the kept planner's value (None: unknown)
            for cell in out:
                rule.bc, rule.planner = (cell["val"][1], 0.0), (cell["val"][0], 0.0)
                if rule.consider(cell["step"]):
                    kept = cell["own"] if cell["own_planner"] else None
                cell[alpha] = bc_level if rule.best is None else kept
    return bc_level, out


def replayed_run(run: Path, cells: list[dict], alpha: float):
    """``modem report``'s view of ``run`` with each validated evaluation replaced by its value
    replayed at ``alpha`` (None when one of them is unknown at that level)."""
    read = read_run(run)
    by_step = {c["step"]: c[alpha] for c in cells}
    if read is None or any(v is None for v in by_step.values()):
        return None
    values = [by_step.get(int(s), float(v)) for s, v in zip(read.steps, read.values, strict=True)]
    return replace(read, values=np.array(values, dtype=np.float64))


def by_task(found: list[tuple[Path, list[dict]]], alpha: float) -> str:
    """The per-task tables of ``modem report`` over the runs replayed at ``alpha``."""
    runs, left_out = [], []
    for run, cells in found:
        replayed = replayed_run(run, cells, alpha)
        if replayed is None:
            left_out.append(run)
        else:
            runs.append(replayed)
    named = ", ".join(f"{r.parent.name}/{r.name}" for r in left_out)
    if not runs:
        return f"\nalpha {alpha:g}: no run is known at this level (unknown evaluations: {named})"
    steps = sorted({int(s) for r in runs for s in r.steps})
    columns = ["task", "method", "step", "n", "mean", "ci_low", "ci_high"]
    text = [f"\nreplayed at alpha {alpha:g}, {len(runs)} runs, mean over seeds [95% bootstrap "
            f"CI over seeds]", markdown(task_table(runs, steps), columns),
            "head start (each group against its own seeds' BC level)",
            markdown(head_start_table(runs), HEAD_START_COLUMNS)]  # fmt: skip
    if left_out:
        text.append(f"left out (a replayed evaluation unknown at this level): {named}")
    return "\n".join(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories or folders of them")
    parser.add_argument("--alpha", type=float, nargs="+", default=[1.0, 0.3, 0.2, 0.1, 0.05],
                        help="levels of the test (1: more successes suffice)")  # fmt: skip
    bc_help = "the BC policy's validation on M layouts (handover_validation_bc)"
    parser.add_argument("--bc-episodes", type=int, default=None, metavar="M", help=bc_help)
    parser.add_argument("--keep", choices=["last", "best"], default="last",
                        help="the planner deployed (handover_validation_keep)")  # fmt: skip
    parser.add_argument("--by-task", type=float, default=None, metavar="ALPHA",
                        help="per-task tables of the curves replayed at this level")  # fmt: skip
    args = parser.parse_args(argv)
    if not all(0.0 < a <= 1.0 for a in args.alpha):
        parser.error("use --alpha values in (0, 1]")
    if args.bc_episodes is not None and args.bc_episodes < 1:
        parser.error("use --bc-episodes >= 1")
    if args.by_task is not None and args.by_task not in args.alpha:
        args.alpha.append(args.by_task)
    found = found_runs(args.runs)
    if not found:
        return 2
    results, curves = [], []
    for run in found:
        try:
            result = replay(run, args.alpha, args.bc_episodes, args.keep)
        except NotReplayable as why:
            print(f"{run}: {why}")
            continue
        bc, cells = result
        results.append(result)
        curves.append((run, cells))
        print(f"{run.parent.name}/{run.name}: BC {bc:.2f}")
        for c in cells:
            replayed = " ".join(
                f"{a:g}:{'?' if c[a] is None else f'{c[a]:.2f}'}" for a in args.alpha
            )
            print(f"  {c['step']:>6} validation planner {c['val'][0]:.2f} / BC {c['val'][1]:.2f} "
                  f"p {c['p']:.3f} | own {c['own']:.2f} ({'planner' if c['own_planner'] else 'BC'})"
                  f" | replayed at alpha {replayed}")  # fmt: skip
    if not results:
        return 2
    print(f"\n{len(results)} runs, {sum(len(c) for _, c in results)} validated evaluations")
    print("alpha: below BC / more than 0.10 below / unknown | mean, lowest (replayed - BC) | "
          "mean at the last evaluation (replayed / BC)")  # fmt: skip
    for alpha in args.alpha:
        gaps = [c[alpha] - bc for bc, cells in results for c in cells if c[alpha] is not None]
        unknown = sum(c[alpha] is None for _, cells in results for c in cells)
        last = [(cells[-1][alpha], bc) for bc, cells in results if cells[-1][alpha] is not None]
        print(f"{alpha:g}: {sum(g < -1e-9 for g in gaps)} / {sum(g < -0.10 - 1e-9 for g in gaps)}"
              f" / {unknown} | {np.mean(gaps):+.3f}, {min(gaps):+.2f} | "
              f"{np.mean([v for v, _ in last]):.3f} / {np.mean([b for _, b in last]):.3f}"
              f" over {len(last)} runs")  # fmt: skip
    if args.by_task is not None:
        print(by_task(curves, args.by_task))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
