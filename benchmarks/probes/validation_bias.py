"""How optimistic the deployed planner's validation is (issue 11, docs/results.md section 5):
its validation minus its evaluation, over the evaluations that deployed a planner.

    python benchmarks/probes/validation_bias.py RUN_DIR_OR_SWEEP... [--after STEP]

Reads eval.csv of ``handover_validation`` runs. Per folder given, over every evaluation
after ``--after`` (default 0) that acted with a planner (``deployed_planner`` = 1), prints
the mean of the deployed planner's validation minus the evaluation's success
(``deployed_validation``, the kept snapshot's, with ``handover_validation_keep=best`` and,
with ``handover_validation_retest``, its pooled record; else ``validation_planner``), and
the same for the current planner's validation (``validation_planner``). Where the first is
well above 0 the deployed record overstates the planner: with keep=best, the best of several
noisy validations (the winner's curse).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from modem.runlog import CsvLog
from run_logs import found_runs


def number(value: str | None) -> float:
    try:
        return float(value) if value not in (None, "") else math.nan
    except ValueError:
        return math.nan


def biases(run: Path, after: int) -> list[tuple[float, float]]:
    """(deployed validation - success, current planner's validation - success) at each
    evaluation of ``run`` after step ``after`` that deployed a planner."""
    out = []
    for r in CsvLog(run / "eval.csv").rows():
        if number(r.get("deployed_planner")) != 1.0 or int(float(r["step"])) <= after:
            continue
        success, current = number(r.get("success")), number(r.get("validation_planner"))
        deployed = number(r.get("deployed_validation"))
        deployed = current if math.isnan(deployed) else deployed  # keep=last: the current one
        if not math.isnan(success) and not math.isnan(deployed):
            out.append((deployed - success, current - success))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories or folders of them")
    parser.add_argument("--after", type=int, default=0, help="only evaluations after this step")
    args = parser.parse_args(argv)
    if args.after < 0:
        parser.error(f"--after {args.after}: use a step >= 0")
    print("| folder | runs | evaluations with a planner | deployed validation - eval | "
          "current planner's validation - eval |")  # fmt: skip
    print("|---|---|---|---|---|")
    status = 0
    for folder in args.runs:
        found = found_runs([folder])
        if not found:
            status = 2
            continue
        pairs = [p for run in found for p in biases(run, args.after)]
        if not pairs:
            print(f"| {folder} | {len(found)} | 0 | - | - |")
            continue
        deployed = sum(p[0] for p in pairs) / len(pairs)
        current = sum(p[1] for p in pairs) / len(pairs)
        print(f"| {folder} | {len(found)} | {len(pairs)} | {deployed:+.3f} | {current:+.3f} |")
    return status


if __name__ == "__main__":
    sys.exit(main())
