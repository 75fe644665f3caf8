"""The quick preset's rule and ``remedies=anchored`` on one training draw (issue 47).

    python benchmarks/probes/paired_anchored.py sweep task=mw-soccer seed=1,2,3 preset=quick \
        steps=20000 eval_every=2000 launcher=sequential threads=1 name=heldout-paired-20k
    python benchmarks/probes/paired_anchored.py export runs/sweeps/heldout-paired-20k OUT
    modem report OUT runs/sweeps/heldout-paired-20k x=interaction

A validated run (``remedies=validated-best``) trains as ``remedies=anchored`` does, draw for
draw: the bundle's training is anchored's, and validation and evaluation draw from random
streams of their own (tests/test_anchor.py). So the two rules differ only in what evaluation
acts with, and one run can measure both. ``train`` and ``sweep`` are ``modem train`` and
``modem sweep`` (the same arguments; a sweep needs ``launcher=sequential``, which runs its jobs
in this process) with one addition: after each of the run's own evaluations past phase 1, the
agent is evaluated once more as a ``remedies=anchored`` run evaluates (the clock's share of
planner episodes, no validation gate, the training weights, evaluation's stream of that step),
and the row goes to ``<run>/anchored-eval.csv``. Those episodes are not counted in the run's
budget (nothing else in the run changes: tests/test_benchmarks.py checks them against a real
anchored run's evaluations, equal to the digit).

``export SWEEP OUT`` writes each such run's anchored evaluations as a run folder of its own
under OUT (config.yaml: the run's, as ``remedies=anchored``; eval.csv: the run's BC evaluation,
then anchored's; machine.json: the run's; ``paired.txt`` names the run), which ``modem report``
reads beside the validated runs (anchored's total steps are its training steps: it validates
nothing).
"""

from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path

from omegaconf import OmegaConf

from modem.agent.handover import ValidationHandover
from modem.runlog import CsvLog
from modem.runner import eval_episodes, eval_width, summarize
from modem.trainer import Trainer

ANCHORED_LOG = "anchored-eval.csv"
COLUMNS = ["step", "env_step", "phase", "success", "success_ci_low", "success_ci_high",
           "return", "return_ci_low", "return_ci_high", "episodes", "validation_steps",
           "interaction_steps"]  # fmt: skip
# what a validated run sets beside remedies=anchored's settings (config/train.py REMEDIES)
VALIDATION_DEFAULTS = {"handover_validation": 0, "handover_validation_keep": "last",
                       "handover_validation_cost": "full"}  # fmt: skip

_own_evaluate = Trainer.evaluate


def evaluate_both(self: Trainer, step: int, phase: str, *, plan: bool = True) -> dict[str, float]:
    """The run's own evaluation, then (past phase 1, with a validation gate) anchored's."""
    row = _own_evaluate(self, step, phase, plan=plan)
    gate = self.agent.gate
    if plan and phase != "bc" and isinstance(gate, ValidationHandover):
        self.agent.gate = None  # evaluation acts by the clock, as remedies=anchored's does
        try:
            with self.evaluation_streams(step):
                successes, returns, _, _ = eval_episodes(
                    self.agent, self.evaluation_envs, self.cfg, step, self.cfg.eval_episodes,
                    plan=True, log=self.print, width=eval_width(self.cfg),
                )  # fmt: skip
        finally:
            self.agent.gate = gate
        anchored = {"step": step, "env_step": step * self.cfg.action_repeat, "phase": phase,
                    **summarize("success", successes), **summarize("return", returns),
                    "episodes": len(successes), "validation_steps": 0,
                    "interaction_steps": step}  # fmt: skip
        CsvLog(self.run_dir / ANCHORED_LOG).write(anchored)  # as eval.csv is written
        self.print(f"anchored's evaluation at step {step}: success {anchored['success']:.2f}, "
                   f"return {anchored['return']:.1f}")  # fmt: skip
    return row


def export(sweep: Path, out: Path) -> int:
    """Each run under ``sweep`` with anchored evaluations as a run folder under ``out``."""
    runs = sorted(p.parent for p in sweep.rglob(ANCHORED_LOG))
    if not runs:
        print(f"no {ANCHORED_LOG} under {sweep}", file=sys.stderr)
        return 2
    for run in runs:
        bc = [r for r in CsvLog(run / "eval.csv").rows() if r["phase"] == "bc"]
        by_step: dict[int, dict[str, str]] = {}
        for r in CsvLog(run / ANCHORED_LOG).rows():  # rows redone after a resume: the last one
            by_step[int(float(r["step"]))] = r
        cfg = OmegaConf.load(run / "config.yaml")
        cfg.remedies = "anchored"
        for key, value in VALIDATION_DEFAULTS.items():
            if key in cfg:
                cfg[key] = value
        target = out / run.relative_to(sweep)
        target.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, target / "config.yaml")
        with (target / "eval.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            writer.writeheader()
            for r in bc[:1]:
                writer.writerow({**r, "validation_steps": 0, "interaction_steps": 0})
            steps = sorted(by_step)
            writer.writerows(by_step[s] for s in steps)
        if (run / "machine.json").is_file():  # the machine its training ran on
            shutil.copy2(run / "machine.json", target / "machine.json")
        (target / "paired.txt").write_text(
            f"remedies=anchored's evaluations of the training of {run.resolve()}\n"
            "(benchmarks/probes/paired_anchored.py)\n"
        )
        last = by_step[steps[-1]]
        print(f"{target}: {len(steps)} evaluations, to step {steps[-1]} "
              f"(success {float(last['success']):.2f})")  # fmt: skip
    return 0


def main(argv: list[str]) -> int:
    if argv[:1] == ["export"] and len(argv) == 3:
        return export(Path(argv[1]), Path(argv[2]))
    if argv[:1] not in (["train"], ["sweep"]):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "sweep" and "launcher=sequential" not in argv:
        print("sweep: add launcher=sequential (the jobs must run in this process)",
              file=sys.stderr)  # fmt: skip
        return 2
    from modem.cli import main as modem_main

    Trainer.evaluate = evaluate_both  # type: ignore[method-assign]
    return modem_main(argv)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
