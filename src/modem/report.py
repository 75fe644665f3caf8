"""Aggregate training runs: tables per task and per suite, and paper-style curves.

``modem report RUN_DIR...`` finds every run directory (one with ``config.yaml`` and
``eval.csv``) under the given paths, groups runs by task and method, and reports the mean
success (Meta-World, Adroit, gym: tasks that report it) or return (DMControl, other gym: tasks;
``scored_metric``) at chosen interaction steps with 95% percentile
bootstrap confidence intervals over seeds; per suite, the interquartile mean (IQM) over all
(task, seed) scores with a stratified bootstrap (seeds resampled within each task), as rliable
(Agarwal et al., 2021) defines them. Partial and still-running runs count at the steps they
have reached. The BC policy's evaluation at the end of phase 1 is reported as its own method,
``bc-policy``, at every step.

Steps are read on one axis (``x``, modem.budget): ``interaction`` (the default: training plus
validation steps, what a method costs in the environment; equal to training for methods that do
not validate) or ``train`` (training steps alone). Evaluation episodes are never counted.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from modem.errors import ModemUserError
from modem.suites import scored_by_success, suite_of

# config keys that never tell methods apart (every other key that varies between runs of one
# algo on one task becomes part of the method's name)
NOT_A_METHOD = ("task", "algo", "seed", "run_dir", "resume", "threads", "device", "tensorboard",
                "wandb", "checkpoint_every", "video", "data_dir", "demo_dir", "eval_every",
                "eval_episodes", "eval_parallel", "dapg.workers", "video_format")  # fmt: skip
BOOTSTRAP_SAMPLES = 2000
LEVEL_STYLES = (("dimgrey", "--"), ("darkgrey", ":"), ("black", "-."))  # constant levels


@dataclass(frozen=True)
class Run:
    path: Path
    task: str
    suite: str
    algo: str
    seed: int
    config: dict
    metric: str  # "success" or "return" (scored_metric; one per task)
    steps: np.ndarray  # evaluation steps on the report's axis (x), BC row excluded
    values: np.ndarray  # metric at those steps
    bc_value: float | None  # the BC policy after phase 1, when evaluated
    constant: bool = False  # the "bc-policy" pseudo-run: one value, valid at every step
    machine: str | None = None  # where its phase 1 ran (machine.json), if recorded
    train_steps: np.ndarray | None = None  # the training steps of ``steps`` (None: the same)


def read_run(path: Path, metric: str | None = None, x: str = "train") -> Run | None:
    """One run directory, or None when it has no evaluation yet; read by ``metric`` (default:
    the run's own, ``scored_metric``), its steps on the axis ``x`` (``train`` | ``interaction``:
    training + validation steps, modem.budget; counted from the validation columns for runs
    made before eval.csv had them)."""
    from omegaconf import OmegaConf

    from modem.budget import budget_rows, check_axis, episode_length_of
    from modem.config.retired import bc_validation_episodes, saved_retired
    from modem.config.train import augment_images, flat_dict, from_dict
    from modem.runlog import machine_label, read_machines, run_reward_type

    saved = OmegaConf.to_container(OmegaConf.load(path / "config.yaml"), resolve=True)
    # settings added since the run was made take their defaults (older layouts are mapped),
    # and "null = default" values are resolved, so that old and new runs of one method compare
    # equal; a baseline's settings group appears as <group>.<key>; the retired settings as
    # the run had them (their "off" values where it did not name them)
    cfg = from_dict(saved, retired="drop")
    config = flat_dict(cfg) | saved_retired(saved)
    config["augment"] = augment_images(cfg)
    eval_csv = path / "eval.csv"
    if not eval_csv.is_file():
        return None
    with eval_csv.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    if config.get("algo") == "tdmpc":
        config["demos"] = 0  # plain TD-MPC ignores demos: not a distinguishing setting
    task = str(config["task"])
    if config.get("bc_updates") is None:  # null = 2 x demos x episode length, as trained
        length = episode_length_of(task)
        if length is not None:
            config["bc_updates"] = 2 * int(config["demos"]) * length
    check_axis(x)
    metric = metric or scored_metric(task, rows, run_reward_type(cfg))
    bc = [float(r[metric]) for r in rows if r["phase"] == "bc"]
    try:
        length = episode_length_of(task, path)
        budget = budget_rows(rows, cfg, length, bc_validation_episodes(saved))
    except ValueError as exc:
        raise ModemUserError(f"{path}: {exc}; read it with x=train") from None
    curve = sorted(  # by step; at equal steps the later row (e.g. "final") wins in value_at
        ((b["train_steps"], b["interaction_steps"], float(r[metric]))
         for r, b in zip(rows, budget, strict=True) if r["phase"] != "bc"),
        key=lambda row: row[0],
    )  # fmt: skip
    train = np.array([t for t, _, _ in curve], dtype=np.int64)
    steps = train if x == "train" else np.array([i for _, i, _ in curve], dtype=np.int64)
    values = np.array([v for _, _, v in curve], dtype=np.float64)
    machines = read_machines(path)
    return Run(path, task, suite_of(task), str(config["algo"]), int(config["seed"]), config,
               metric, steps, values, bc[-1] if bc else None,
               machine=machine_label(machines[0]) if machines else None,
               train_steps=train)  # fmt: skip


def scored_metric(task: str, rows: list[dict[str, str]], reward_type: str) -> str:
    """The column a run's evaluations are read by: ``success`` where its suite reports success
    (Meta-World, Adroit), and on a gym: task that learns from a sparse reward or succeeded in an
    evaluation (its env reports success); else ``return`` (DMControl, whose episodes never
    succeed, and other gym: tasks). A report reads every run of a task by success where one of
    them is."""
    if scored_by_success(task):
        return "success"
    succeeded = any(float(r.get("success") or 0) > 0 for r in rows)
    gym_success = suite_of(task) == "gym" and (reward_type == "sparse" or succeeded)
    return "success" if gym_success else "return"


def run_dirs(path: Path) -> list[Path]:
    """Every run directory at or under ``path`` (resolved, sorted): a folder that holds
    config.yaml and eval.csv (Hydra's ``.hydra/`` also has a config.yaml; a run killed before
    its first evaluation has no eval.csv)."""
    root = path.resolve()
    logs = [root / "eval.csv", *root.rglob("eval.csv")]
    return sorted({c.parent for c in logs if c.is_file() and (c.parent / "config.yaml").is_file()})


def find_runs(paths: list[str | Path], x: str = "interaction") -> list[Run]:
    """Every run directory at or under ``paths`` (sorted, each once), on the axis ``x``."""
    found: set[Path] = set()
    for p in map(Path, paths):
        if not p.exists():
            raise ModemUserError(f"{p} does not exist")
        found.update(run_dirs(p))
    runs = [r for r in (read_run(p, x=x) for p in sorted(found)) if r is not None]
    by_success = {r.task for r in runs if r.metric == "success"}  # one metric per task
    runs = drop_duplicates([r if r.metric == "success" or r.task not in by_success
                            else read_run(r.path, "success", x) for r in runs])  # fmt: skip
    if not any(len(r.steps) or r.bc_value is not None for r in runs):
        raise ModemUserError(
            f"no run with evaluations under {', '.join(map(str, paths))} "
            "(a run directory holds config.yaml and eval.csv)"
        )
    return with_bc_policy(runs)


def drop_duplicates(runs: list[Run], log=print) -> list[Run]:
    """One run per (task, algo, seed, settings): the same run found twice (a sweep and its
    archive given together, or one copied into the other) counts once, the copy that reached
    the furthest evaluation kept (the first in path order at a tie); each one dropped is named."""

    def identity(run: Run) -> tuple:
        config = _as_bundle(run.config)  # a bundle by name or setting by setting: one method
        settings = sorted((k, str(v)) for k, v in config.items() if k not in NOT_A_METHOD)
        return (run.task, run.algo, run.seed, *settings)

    def reach(run: Run) -> int:
        return int(run.steps[-1]) if len(run.steps) else -1

    kept: dict[tuple, Run] = {}
    for run in runs:
        key = identity(run)
        if key in kept and reach(run) > reach(kept[key]):
            dropped, kept[key] = kept[key], run
        elif key in kept:
            dropped = run
        else:
            kept[key] = run
            continue
        log(f"report: {dropped.path} is the same run as {kept[key].path} (task, method, seed and "
            "settings): counted once")  # fmt: skip
    return [r for r in runs if kept[identity(r)] is r]


# settings that change the BC policy: runs that share them (and the task and seed) share it
BC_KEYS = ("demos", "demo_source", "obs", "image_size", "frame_stack", "action_repeat",
           "render_quality", "preset", "bc_updates", "batch_size", "mlp_dim", "enc_dim",
           "latent_dim", "num_channels", "lr", "precision", "augment", "encoder")  # fmt: skip


def with_bc_policy(runs: list[Run], log=print) -> list[Run]:
    """Replace algo=bc runs by constant ``bc-policy`` runs, and add one for each MoDem run's
    phase-1 evaluation that no algo=bc run with the same task, seed and BC settings gives;
    algo=bc-frozen runs become constant runs of their own. Runs that share those but evaluated
    their BC policy differently on different machines (another CPU, torch or thread count
    rounds differently) give one ``bc-policy`` per machine, labelled ``machine=...``; where
    the machine does not tell them apart, the first run's level is taken and the rest named."""
    shared: dict[tuple, list[Run]] = {}
    for run in sorted(runs, key=lambda r: r.algo != "bc"):  # algo=bc runs first
        if run.bc_value is not None and run.algo in ("bc", "modem"):
            key = (run.task, run.seed, *(str(run.config.get(k)) for k in BC_KEYS))
            shared.setdefault(key, []).append(run)
    policies = []
    for members in shared.values():
        first = members[0]
        levels = {r.bc_value for r in members}
        machines = {r.machine for r in members}
        if len(levels) > 1 and len(machines) > 1:
            per_machine: dict[str | None, Run] = {}
            for run in members:
                per_machine.setdefault(run.machine, run)
            log(f"report: {first.task} seed {first.seed}: the BC policy of the same settings "
                "evaluated differently on different machines ("
                + "; ".join(f"{r.bc_value:g} on {m or 'an unrecorded machine'}"
                            for m, r in per_machine.items())
                + "): one bc-policy per machine")  # fmt: skip
            policies += [_bc_policy(r, machine=r.machine or "unrecorded")
                         for r in per_machine.values()]  # fmt: skip
            continue
        if len(levels) > 1:
            others = ", ".join(f"{r.bc_value:g} ({r.path})" for r in members if
                               r.bc_value != first.bc_value)  # fmt: skip
            log(f"report: {first.task} seed {first.seed}: runs with the same BC settings "
                f"evaluated their BC policy at {first.bc_value:g} ({first.path}) and {others}; "
                "the bc-policy row takes the first")  # fmt: skip
        policies.append(_bc_policy(first))
    frozen = [replace(r, steps=np.array([0]), values=np.array([r.bc_value]), constant=True)
              for r in runs if r.algo == "bc-frozen" and r.bc_value is not None]  # fmt: skip
    return [r for r in runs if r.algo not in ("bc", "bc-frozen")] + policies + frozen


def _bc_policy(run: Run, machine: str | None = None) -> Run:
    """The constant ``bc-policy`` run of ``run``'s phase-1 level, labelled by the settings that
    change the BC policy only (and by ``machine`` when given)."""
    config = {k: v for k, v in run.config.items() if k in BC_KEYS or k in NOT_A_METHOD}
    if machine is not None:
        config["machine"] = machine
    return replace(run, algo="bc-policy", steps=np.array([0]), config=config,
                   values=np.array([run.bc_value]), constant=True)  # fmt: skip


def _explained_by(name: str, config: dict) -> tuple[set[str], set[str]]:
    """(every setting any ``remedies`` bundle sets, plus mix_steps; those of them where
    ``config`` has the value bundle ``name`` gives a run of its steps: the bundle's value,
    else the default)."""
    from dataclasses import fields

    from modem.config.retired import retired_defaults
    from modem.config.train import KNOWN_REMEDIES, TrainConfig

    defaults = {f.name: f.default for f in fields(TrainConfig)} | retired_defaults()
    keys = {k for bundle in KNOWN_REMEDIES.values() for k in bundle} | {"mix_steps"}
    expected = {k: defaults[k] for k in keys} | KNOWN_REMEDIES[name]
    if name != "none":
        expected["mix_steps"] = max(1, int(config["steps"]) - int(config["seed_steps"]))
    return keys, {k for k in keys if str(config.get(k, defaults[k])) == str(expected[k])}


def _as_bundle(config: dict) -> dict:
    """``config`` with ``remedies`` set to the bundle whose every setting it has, if one has:
    a run given a bundle's settings one by one is that bundle's method (e.g. remedies=anchored
    with handover_validation=20 is remedies=validated, a retired bundle)."""
    from modem.config.train import KNOWN_REMEDIES

    if str(config.get("algo", "modem")) != "modem" or "steps" not in config:
        return config
    for name in KNOWN_REMEDIES:
        keys, explained = _explained_by(name, config)
        if explained == keys:
            return {**config, "remedies": name}
    return config


def _bundled(config: dict) -> set[str]:
    """The settings of a run that its ``remedies`` bundle explains (they take the bundle's
    values, or the defaults for remedies=none): ``remedies=...`` names them in a label."""
    from modem.config.train import KNOWN_REMEDIES

    name = str(config.get("remedies", "none"))
    return _explained_by(name, config)[1] if name in KNOWN_REMEDIES else set()


def method_labels(runs: list[Run]) -> list[str]:
    """``algo``, plus ``key=value`` for each setting (outside NOT_A_METHOD) that varies among
    runs of that algo on some task (so ablations of one algo get distinct names, and the same
    ones on every task: a suite's table groups by them); settings a ``remedies=`` bundle
    explains are left to its name; ``machine`` (a bc-policy's, where machines disagreed on
    it) only where a run has it."""
    configs = [_as_bundle(r.config) for r in runs]
    varying: dict[str, set[str]] = {}  # algo -> the settings that tell its methods apart
    for algo, task in {(r.algo, r.task) for r in runs}:
        peers = [c for r, c in zip(runs, configs, strict=True) if (r.algo, r.task) == (algo, task)]
        keys = {k for c in peers for k in c} - set(NOT_A_METHOD)
        differ = {k for k in keys if len({str(c.get(k)) for c in peers}) > 1}
        varying.setdefault(algo, set()).update(differ)
    labels = []
    for run, config in zip(runs, configs, strict=True):
        bundled = _bundled(config)
        extra = [f"{k}={config.get(k)}" for k in sorted(varying[run.algo])
                 if k not in bundled and (k in config or k != "machine")]  # fmt: skip
        labels.append(" ".join([run.algo, *extra]))
    return labels


def _by_train_step(run: Run) -> dict[int, tuple[int, float]]:
    """The run's evaluations by training step: (the step on the report's axis, value); at
    equal training steps the later row wins, as in value_at."""
    train = run.steps if run.train_steps is None else run.train_steps
    return {int(t): (int(s), float(v)) for t, s, v in zip(train, run.steps, run.values,
                                                          strict=True)}  # fmt: skip


def value_at(run: Run, step: int) -> float | None:
    """The run's last evaluation at or before ``step``, if the run has reached ``step``."""
    if run.constant:
        return float(run.values[0])
    if len(run.steps) == 0 or run.steps[-1] < step:
        return None
    i = int(np.searchsorted(run.steps, step, side="right")) - 1
    return float(run.values[i]) if i >= 0 else None


def bootstrap_ci(
    values: np.ndarray, rng: np.random.Generator, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean (a single value: that value)."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return float(values.mean()), float(values.mean())
    means = values[rng.integers(0, len(values), (samples, len(values)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (rliable's ``trim_mean(x, 0.25)``)."""
    x = np.sort(np.asarray(values, dtype=np.float64).ravel())
    cut = math.floor(0.25 * len(x))
    return float(x[cut : len(x) - cut].mean())


def stratified_iqm_ci(
    per_task: list[np.ndarray], rng: np.random.Generator, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float, float]:
    """IQM over all (task, seed) scores and its 95% stratified bootstrap interval."""
    point = iqm(np.concatenate(per_task))
    draws = np.empty(samples)
    for b in range(samples):
        draws[b] = iqm(np.concatenate([t[rng.integers(0, len(t), len(t))] for t in per_task]))
    return point, float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def default_steps(runs: list[Run]) -> list[int]:
    """Up to five of the runs' evaluation steps, evenly spaced, the last one included."""
    steps = np.unique(np.concatenate([r.steps for r in runs if not r.constant] or [[0]]))
    picks = np.linspace(0, len(steps) - 1, min(5, len(steps))).round().astype(int)
    return sorted({int(steps[i]) for i in picks})


def task_table(runs: list[Run], steps: list[int], seed: int = 0) -> list[dict]:
    """One row per (task, method, step): n, mean and 95% bootstrap CI over seeds."""
    rng = np.random.default_rng(seed)
    groups: dict[tuple[str, str], list[Run]] = {}
    for run, label in zip(runs, method_labels(runs), strict=True):
        groups.setdefault((run.task, label), []).append(run)
    rows = []
    for (task, label), members in sorted(groups.items()):
        for step in [0] if members[0].constant else steps:
            vals = np.array([v for r in members if (v := value_at(r, step)) is not None])
            if len(vals) == 0:
                continue
            lo, hi = bootstrap_ci(vals, rng)
            rows.append(dict(task=task, method=label, step=step, metric=members[0].metric,
                             n=len(vals), mean=float(vals.mean()), ci_low=lo,
                             ci_high=hi))  # fmt: skip
    return rows


HEAD_START_COLUMNS = ["task", "method", "n", "bc", "bc_ci_low", "bc_ci_high", "after_phase_2",
                      "lowest_vs_bc", "lowest_step", "end_step", "end", "end_ci_low",
                      "end_ci_high", "above_bc"]  # fmt: skip


def head_start_table(runs: list[Run], seed: int = 0) -> list[dict]:
    """Per (task, method) of runs that evaluated their BC policy after phase 1 (MoDem's): did
    it keep the demos' head start? Over the seeds of the group, each against its own BC level:
    ``bc`` (mean BC level, with its 95% bootstrap CI), ``after_phase_2`` (mean of each run's
    first evaluation after phase 1, the one at the end of seeding and model pretraining),
    ``lowest_vs_bc`` (the lowest mean over seeds at any evaluation that every seed reached,
    minus ``bc``, and its ``lowest_step``), ``end`` (the mean at the last evaluation every seed
    reached, at ``end_step``, with its CI) and ``above_bc``: the end's CI lies wholly above the
    BC's (None for one seed, whose "CI" over seeds is a point and says nothing about the
    spread). The seeds' evaluations are matched by training step (every seed evaluates at the
    same ones); a step reported is on the report's axis, the largest of the seeds' there (on
    the interaction axis seeds may differ by their validation)."""
    rng = np.random.default_rng(seed)
    groups: dict[tuple[str, str], list[Run]] = {}
    for run, label in zip(runs, method_labels(runs), strict=True):
        if not run.constant and run.bc_value is not None and len(run.steps):
            groups.setdefault((run.task, label), []).append(run)
    rows = []
    for (task, label), members in sorted(groups.items()):
        bc = np.array([r.bc_value for r in members], dtype=np.float64)
        evals = [_by_train_step(r) for r in members]
        common = sorted(set.intersection(*(set(e) for e in evals)))
        if not common:
            continue
        means = {t: float(np.mean([e[t][1] for e in evals])) for t in common}
        axis = {t: max(e[t][0] for e in evals) for t in common}
        lowest = min(common, key=lambda t: (means[t], t))
        end = common[-1]
        end_values = np.array([e[end][1] for e in evals], dtype=np.float64)
        bc_lo, bc_hi = bootstrap_ci(bc, rng)
        end_lo, end_hi = bootstrap_ci(end_values, rng)
        rows.append(dict(task=task, method=label, n=len(members), bc=float(bc.mean()),
                         bc_ci_low=bc_lo, bc_ci_high=bc_hi,
                         after_phase_2=float(np.mean([r.values[0] for r in members])),
                         lowest_vs_bc=means[lowest] - float(bc.mean()),
                         lowest_step=axis[lowest], end_step=axis[end], end=means[end],
                         end_ci_low=end_lo, end_ci_high=end_hi,
                         above_bc=bool(end_lo > bc_hi) if len(members) > 1 else None))  # fmt: skip
    return rows


END_COLUMNS = ["task", "method", "n", "end_step", "end", "end_ci_low", "end_ci_high", "above"]


def end_table(runs: list[Run], seed: int = 0) -> list[dict]:
    """Per (task, method): where each method stands at the end of the task's budget, and which
    others it is above. ``end_step`` is the same for every method of a task: the last step
    that every (non-constant) run of the task reached; constant methods (``bc-policy``,
    ``bc-frozen``) count with their one value. ``end`` is the mean over seeds with its 95%
    bootstrap CI; ``above`` names the methods of the task whose CI lies wholly below this one's
    (comma-separated; only methods with at least two seeds are compared, on either side: one
    seed's "CI" over seeds is a point)."""
    rng = np.random.default_rng(seed)
    groups: dict[str, dict[str, list[Run]]] = {}
    for run, label in zip(runs, method_labels(runs), strict=True):
        if run.constant or len(run.steps):
            groups.setdefault(run.task, {}).setdefault(label, []).append(run)
    rows = []
    for task, methods in sorted(groups.items()):
        lasts = [int(r.steps[-1]) for ms in methods.values() for r in ms if not r.constant]
        if not lasts:
            continue
        end = min(lasts)
        stats = {}
        for label, members in sorted(methods.items()):
            vals = np.array([value_at(r, end) for r in members], dtype=np.float64)
            lo, hi = bootstrap_ci(vals, rng)
            stats[label] = (len(vals), float(vals.mean()), lo, hi)
        for label, (n, mean, lo, hi) in stats.items():
            above = [other for other, (n2, _, _, hi2) in stats.items()
                     if other != label and n > 1 and n2 > 1 and hi2 < lo]  # fmt: skip
            rows.append(dict(task=task, method=label, n=n, end_step=end, end=mean,
                             end_ci_low=lo, end_ci_high=hi, above=", ".join(above)))  # fmt: skip
    return rows


def suite_table(runs: list[Run], steps: list[int], seed: int = 0) -> list[dict]:
    """One row per (suite, method, step): IQM over tasks and seeds, stratified bootstrap CI;
    only tasks where the method has a value at that step count (``tasks`` says how many). A
    suite whose tasks are read by different metrics (gym: tasks with and without success) is
    one suite per metric, ``gym (success)`` and ``gym (return)``: an IQM mixes no units."""
    rng = np.random.default_rng(seed)
    labels = method_labels(runs)
    rows = []
    scored = sorted({(r.suite, r.metric) for r in runs})  # a gym: suite may mix the two
    for suite, metric in scored:
        name = suite if [s for s, _ in scored].count(suite) == 1 else f"{suite} ({metric})"
        for label in sorted(set(labels)):
            constant = any(r.constant for r, lab in zip(runs, labels, strict=True) if lab == label)
            for step in [0] if constant else steps:
                per_task: dict[str, list[float]] = {}
                for run, lab in zip(runs, labels, strict=True):
                    if (run.suite, run.metric) == (suite, metric) and lab == label:
                        v = value_at(run, step)
                        if v is not None:
                            per_task.setdefault(run.task, []).append(v)
                if not per_task:
                    continue
                arrays = [np.array(v) for v in per_task.values()]
                point, lo, hi = stratified_iqm_ci(arrays, rng)
                rows.append(dict(suite=name, method=label, step=step, tasks=len(arrays),
                                 n=sum(len(a) for a in arrays), iqm=point, ci_low=lo,
                                 ci_high=hi))  # fmt: skip
    return rows


def plot_curves(
    runs: list[Run], out_dir: Path, seed: int = 0, x: str = "interaction"
) -> list[Path]:
    """One PNG per task: mean over seeds per method vs steps on the axis ``x``, shaded 95%
    bootstrap CI; the BC policy (after phase 1) as a dashed level."""
    import matplotlib

    from modem.budget import AXES

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    labels = method_labels(runs)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for task in sorted({r.task for r in runs}):
        fig, ax = plt.subplots(figsize=(6, 4))
        members = [(r, lab) for r, lab in zip(runs, labels, strict=True) if r.task == task]
        metric = members[0][0].metric
        levels = 0
        for label in sorted({lab for _, lab in members}):
            group = [r for r, lab in members if lab == label]
            if group[0].constant:  # the BC policy: a dashed level (one style per variant)
                level = float(np.mean([r.values[0] for r in group]))
                style = LEVEL_STYLES[levels % len(LEVEL_STYLES)]
                levels += 1
                ax.axhline(level, color=style[0], linestyle=style[1],
                           label=f"{label} after phase 1 (n={len(group)})")  # fmt: skip
                continue
            steps = np.unique(np.concatenate([r.steps for r in group]))
            means, lows, highs, xs = [], [], [], []
            for step in steps:
                vals = np.array([v for r in group if (v := value_at(r, int(step))) is not None])
                if len(vals) == 0:
                    continue
                lo, hi = bootstrap_ci(vals, rng)
                xs.append(step), means.append(vals.mean()), lows.append(lo), highs.append(hi)
            (line,) = ax.plot(
                xs, means, marker="o", markersize=3, label=f"{label} (n={len(group)})"
            )
            ax.fill_between(xs, lows, highs, alpha=0.2, color=line.get_color())
        ax.set_xlabel(AXES[x])
        ax.set_ylabel(f"eval {metric}")
        ax.set_title(task)
        ax.grid(alpha=0.3)
        if len(ax.get_legend_handles_labels()[1]) > 4:  # many methods: the legend goes below
            fig.set_size_inches(6, 4 + 0.22 * len(ax.get_legend_handles_labels()[1]))
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=1)
        else:
            ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        path = out_dir / f"{task}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def markdown(rows: list[dict], columns: list[str], names: dict[str, str] | None = None) -> str:
    """A markdown table of ``rows``' ``columns``, headed by their ``names`` where given."""

    def fmt(v):
        return f"{v:.3g}" if isinstance(v, float) else "-" if v is None or v == "" else str(v)

    header = [(names or {}).get(c, c) for c in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def archive_runs(paths: list[str | Path], dest: Path) -> tuple[list[Path], list[Path]]:
    """Copy every finished run's result files (modem.runlog.RESULT_FILES, no checkpoint) found
    at or under ``paths`` into ``dest``, each given folder as ``dest/<its name>/...`` with the
    layout below it kept, so that ``modem report dest/...`` gives the same tables and copying a
    sweep's folder back under runs/sweeps lets the sweep skip its finished runs. Returns the
    archived destinations and the unfinished runs left out."""
    from modem.runlog import archive_run, read_complete

    archived, unfinished = [], []
    dest_abs = dest.resolve()
    for given in map(Path, paths):
        root = given.resolve()
        for run_dir in run_dirs(root):
            if run_dir == dest_abs or dest_abs in run_dir.parents:  # an earlier archive's copy
                continue
            if read_complete(run_dir) is None:
                unfinished.append(run_dir)
                continue
            target = dest / root.name / run_dir.relative_to(root)
            archive_run(run_dir, target)
            archived.append(target)
    return archived, unfinished


def bc_acted(row: dict) -> bool | None:
    """Whether the BC controller acted a phase-3 training episode (a train.csv row) of a run
    whose handover draws one controller per episode: its ``bc_episode`` is 1; in runs from
    before that column, its ``bc_action_share`` is 1 (a planner episode in which IBRL kept
    every BC action counts as BC there). None where the row says neither."""
    if row.get("bc_episode") not in (None, ""):
        return float(row["bc_episode"]) == 1.0
    if row.get("bc_action_share") not in (None, ""):
        return float(row["bc_action_share"]) >= 0.999
    return None


def controller_episodes(run_dir: Path, window: int) -> list[dict]:
    """The phase-3 training episodes of a run whose handover draws one controller per episode
    (``mix_unit=episode``), per ``window`` interaction steps: how often the episodes the BC
    controller acted succeeded, and those the learned planner acted (training noise
    included; which acted: :func:`bc_acted`). ``p_end`` is the evidence rule's
    last logged P(the planner is better) (train.csv's ``handover_p_better``) at or before the
    window's end, None where the run logged none (the retired evidence rule's runs logged it)."""
    from modem.runlog import CsvLog

    logged = CsvLog(run_dir / "train.csv").rows()
    rows = [r for r in logged if r.get("phase") == "interact" and r.get("episode_success")]
    table: dict[int, dict[bool, list[float]]] = {}
    for row in rows:
        bc = bc_acted(row)
        if bc is None:
            continue
        start = (int(float(row["step"])) - 1) // window * window
        table.setdefault(start, {True: [], False: []})[bc].append(float(row["episode_success"]))
    last = max((int(float(r["step"])) for r in rows), default=0)
    p_logged = [(int(float(r["step"])), float(r["handover_p_better"]))
                for r in logged if r.get("handover_p_better") not in (None, "")]  # fmt: skip
    out = []
    for start in sorted(table):
        bc, planner = table[start][True], table[start][False]
        end = min(start + window, last)
        p_end = [p for step, p in p_logged if step <= end]
        out.append({
            "steps": f"{start}-{end}", "p_end": p_end[-1] if p_end else None,
            "bc_success": float(np.mean(bc)) if bc else None, "bc_episodes": len(bc),
            "planner_success": float(np.mean(planner)) if planner else None,
            "planner_episodes": len(planner),
        })  # fmt: skip
    return out


def write_report(
    paths: list[str], out: Path, steps: list[int] | None = None, x: str = "interaction"
) -> str:
    """Tables (markdown + CSV) and curves for the runs under ``paths``, their steps on the axis
    ``x`` (modem.budget.AXES); returns the markdown."""
    from modem.budget import AXES, check_axis

    check_axis(x)  # before any run directory is read
    runs = find_runs(paths, x)
    steps = steps or default_steps(runs)
    tasks = task_table(runs, steps)
    suites = suite_table(runs, steps)
    head_start = head_start_table(runs)
    ends = end_table(runs)
    out.mkdir(parents=True, exist_ok=True)
    tables = {"tasks.csv": tasks, "suites.csv": suites, "head_start.csv": head_start,
              "end.csv": ends}  # fmt: skip
    for name, rows in tables.items():
        with (out / name).open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["empty"])
            writer.writeheader()
            writer.writerows(rows)
    plots = plot_curves(runs, out / "curves", x=x)
    unit = {"interaction": "interaction", "train": "training"}[x]
    names = {"step": f"{unit} step", "lowest_step": f"lowest ({unit} step)",
             "end_step": f"end ({unit} step)"}  # fmt: skip
    text = "\n\n".join([
        f"{len(runs)} runs; mean over seeds, 95% bootstrap CI (n = seeds that reached the step)",
        f"steps: {AXES[x]} (x={x}); "
        + ("a method's validation episodes count as what it costs; evaluation episodes are not "
           "counted" if x == "interaction" else
           "validation episodes are not counted (x=interaction counts them)"),
        machines_line(runs),
        markdown(tasks, ["task", "method", "step", "metric", "n", "mean", "ci_low", "ci_high"],
                 names),
        "IQM over tasks and seeds per suite, 95% stratified bootstrap CI",
        markdown(suites, ["suite", "method", "step", "tasks", "n", "iqm", "ci_low", "ci_high"],
                 names),
        "Head start (runs that evaluated their BC policy): mean over seeds against the same "
        "seeds' BC level; lowest = the lowest mean at a step every seed reached, minus BC; "
        "above_bc = the 95% CIs at the end and of BC do not overlap (- for one seed)",
        markdown(head_start, HEAD_START_COLUMNS, names),
        "At the end of each task's budget (the last step every run of the task reached): mean "
        "over seeds, 95% bootstrap CI; above = the methods whose CI lies wholly below this "
        "one's (methods with one seed are not compared)",
        markdown(ends, END_COLUMNS, names),
        "curves: " + ", ".join(str(p) for p in plots),
    ])  # fmt: skip
    (out / "report.md").write_text(text + "\n")
    return text


def machines_line(runs: list[Run]) -> str:
    """Where the runs' phase 1 ran (machine.json), with how many runs each, most first; runs
    made before runs recorded it count as unrecorded."""
    trained = [r for r in runs if not r.constant]
    counts: dict[str, int] = {}
    for run in trained:
        name = run.machine or "unrecorded (made before runs recorded their machine)"
        counts[name] = counts.get(name, 0) + 1
    ranked = sorted(counts.items(), key=lambda item: (-item[1], item[0]))
    return "machines: " + "; ".join(f"{name}: {n} run{'s' if n != 1 else ''}"
                                    for name, n in ranked)  # fmt: skip


def eval_summary(run_dir: Path) -> str | None:
    """One line on a run's evaluations, for the end of `modem train`: the BC policy's level
    after phase 1, the first evaluation after it (right after phase 2), the last one and the
    controller it acted with (where the run validates), the lowest after phase 1, and the
    budget: training and validation steps (modem.budget)."""
    from modem.budget import budget_rows, budget_text, episode_length_of
    from modem.runlog import CsvLog, read_config, run_reward_type

    rows = CsvLog(run_dir / "eval.csv").rows()
    if not rows:
        return None
    cfg = read_config(run_dir)
    key = scored_metric(cfg.task, rows, run_reward_type(cfg))

    def value(row: dict[str, str]) -> float:
        return float(row[key])

    def at(row: dict[str, str]) -> str:
        return f"step {int(float(row['step']))}"

    bc = [r for r in rows if r["phase"] == "bc"]
    later = [r for r in rows if r["phase"] != "bc"]
    parts = [f"BC policy {value(bc[-1]):.2f}"] if bc else []
    if later:
        first, last = later[0], later[-1]
        lowest = min(later, key=value)
        parts.append(f"after phase 2 ({at(first)}) {value(first):.2f}")
        end = f"last ({at(last)}) {value(last):.2f}"
        deployed = _number_or_none(last.get("deployed_planner"))
        if deployed == 1.0:
            kept = _number_or_none(last.get("deployed_step"))
            end += " with the planner" + (f" of step {int(kept)}" if kept is not None else "")
        elif deployed == 0.0:
            end += " with the BC policy"
        parts += [end, f"lowest {value(lowest):.2f} ({at(lowest)})"]
    try:
        last_budget = budget_rows(rows, cfg, episode_length_of(cfg.task, run_dir))[-1]
        parts.append(budget_text(last_budget["train_steps"], last_budget["validation_steps"]))
    except ValueError:  # a validated gym: run whose episode length is unknown
        pass
    return f"eval {key}: " + "; ".join(parts)


def _number_or_none(text: str | None) -> float | None:
    """A CSV cell as a number; None where it is empty, missing or NaN."""
    try:
        x = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return None if math.isnan(x) else x


def plot_eval(run_dir: Path) -> Path | None:
    """eval.csv -> eval.png (success, or return where ``scored_metric`` says, with the 95% CI)
    against training steps; where the run validated, interaction steps (training +
    validation, modem.budget) on the top axis."""
    from modem.budget import AXES, budget_rows, episode_length_of
    from modem.runlog import CsvLog, read_config, run_reward_type

    rows = CsvLog(run_dir / "eval.csv").rows()
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = read_config(run_dir)
    key = scored_metric(cfg.task, rows, run_reward_type(cfg))
    try:
        budget = budget_rows(rows, cfg, episode_length_of(cfg.task, run_dir))
    except ValueError:  # a validated gym: run whose episode length is unknown
        budget = []
    bc_rows = [r for r in rows if r["phase"] == "bc"]
    rows = [r for r in rows if r["phase"] != "bc"]
    fig, ax = plt.subplots(figsize=(6, 4))
    if rows:
        steps = np.array([float(r["step"]) for r in rows])
        y = np.array([float(r[key]) for r in rows])
        lo = np.array([float(r[f"{key}_ci_low"]) for r in rows])
        hi = np.array([float(r[f"{key}_ci_high"]) for r in rows])
        ax.plot(steps, y, marker="o", label=f"{cfg.algo} (planning)")
        ax.fill_between(steps, lo, hi, alpha=0.25)
    if bc_rows:  # the BC policy after phase 1, as a reference level
        bc = float(bc_rows[-1][key])
        ax.axhline(bc, color="grey", linestyle="--", label=f"BC policy after phase 1: {bc:.2f}")
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel(AXES["train"])
    ax.set_ylabel(f"eval {key}")
    title = f"{cfg.task}, algo={cfg.algo}, seed {cfg.seed}"
    train = np.array([0] + [b["train_steps"] for b in budget], dtype=np.float64)
    total = np.array([0] + [b["interaction_steps"] for b in budget], dtype=np.float64)
    if len(budget) and total[-1] > train[-1] and np.all(np.diff(train) >= 0):
        # the two axes map one onto the other through the evaluations' (training, total) pairs
        ax.secondary_xaxis(
            "top", functions=(lambda t: np.interp(t, train, total),
                              lambda i: np.interp(i, total, train)),
        ).set_xlabel(AXES["interaction"], fontsize=8)  # fmt: skip
        title += f": {int(train[-1])} training + {int(total[-1] - train[-1])} validation steps"
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    out = run_dir / "eval.png"
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
