"""The critic of a run against the values its task allows (issue 11, docs/results.md section 5):
per window of interaction steps, the value loss and the Q of the learned policy's actions, beside
the evaluation success.

    python benchmarks/probes/value_trace.py RUN_DIR... [--window 4000]

Reads each run's train.csv (phase 3; a window is (start, end]) and eval.csv. The Q of the
policy's actions is what the policy loss maximises: the rho-weighted mean of min-Q over the
latent rollout z_0..z_H, read back from ``policy_q_loss`` (``bc_weight`` > 0) or ``policy_loss``
(no BC term). Runs since ``value_clip`` was added also log ``value_mean`` (Q of the replayed
actions) and ``target_mean`` (their TD targets). On a sparse task (Meta-World, Adroit: rewards
-1 or 0 per step) every value lies in [-1/(1-gamma), 0]; a Q above 0 is an overestimate no data
can support, marked ``!``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from modem.agent.losses import LossWeights
from modem.runlog import CsvLog, read_config, run_reward_type
from run_logs import windowed_runs


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _number(row: dict[str, str], key: str) -> float | None:
    try:
        value = float(row.get(key) or "nan")
    except ValueError:
        return None
    return None if math.isnan(value) else value


def trace(run: Path, window: int) -> tuple[list[dict], tuple[float, float] | None]:
    """Rows of (steps, value_loss, q_policy, value_mean, target_mean, success at the window's
    end) for one run, and its task's value range (None for dense rewards)."""
    cfg = read_config(run)
    w = LossWeights()
    weights = sum(w.rho**t for t in range(cfg.horizon + 1))
    # sparse rewards are -1 or 0 per step: a discounted return lies in [-1 / (1 - gamma), 0]
    bounds = (-1.0 / (1.0 - w.gamma), 0.0) if run_reward_type(cfg) == "sparse" else None
    bins: dict[int, dict[str, list[float]]] = {}
    for row in CsvLog(run / "train.csv").rows():
        if row.get("phase") != "interact":
            continue
        b = bins.setdefault(max(int(float(row["step"])) - 1, 0) // window, {})
        for key in ("value_loss", "value_mean", "target_mean"):
            if (value := _number(row, key)) is not None:
                b.setdefault(key, []).append(value)
        loss = _number(row, "policy_q_loss")
        if loss is None and not cfg.bc_weight:
            loss = _number(row, "policy_loss")
        if loss is not None:
            b.setdefault("q_policy", []).append(-loss / weights)
    evals = [(int(float(r["step"])), float(r["success"])) for r in CsvLog(run / "eval.csv").rows()]
    rows = []
    for k in sorted(bins):
        end = (k + 1) * window
        success = [s for step, s in evals if step <= end]
        rows.append({
            "steps": f"{k * window}-{end}",
            **{key: _mean(bins[k].get(key, [])) for key in
               ("value_loss", "q_policy", "value_mean", "target_mean")},
            "success": success[-1] if success else None,
        })  # fmt: skip
    return rows, bounds


def main(argv: list[str] | None = None) -> int:
    args, found = windowed_runs(__doc__, argv)
    if not found:
        return 2
    for run in found:
        rows, bounds = trace(run, args.window)
        where = "" if bounds is None else f"; values allowed: [{bounds[0]:.0f}, {bounds[1]:.0f}]"
        print(f"\n{run}{where}")
        if not rows:
            print("no phase-3 row in train.csv")
            continue
        print("| steps | value loss | Q of the policy's actions | Q of the replayed actions "
              "| TD target | eval success at the end |")  # fmt: skip
        print("|---|---|---|---|---|---|")
        for r in rows:
            cells = []
            for key in ("value_loss", "q_policy", "value_mean", "target_mean"):
                v = r[key]
                above = bounds is not None and v is not None and key != "value_loss" and v > 0
                cells.append("-" if v is None else f"{v:.1f}" + (" !" if above else ""))
            success = "-" if r["success"] is None else f"{r['success']:.2f}"
            print(f"| {r['steps']} | " + " | ".join(cells) + f" | {success} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
