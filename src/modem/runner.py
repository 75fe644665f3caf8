"""What every training algorithm shares: run-dir logging, checkpoints, fixed-seed evaluation.

:class:`Runner` is the base of MoDem's :class:`~modem.trainer.Trainer` and of the baselines
(:mod:`modem.baselines`). A runner owns its env, evaluation envs, run log and progress
counters; it implements ``run``, ``state_dict`` / ``load_state_dict`` and says when it is
``complete``. Evaluation rows look the same for every algorithm, so ``modem report`` puts them
on one plot.
"""

from __future__ import annotations

import math
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch

from modem.config.train import VIDEO_FORMATS, TrainConfig, env_reward, to_dict
from modem.envs import ModemEnv, env_kwargs, make_env
from modem.envs.workers import EnvGroup, EnvWorkers, LocalEnvs, Observation, StepResult
from modem.errors import ModemUserError, Preempted
from modem.runlog import RunLog, machine_record, mark_complete, record_machine, save_checkpoint
from modem.suites import scored_by_success

EVAL_SEED_BASE = 10**9
TRAIN_SEED_STRIDE = 1_000_003
VALIDATION_SEED_BASE = 2 * 10**9  # handover_validation's layouts: neither eval's nor training's
# modem eval layouts=: the evaluation's, the training episodes', or handover_validation's
LAYOUTS = ("eval", "training", "validation")


def train_episode_seed(seed: int, index: int) -> int:
    """The reset seed of a run's training episode ``index`` (seeding and interaction alike)."""
    return seed * TRAIN_SEED_STRIDE + index


def eval_episode_seed(seed: int, index: int) -> int:
    """The reset seed of a run's evaluation episode ``index`` (the same at every evaluation)."""
    return EVAL_SEED_BASE + seed * 1000 + index


def validation_episode_seed(seed: int, index: int) -> int:
    """The reset seed of ``handover_validation``'s episode ``index`` (the same at every one)."""
    return VALIDATION_SEED_BASE + seed * 1000 + index


EVAL_ATTEMPTS = 3  # tries of a group of evaluation episodes whose environment workers fail
# what a cluster sends before it stops a job: SIGTERM (SLURM's preemption and scancel),
# SIGUSR1 (SLURM's --signal=USR1@T ahead of the time limit), SIGUSR2 (submitit's, ahead of
# timeout_min and on preemption); the run checkpoints at the next episode's end and stops
PREEMPT_SIGNALS = ("SIGTERM", "SIGUSR1", "SIGUSR2")


def _write(message: str) -> None:
    """Print without breaking the progress bar; plain lines (no carriage returns) in a log."""
    from modem.progress import write_line

    write_line(message)


@dataclass
class Progress:
    """Counters saved in every checkpoint."""

    step: int = 0  # interaction steps done (seeding included)
    episode: int = 0  # training episodes started
    phase: str = "start"  # last completed phase: start | bc | seed | interact
    last_eval_step: int = -1
    last_success: float = float("nan")
    last_return: float = float("nan")  # the last evaluation's mean return
    # interaction steps outside training (modem.budget): validation episodes (they choose the
    # deployed controller: part of the budget) and the reported evaluation's episodes
    validation_steps: int = 0
    eval_steps: int = 0
    # wall-clock seconds the run took before this process, over every process that ran it up
    # to the checkpoint it resumed from (a checkpoint saves the run's seconds so far here;
    # eval.csv's wall_s goes on from it; the killed process's time after its last checkpoint
    # is not in it: those steps are redone, and counted as they are)
    wall_s: float = 0.0


def _number(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text


# -- setup -------------------------------------------------------------------------------------
NOISE_CLIP = 0.3  # exploration noise of policy actions is clipped at this, as in WorldModel.pi


def policy_noise(actions: np.ndarray, std: float) -> np.ndarray:
    """``actions`` (N, A) plus Gaussian noise of ``std`` clipped at ``NOISE_CLIP``, then
    clipped to [-1, 1]: what ``WorldModel.pi(z, std)`` adds, for the policy actions of
    ``act_batch`` (torch's global generator, saved in checkpoints, as there)."""
    noise = (torch.randn(actions.shape, device="cpu") * std).clamp(-NOISE_CLIP, NOISE_CLIP)
    return np.clip(actions + noise.numpy(), -1.0, 1.0).astype(np.float32)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ModemUserError("device=cuda but no CUDA GPU is visible; use device=auto or cpu")
    return torch.device(name)


def train_env_kwargs(cfg: TrainConfig, seed: int) -> dict[str, Any]:
    """The ``make_env`` arguments of a run's envs (in this process or in a worker)."""
    return {"task": cfg.task, **env_kwargs(cfg, seed=seed, reward=env_reward(cfg))}


def make_train_env(cfg: TrainConfig, seed: int) -> ModemEnv:
    return make_env(**train_env_kwargs(cfg, seed))


def available_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def eval_width(cfg: TrainConfig, episodes: int | None = None) -> int:
    """Evaluation episodes side by side: ``eval_parallel``, at most one per episode."""
    return max(1, min(cfg.eval_parallel, cfg.eval_episodes if episodes is None else episodes))


def start_workers(
    cfg: TrainConfig, processes: int, log=_write, envs: int | None = None
) -> EnvWorkers:
    """``processes`` environment workers for ``num_envs`` > 1, holding ``envs`` envs (default
    one each) between them; a warning, not an error, when there are more workers than cores
    available (they then share them)."""
    cores = available_cores()
    if processes > cores:
        log(
            f"warning: num_envs={processes} is more than the {cores} cores this process may "
            "use; the workers share them (slower per worker, the same results)"
        )
    kwargs = train_env_kwargs(cfg, EVAL_SEED_BASE + cfg.seed)
    return EnvWorkers(kwargs, processes, envs=max(processes, envs or processes))


def make_eval_envs(cfg: TrainConfig) -> list[ModemEnv]:
    """``eval_parallel`` evaluation envs (at most one per evaluation episode); every episode is
    reset with its own seed, so their construction seed does not matter."""
    return [make_train_env(cfg, EVAL_SEED_BASE + cfg.seed) for _ in range(eval_width(cfg))]


# -- episodes side by side: training's and evaluation's ----------------------------------------
class ActBatch(Protocol):
    """Actions (N, A) for the N observations of episodes side by side at their step ``t``."""

    def __call__(self, observations: list[dict[str, np.ndarray]], t: int) -> np.ndarray: ...


class SideBySide(Protocol):
    """One episode of ``step_episodes``: given its first observation and each step's result
    (None: its worker failed), it says whether it goes on."""

    def start(self, obs: Observation | None) -> bool: ...

    def record(self, action: np.ndarray, result: StepResult | None) -> bool: ...


def step_episodes(
    group: EnvGroup, seeds: list[int], act: ActBatch, episodes: Sequence[SideBySide]
) -> None:
    """Episodes side by side in ``group``, env k reset with ``seeds[k]`` and its steps given
    to ``episodes[k]``, until each is over or the episode length is reached: one
    ``act(observations, t)`` call per step for all of them. An episode that is over keeps its
    last observation there, one whose worker failed at reset another's (stand-ins)."""
    first = group.reset(seeds)
    done = [not episode.start(o) for episode, o in zip(episodes, first, strict=True)]
    alive = next((o for o in first if o is not None), None)
    observations = [alive if o is None else o for o in first]
    for t in range(group.task_spec.episode_length):
        if all(done):
            break
        actions = act(observations, t)
        results = group.step({k: actions[k] for k in range(len(episodes)) if not done[k]})
        for k, result in results.items():
            if result is not None:
                observations[k] = result[0]
            done[k] = not episodes[k].record(actions[k], result)


# -- evaluation --------------------------------------------------------------------------------
class EvalAgent(Protocol):
    """What evaluation needs of an agent: actions (N, A) for N observations side by side."""

    def act_batch(
        self,
        observations: list[dict[str, np.ndarray]],
        *,
        step: int,
        first: bool,
        eval_mode: bool,
        plan: bool = True,
    ) -> np.ndarray: ...


class EvalEpisodes(NamedTuple):
    """What ``eval_episodes`` returns."""

    successes: list[float]
    returns: list[float]
    frames: list[np.ndarray]  # the first episode's, when a video was asked for
    steps: int  # interaction steps taken, a group's that was run again included


def eval_episodes(
    agent: EvalAgent,
    envs: list[ModemEnv] | EnvWorkers,
    cfg: TrainConfig,
    step: int,
    episodes: int,
    video: bool = False,
    *,
    plan: bool = True,
    log=_write,
    width: int | None = None,
    noise: float = 0.0,
    layouts: str = "eval",
    first: int = 0,
) -> EvalEpisodes:
    """Evaluation episodes on fixed seeds (episode j: ``EVAL_SEED_BASE + 1000 seed + j``;
    ``layouts="training"``: the seeds of the run's training episodes ``first``, ``first + 1``
    .., to see how the agent does on layouts its training episodes had; ``"validation"``:
    ``handover_validation``'s),
    ``width`` (default ``len(envs)``) at a time side by side with batched planning without
    noise (``plan``) or the policy; ``envs`` are envs of this process or environment workers
    (``num_envs`` > 1), which give the same episodes. A group of episodes whose worker failed
    is run again on a new worker. ``noise`` > 0 adds clipped Gaussian noise of that std to
    every action (``policy_noise``), to see what noisy training episodes act like. Returns
    successes, returns, the frames of the first episode when ``video``, and the interaction
    steps taken (every env's step, a failed group's included: they happened)."""
    group = envs if isinstance(envs, EnvWorkers) else LocalEnvs(envs)
    width = len(group) if width is None else min(width, len(group))
    successes: list[float] = []
    returns: list[float] = []
    frames: list[np.ndarray] = []
    taken = [0]  # _eval_group adds the steps it takes
    for first_episode in range(0, episodes, width):
        last = min(first_episode + width, episodes)
        seed_of = {"training": train_episode_seed, "validation": validation_episode_seed}.get(
            layouts, eval_episode_seed
        )
        seeds = [seed_of(cfg.seed, first + j) for j in range(first_episode, last)]
        for _ in range(EVAL_ATTEMPTS):
            result = _eval_group(
                agent, group, seeds, step, plan, video and first_episode == 0, noise, taken
            )
            failed = dict(group.failed)
            for k, why in group.restart_failed():
                log(f"evaluation at step {step}: environment worker {k} replaced ({why})")
            if result is not None:
                break
            log(
                f"evaluation at step {step}: episodes {first_episode}-{last - 1} are run again "
                f"({len(failed)} worker(s) failed)"
            )
        else:
            raise RuntimeError(
                f"evaluation at step {step}: environment workers failed {EVAL_ATTEMPTS} times in "
                f"a row ({'; '.join(failed.values())})"
            )
        success, ret, group_frames = result
        successes += [float(x) for x in success]
        returns += ret
        frames = frames or group_frames
    return EvalEpisodes(successes, returns, frames, taken[0])


def _eval_group(
    agent: EvalAgent,
    group: EnvGroup,
    seeds: list[int],
    step: int,
    plan: bool,
    video: bool,
    noise: float = 0.0,
    taken: list[int] | None = None,
) -> tuple[list[bool], list[float], list[np.ndarray]] | None:
    """One group of evaluation episodes side by side (env k reset with ``seeds[k]``); None when
    a worker failed on the way. ``taken[0]`` grows by each env step taken."""
    episodes = [_Scored(group, k, video and k == 0) for k in range(len(seeds))]

    def act(observations: list[Observation], t: int) -> np.ndarray:
        actions = agent.act_batch(observations, step=step, first=t == 0, eval_mode=True, plan=plan)
        return policy_noise(actions, noise) if noise > 0 else actions

    try:
        step_episodes(group, seeds, act, episodes)
    except _GroupFailed:
        return None
    finally:
        if taken is not None:
            taken[0] += sum(episode.steps for episode in episodes)
    return [e.success for e in episodes], [e.ret for e in episodes], episodes[0].frames


class _GroupFailed(Exception):
    """A worker of a group of evaluation episodes failed: the group is run again."""


@dataclass
class _Scored:
    """One evaluation episode of a group: its return, success, steps and (``video``) frames."""

    group: EnvGroup
    slot: int
    video: bool
    ret: float = 0.0
    success: bool = False
    steps: int = 0
    frames: list[np.ndarray] = field(default_factory=list)

    def start(self, obs: Observation | None) -> bool:
        if obs is None:
            raise _GroupFailed
        return True

    def record(self, action: np.ndarray, result: StepResult | None) -> bool:
        if result is None:
            raise _GroupFailed
        self.steps += 1
        obs, reward, _, truncated, info = result
        self.ret += reward
        self.success = bool(info["success"])
        if info["unstable"]:  # a worker's simulator that diverged is replaced afterwards
            self.group.retire(self.slot, "simulator instability")
        if self.video and self.group.task_spec.has_rgb:
            self.frames.append(obs["rgb"][-3:].transpose(1, 2, 0))  # the frame just rendered
        return not truncated  # an episode that ended early (simulator instability) too


VIDEO_FPS = 20  # one frame per interaction step


def write_video(frames: list[np.ndarray], path: Path, video_format: str = "mp4") -> Path:
    """One episode's frames (H, W, 3) as ``path`` with the suffix of ``video_format``
    (``.mp4``: H.264, yuv420p, plays in browsers; ``.gif``), written atomically. A ``.mp4`` or
    ``.gif`` suffix of ``path`` is replaced, any other name gets the suffix appended."""
    if video_format not in VIDEO_FORMATS:
        raise ValueError(f"video_format={video_format!r}; use one of {', '.join(VIDEO_FORMATS)}")
    stem = path.with_suffix("") if path.suffix[1:].lower() in VIDEO_FORMATS else path
    path = stem.with_name(f"{stem.name}.{video_format}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{stem.name}.tmp.{video_format}")  # hidden until complete
    video = np.stack(frames)
    try:
        if video_format == "gif":
            import imageio.v3 as iio

            iio.imwrite(tmp, video, extension=".gif", duration=1000 // VIDEO_FPS, loop=0)
        else:
            _write_mp4(video, tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _write_mp4(video: np.ndarray, path: Path) -> None:
    """H.264 in yuv420p, which needs even sizes: an odd width or height is padded by repeating
    the last column / row (not rescaled)."""
    import imageio_ffmpeg

    _, h, w, _ = video.shape
    video = np.pad(video, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    writer = imageio_ffmpeg.write_frames(
        str(path), (video.shape[2], video.shape[1]), fps=VIDEO_FPS, codec="libx264",
        pix_fmt_out="yuv420p", macro_block_size=2, quality=8,
        output_params=["-movflags", "+faststart"],
    )  # fmt: skip
    writer.send(None)  # starts ffmpeg
    for frame in video:
        writer.send(np.ascontiguousarray(frame, dtype=np.uint8))
    writer.close()


def summarize(name: str, values: list[float]) -> dict[str, float]:
    """Mean and a 95% confidence interval: Wilson's score interval for 0/1 outcomes (success),
    the normal approximation otherwise (return)."""
    arr = np.asarray(values, dtype=np.float64)
    n, mean = len(arr), float(arr.mean())
    if n and np.all((arr == 0) | (arr == 1)):
        z = 1.96
        centre = (mean + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(mean * (1 - mean) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        # Wilson's bounds lie in [0, 1]; rounding can put them a hair outside (-1e-17 at 0/20,
        # printed "-0.00"), so clamp.
        low, high = max(0.0, centre - half), min(1.0, centre + half)
        return {name: mean, f"{name}_ci_low": low, f"{name}_ci_high": high}
    half = 1.96 * float(arr.std(ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    return {name: mean, f"{name}_ci_low": mean - half, f"{name}_ci_high": mean + half}


# -- training episodes -------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeResult:
    """One training episode of ``Runner.run_episodes`` (or ``run_episode``)."""

    index: int  # training episode index (its seed: train_episode_seed(seed, index))
    steps: int  # interaction steps taken
    end_step: int  # progress.step after it, the batch's episodes counted in index order
    ret: float
    success: bool
    dropped: str | None  # why it was not added to the replay (None: it was)


@dataclass
class _Collected:
    """What one training episode (env ``slot`` of ``group``) has collected so far."""

    index: int
    group: EnvGroup
    slot: int
    frames: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    success: bool = False
    dropped: str | None = None

    def add_to(self, replay: Any) -> None:
        """Put the episode into ``replay`` (an :class:`~modem.agent.buffer.EpisodeBuffer`)."""
        replay.add_episode(
            np.stack(self.frames) if self.frames else None,
            np.stack(self.states) if self.states else None,
            np.stack(self.actions),
            np.asarray(self.rewards, dtype=np.float32),
        )

    def observe(self, obs: dict[str, np.ndarray]) -> bool:
        """Keep the newest frame and the state; False for a non-finite state."""
        if "rgb" in obs:
            self.frames.append(obs["rgb"][-3:])
        if "state" in obs:
            if not np.all(np.isfinite(obs["state"])):
                return False
            self.states.append(obs["state"])
        return True

    def start(self, obs: Observation | None) -> bool:
        if obs is None:
            failure = self.group.failure(self.slot)
            self.dropped = f"its environment worker failed at reset ({failure})"
        elif not self.observe(obs):
            self._diverged()
        return self.dropped is None

    def record(self, action: np.ndarray, result: StepResult | None) -> bool:
        if result is None:
            self.dropped = f"its environment worker failed ({self.group.failure(self.slot)})"
            return False
        obs, reward, _, truncated, info = result
        self.actions.append(action)
        self.rewards.append(reward)
        self.success = bool(info["success"])
        if info["unstable"] or not self.observe(obs):
            self._diverged()
            return False
        return not truncated

    def _diverged(self) -> None:
        """Dropped: its simulator became unstable (its worker is replaced afterwards)."""
        self.dropped = f"simulator instability at step {len(self.actions)}"
        self.group.retire(self.slot, "simulator instability")


# -- the shared base ---------------------------------------------------------------------------
class Runner(ABC):
    """A training run in ``run_dir``: env, evaluation envs, run log, progress counters."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, log=_write) -> None:
        self.cfg = cfg
        self.run_dir = run_dir
        self.print = log
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.device = pick_device(cfg.device)
        self.env = make_train_env(cfg, cfg.seed)
        # num_envs > 1: the training and evaluation episodes run in environment workers
        self.workers: EnvWorkers | None = None
        if cfg.num_envs > 1:  # one env per worker, eval_parallel spread over them
            self.workers = start_workers(cfg, cfg.num_envs, log, envs=eval_width(cfg))
            self.eval_envs: list[ModemEnv] = []
        else:
            self.eval_envs = make_eval_envs(cfg)
        self.progress = Progress()
        self.runlog = RunLog(
            run_dir, tensorboard=cfg.tensorboard, wandb=cfg.wandb, config=to_dict(cfg)
        )
        record_machine(run_dir, machine_record(self.device))
        self._start = time.perf_counter()
        self._steps_at_start = 0
        self.last_eval: dict[str, float] = {}
        self.stop_signal: int | None = None  # set by a PREEMPT_SIGNALS handler (entry.py)

    # whether ``run`` calls ``stop_if_signalled`` at its safe points (else the signals keep
    # their default: they end the process, its last checkpoint kept)
    checks_stop_signal: bool = False

    def stop_if_signalled(self) -> None:
        """At a safe point (an episode's end, its updates done): after a PREEMPT_SIGNALS
        signal, checkpoint and raise :class:`Preempted`."""
        if self.stop_signal is not None:
            self.checkpoint()
            raise Preempted(self.stop_signal, self.progress.step, self.run_dir)

    @abstractmethod
    def run(self) -> dict[str, float]:
        """Train from ``self.progress`` to the end; returns the last evaluation row."""

    def start_run(self, *details: str) -> None:
        """What every ``run`` does first: print the run's header line (task, suite, algo, obs,
        ``details``, run dir) and count steps_per_s from the step it starts at."""
        cfg = self.cfg
        header = [f"{cfg.task} ({self.env.task_spec.suite})", f"algo={cfg.algo}",
                  f"obs={cfg.obs}", *details, f"run dir {self.run_dir}"]  # fmt: skip
        self.print(", ".join(header))
        self._steps_at_start = self.progress.step

    @abstractmethod
    def state_dict(self) -> dict[str, Any]: ...

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    @property
    def evaluation_envs(self) -> list | EnvWorkers:
        """Where evaluation episodes run: the environment workers when there are some."""
        return self.eval_envs if self.workers is None else self.workers

    @property
    def complete(self) -> bool:
        """True when a resumed run has nothing left to do (``close_run`` marks it)."""
        return self.progress.phase == "interact"

    def checkpoint(self) -> None:
        save_checkpoint(self.run_dir / "checkpoint.pt", self.state_dict())

    def close(self) -> None:
        """Stop the environment workers (``num_envs`` > 1); the run itself is unchanged."""
        if self.workers is not None:
            self.workers.close()

    def close_run(self, evaluate: Callable[[int, str], dict[str, float]]) -> dict[str, float]:
        """The closing step of every run: ``evaluate(step, "final")`` unless the last step was
        just evaluated, then the run marked complete in a checkpoint, then the log closed.
        Evaluating first means a run killed during the final evaluation evaluates on resume;
        returns the last evaluation row."""
        if self.progress.last_eval_step != self.progress.step:
            evaluate(self.progress.step, "final")
        self.progress.phase = "interact"
        self.checkpoint()
        self.runlog.close()
        if not self.last_eval:  # resumed right after its last evaluation: read it back
            self.last_eval = self.logged_last_eval()
        mark_complete(self.run_dir, self.progress.step, self.last_eval)
        return self.last_eval

    def score_postfix(self) -> dict[str, str]:
        """The progress line's score: the last evaluation's success, or its mean return on a
        task whose episodes report no success (DMControl, most ``gym:`` tasks)."""
        if scored_by_success(self.cfg.task):
            return {"success": f"{self.progress.last_success:.2f}"}
        return {"return": f"{self.progress.last_return:.1f}"}

    def logged_last_eval(self) -> dict[str, Any]:
        """eval.csv's last row, numbers read as numbers; empty when it has none."""
        rows = self.runlog.eval.rows()
        return {k: _number(v) for k, v in rows[-1].items()} if rows else {}

    def discard_unsaved_logs(self, drop_train=None) -> None:
        """Before a resume: drop what was logged after the checkpoint that is loaded (train rows
        beyond its step, and ``drop_train(row)``; evaluations after its last one), so the
        logs of a resumed run end exactly as an uninterrupted run's."""
        p = self.progress
        self.runlog.train.truncate_after(p.step, drop=drop_train)
        self.runlog.eval.truncate_after(max(p.last_eval_step, -1))

    def check_finite(self, logs: dict[str, float], step: int) -> None:
        """Stop with the state saved when a loss became NaN or inf."""
        bad = [k for k, v in logs.items() if not math.isfinite(v)]
        if bad:
            path = self.run_dir / "checkpoint-nonfinite.pt"
            save_checkpoint(path, self.state_dict())
            raise ModemUserError(
                f"non-finite {', '.join(bad)} at update step {step}; the model state was saved "
                f"to {path} (the last good checkpoint is {self.run_dir / 'checkpoint.pt'})"
            )

    # -- training episodes ---------------------------------------------------------------------
    def run_episode(self, act) -> tuple[float, bool]:
        """Collect one training episode in ``self.env`` with ``act(obs, t)`` and add it to
        ``self.replay`` (an :class:`~modem.agent.buffer.EpisodeBuffer` the subclass owns; the
        episode is dropped, and logged, when the simulator became unstable). Returns its return
        and success."""

        def act_one(observations: list[Observation], t: int) -> np.ndarray:
            return np.asarray(act(observations[0], t))[None]

        (episode,) = self._collect(LocalEnvs([self.env]), act_one, 1)
        if episode.dropped is not None:
            self.log_dropped(episode)
        return episode.ret, episode.success

    def episodes_to_run(self, until: int) -> int:
        """How many episodes the next side-by-side batch runs: ``num_envs``, or fewer where
        fewer full episodes reach the step ``until``, so that the batches run the episodes
        (and seeds) of ``num_envs=1``."""
        length = self.env.task_spec.episode_length
        return max(1, min(self.cfg.num_envs, -(-(until - self.progress.step) // length)))

    def run_episodes(self, act: ActBatch, count: int) -> list[EpisodeResult]:
        """The batched counterpart of ``run_episode``: ``count`` training episodes side by side
        in the environment workers, acted by ``act(observations, t)`` -> actions (count, A),
        one call per step for all of them. Returns the episodes in index order; the caller logs
        them (``log_dropped``, ``log_episode``)."""
        assert self.workers is not None, "run_episodes needs environment workers (num_envs > 1)"
        return self._collect(self.workers, act, count)

    def _collect(self, group: EnvGroup, act: ActBatch, count: int) -> list[EpisodeResult]:
        """``count`` training episodes side by side in ``group``, acted by ``act`` (its actions
        clipped to [-1, 1]). Episode ``i`` (counted from ``progress.episode``) keeps its seed
        ``train_episode_seed(seed, i)``. The complete episodes are added to ``self.replay`` in
        index order; one whose simulator became unstable, or whose worker died or stopped
        answering, is dropped (the worker is replaced). ``progress.step`` moves on by every
        step taken. Returns the episodes in index order."""
        first = self.progress.episode
        self.progress.episode += count
        records = [_Collected(first + k, group, k) for k in range(count)]
        seeds = [train_episode_seed(self.cfg.seed, r.index) for r in records]

        def clipped(observations: list[Observation], t: int) -> np.ndarray:
            return np.clip(np.asarray(act(observations, t), dtype=np.float32), -1, 1)

        step_episodes(group, seeds, clipped, records)
        out = []
        step = self.progress.step
        for rec in records:
            step += len(rec.actions)
            if rec.dropped is None:
                rec.add_to(self.replay)
            ret = float(sum(rec.rewards))
            out.append(EpisodeResult(rec.index, len(rec.actions), step, ret, rec.success,
                                     rec.dropped))  # fmt: skip
        self.progress.step = step
        for k, why in group.restart_failed():
            self.print(f"environment worker {k} replaced ({why})")
        return out

    def log_dropped(self, episode: EpisodeResult) -> None:
        """The line and train.csv row of an episode ``run_episodes`` dropped (as ``run_episode``
        logs an unstable one): ``unstable_episode``, or ``worker_failure`` for a worker that
        died or stopped answering."""
        assert episode.dropped is not None
        self.print(
            f"episode {episode.index + 1}: {episode.dropped}; episode dropped, run continues"
        )
        key = "unstable_episode" if episode.dropped.startswith("simulator") else "worker_failure"
        self.runlog.log("train", {"step": episode.end_step, key: 1})

    def evaluate_agent(
        self,
        agent: EvalAgent,
        step: int,
        phase: str,
        *,
        plan: bool = True,
        columns: dict[str, float] | None = None,
    ) -> dict[str, float]:
        """``eval_episodes`` fixed-seed episodes with ``agent`` (in the environment workers
        when there are some); one row of eval.csv (plus ``columns``)."""
        successes, returns, frames, taken = eval_episodes(
            agent, self.evaluation_envs, self.cfg, step, self.cfg.eval_episodes,
            video=self.cfg.video, plan=plan, log=self.print, width=eval_width(self.cfg),
        )  # fmt: skip
        self.progress.eval_steps += taken
        if frames:
            stem = self.run_dir / "videos" / f"eval-{step:07d}-{phase}"
            write_video(frames, stem, self.cfg.video_format)
        row = {
            "step": step,
            "env_step": step * self.cfg.action_repeat,
            "phase": phase,
            **summarize("success", successes),
            **summarize("return", returns),
            "episodes": len(successes),
            "wall_s": round(self.wall_s(), 1),
            **self.budget(step),
            **(columns or {}),
        }
        self.runlog.log("eval", row)
        self.last_eval = row
        self.progress.last_eval_step = step
        self.progress.last_success = row["success"]
        self.progress.last_return = row["return"]
        how = "" if plan else ", policy only"
        self.print(
            f"eval at step {step} ({phase}{how}): success {row['success']:.2f} "
            f"[{row['success_ci_low']:.2f}, {row['success_ci_high']:.2f}], "
            f"return {row['return']:.1f}"
        )
        return row

    def budget(self, step: int) -> dict[str, int]:
        """The interaction steps so far besides training's ``step`` (modem.budget):
        validation's, evaluation's, and training + validation."""
        p = self.progress
        return {"validation_steps": p.validation_steps, "eval_steps": p.eval_steps,
                "interaction_steps": step + p.validation_steps}  # fmt: skip

    def wall_s(self) -> float:
        """Wall-clock seconds the run has taken so far, its earlier processes' included (up to
        the checkpoint this one resumed from)."""
        return self.progress.wall_s + time.perf_counter() - self._start

    def progress_state(self) -> dict[str, Any]:
        """``progress`` as a checkpoint saves it, with the run's wall seconds so far."""
        return {**vars(self.progress), "wall_s": round(self.wall_s(), 1)}

    def restore_progress(self, saved: dict[str, Any]) -> Progress:
        """A checkpoint's ``progress``; the run's wall seconds go on from its ``wall_s`` (0 in
        a checkpoint from before it). One saved before the budget counters had them counts
        its validation and evaluation steps from eval.csv up to its last evaluation, as
        ``modem report`` reads such runs (modem.budget.budget_rows)."""
        progress = Progress(**saved)
        if "validation_steps" in saved and "eval_steps" in saved:
            return progress
        from modem.budget import budget_rows, episode_length_of

        rows = [r for r in self.runlog.eval.rows()
                if int(float(r["step"])) <= progress.last_eval_step]  # fmt: skip
        length = episode_length_of(self.cfg.task, self.run_dir)
        counted = budget_rows(rows, self.cfg, length or self.env.task_spec.episode_length)
        if counted:
            progress.validation_steps = counted[-1]["validation_steps"]
            progress.eval_steps = counted[-1]["eval_steps"]
        return progress

    def eval_due(self, step: int | None = None) -> bool:
        """True when ``step`` (default ``progress.step``) crossed an ``eval_every`` boundary
        since the last eval."""
        every = self.cfg.eval_every
        step = self.progress.step if step is None else step
        return step // every > self.progress.last_eval_step // every

    def log_episode(
        self, ret: float, success: bool, phase: str, logs: dict, step: int | None = None
    ) -> None:
        """One train.csv row per training episode, at ``step`` (default ``progress.step``)."""
        step = self.progress.step if step is None else step
        elapsed = time.perf_counter() - self._start
        sps = (step - self._steps_at_start) / max(elapsed, 1e-9)
        row = {
            "step": step,
            "env_step": step * self.cfg.action_repeat,
            "phase": phase,
            "episode_return": ret,
            "episode_success": float(success),
            "steps_per_s": sps,
            "interaction_steps": step + self.progress.validation_steps,
            **logs,
        }
        self.runlog.log("train", row)
