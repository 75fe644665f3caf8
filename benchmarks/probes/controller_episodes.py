"""Which controller does better in a run's training episodes (issue 11, docs/results.md
section 5): the BC controller or the learned planner, per window of interaction steps.

    python benchmarks/probes/controller_episodes.py RUN_DIR... [--window 4000]

For runs whose handover draws one controller per episode (``remedies=anchored``:
``mix_unit=episode``), reads each run's train.csv and prints, per window, the success rate
and count of the phase-3 training episodes each controller acted (training noise included;
``modem.report.controller_episodes``), and, for ``handover_evidence=true`` runs, the rule's
P(the planner is better) at the window's end. Where the planner's rate passes the BC controller's
long before the schedule hands over, the clock is slower than the evidence
(``handover_evidence=true``); where it never does, the handover costs success.
"""

from __future__ import annotations

import sys

from modem.report import controller_episodes
from run_logs import windowed_runs


def main(argv: list[str] | None = None) -> int:
    args, found = windowed_runs(__doc__, argv)
    if not found:
        return 2

    def rate(value: float | None, n: int) -> str:
        return "-" if value is None else f"{value:.2f} ({n})"

    for run in found:
        rows = controller_episodes(run, args.window)
        print(f"\n{run}")
        if not rows:
            print("no phase-3 episode with its controller logged (mix_unit=episode runs only)")
            continue
        evidence = any(r["p_end"] is not None for r in rows)
        head = "| steps | BC controller: success (episodes) | planner: success (episodes) |"
        print(head + (" p(planner better) at the end |" if evidence else ""))
        print("|---|---|---|" + ("---|" if evidence else ""))
        for r in rows:
            bc, planner = (rate(r["bc_success"], r["bc_episodes"]),
                           rate(r["planner_success"], r["planner_episodes"]))  # fmt: skip
            p = "" if not evidence else " - |" if r["p_end"] is None else f" {r['p_end']:.2f} |"
            print(f"| {r['steps']} | {bc} | {planner} |{p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
