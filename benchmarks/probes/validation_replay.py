"""What evaluation would have acted with under another level of deploy-by-validation's test,
replayed over finished ``handover_validation`` runs (issue 11, docs/results.md section 5).

    python benchmarks/probes/validation_replay.py RUN_DIR... [--alpha 1 0.3 0.2 0.1 0.05]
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

``--rule SPEC... [--against DIR...] [--total-steps T...] [--detail]`` (issue 47) replays
cheaper validation schedules over keep=best runs (``remedies=validated-best``; a retest run and
a second run of one task and seed are left out): per rule (``Rule``: futility curtailment,
a two-stage pilot, validating every k-th evaluation or from a step on, a screen on the
planner's training episodes, joined by ``+``; ``full`` is today's rule, and its replay must
give each run's own deployments) and per run length, the expected validation episodes and
steps (the BC policy's 20 at the rule's first validation) and their ratio to training; then
per task the replayed mean over seeds on the total-steps axis (training + validation so far,
an evaluation's validation counted before it; the value at a budget is the last evaluation
within it, the BC policy before any) against ``--against``'s runs at the same total (theirs
= training), the lowest mean against BC at any evaluation, and the means over the held-out
tasks and all tasks. Only the 20-episode counts are logged, so where a rule stops a
validation early its episode order is taken as random (the successes after n of 20
hypergeometric given the count): futility curtailment then decides as the full validation
does (its cost is an expectation), a pilot may stop one the full validation would have
deployed (the paths that opens are followed with their probabilities, and the costs and
values are expectations, placed on the axis at their expected totals). A kept snapshot's
value is the run's own evaluation where the run deployed that snapshot there (exact), its
mean evaluation elsewhere (approximate: another draw of its planning noise), or, for a
snapshot the run never deployed, its validation rate (unknown: that overstates it); the
shares of each are printed.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from math import comb
from pathlib import Path

import numpy as np

from modem.agent.handover import ValidationHandover, planner_p_value
from modem.agent.planner import linear_schedule
from modem.config.retired import used_retired
from modem.report import (
    HEAD_START_COLUMNS,
    Run,
    head_start_table,
    markdown,
    read_run,
    run_dirs,
    task_table,
    value_at,
)
from modem.runlog import CsvLog, read_config, saved_config
from run_logs import found_runs


@dataclass
class ReplayedRule(ValidationHandover):
    """The agent's rule on success counts, with the BC side over ``bc_episodes`` layouts (None:
    N), as the retired ``handover_validation_bc`` validated it."""

    bc_episodes: int | None = None

    def _p(self, record: tuple[float, float], episodes: int, std: float) -> float:
        assert self.bc is not None
        return planner_p_value(record[0], self.bc[0], episodes, self.bc_episodes or self.episodes)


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
    saved = read_config(run, retired="drop")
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
        measured = ReplayedRule(episodes=episodes, planner=(val[0], 0.0), bc=(val[1], 0.0),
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
            rule = ReplayedRule(episodes=episodes, alpha=alpha, keep="best",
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


# --- what validation costs, and cheaper rules (issue 47) -------------------------------------

HELD_OUT = ("mw-door-unlock", "mw-lever-pull", "mw-soccer", "mw-sweep-into", "mw-hammer",
            "mw-door-open", "mw-door-lock", "mw-plate-slide", "mw-reach-wall", "mw-coffee-pull",
            "mw-sweep")  # fmt: skip
TRAINING_KEYS = ("updates_per_step", "mix_steps", "eval_every", "bc_updates", "demos", "obs")


@dataclass
class Rule:
    """A deploy rule's validation schedule (``--rule``), replayed over keep=best runs: which
    evaluations validate (``every`` k-th of those at or after step ``start``; ``screen``: only
    where the planner's last ``screen`` training episodes succeeded at least as often as the
    BC policy's, ``screen_on="train"``, or as its validation, ``"validation"``, plus
    ``screen_margin``) and how a validation stops early (``futility``: in batches of that
    many, once even all remaining successes cannot deploy the planner; ``pilot``: after that
    many episodes, unless their success rate is above the BC policy's validation rate plus
    ``pilot_margin``). Spec: terms joined by ``+``, e.g. ``futility:5``, ``pilot:10``,
    ``pilot:10:-0.1``, ``every:2``, ``from:3000``, ``screen:5``, ``screenv:5:-0.1``, or
    ``full`` (today's rule)."""

    name: str = "full"
    futility: int | None = None
    pilot: int | None = None
    pilot_margin: float = 0.0
    every: int = 1
    start: int = 0
    screen: int | None = None
    screen_on: str = "train"
    screen_margin: float = 0.0

    @classmethod
    def parse(cls, spec: str, episodes: int = 20) -> Rule:
        rule = cls(name=spec)
        for term in spec.split("+"):
            key, *vals = term.split(":")
            try:
                if key == "full" and not vals:
                    continue
                if key == "futility" and len(vals) == 1:
                    rule.futility = int(vals[0])
                elif key == "pilot" and len(vals) in (1, 2):
                    rule.pilot = int(vals[0])
                    rule.pilot_margin = float(vals[1]) if len(vals) == 2 else 0.0
                elif key == "every" and len(vals) == 1:
                    rule.every = int(vals[0])
                elif key == "from" and len(vals) == 1:
                    rule.start = int(vals[0])
                elif key in ("screen", "screenv") and len(vals) in (1, 2):
                    rule.screen = int(vals[0])
                    rule.screen_on = "train" if key == "screen" else "validation"
                    rule.screen_margin = float(vals[1]) if len(vals) == 2 else 0.0
                else:
                    raise ValueError
            except ValueError:
                raise SystemExit(f"--rule {spec}: cannot read {term!r}") from None
        if rule.futility is not None and not 1 <= rule.futility <= episodes:
            raise SystemExit(f"--rule {spec}: futility batches in 1..{episodes}")
        if rule.pilot is not None and not 1 <= rule.pilot < episodes:
            raise SystemExit(f"--rule {spec}: pilot episodes in 1..{episodes - 1}")
        if rule.every < 1 or (rule.screen is not None and rule.screen < 1):
            raise SystemExit(f"--rule {spec}: every and screen take k >= 1")
        return rule


@dataclass
class Validated:
    """A finished keep=best run (``remedies=validated-best``), read for the cost replay."""

    path: Path
    task: str
    seed: int
    steps: int  # the run's training steps (its ``steps`` setting)
    length: int  # interaction steps per episode
    episodes: int  # validation episodes per side
    bc_level: float  # the BC policy's evaluation (the value wherever BC is deployed)
    bc_count: int  # its validation successes (of ``episodes``)
    evals: list[dict]  # per validated evaluation: step, count, own, deployed (snapshot step)
    planner_train: list[tuple[int, float]]  # phase 3 training episodes (step, success)
    bc_train: list[tuple[int, float]]
    config: dict


def read_validated(run: Path) -> Validated:
    """A keep=best run's validations, evaluations and training episodes (NotReplayable for
    any other run)."""
    saved = read_config(run, retired="drop")
    if saved.handover_validation_keep != "best" or not saved.handover_validation:
        raise NotReplayable("not a keep=best validated run")
    retired = used_retired(saved_config(run))  # e.g. retest: its snapshot validated again
    if retired:
        raise NotReplayable(f"a run of retired settings ({', '.join(retired)})")
    read = read_run(run)
    rows = CsvLog(run / "eval.csv").rows()
    bc_rows = [r for r in rows if r.get("phase") == "bc"]
    n = int(saved.handover_validation)
    evals = []
    for r in rows:
        if r.get("validation_planner") in (None, ""):
            continue
        deployed = float(r["deployed_planner"]) == 1.0
        count = round(float(r["validation_planner"]) * n)
        kept = int(float(r["deployed_step"])) if deployed else None
        evals.append(dict(step=int(float(r["step"])), count=count, own=float(r["success"]),
                          deployed=kept))  # fmt: skip
    if not bc_rows or not evals or read is None:
        raise NotReplayable("no validation columns in eval.csv")
    planner, bc = [], []
    train = run / "train.csv"
    for r in CsvLog(train).rows() if train.is_file() else []:
        if r.get("bc_episode") in (None, "") or r.get("episode_success") in (None, ""):
            continue
        (bc if float(r["bc_episode"]) == 1.0 else planner).append(
            (int(float(r["step"])), float(r["episode_success"])))  # fmt: skip
    from modem.budget import episode_length_of

    bc_count = next(round(float(r["validation_bc"]) * n) for r in rows
                    if r.get("validation_bc") not in (None, ""))  # fmt: skip
    length = episode_length_of(read.task) or 100
    return Validated(run, read.task, read.seed, int(saved.steps), length,
                     n, float(bc_rows[0]["success"]), bc_count, evals, planner, bc,
                     read.config)  # fmt: skip


def needed(bc_count: int, best: int | None, episodes: int, alpha: float) -> int:
    """The fewest planner successes (of ``episodes``) that deploy it: more than the BC
    policy's and ahead at ``alpha``, and at least the kept snapshot's; episodes + 1 where none
    does."""
    for k in range(bc_count + 1, episodes + 1):
        if best is not None and k < best:
            continue
        if planner_p_value(k / episodes, bc_count / episodes, episodes) <= alpha:
            return k
    return episodes + 1


def sequential(count: int, need: int, rule: Rule, bc_count: int, episodes: int
               ) -> tuple[float, float]:  # fmt: skip
    """(expected planner episodes, P(the pilot stops it)) of one validation whose full run has
    ``count`` successes, its order random (the successes after n episodes hypergeometric)."""
    if rule.futility is not None and need > episodes:
        return 0.0, 0.0  # nothing can deploy it: no episode is run
    checks = set()
    if rule.futility is not None:
        checks.update(range(rule.futility, episodes, rule.futility))
    if rule.pilot is not None:
        checks.add(rule.pilot)
    dist, n, cost, pilot_stop = {0: 1.0}, 0, 0.0, 0.0
    for nxt in [*sorted(checks), episodes]:
        d, left = nxt - n, episodes - n
        cost += d * sum(dist.values())
        new: dict[int, float] = {}
        for x, p in dist.items():
            s = count - x
            for y in range(max(0, d - (left - s)), min(d, s) + 1):
                q = comb(s, y) * comb(left - s, d - y) / comb(left, d)
                new[x + y] = new.get(x + y, 0.0) + p * q
        dist, n = new, nxt
        if n == episodes:
            break
        for x in list(dist):
            if rule.futility is not None and n - x >= episodes + 1 - need:
                del dist[x]  # futile (the full validation would not deploy it either)
            elif n == rule.pilot and x / n <= bc_count / episodes + rule.pilot_margin + 1e-9:
                pilot_stop += dist.pop(x)
    return cost, pilot_stop


def validates(run: Validated, rule: Rule, index: int) -> bool:
    """Whether ``rule`` validates at the run's ``index``-th validated evaluation."""
    step = run.evals[index]["step"]
    on = [i for i, e in enumerate(run.evals) if e["step"] >= rule.start]
    if index not in on or on.index(index) % rule.every:
        return False
    if rule.screen is None:
        return True
    planner = [s for t, s in run.planner_train if t <= step][-rule.screen :]
    if not planner:
        return False
    if rule.screen_on == "validation":
        ref = run.bc_count / run.episodes
    else:
        bc = [s for t, s in run.bc_train if t <= step][-rule.screen :]
        ref = float(np.mean(bc)) if bc else run.bc_count / run.episodes
    return float(np.mean(planner)) >= ref + rule.screen_margin - 1e-9


def snapshot_value(run: Validated, index: int, snapshot: int | None) -> tuple[float, str]:
    """The value of deploying ``snapshot`` (a step; None: the BC policy) at the run's
    ``index``-th evaluation and how it is known: "exact" (the BC level, or the run deployed
    that snapshot there), "approx" (the run's mean evaluation of that snapshot at its other
    evaluations: another draw of its planning noise) or "unknown" (the run never deployed it:
    its validation stands in, which overstates it)."""
    if snapshot is None:
        return run.bc_level, "exact"
    if run.evals[index]["deployed"] == snapshot:
        return run.evals[index]["own"], "exact"
    seen = [e["own"] for e in run.evals if e["deployed"] == snapshot]
    if seen:
        return float(np.mean(seen)), "approx"
    count = next(e["count"] for e in run.evals if e["step"] == snapshot)
    return count / run.episodes, "unknown"


def cost_replay(run: Validated, rule: Rule, alpha: float) -> list[dict]:
    """Per validated evaluation of ``run`` under ``rule``: expected validation episodes
    (planner and BC, this evaluation's), the expected replayed value, the probability mass of
    its approximate and unknown parts, and P(the deployed controller differs from the full
    rule's). The paths a pilot's misses open are followed with their probabilities."""
    n = run.episodes
    paths = {(None, None, False): 1.0}  # (kept count, kept step, BC measured) -> probability
    full: tuple[int | None, int | None] = (None, None)
    out = []
    for i, e in enumerate(run.evals):
        need_full = needed(run.bc_count, full[0], n, alpha)
        if e["count"] >= need_full:
            full = (e["count"], e["step"])
        on = validates(run, rule, i)
        cell = dict(step=e["step"], planner=0.0, bc=0.0, value=0.0, approx=0.0, unknown=0.0,
                    differs=0.0, full=full[1], own=e["own"],
                    run_deployed=e["deployed"])  # fmt: skip
        new: dict[tuple, float] = {}
        for (kept, kept_step, measured), p in paths.items():
            branches = [((kept, kept_step), 1.0)]
            if on:
                if not measured:
                    cell["bc"] += p * n
                need = needed(run.bc_count, kept, n, alpha)
                cost, stop = sequential(e["count"], need, rule, run.bc_count, n)
                cell["planner"] += p * cost
                if e["count"] >= need:
                    branches = [((e["count"], e["step"]), 1.0 - stop), ((kept, kept_step), stop)]
            for (k, s), q in branches:
                if q > 0:
                    key = (k, s, measured or on)
                    new[key] = new.get(key, 0.0) + p * q
        paths = new
        for (_, kept_step, _), p in paths.items():
            value, how = snapshot_value(run, i, kept_step)
            cell["value"] += p * value
            cell["approx"] += p * (how == "approx")
            cell["unknown"] += p * (how == "unknown")
            cell["differs"] += p * (kept_step != full[1])
        out.append(cell)
    return out


def check_full(run: Validated, cells: list[dict]) -> list[int]:
    """The steps where the full rule's replayed deployment is not the run's own (none
    expected: a check on the reading)."""
    return [c["step"] for c in cells if c["full"] != c["run_deployed"]]


def on_total_axis(run: Validated, cells: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(total steps, value) per evaluation: training steps plus the expected validation steps
    so far, an evaluation's validation counted before it."""
    spent = np.cumsum([(c["planner"] + c["bc"]) * run.length for c in cells])
    return np.array([c["step"] for c in cells]) + spent, np.array([c["value"] for c in cells])


def value_at_total(totals: np.ndarray, values: np.ndarray, bc: float, budget: float) -> float:
    """What a run deploys with ``budget`` steps spent: its last evaluation within it (the BC
    policy before its first)."""
    within = np.flatnonzero(totals <= budget + 1e-6)
    return float(values[within[-1]]) if len(within) else bc


def cost_report(found: list[Path], against: list[Path], rules: list[str], alpha: float,
                budgets: list[int] | None, detail: bool, estimate: bool = False
                ) -> int:  # fmt: skip
    """``--rule``: per rule and per run length, validation's cost and the replayed curves on
    the total-steps axis against ``against``'s runs (their total: their training)."""
    runs, left_out = [], []
    for path in found:
        try:
            runs.append(read_validated(path))
        except NotReplayable as why:
            left_out.append(f"{path.parent.name}/{path.name} ({why})")
    seen: dict[tuple, Path] = {}
    for run in list(runs):  # a rerun of one (task, seed, steps) counts once in the means
        key = (run.task, run.seed, run.steps)
        if key in seen:
            runs.remove(run)
            left_out.append(f"{run.path.parent.name}/{run.path.name} (a second run of "
                            f"{seen[key].parent.name}/{seen[key].name})")  # fmt: skip
        seen.setdefault(key, run.path)
    if left_out:
        print(f"left out {len(left_out)}: {'; '.join(left_out)}")
    if not runs:
        return 2
    if estimate:  # the validated runs' own anchored estimate instead of --against's runs
        baseline = [anchored_estimate(r) for r in runs]
        print(
            "baseline: remedies=anchored estimated from the validated runs (p(step) x "
            "validation_planner + (1 - p) x BC; anchored_estimate)"
        )
    else:
        baseline = [r for p in against if (r := read_run(p)) is not None and r.bc_value is not None]
    lengths = sorted({r.steps for r in runs})
    for rule_spec in rules:
        rule = Rule.parse(rule_spec, runs[0].episodes)
        print(f"\n## rule {rule.name} (alpha {alpha:g})")
        replayed = {}
        for run in runs:
            cells = cost_replay(run, rule, alpha)
            if bad := check_full(run, cells):
                print(f"  {run.path.name}: the full rule's replay misses the run's own at {bad}")
            replayed[run.path] = cells
            if detail:
                print(f"{run.path.parent.name}/{run.path.name}: BC {run.bc_level:.2f} "
                      f"(validation {run.bc_count}/{run.episodes})")  # fmt: skip
                totals, _ = on_total_axis(run, cells)
                for c, t in zip(cells, totals, strict=True):
                    print(f"  {c['step']:>6} total {t:>8.0f} | planner {c['planner']:5.2f} + BC "
                          f"{c['bc']:4.1f} episodes | value {c['value']:.2f} (own {c['own']:.2f})"
                          f" differs {c['differs']:.2f} approx {c['approx']:.2f} unknown "
                          f"{c['unknown']:.2f}")  # fmt: skip
        for length in lengths:
            group = [r for r in runs if r.steps == length]
            print(cost_summary(group, replayed, length))
            print(axis_tables(group, replayed, baseline, budgets))
    return 0


def cost_summary(group: list[Validated], replayed: dict, length: int) -> str:
    """Validation's expected episodes, steps and ratio to training, and how often the
    deployed controller differs from the full rule's, over ``group``."""
    episodes = [sum(c["planner"] + c["bc"] for c in replayed[r.path]) for r in group]
    steps = [e * r.length for e, r in zip(episodes, group, strict=True)]
    cells = [c for r in group for c in replayed[r.path]]
    differs = [c["differs"] for c in cells]
    ends = [on_total_axis(r, replayed[r.path])[0][-1] for r in group]
    return (f"\n{length}-step runs: {len(group)} | validation per run {np.mean(episodes):.1f} "
            f"episodes (min {min(episodes):.1f}, max {max(episodes):.1f}), {np.mean(steps):,.0f} "
            f"steps, {np.mean(steps) / length:.2f} x training | evaluations deploying another "
            f"controller than the full rule: {np.mean(differs):.3f} (expected share), approx "
            f"{np.mean([c['approx'] for c in cells]):.3f}, unknown "
            f"{np.mean([c['unknown'] for c in cells]):.3f} | total at the last evaluation "
            f"{np.mean(ends):,.0f}")  # fmt: skip


def axis_tables(group: list[Validated], replayed: dict, baseline: list, budgets: list[int] | None
                ) -> str:  # fmt: skip
    """Per task: the replayed mean over seeds at each total budget (and at the runs' own end)
    against the baseline's at the same total, and the lowest mean (over the evaluations every
    seed has) minus BC; then the means over the held-out tasks both have. At a budget the
    baseline is its runs that reach it, those that train as the validated runs where there are
    any (a cell marked ``(n*)``: n baseline runs that train otherwise; ``(n)``: n seeds)."""
    if budgets is None:
        budgets = sorted({int(s) for b in baseline for s in b.steps}) or [
            1000 * i for i in range(1, 7)
        ]
    columns = ["task", "n", "bc", *map(str, budgets), "end", "lowest_vs_bc", "lowest_step",
               "base_lowest_vs_bc", "unknown"]  # fmt: skip
    rows, held = [], {c: ([], [], []) for c in columns}  # per column: mine, theirs, n seeds
    every = {c: ([], [], []) for c in columns}  # the same over all tasks
    tasks = sorted({r.task for r in group})
    for task in tasks:
        members = [r for r in group if r.task == task]
        bc = float(np.mean([r.bc_level for r in members]))
        steps = sorted(set.intersection(*({c["step"] for c in replayed[r.path]} for r in members)))
        means = [np.mean([next(c["value"] for c in replayed[r.path] if c["step"] == s)
                          for r in members]) for s in steps]  # fmt: skip
        lowest = int(np.argmin(means))
        row = dict(task=task, n=len(members), bc=bc, lowest_vs_bc=means[lowest] - bc,
                   lowest_step=steps[lowest],
                   unknown=max(c["unknown"] for r in members for c in replayed[r.path]),
                   base_lowest_vs_bc=None)  # fmt: skip
        alike = ([b for b in baseline if b.task == task and trains_alike(members[0], b)]
                 or [b for b in baseline if b.task == task
                     and b.config["steps"] == members[0].steps])  # fmt: skip
        if alike:
            base_steps = sorted(set.intersection(*(set(map(int, b.steps)) for b in alike)))
            base_means = [np.mean([value_at(b, s) for b in alike]) for s in base_steps]
            row["base_lowest_vs_bc"] = min(base_means) - float(np.mean([b.bc_value for b in alike]))
        ends = [on_total_axis(r, replayed[r.path])[0][-1] for r in members]
        for column, budget in [*((str(b), b) for b in budgets), ("end", float(np.mean(ends)))]:
            if column == "end":  # each run's last evaluation, at its own total
                mine = np.mean([replayed[r.path][-1]["value"] for r in members])
            else:
                mine = np.mean([value_at_total(*on_total_axis(r, replayed[r.path]), r.bc_level,
                                               budget) for r in members])  # fmt: skip
            row[column] = f"{mine:.2f}" + (f" @{budget:,.0f}" if column == "end" else "")
            reach = [b for b in baseline if b.task == task and b.steps[-1] >= budget - 1e-6]
            base = (
                [b for b in reach if trains_alike(members[0], b)]
                or [b for b in reach if b.config["steps"] == members[0].steps]
                or reach
            )
            if not base:
                continue
            theirs = np.mean([value_at_total(b.steps, b.values, b.bc_value, budget)
                              for b in base])  # fmt: skip
            mark = "" if trains_alike(members[0], base[0]) else "*"
            note = f" ({len(base)}{mark})" if mark or len(base) != len(members) else ""
            row[column] += f" / {theirs:.2f}{note}"
            for pools in (held[column], every[column]) if task in HELD_OUT else (every[column],):
                for pool, value in zip(pools, (mine, theirs, len(base)), strict=True):
                    pool.append(value)
        rows.append(row)
    header = ("at total steps (training + validation so far): replayed mean over seeds / the "
              "baseline's (total = training)")  # fmt: skip
    lines = [header, markdown(rows, columns)]
    for pools, least, name in ((held, 1, "held-out"), (held, 3, "held-out"), (every, 1, "all")):
        parts = []
        for column in [*map(str, budgets), "end"]:
            mine, theirs, n = pools[column]
            keep = [i for i, k in enumerate(n) if k >= least]
            if keep:
                parts.append(f"{column}: {np.mean([mine[i] for i in keep]):.3f} / "
                             f"{np.mean([theirs[i] for i in keep]):.3f} [{len(keep)}]")  # fmt: skip
        lines.append(f"{name} mean over the tasks with >= {least} baseline seeds [tasks], "
                     f"replayed / baseline: {' | '.join(parts) or 'none'}")  # fmt: skip
    worst = min(rows, key=lambda r: r["lowest_vs_bc"])
    based = [r for r in rows if r["base_lowest_vs_bc"] is not None]
    base_worst = min(based, key=lambda r: r["base_lowest_vs_bc"]) if based else None
    lines.append(f"lowest mean over seeds - BC at any evaluation: replayed "
                 f"{worst['lowest_vs_bc']:+.3f} ({worst['task']} at {worst['lowest_step']}; tasks "
                 f"below -0.05: {sum(r['lowest_vs_bc'] < -0.05 - 1e-9 for r in rows)} of "
                 f"{len(rows)})" + (f", baseline {base_worst['base_lowest_vs_bc']:+.3f} "
                                    f"({base_worst['task']})" if base_worst else ""))  # fmt: skip
    return "\n".join([*lines, *training_differences(group, baseline)])


def anchored_estimate(run: Validated) -> Run:
    """``--anchored-estimate``: what ``remedies=anchored`` trained alike would evaluate, read
    from a keep=best run (whose training is anchored's: the bundle's clock, its updates per
    step). Anchored's evaluation acts, episode by episode, with the planner with the clock's
    probability p(step) and with the BC side otherwise; the run's validation of the planner at
    that step (``validation_planner``: the latest planner, noise-free, on N fresh layouts) is
    an unbiased estimate of the planner's share, and the BC level of the other's, so the
    estimate is p * validation_planner + (1 - p) * BC. Approximate: anchored's BC-side
    episodes are the BC-centred planner's with IBRL's choice, not the frozen policy alone,
    and N validation episodes are another draw than the evaluation's (same expectation)."""
    mix_start = int(run.config["seed_steps"])
    mix_steps = int(run.config.get("mix_steps") or max(1, run.steps - mix_start))
    steps, values = [], []
    for e in run.evals:
        p = linear_schedule(0.0, 1.0, mix_steps, e["step"] - mix_start)  # training's clock
        steps.append(e["step"])
        values.append(p * e["count"] / run.episodes + (1.0 - p) * run.bc_level)
    return Run(path=run.path, task=run.task, suite="", algo="modem", seed=run.seed,
               config={**run.config, "remedies": "anchored (estimated)"}, metric="success",
               steps=np.array(steps, dtype=float), values=np.array(values),
               bc_value=run.bc_level)  # fmt: skip


def trains_alike(run: Validated, base) -> bool:
    """Whether a baseline run trains with the validated run's settings (TRAINING_KEYS)."""
    return all(str(run.config.get(k)) == str(base.config.get(k)) for k in TRAINING_KEYS)


def training_differences(group: list[Validated], baseline: list) -> list[str]:
    """One line: the settings in which the baseline runs that train otherwise than the
    validated runs of their task differ (the cells marked ``*``)."""
    diff: dict[str, set[str]] = {}
    for run in group:
        for base in baseline:
            if base.task == run.task and not trains_alike(run, base):
                for k in TRAINING_KEYS:
                    if str(run.config.get(k)) != str(base.config.get(k)):
                        diff.setdefault(k, set()).add(
                            f"{run.config.get(k)} vs {base.config.get(k)}"
                        )
    if not diff:
        return []
    return [
        "* trains otherwise (validated vs baseline): "
        + "; ".join(f"{k} {', '.join(sorted(v))}" for k, v in sorted(diff.items()))
    ]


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
    parser.add_argument("--rule", nargs="+", default=None, metavar="SPEC",
                        help="validation cost and total-steps replay of these rules over "
                        "keep=best runs (Rule: full, futility:B, pilot:N[:M], every:K, from:S, "
                        "screen:W[:M], screenv:W[:M], joined by +)")  # fmt: skip
    parser.add_argument(
        "--against",
        nargs="*",
        type=Path,
        default=[],
        help="--rule: baseline runs (e.g. remedies=anchored), total = training",
    )
    parser.add_argument("--total-steps", type=int, nargs="+", default=None, metavar="T",
                        help="--rule: the total-steps budgets compared (default: the baseline's "
                        "evaluation steps)")  # fmt: skip
    parser.add_argument("--detail", action="store_true", help="--rule: every run's evaluations")
    parser.add_argument("--anchored-estimate", action="store_true",
                        help="--rule: the baseline is remedies=anchored estimated from the "
                        "validated runs' own planner validations (anchored_estimate)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.rule is not None:
        found = found_runs(args.runs)
        against = [d for p in args.against for d in run_dirs(p)]
        if not found:
            return 2
        return cost_report(found, against, args.rule, args.alpha[0] if len(args.alpha) == 1
                           else 0.2, args.total_steps, args.detail,
                           args.anchored_estimate)  # fmt: skip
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
