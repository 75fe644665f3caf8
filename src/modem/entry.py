"""The entry points the CLI and sweeps call: start a run, resume one, evaluate a checkpoint.

They pick the runner of ``cfg.algo`` (:class:`~modem.trainer.Trainer` for MoDem and its TD-MPC
/ BC configurations, or a baseline of :mod:`modem.baselines`); this is the only module that
knows every runner.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

from modem.config.train import VIDEO_FORMATS, TrainConfig
from modem.envs.workers import EnvWorkers
from modem.errors import ModemUserError, Preempted
from modem.runlog import load_checkpoint, read_config, read_config_to_look_at, run_lock, save_config
from modem.runner import (
    LAYOUTS,
    PREEMPT_SIGNALS,
    Runner,
    _write,
    eval_episodes,
    eval_width,
    make_eval_envs,
    pick_device,
    start_workers,
    summarize,
    write_video,
)


def make_runner(cfg: TrainConfig, run_dir: Path, log=_write, *, resume: bool = False) -> Runner:
    """The runner of ``cfg.algo``: :class:`~modem.trainer.Trainer` (MoDem and its TD-MPC / BC
    configurations) or a baseline of :mod:`modem.baselines`."""
    from modem.baselines import runner_class
    from modem.trainer import Trainer

    cls = runner_class(cfg.algo) or Trainer
    return cls(cfg, run_dir, log, resume=resume)


@contextmanager
def stop_on_signals(runner: Runner) -> Iterator[None]:
    """While a run trains: PREEMPT_SIGNALS (SIGTERM, SIGUSR1, SIGUSR2) ask it to checkpoint at
    the next episode's end and stop (``Runner.stop_if_signalled`` raises Preempted). Then the
    handler the signal had before is called where it was a function (submitit's: it requeues
    the job, which resumes the run), and Preempted goes on up (``modem train`` exits with
    128 + the signal's number)."""
    import signal

    def ask_to_stop(signum, frame) -> None:
        runner.stop_signal = signum

    before: dict[int, Any] = {}
    for name in PREEMPT_SIGNALS if runner.checks_stop_signal else ():
        signum = getattr(signal, name, None)
        if signum is None:
            continue
        try:
            before[signum] = signal.signal(signum, ask_to_stop)
        except ValueError:  # not the main thread: signals stay as they were
            break
    try:
        yield
    except Preempted as stop:
        previous = before.get(stop.signum)
        _restore(before)
        before.clear()  # restored: nothing left for ``finally``
        if callable(previous):
            previous(stop.signum, None)  # e.g. submitit's checkpoint_and_try_requeue
        raise
    finally:
        _restore(before)


def _restore(handlers: dict[int, Any]) -> None:
    import signal

    for signum, handler in handlers.items():
        signal.signal(signum, signal.SIG_DFL if handler is None else handler)


def train(cfg: TrainConfig, user_keys: frozenset[str] = frozenset(), log=_write) -> Path:
    """Run (or, with ``cfg.resume``, continue) a training run; returns its run directory."""
    from modem.config.train import apply_preset, check
    from modem.runlog import default_run_dir

    if cfg.resume:
        return resume_run(Path(cfg.resume), log=log)
    cfg = apply_preset(cfg, set(user_keys))
    check(cfg)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg.task, cfg.algo, cfg.seed)
    with run_lock(run_dir):  # one writer per run directory
        return _train_new(cfg, run_dir, log)


def _train_new(cfg: TrainConfig, run_dir: Path, log) -> Path:
    """``train`` of a new run in ``run_dir``, whose lock the caller holds."""
    from modem.runlog import COMPLETE_FILE, read_complete

    if (run_dir / "checkpoint.pt").exists():
        raise ModemUserError(
            f"{run_dir} already holds a run; continue it with resume={run_dir} "
            "or choose another run_dir"
        )
    if read_complete(run_dir) is not None:
        raise ModemUserError(
            f"{run_dir} holds a finished run (its {COMPLETE_FILE}; the checkpoint was removed "
            "or never copied): its logs are kept; choose another run_dir"
        )
    stale = [p for p in (run_dir / "train.csv", run_dir / "eval.csv") if p.exists()]
    if stale:  # an attempt killed before its first checkpoint: it starts again from nothing
        log(f"{run_dir}: no checkpoint; the logs of an unfinished first attempt are replaced")
        for path in stale:
            path.unlink()
    save_config(cfg, run_dir)
    runner = make_runner(cfg, run_dir, log)
    try:
        with stop_on_signals(runner):
            runner.run()
    finally:
        runner.close()  # its environment workers (num_envs > 1)
    return _finish(run_dir, log)


def resume_run(run_dir: Path, log=_write) -> Path:
    """Continue a run from its last checkpoint (any kill, SIGKILL included). What was logged
    after that checkpoint is dropped and redone, so the logs end as an uninterrupted run's. A
    directory another training process holds is refused (``run_lock``)."""
    if not (run_dir / "config.yaml").is_file():
        read_config(run_dir)  # the error for a directory that is not a run's
    with run_lock(run_dir):
        return _resume_locked(run_dir, log)


def _resume_locked(run_dir: Path, log) -> Path:
    """``resume_run`` of ``run_dir``, whose lock the caller holds."""
    from modem.runlog import mark_complete, read_complete

    cfg = read_config(run_dir)
    state = load_checkpoint(run_dir / "checkpoint.pt")
    runner = make_runner(cfg, run_dir, log, resume=True)
    try:
        runner.load_state_dict(state)
        step = runner.progress.step
        if runner.complete:
            log(f"{run_dir} is already complete (step {step}); nothing to resume")
            if read_complete(run_dir) is None:  # finished before runs recorded complete.json
                mark_complete(run_dir, step, runner.logged_last_eval())
            return run_dir
        logged = [int(float(r["step"])) for r in runner.runlog.train.rows()]
        reached = max(logged, default=step)
        runner.discard_unsaved_logs()
        log(
            f"resuming {run_dir} at step {step} (phase {runner.progress.phase} done); "
            f"{max(0, reached - step)} steps logged after the checkpoint are redone"
        )
        with stop_on_signals(runner):
            runner.run()
    finally:
        runner.close()  # its environment workers (num_envs > 1)
    return _finish(run_dir, log)


def _finish(run_dir: Path, log) -> Path:
    from modem.report import eval_summary, plot_eval

    summary = eval_summary(run_dir)
    if summary:
        log(summary)
    png = plot_eval(run_dir)
    log(f"done: {run_dir}" + (f"; eval curve {png}" if png else ""))
    return run_dir


def evaluate_checkpoint(
    path: Path,
    episodes: int,
    video: bool = False,
    log=_write,
    *,
    plan: bool = True,
    video_format: str | None = None,
    num_envs: int | None = None,
    noise: float = 0.0,
    layouts: str = "eval",
    first: int = 0,
    controller: str = "run",
) -> dict:
    """Load a run's checkpoint and evaluate it for ``episodes`` episodes: planning, or with
    ``plan=False`` the policy alone (DAPG and FERM have no planner: the same either way).
    ``video``: the first episode as ``eval-<step>.mp4`` (or ``video_format``, default the
    run's) next to the checkpoint. ``num_envs`` (default the run's): > 1 runs the episodes
    in that many environment workers (the run's ``eval_parallel`` side by side, spread over
    them), which gives the episodes of an evaluation in this process. ``noise`` > 0: every
    action plus clipped Gaussian noise of that std (as seeding adds 0.05 to the BC policy's),
    to measure what noisy training episodes achieve. ``layouts="training"``: the episodes
    start from the layouts of the run's training episodes ``first``, ``first + 1``, .. instead
    of its evaluation seeds (did the agent do better where it trained, or were its training
    episodes' layouts easier?); ``"validation"``: ``handover_validation``'s. ``controller``:
    run (the controller the run's evaluation acts with), bc (the frozen BC policy's own
    actions, noise-free: with ``bc_centre_std=0`` the handover's BC controller, else not, as
    that one picks among candidates by the learned Q) or planner (the learned planner, IBRL's
    choice included), for runs whose agent consults a frozen BC policy beside the planner
    (mix_steps > 0 or IBRL): what ``handover_validation`` compares. With
    ``handover_validation_keep=best``, run acts with the kept planner (as the run's evaluation
    did) and planner with the current one (as its validation did)."""
    from modem.agent.build import build_eval_agent
    from modem.agent.handover import ValidationHandover
    from modem.baselines import runner_class
    from modem.config.train import derive

    run_dir = path.parent if path.is_file() else path
    ckpt = path if path.is_file() else path / "checkpoint.pt"
    cfg, retired = read_config_to_look_at(run_dir, log, "evaluated")
    state = load_checkpoint(ckpt)
    if video and "rgb" not in cfg.obs:
        raise ModemUserError(f"video=true needs an image run; {run_dir} has obs={cfg.obs}")
    video_format = video_format or cfg.video_format
    if video_format not in VIDEO_FORMATS:
        raise ModemUserError(
            f"video_format={video_format!r} is not allowed; use {' or '.join(VIDEO_FORMATS)}"
        )
    if not 0 <= noise <= 1:
        raise ModemUserError(f"noise={noise} is not allowed; use a std in [0, 1] (0 = none)")
    if layouts not in LAYOUTS:
        raise ModemUserError(
            f"layouts={layouts!r} is not allowed; use eval (the run's evaluation seeds), "
            "training (the seeds of its training episodes, from first=N) or validation "
            "(handover_validation's)"
        )
    if first < 0 or (first and layouts != "training"):
        raise ModemUserError(
            f"first={first} is not allowed: it is the first training episode whose layout is "
            "used, >= 0, with layouts=training"
        )
    if controller not in ("run", "bc", "planner"):
        raise ModemUserError(
            f"controller={controller!r} is not allowed; use run (as the run evaluated), bc "
            "(the frozen BC policy) or planner (the learned planner)"
        )
    if controller != "run" and not plan:
        raise ModemUserError(
            f"controller={controller} and plan=false are two choices of what acts: plan=false "
            "is the learned policy alone, controller= one of the handover's controllers; set one"
        )
    num_envs = cfg.num_envs if num_envs is None else num_envs
    if num_envs < 1:
        raise ModemUserError(f"num_envs={num_envs} is not allowed; it must be >= 1")
    width = eval_width(cfg, episodes)  # eval_parallel side by side, in workers or here
    workers = None
    if num_envs > 1:
        workers = start_workers(cfg, min(num_envs, width), log, envs=width)
    try:
        if workers is not None:
            envs: list | EnvWorkers = workers
            spec_env = workers  # the agent is built from its task_spec
        else:
            envs = make_eval_envs(replace(cfg, eval_episodes=episodes))
            spec_env = envs[0]
        cls = runner_class(cfg.algo)
        device = pick_device(cfg.device)
        if cls is not None:
            agent = cls.eval_agent(cfg, spec_env, state, device)
        else:
            spec = spec_env.task_spec
            d = derive(cfg, spec.suite, spec.episode_length)
            try:
                agent = build_eval_agent(cfg, d, spec_env, device, state)
            except RuntimeError as exc:  # a model with parts this version does not build
                if not retired or "state_dict" not in str(exc):
                    raise
                raise ModemUserError(
                    f"{run_dir}'s model has parts this version no longer builds (it used "
                    f"{', '.join(retired)}): evaluate it with a checkout from before they "
                    "were retired"
                ) from None
        # the controllers of the handover: a frozen BC policy beside the planner, consulted
        has_handover = (
            cls is None and agent.bc_model is not None and agent.cfg.anchor.needs_bc_model
        )
        if controller != "run" and not has_handover:
            raise ModemUserError(
                f"controller={controller} chooses a controller of the handover; {run_dir} has "
                f"none (algo={cfg.algo}, mix_steps={cfg.mix_steps}, ibrl={cfg.ibrl}): leave "
                "controller out"
            )
        if cls is None:
            if controller == "planner":  # handover_validation's planner side, IBRL included
                agent.gate = ValidationHandover(forced="planner")
            kept = state.get("deployed_weights")
            if controller == "run" and kept is not None:  # handover_validation_keep=best:
                from modem.trainer import load_acting_weights

                load_acting_weights(agent, kept)  # the run evaluated the kept planner
            agent.act_frozen_bc = controller == "bc"  # the frozen BC policy's own actions
            plan = plan and not d.phases.bc_only  # BC runs have only their policy
        step = int(state["progress"]["step"])
        successes, returns, frames, _ = eval_episodes(
            agent, envs, cfg, step, episodes, video, plan=plan, log=log, width=width,
            noise=noise, layouts=layouts, first=first,
        )  # fmt: skip
    finally:
        if workers is not None:
            workers.close()
    result = {
        "step": step,
        "episodes": episodes,
        **summarize("success", successes),
        **summarize("return", returns),
    }
    if frames:
        result["video"] = str(write_video(frames, run_dir / f"eval-{step}", video_format))
    log(
        f"{ckpt}: success {result['success']:.2f} [{result['success_ci_low']:.2f}, "
        f"{result['success_ci_high']:.2f}], return {result['return']:.1f} "
        f"[{result['return_ci_low']:.1f}, {result['return_ci_high']:.1f}] over {episodes} "
        "episodes"
        + ("" if plan else ", policy only")
        + (f", action noise {noise}" if noise else "")
        + (f", layouts of training episodes {first}-{first + episodes - 1}"
           if layouts == "training" else "")
        + (", validation layouts" if layouts == "validation" else "")
        + {"run": "", "bc": ", the frozen BC policy", "planner": ", the planner"}[controller]
    )  # fmt: skip
    result["noise"] = noise
    result["layouts"] = layouts
    result["controller"] = controller
    return result
