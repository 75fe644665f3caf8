"""Sweeps over tasks x seeds x settings with Hydra's multirun.

    modem sweep task=mw-drawer-close,mw-coffee-push seed=1,2,3 algo=modem,tdmpc preset=quick
    modem sweep ... jobs=2 name=study             # two runs at a time on this machine (joblib)
    modem sweep ... launcher=slurm hydra.launcher.partition=gpu hydra.launcher.timeout_min=600
    modem sweep ... launcher=submitit-local       # the SLURM code path (submitit) on this machine

Every combination is one training run in ``runs/sweeps/<name>/<key=value,...>/``, named by the
swept settings and by ``task`` and ``seed`` where given (Hydra's ``override_dirname``; the other
fixed ones are in each ``config.yaml``), so the layout is the same on every machine and a grid
run in parts has the layout of the whole.
Running the same sweep again continues it: finished runs are kept, interrupted ones resume
from their last checkpoint, missing ones start. A run folder that holds a run of other
settings (a second sweep of the same name with another fixed ``steps=``) is refused, not
continued, and so is a new run whose settings (after its preset and remedies bundle) differ
from those of the other seeds of its grid point (a default that moved since they ran). All
combinations are checked before any work.
Local parallel runs split the CPU threads between them (``threads`` unless you set it).
A run that fails does not stop the others; its error is written to ``sweep-error.txt`` in its
directory and the sweep ends by naming every failed run in one line each (with the log that
holds the traceback). submitit's job folders and logs go to ``<sweep>/.submitit/<job id>/``.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

from modem.errors import ModemUserError

if TYPE_CHECKING:
    from modem.config.train import TrainConfig

# launcher=<name> -> Hydra's launcher plugin; the submitit ones run each job in a process of
# its own (submitit-local: on this machine, slurm: one SLURM job each) with its log in the sweep
LAUNCHERS = {
    "local": "joblib",
    "sequential": "basic",
    "submitit-local": "submitit_local",
    "slurm": "submitit_slurm",
}
SUBMITIT = ("submitit-local", "slurm")
SUBMITIT_LOCAL_TIMEOUT_MIN = 7 * 24 * 60  # submitit's local executor kills a job after this
SWEEP_OPTIONS = ("jobs", "name", "launcher", "root")
NOT_IN_DIRNAME = ("threads", "device", "tensorboard", "wandb")
# a run's identity in a report: in its folder's name whenever the sweep sets them, swept or
# not, so that a grid run in parts (task=a seed=1,2 here, task=a seed=3 there) has one layout
ALWAYS_IN_DIRNAME = ("task", "seed")
# settings that may differ when a sweep is continued (on another machine, say)
NOT_COMPARED = {"data_dir", "demo_dir", "run_dir", "resume"}
FAILURE_FILE = "sweep-error.txt"  # in a run directory: why the run's last sweep job failed


def expand(overrides: list[str]) -> list[list[str]]:
    """Every combination of the swept settings (Hydra's sweep syntax: ``a,b``, ``range(1,4)``,
    ``choice(...)``), as lists of plain ``key=value`` overrides."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:  # Hydra's parse errors
        raise ModemUserError(f"could not parse the sweep settings {overrides}: {exc}") from None
    axes = []
    for o in parsed:
        key = o.get_key_element()
        values = (
            list(o.sweep_string_iterator())
            if o.is_sweep_override()
            else [o.get_value_element_as_str()]
        )
        axes.append([f"{key}={v}" for v in values])
    return [list(combo) for combo in itertools.product(*axes)]


def _is_swept(key: str, combinations: list[list[str]]) -> bool:
    values = {c for combo in combinations for c in combo if c.partition("=")[0] == key}
    return len(values) > 1


def check_all(combinations: list[list[str]]) -> None:
    """Compose and check every run's config; raise on the first bad one, naming it."""
    from modem.config.train import resolve

    for combo in combinations:
        try:
            resolve(combo)
        except ModemUserError as exc:
            raise ModemUserError(f"in the sweep run {' '.join(combo)}: {exc}") from None


def _cores() -> int:
    """The CPU cores this process may use (a SLURM job's allocation, not the node's count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _default_threads(cpus_per_task: int | None) -> int:
    """Torch threads of a run that sets none: the launcher's ``cpus_per_task`` where given
    (submitit), else the cores split over the runs this machine runs at once."""
    if cpus_per_task:
        return int(cpus_per_task)
    return max(1, _cores() // int(os.environ.get("MODEM_SWEEP_JOBS", "1")))


def check_same_run(run_dir: Path, values: dict, user_keys: set[str]) -> None:
    """Raise if ``run_dir`` holds a run started with other values of this job's settings.

    Run folders are named by the swept settings (and task, seed), so a second sweep with the
    same name and another fixed setting (``steps=30000`` after ``steps=20000``) maps to the
    first one's folders, and continuing would resume (or skip) that other run. Paths and
    resources may differ (another machine's data_dir, threads)."""
    from omegaconf import OmegaConf

    path = run_dir / "config.yaml"
    if not path.is_file():
        return
    saved = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    for key in sorted(user_keys - set(NOT_IN_DIRNAME) - NOT_COMPARED):
        if key == "remedies" and values.get(key) == _saved_bundle(saved):
            continue  # a bundle's settings given one by one then, by its name now: the same run
        if key in saved and key in values and saved[key] != values[key]:
            old, new = _as_setting(saved[key]), _as_setting(values[key])
            raise ModemUserError(
                f"{run_dir} holds a run with {key}={old}, but this sweep sets {key}={new}: a "
                "sweep names its run folders by its swept settings (and task, seed), so this "
                "one would continue that run. Give this sweep another name=, or sweep both "
                f"values in one command ({key}={old},{new})"
            )


def _grid_point(run_dir: Path) -> dict[str, str] | None:
    """A sweep run folder's name (``key=value,...``: the swept settings, task, seed) as a dict
    without the seed; None where it does not read as one (e.g. ``run``)."""
    point = dict(part.partition("=")[::2] for part in run_dir.name.split(","))
    if any(not key or not value for key, value in point.items()):
        return None
    point.pop("seed", None)
    return point


def check_same_method(run_dir: Path, resolved: TrainConfig) -> None:
    """Raise if a new run of a sweep would not run the method its siblings ran: the other
    seeds of its grid point (same folder name but the seed) in the same sweep.

    ``resolved`` is the new run's config after its preset and remedies bundle. A sweep
    continued after a default moved (the quick preset's updates_per_step, 2026-12-20) would
    otherwise add seeds of another method under the same name, which a report groups apart
    or, where the setting does not vary, mixes. A setting a saved run lacks (it is older than
    the setting) counts as its default, as when the run is resumed."""
    from modem.config.train import flat_dict
    from modem.report import _as_bundle
    from modem.runlog import read_config

    point = _grid_point(run_dir)
    if point is None or not run_dir.parent.is_dir():
        return
    ignored = {"seed", *NOT_IN_DIRNAME, *NOT_COMPARED}
    mine = _as_bundle(flat_dict(resolved))
    for sibling in sorted(run_dir.parent.iterdir()):
        if sibling == run_dir or _grid_point(sibling) != point:
            continue
        try:
            if not (sibling / "config.yaml").read_text().strip():
                continue  # empty: cut off mid-write (written atomically since 2026-12-21)
            saved = read_config(sibling)
        except (OSError, ModemUserError, TypeError, ValueError):  # none, or one we cannot read
            continue
        saved = _as_bundle(flat_dict(saved))
        differ = [k for k in sorted(saved.keys() & mine.keys() - ignored) if saved[k] != mine[k]]
        if differ:
            was = " ".join(f"{k}={_as_setting(saved[k])}" for k in differ)
            now = " ".join(f"{k}={_as_setting(mine[k])}" for k in differ)
            raise ModemUserError(
                f"{sibling.name} of this sweep ran with {was}, but this run ({run_dir.name}) "
                f"would run with {now} (a default may have changed since, e.g. the quick "
                f"preset's updates_per_step): its seeds would be another method. Add {was} to "
                "the command to continue the sweep's method, or give this sweep another name="
            )


def _saved_bundle(saved: dict) -> str | None:
    """The ``remedies`` bundle a saved run's settings equal (modem.report names runs by it)."""
    from modem.report import _as_bundle

    try:
        return str(_as_bundle(saved).get("remedies"))
    except (KeyError, TypeError, ValueError):  # a config too old or partial to tell
        return None


def _as_setting(value) -> str:
    """A config value as one writes it on the command line (null, true, 0.1)."""
    return (
        "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)
    )


def _resolved(values: dict, user_keys: set[str]) -> TrainConfig:
    """A job's config as its run will have it: preset and remedies applied, checked."""
    from modem.config.train import apply_preset, check, from_dict

    cfg = apply_preset(from_dict(values), set(user_keys))
    check(cfg)
    return cfg


def _job_log(launcher_target: str) -> Path | None:
    """The log file of this job where the launcher keeps one (submitit), else None."""
    if "submitit" not in launcher_target:
        return None
    import submitit

    return submitit.JobEnvironment().paths.stderr


def _job(cfg) -> None:
    """One Hydra job: train (or resume) the run of these settings in its own directory.

    An error is printed with its traceback (into the job's log under submitit) and written to
    the run's ``sweep-error.txt``, not raised, so the other runs of the sweep go on; run_sweep
    reports every failed run at the end."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from modem.config.train import from_dict
    from modem.entry import train
    from modem.errors import Preempted
    from modem.runlog import read_complete

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    failure = run_dir / FAILURE_FILE
    failure.unlink(missing_ok=True)
    values = OmegaConf.to_container(cfg, resolve=True)
    user_keys = {o.partition("=")[0] for o in hydra_cfg.overrides.task}
    values["run_dir"] = str(run_dir)
    finished = read_complete(run_dir) is not None
    if values.get("threads") is None:
        values["threads"] = _default_threads(hydra_cfg.launcher.get("cpus_per_task"))
        user_keys.add("threads")
    try:
        if (run_dir / "checkpoint.pt").exists() or finished:
            check_same_run(run_dir, values, user_keys)
        else:
            check_same_method(run_dir, _resolved(values, user_keys))
        if (run_dir / "checkpoint.pt").exists():
            values["resume"] = str(run_dir)
        elif finished:  # e.g. restored from an archive (report archive=)
            print(f"{run_dir} is finished (its results, no checkpoint); skipped", flush=True)
            return
        train(from_dict(values), frozenset(user_keys | {"run_dir"}))
    except Preempted:  # checkpointed: the job stops (submitit requeued it), not a failure
        raise
    except Exception as exc:  # recorded for run_sweep, which names every failed run
        trace = traceback.format_exc()
        print(trace, file=sys.stderr, flush=True)
        log = _job_log(str(hydra_cfg.launcher.get("_target_", "")))
        message = " ".join(str(exc).split())
        where = f"log {log}" if log else f"traceback in {failure}"
        failure.write_text(f"{run_dir.name}: {type(exc).__name__}: {message} ({where})\n\n{trace}")


def _launcher_args(launcher: str, jobs: int, jobs_given: bool, name: str) -> list[str]:
    """Hydra overrides that carry ``jobs=N`` (at most N runs at a time) to the launcher, with
    our defaults for the submitit ones (the user's ``hydra.launcher.*`` come later and win)."""
    if launcher == "local":
        return [f"hydra.launcher.n_jobs={jobs}"]
    if launcher == "submitit-local":  # no queue: runs go in batches of `jobs`
        return [f"hydra.sweeper.max_batch_size={jobs}", f"hydra.launcher.name=modem-{name}",
                f"hydra.launcher.timeout_min={SUBMITIT_LOCAL_TIMEOUT_MIN}"]  # fmt: skip
    if launcher == "slurm":  # without jobs=N, Hydra's array_parallelism (256)
        parallel = [f"hydra.launcher.array_parallelism={jobs}"] if jobs_given else []
        return [f"hydra.launcher.name=modem-{name}", *parallel]
    return []


def _submitit_failure(exc: Exception) -> str:
    """One line for a submitit job that ended without a result (killed, out of memory, past
    its time limit, or failed outside the training run): what happened and its log."""
    text = str(exc)
    log = re.search(r"(\S+_log\.err)", text)  # a FailedJobError names its logs
    pickle = re.search(r"with path (\S+)_result\.pkl", text)  # an UncompletedJobError
    path = log.group(1) if log else (pickle.group(1) + "_log.err" if pickle else "?")
    if "failed during processing" in text:
        trace = [line for line in text.split("-" * 22)[1].splitlines() if line.strip()]
        what = f"failed: {trace[-1].strip()}" if trace else "failed"
    else:
        state = re.search(r"\(state: ([^)]*)\)", text)
        what = f"ended without a result (state {state.group(1) if state else 'unknown'})"
    return (f"a sweep job {what}; log {path}. The sweep's other jobs may still be running: "
            "let them end before running the same command again")  # fmt: skip


def run_sweep(args: list[str]) -> Path:
    """``modem sweep key=a,b ... [jobs=N] [name=NAME] [launcher=local|sequential|
    submitit-local|slurm]``; raises ModemUserError naming every run that failed."""
    options = {k: v for k, _, v in (a.partition("=") for a in args) if k in SWEEP_OPTIONS}
    hydra_args = [a for a in args if a.lstrip("+").startswith("hydra.")]  # +hydra.x adds a key
    settings = [a for a in args if a.partition("=")[0] not in SWEEP_OPTIONS and a not in hydra_args]
    if not settings:
        raise ModemUserError("usage: modem sweep key=a,b ... [jobs=N] [name=NAME] (see --help)")
    launcher = options.get("launcher", "local")
    if launcher not in LAUNCHERS:
        raise ModemUserError(f"launcher={launcher!r} is not allowed; use {', '.join(LAUNCHERS)}")
    try:
        jobs = int(options.get("jobs", "1"))
    except ValueError:
        raise ModemUserError(
            f"jobs={options['jobs']!r} is not allowed; use a number >= 1"
        ) from None
    if jobs < 1:
        raise ModemUserError(f"jobs={jobs} is not allowed; use a number >= 1")
    if launcher == "slurm" and shutil.which("sbatch") is None:
        raise ModemUserError(
            "launcher=slurm submits with SLURM's sbatch, which is not on PATH here: start the "
            "sweep on the cluster's login node, or use launcher=submitit-local to run the same "
            "code path (submitit, one process per run) on this machine"
        )
    if any(s.partition("=")[0] in ("run_dir", "resume") for s in settings):
        raise ModemUserError("a sweep chooses each run's directory; do not set run_dir or resume")
    combinations = expand(settings)
    check_all(combinations)
    root = Path(options.get("root", "runs/sweeps")) / options.get(
        "name", time.strftime("%Y%m%d-%H%M%S")
    )
    at_once = 1 if launcher == "sequential" else jobs
    if launcher == "slurm":
        pace = f"one SLURM job per run, {jobs if 'jobs' in options else 'up to 256'} at a time"
    else:
        pace = f"{at_once} at a time"
    logs = f"; job logs in {root / '.submitit'}" if launcher in SUBMITIT else ""
    print(f"sweep: {len(combinations)} runs into {root} ({launcher}, {pace}{logs})")

    import hydra

    from modem.config.schema import register_configs

    register_configs()
    given = {c.partition("=")[0] for c in settings}
    named = {k for k in given if _is_swept(k, combinations) or k in ALWAYS_IN_DIRNAME}
    fixed = [k for k in given if k not in named]
    exclude = ",".join([*NOT_IN_DIRNAME, *fixed])  # run folders are named by the keys `named`
    subdir = "${hydra.job.override_dirname}" if named else "run"
    # absolute: a SLURM job need not start in this folder; submitit's folder defaults to
    # ${hydra.sweep.dir}/.submitit/%j, so its job folders and logs are inside the sweep
    argv = [
        "modem-sweep", "--multirun",
        f"hydra/launcher={LAUNCHERS[launcher]}",
        f"hydra.sweep.dir={root.absolute()}", f"hydra.sweep.subdir={subdir}",
        f"hydra.job.config.override_dirname.exclude_keys=[{exclude}]",
        "hydra.job.chdir=false", "hydra/job_logging=disabled", "hydra/hydra_logging=disabled",
        *_launcher_args(launcher, jobs, "jobs" in options, root.name),
        *hydra_args, *settings,
    ]  # fmt: skip
    os.environ["MODEM_SWEEP_JOBS"] = str(1 if launcher == "slurm" else at_once)
    for old in root.glob(f"*/{FAILURE_FILE}"):  # from an earlier attempt; the runs go again
        old.unlink()
    # a package search path: with config_path=None Hydra would also search the working folder
    main = hydra.main(version_base="1.3", config_path="pkg://modem.config", config_name="train")(
        _job
    )
    saved_argv, saved_full_error = sys.argv, os.environ.get("HYDRA_FULL_ERROR")
    sys.argv = argv
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra raises, instead of printing and exiting
    try:
        main()
    except Exception as exc:
        from hydra.errors import HydraException

        if isinstance(exc, HydraException):  # e.g. a hydra.launcher.* key the launcher lacks
            cause = f" ({str(exc.__cause__).splitlines()[0]})" if exc.__cause__ else ""
            first, *rest = str(exc).splitlines() or [type(exc).__name__]
            message = " ".join([first + cause, *rest])
            raise ModemUserError(f"Hydra could not set up the sweep: {message}") from None
        if launcher in SUBMITIT:
            from submitit.core.utils import UncompletedJobError

            if isinstance(exc, UncompletedJobError):
                raise ModemUserError(_submitit_failure(exc)) from None
        raise
    finally:
        sys.argv = saved_argv
        if saved_full_error is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = saved_full_error
        unformatted = root / ".submitit" / "%j"  # made (and left empty) by submitit's local jobs
        if unformatted.is_dir() and not any(unformatted.iterdir()):
            unformatted.rmdir()
    failed = sorted(root.glob(f"*/{FAILURE_FILE}"))
    if failed:
        lines = [f.read_text().partition("\n")[0] for f in failed]
        raise ModemUserError(
            f"{len(failed)} of {len(combinations)} sweep runs failed (the others are done; the "
            "same command runs the failed ones again):\n  " + "\n  ".join(lines)
        )
    print(f"sweep done: {root}; summarise with `modem report {root}`")
    return root
