"""What every training algorithm shares: run-dir logging, checkpoints, fixed-seed evaluation.

:class:`Runner` is the base of MoDem's :class:`~modem.trainer.Trainer` and of the baselines
(:mod:`modem.baselines`). A runner owns its env, evaluation envs, run log and progress
counters; it implements ``run``, ``state_dict`` / ``load_state_dict`` and says when it is
``complete``. Evaluation rows look the same for every algorithm, so ``modem report`` puts them
on one plot.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from modem.config.train import TrainConfig, env_reward, to_dict
from modem.envs import ModemEnv, make_env
from modem.errors import ModemUserError
from modem.runlog import RunLog, save_checkpoint

EVAL_SEED_BASE = 10**9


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


def _number(text: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        return text


# -- setup -------------------------------------------------------------------------------------
def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ModemUserError("device=cuda but no CUDA GPU is visible; use device=auto or cpu")
    return torch.device(name)


def make_train_env(cfg: TrainConfig, seed: int) -> ModemEnv:
    return make_env(
        cfg.task,
        obs=cfg.obs,
        image_size=cfg.image_size,
        frame_stack=cfg.frame_stack,
        action_repeat=cfg.action_repeat,
        seed=seed,
        render_quality=cfg.render_quality,
        reward=env_reward(cfg),
    )


def make_eval_envs(cfg: TrainConfig) -> list[ModemEnv]:
    """``eval_parallel`` evaluation envs (at most one per evaluation episode); every episode is
    reset with its own seed, so their construction seed does not matter."""
    count = max(1, min(cfg.eval_parallel, cfg.eval_episodes))
    return [make_train_env(cfg, EVAL_SEED_BASE + cfg.seed) for _ in range(count)]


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


def eval_episodes(
    agent: EvalAgent,
    envs: list[ModemEnv],
    cfg: TrainConfig,
    step: int,
    episodes: int,
    video: bool = False,
    *,
    plan: bool = True,
) -> tuple[list[float], list[float], list[np.ndarray]]:
    """Evaluation episodes on fixed seeds (episode j: ``EVAL_SEED_BASE + 1000 seed + j``),
    ``len(envs)`` at a time side by side with batched planning without noise (``plan``) or
    the policy. Returns successes, returns, and the frames of the first episode when ``video``."""
    successes: list[float] = []
    returns: list[float] = []
    frames: list[np.ndarray] = []
    for first_episode in range(0, episodes, len(envs)):
        group = envs[: min(len(envs), episodes - first_episode)]
        obs = [env.reset(seed=EVAL_SEED_BASE + cfg.seed * 1000 + first_episode + k)[0]
               for k, env in enumerate(group)]  # fmt: skip
        ret, success, done = [0.0] * len(group), [False] * len(group), [False] * len(group)
        for t in range(group[0].task_spec.episode_length):
            actions = agent.act_batch(obs, step=step, first=t == 0, eval_mode=True, plan=plan)
            for k, env in enumerate(group):
                if done[k]:  # ended early (simulator instability): its last obs stands in
                    continue
                obs[k], reward, _, truncated, info = env.step(actions[k])
                ret[k] += reward
                success[k] = bool(info["success"])
                done[k] = truncated
                if video and first_episode == 0 and k == 0 and env.task_spec.has_rgb:
                    frames.append(obs[k]["rgb"][-3:].transpose(1, 2, 0))  # the frame just rendered
            if all(done):
                break
        successes += [float(s) for s in success]
        returns += ret
    return successes, returns, frames


VIDEO_FORMATS = ("mp4", "gif")
VIDEO_FPS = 20  # one frame per interaction step


def write_video(frames: list[np.ndarray], path: Path, video_format: str = "mp4") -> Path:
    """One episode's frames (H, W, 3) as ``path`` with the suffix of ``video_format``
    (``.mp4``: H.264, yuv420p, plays in browsers; ``.gif``), written atomically. A ``.mp4`` or
    ``.gif`` suffix of ``path`` is replaced, any other name gets the suffix appended."""
    if video_format not in VIDEO_FORMATS:
        raise ValueError(f"video_format={video_format!r}; use one of {', '.join(VIDEO_FORMATS)}")
    stem = path.with_suffix("") if path.suffix.lower() in (".mp4", ".gif") else path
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
        return {name: mean, f"{name}_ci_low": centre - half, f"{name}_ci_high": centre + half}
    half = 1.96 * float(arr.std(ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    return {name: mean, f"{name}_ci_low": mean - half, f"{name}_ci_high": mean + half}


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
        self.eval_envs = make_eval_envs(cfg)
        self.progress = Progress()
        self.runlog = RunLog(
            run_dir, tensorboard=cfg.tensorboard, wandb=cfg.wandb, config=to_dict(cfg)
        )
        self._start = time.perf_counter()
        self._steps_at_start = 0
        self.last_eval: dict[str, float] = {}

    @abstractmethod
    def run(self) -> dict[str, float]:
        """Train from ``self.progress`` to the end; returns the last evaluation row."""

    @abstractmethod
    def state_dict(self) -> dict[str, Any]: ...

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    @property
    def complete(self) -> bool:
        """True when a resumed run has nothing left to do (``close_run`` marks it)."""
        return self.progress.phase == "interact"

    def checkpoint(self) -> None:
        save_checkpoint(self.run_dir / "checkpoint.pt", self.state_dict())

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
            rows = self.runlog.eval.rows()
            self.last_eval = {k: _number(v) for k, v in rows[-1].items()} if rows else {}
        return self.last_eval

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

    # -- one training episode ------------------------------------------------------------------
    def run_episode(self, act) -> tuple[float, bool]:
        """Collect one training episode with ``act(obs, t)`` and add it to ``self.replay`` (an
        :class:`~modem.agent.buffer.EpisodeBuffer` the subclass owns; the episode is dropped,
        and logged, when the simulator became unstable). Returns its return and success."""
        env = self.env
        seed = self.cfg.seed * 1_000_003 + self.progress.episode
        self.progress.episode += 1
        obs, _ = env.reset(seed=seed)
        frames, states, actions, rewards = [], [], [], []
        ret, success, complete = 0.0, False, True

        def observe(o):
            if "rgb" in o:
                frames.append(o["rgb"][-3:])
            if "state" in o:
                if not np.all(np.isfinite(o["state"])):
                    return False
                states.append(o["state"])
            return True

        observe(obs)
        for t in range(env.task_spec.episode_length):
            action = np.clip(np.asarray(act(obs, t), dtype=np.float32), -1, 1)
            obs, reward, _, truncated, info = env.step(action)
            actions.append(action)
            rewards.append(reward)
            ret += reward
            success = info["success"]
            if info["unstable"] or not observe(obs):
                complete = False
                break
            if truncated:
                break
        self.progress.step += len(actions)
        if complete:
            self.replay.add_episode(
                np.stack(frames) if frames else None,
                np.stack(states) if states else None,
                np.stack(actions),
                np.asarray(rewards, dtype=np.float32),
            )
        else:
            self.print(
                f"episode {self.progress.episode}: simulator instability at step "
                f"{len(actions)}; episode dropped, run continues"
            )
            self.runlog.log("train", {"step": self.progress.step, "unstable_episode": 1})
        return ret, bool(success)

    def evaluate_agent(
        self, agent: EvalAgent, step: int, phase: str, *, plan: bool = True
    ) -> dict[str, float]:
        """``eval_episodes`` fixed-seed episodes with ``agent``; one row of eval.csv."""
        successes, returns, frames = eval_episodes(
            agent, self.eval_envs, self.cfg, step, self.cfg.eval_episodes,
            video=self.cfg.video, plan=plan,
        )  # fmt: skip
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
            "wall_s": round(time.perf_counter() - self._start, 1),
        }
        self.runlog.log("eval", row)
        self.last_eval = row
        self.progress.last_eval_step = step
        self.progress.last_success = row["success"]
        how = "" if plan else ", policy only"
        self.print(
            f"eval at step {step} ({phase}{how}): success {row['success']:.2f} "
            f"[{row['success_ci_low']:.2f}, {row['success_ci_high']:.2f}], "
            f"return {row['return']:.1f}"
        )
        return row

    def eval_due(self) -> bool:
        """True when ``progress.step`` crossed an ``eval_every`` boundary since the last eval."""
        every = self.cfg.eval_every
        return self.progress.step // every > self.progress.last_eval_step // every

    def log_episode(self, ret: float, success: bool, phase: str, logs: dict) -> None:
        """One train.csv row per training episode."""
        elapsed = time.perf_counter() - self._start
        sps = (self.progress.step - self._steps_at_start) / max(elapsed, 1e-9)
        row = {
            "step": self.progress.step,
            "env_step": self.progress.step * self.cfg.action_repeat,
            "phase": phase,
            "episode_return": ret,
            "episode_success": float(success),
            "steps_per_s": sps,
            **logs,
        }
        self.runlog.log("train", row)
