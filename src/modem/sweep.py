"""Sweeps over tasks x seeds x settings with Hydra's multirun.

    modem sweep task=mw-drawer-close,mw-coffee-push seed=1,2,3 algo=modem,tdmpc preset=quick
    modem sweep ... jobs=2 name=study             # two runs at a time on this machine (joblib)
    modem sweep ... launcher=slurm hydra.launcher.partition=gpu hydra.launcher.timeout_min=600

Every combination is one training run in ``runs/sweeps/<name>/<key=value,...>/``, named by the
swept settings only (Hydra's ``override_dirname``; the fixed ones are in each ``config.yaml``),
so the layout is the same on every machine.
Running the same sweep again continues it: finished runs are kept, interrupted ones resume
from their last checkpoint, missing ones start. All combinations are checked before any work.
Local parallel runs split the CPU threads between them (``threads`` unless you set it).
"""

from __future__ import annotations

import itertools
import os
import sys
import time
from pathlib import Path

from modem.errors import ModemUserError

LAUNCHERS = {"local": "joblib", "sequential": "basic", "slurm": "submitit_slurm"}
SWEEP_OPTIONS = ("jobs", "name", "launcher", "root")
NOT_IN_DIRNAME = ("threads", "device", "tensorboard", "wandb")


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


def _job(cfg) -> None:
    """One Hydra job: train (or resume) the run of these settings in its own directory."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from modem.config.train import TrainConfig
    from modem.trainer import train

    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    values = OmegaConf.to_container(cfg, resolve=True)
    user_keys = {o.partition("=")[0] for o in hydra_cfg.overrides.task}
    values["run_dir"] = str(run_dir)
    if (run_dir / "checkpoint.pt").exists():
        values["resume"] = str(run_dir)
    if values.get("threads") is None:
        jobs = int(os.environ.get("MODEM_SWEEP_JOBS", "1"))
        values["threads"] = max(1, (os.cpu_count() or 1) // jobs)
        user_keys.add("threads")
    train(TrainConfig(**values), frozenset(user_keys | {"run_dir"}))


def run_sweep(args: list[str]) -> Path:
    """``modem sweep key=a,b ... [jobs=N] [name=NAME] [launcher=local|sequential|slurm]``."""
    options = {k: v for k, _, v in (a.partition("=") for a in args) if k in SWEEP_OPTIONS}
    hydra_args = [a for a in args if a.startswith("hydra.")]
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
    if any(s.partition("=")[0] in ("run_dir", "resume") for s in settings):
        raise ModemUserError("a sweep chooses each run's directory; do not set run_dir or resume")
    combinations = expand(settings)
    check_all(combinations)
    root = Path(options.get("root", "runs/sweeps")) / options.get(
        "name", time.strftime("%Y%m%d-%H%M%S")
    )
    print(f"sweep: {len(combinations)} runs into {root} ({launcher}, {jobs} at a time)")

    import hydra

    from modem.config.schema import register_configs

    register_configs()
    swept = [k for k in {c.partition("=")[0] for c in settings} if _is_swept(k, combinations)]
    fixed = [c.partition("=")[0] for c in settings if c.partition("=")[0] not in swept]
    exclude = ",".join([*NOT_IN_DIRNAME, *fixed])  # run folders are named by the swept keys
    subdir = "${hydra.job.override_dirname}" if swept else "run"
    argv = [
        "modem-sweep", "--multirun",
        f"hydra/launcher={LAUNCHERS[launcher]}",
        f"hydra.sweep.dir={root}", f"hydra.sweep.subdir={subdir}",
        f"hydra.job.config.override_dirname.exclude_keys=[{exclude}]",
        "hydra.job.chdir=false", "hydra/job_logging=disabled", "hydra/hydra_logging=disabled",
        *([f"hydra.launcher.n_jobs={jobs}"] if launcher == "local" else []),
        *hydra_args, *settings,
    ]  # fmt: skip
    os.environ["MODEM_SWEEP_JOBS"] = str(jobs if launcher == "local" else 1)
    # a package search path: with config_path=None Hydra would also search the working folder
    main = hydra.main(version_base="1.3", config_path="pkg://modem.config", config_name="train")(
        _job
    )
    saved = sys.argv
    sys.argv = argv
    try:
        main()
    finally:
        sys.argv = saved
    print(f"sweep done: {root}; summarise with `modem report {root}`")
    return root
