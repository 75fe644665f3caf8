"""A run's interaction budget: the environment steps taken by training, by validation and by
evaluation, counted separately (issue 47).

A sample-efficiency figure counts ``interaction_steps`` = training + validation. Validation
episodes (``handover_validation``) are episodes in the environment (on a robot, real ones) that
choose the controller a run deploys, so they are part of what the method costs; the reported
evaluation's episodes measure the run and are not (they are counted, as ``eval_steps``, and
never change training). All three are interaction steps, the unit of ``step``: one per agent
decision (``env_step`` = ``step`` x ``action_repeat``).

Each eval.csv row holds ``step`` (training steps, seeding included), and, counted so far with
this evaluation's own episodes included, ``validation_steps``, ``eval_steps`` and
``interaction_steps``. A validation runs right before the evaluation it chooses the controller
for, so its steps are in that row. Runs made before these columns are read with their
validation counted from their validation columns (:func:`budget_rows`): each evaluation row
with a ``validation_planner`` value ran ``handover_validation`` planner episodes, the first of
them also the BC policy's (N, or what the run's config says: modem.config.retired), a
``retest_kept`` value N more; every episode the task's full length (episodes end early only
when the simulator diverges, which those runs logged as rare).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

STEP_COLUMNS = ("validation_steps", "eval_steps", "interaction_steps")
# modem report x=: the x-axis of tables and curves
AXES = {
    "interaction": "interaction steps (training + validation)",
    "train": "training steps",
}


def check_axis(x: str) -> None:
    """Refuse an ``x`` that is not one of AXES, naming the allowed ones."""
    if x not in AXES:
        from modem.errors import ModemUserError

        raise ModemUserError(f"x={x!r} is not an axis; use one of {', '.join(AXES)}")


def _cell(row: dict[str, str], key: str) -> float | None:
    """A CSV cell as a number; None where it is missing, empty or NaN."""
    try:
        x = float(row[key])
    except (KeyError, TypeError, ValueError):
        return None
    return None if math.isnan(x) else x


def episode_length_of(task: str, run_dir: Path | None = None) -> int | None:
    """A task's interaction steps per episode: a benchmark task's from its name (no suite is
    imported: archived runs are read without them), a ``gym:`` task's from its run's first
    training episode (train.csv: the step at which the first episode row was logged); None
    where neither tells."""
    from modem.envs.registry import ParsedTask, default_episode_length
    from modem.suites import suite_of

    suite = suite_of(task)
    length = default_episode_length(ParsedTask(suite, task, task.removeprefix("adroit-")))
    if length is not None or run_dir is None:
        return length
    from modem.runlog import CsvLog

    for row in CsvLog(run_dir / "train.csv").rows():
        if row.get("phase") in ("seed", "interact") and _cell(row, "step"):
            return int(_cell(row, "step") or 0)
    return None


def validation_episodes_of(
    rows: list[dict[str, str]], cfg: Any, bc_episodes: int | None = None
) -> list[int]:
    """Per eval.csv row, the validation episodes run right before it, read from its validation
    columns, ``cfg`` (the run's TrainConfig) and ``bc_episodes`` (the BC policy's, None: the
    planner's N): for runs made before eval.csv counted them."""
    planner = int(getattr(cfg, "handover_validation", 0) or 0)
    bc = bc_episodes or planner
    out, seen_bc = [], False
    for row in rows:
        if row.get("phase") == "bc" or _cell(row, "validation_planner") is None:
            out.append(0)
            continue
        episodes = planner
        if not seen_bc:  # the frozen BC policy is validated once, at the first validation
            episodes += bc
            seen_bc = True
        if _cell(row, "retest_kept") is not None:  # the kept snapshot validated again
            episodes += planner
        out.append(episodes)
    return out


def budget_rows(
    rows: list[dict[str, str]],
    cfg: Any,
    episode_length: int | None,
    bc_episodes: int | None = None,
) -> list[dict[str, int]]:
    """Per eval.csv row: ``train_steps`` (its ``step``), ``validation_steps``, ``eval_steps`` and
    ``interaction_steps`` so far. A row's own columns where it has them; else counted from the
    validation columns and ``episodes`` (times ``episode_length``; ``bc_episodes`` as in
    validation_episodes_of), continuing from the row before. ``reconstructed`` is 1 for a
    counted row. Raises ValueError for a run that validated where ``episode_length`` is
    unknown (None)."""
    validation_eps = validation_episodes_of(rows, cfg, bc_episodes)
    out: list[dict[str, int]] = []
    validation, evaluation = 0, 0
    for row, val_eps in zip(rows, validation_eps, strict=True):
        train = int(_cell(row, "step") or 0)
        logged_val, logged_eval = _cell(row, "validation_steps"), _cell(row, "eval_steps")
        reconstructed = logged_val is None or logged_eval is None
        if logged_val is not None:
            validation = int(logged_val)
        elif val_eps:
            if episode_length is None:
                raise ValueError("the run validated, and its episode length is unknown")
            validation += val_eps * episode_length
        if logged_eval is not None:
            evaluation = int(logged_eval)
        elif episode_length is not None:
            evaluation += int(_cell(row, "episodes") or 0) * episode_length
        out.append({"train_steps": train, "validation_steps": validation,
                    "eval_steps": evaluation, "interaction_steps": train + validation,
                    "reconstructed": int(reconstructed)})  # fmt: skip
    return out


def run_budget(run_dir: Path) -> list[dict[str, int]]:
    """``budget_rows`` of a run directory's eval.csv (its config and task's episode length)."""
    from modem.runlog import CsvLog, read_config

    cfg = read_config(run_dir)
    rows = CsvLog(run_dir / "eval.csv").rows()
    return budget_rows(rows, cfg, episode_length_of(cfg.task, run_dir))


def budget_text(train: int, validation: int) -> str:
    """The budget of a run as the end-of-run line states it, e.g. ``budget 6000 training +
    14000 validation = 20000 interaction steps``."""
    return (
        f"budget {train} training + {validation} validation = {train + validation} "
        "interaction steps"
    )
