"""DAPG (Rajeswaran et al., RSS 2018): behaviour cloning on the demos, then natural policy
gradient with a demo-augmented gradient, from states (the paper's oracle baseline).

The run, top to bottom (:meth:`DAPGRunner.run`):

1. ``initialise``: BC of the Gaussian MLP policy on the demos (skipped with ``demos=0``: plain
   NPG from the initial policy), an evaluation of the mean action at step 0 (phase ``init``), a
   checkpoint.
2. ``iteration`` until ``steps`` interaction steps: ``dapg.trajectories`` episodes with the
   stochastic policy (``dapg.workers`` processes), GAE advantages from the value baseline, one
   normalised NPG step on the RL samples plus the demo term ``lam_0 * lam_1 ** k``
   (:func:`modem.baselines.npg.dapg_update`), then the baseline refit on the new returns. One
   train.csv row per iteration; evaluations every ``eval_every`` steps, checkpoints every
   ``checkpoint_every`` steps, both at iteration ends.
3. A final evaluation unless the last step was just evaluated.

Episode ``i`` (counted over the run) is reset with seed ``seed * 1_000_003 + i``, as MoDem's
trainer does, and draws its action noise from ``numpy.random.default_rng(that seed)``, so the
batches do not depend on the worker count and a resumed run repeats the uninterrupted one.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modem.baselines.npg import (
    GaussianMLP,
    ValueBaseline,
    behaviour_clone,
    dapg_update,
    demo_weight,
    discounted_sum,
    gae_advantages,
    mean_action,
)
from modem.config.train import TrainConfig, to_dict
from modem.demos.training import load_training_demos
from modem.envs import ModemEnv
from modem.errors import ModemUserError
from modem.runner import Runner, _write, make_train_env, train_episode_seed


# -- rollouts ---------------------------------------------------------------------------------
@dataclass
class Rollout:
    """One training episode: T states s_0..s_{T-1}, the T sampled (unclipped) actions and
    rewards; ``success`` at any step; ``terminated`` by the env (not truncated); ``unstable``
    when the simulator diverged (the episode is then left out of the update)."""

    states: np.ndarray  # float32 (T, S)
    actions: np.ndarray  # float32 (T, A)
    rewards: np.ndarray  # float64 (T,)
    success: bool
    terminated: bool
    unstable: bool


def episode_seed(seed: int, episode: int) -> int:
    return train_episode_seed(seed, episode)  # as the Trainer's episodes


def rollout_episodes(
    env: ModemEnv, weights: dict[str, np.ndarray], episodes: list[int], seed: int
) -> list[Rollout]:
    """Run episodes ``episodes`` (run-wide indices) with the Gaussian policy ``weights``:
    action = mean + exp(log_std) * noise, the noise from the episode's own generator. The env
    clips actions to [-1, 1]; the sampled action is what the update sees (as mjrl)."""
    std = np.exp(weights["log_std"].astype(np.float64))
    out = []
    for episode in episodes:
        s = episode_seed(seed, episode)
        rng = np.random.default_rng(s)
        obs, _ = env.reset(seed=s)
        states, actions, rewards = [], [], []
        success = terminated = unstable = False
        for _ in range(env.task_spec.episode_length):
            state = obs["state"]
            action = mean_action(weights, state) + std * rng.standard_normal(std.shape[0])
            obs, reward, terminated, truncated, info = env.step(
                np.clip(action, -1, 1).astype(np.float32)
            )
            states.append(state)
            actions.append(action.astype(np.float32))
            rewards.append(reward)
            success = bool(info["success"])
            unstable = bool(info["unstable"]) or not np.all(np.isfinite(obs["state"]))
            if terminated or truncated or unstable:
                break
        out.append(Rollout(np.stack(states), np.stack(actions), np.asarray(rewards, np.float64),
                           success, bool(terminated), unstable))  # fmt: skip
    return out


_WORKER_ENV: ModemEnv | None = None


def _worker_init(cfg: TrainConfig) -> None:
    """Each worker process builds its env once (its construction seed is irrelevant: every
    episode is reset with its own seed)."""
    global _WORKER_ENV
    torch.set_num_threads(1)
    _WORKER_ENV = make_train_env(cfg, cfg.seed)


def _worker_rollouts(job: tuple[dict[str, np.ndarray], list[int], int]) -> list[Rollout]:
    assert _WORKER_ENV is not None, "worker used before _worker_init"
    weights, episodes, seed = job
    return rollout_episodes(_WORKER_ENV, weights, episodes, seed)


class Sampler:
    """Collects episodes in this process (``workers=1``, on ``env``) or in a pool of
    ``workers`` spawned processes, each with its own env; the policy travels as numpy arrays.
    The episodes come back in index order either way."""

    def __init__(self, cfg: TrainConfig, env: ModemEnv, workers: int) -> None:
        self.cfg, self.env, self.workers = cfg, env, workers
        self.pool: Any = None
        if workers > 1:
            ctx = mp.get_context("spawn")
            self.pool = ctx.Pool(workers, initializer=_worker_init, initargs=(cfg,))

    def collect(self, weights: dict[str, np.ndarray], first: int, count: int) -> list[Rollout]:
        episodes = list(range(first, first + count))
        if self.pool is None:
            return rollout_episodes(self.env, weights, episodes, self.cfg.seed)
        chunks = [c.tolist() for c in np.array_split(episodes, self.workers) if len(c)]
        jobs = [(weights, chunk, self.cfg.seed) for chunk in chunks]
        return [r for part in self.pool.map(_worker_rollouts, jobs) for r in part]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool.join()
            self.pool = None


# -- evaluation agent -------------------------------------------------------------------------
class MeanActionAgent:
    """The policy's mean action, clipped to [-1, 1], for evaluation (an
    :class:`modem.runner.EvalAgent`)."""

    def __init__(self, policy: GaussianMLP) -> None:
        self.policy = policy

    def act_batch(
        self, observations: list[dict[str, np.ndarray]], *, step: int, first: bool,
        eval_mode: bool, plan: bool = True,
    ) -> np.ndarray:  # fmt: skip
        states = torch.from_numpy(np.stack([o["state"] for o in observations]).astype(np.float32))
        with torch.no_grad():
            return np.clip(self.policy(states).numpy(), -1, 1)


def build_policy(cfg: TrainConfig, state_dim: int, action_dim: int) -> GaussianMLP:
    return GaussianMLP(
        state_dim, action_dim, (cfg.dapg.hidden, cfg.dapg.hidden),
        init_log_std=cfg.dapg.init_log_std, min_log_std=cfg.dapg.min_log_std, seed=cfg.seed,
    )  # fmt: skip


# -- the run ----------------------------------------------------------------------------------
class DAPGRunner(Runner):
    """DAPG (or NPG with ``demos=0``) on state observations; see the module docstring."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, log=_write, *, resume: bool = False):
        if cfg.obs != "state":
            raise ModemUserError(f"algo=dapg is state-based; use obs=state, not {cfg.obs!r}")
        super().__init__(cfg, run_dir, log)
        spec = self.env.task_spec
        self.policy = build_policy(cfg, spec.state_dim, spec.action_dim)
        self.baseline = ValueBaseline(
            spec.state_dim, cfg.dapg.vf_hidden, lr=cfg.dapg.vf_lr,
            weight_decay=cfg.dapg.vf_weight_decay, seed=cfg.seed + 1,
        )  # fmt: skip
        self.demos = load_training_demos(cfg, log)
        self.demo_states: np.ndarray | None = None
        self.demo_actions: np.ndarray | None = None
        if self.demos is not None:
            self.demo_states = np.concatenate([ep.states[:-1] for ep in self.demos.episodes])
            self.demo_actions = np.concatenate([ep.actions for ep in self.demos.episodes])
        self.iteration = 0  # NPG updates done
        self.rng = np.random.default_rng(cfg.seed)  # BC and value-fit minibatches

    # -- phases -----------------------------------------------------------------------------
    def initialise(self) -> None:
        """BC on the demos (if any), the step-0 evaluation, a checkpoint."""
        cfg = self.cfg
        if self.demo_states is not None and self.demo_actions is not None and cfg.dapg.bc_epochs:
            n = len(self.demo_states)
            self.print(f"DAPG: BC initialisation, {cfg.dapg.bc_epochs} epochs on {n} demo steps")
            logs = behaviour_clone(
                self.policy, self.demo_states, self.demo_actions, epochs=cfg.dapg.bc_epochs,
                batch_size=cfg.dapg.bc_batch_size, lr=cfg.dapg.bc_lr, rng=self.rng,
            )  # fmt: skip
            self.check_finite(logs, 0)
            self.runlog.log("train", {"step": 0, "phase": "bc", **logs})
        self.evaluate_agent(MeanActionAgent(self.policy), 0, "init", plan=False)
        self.progress.phase = "bc"
        self.checkpoint()

    def run_iteration(self, sampler: Sampler) -> dict[str, float]:
        """Collect a batch, one DAPG step, refit the baseline; returns the train.csv row."""
        cfg = self.cfg
        start = time.perf_counter()
        paths = sampler.collect(
            self.policy.numpy_weights(), self.progress.episode, cfg.dapg.trajectories
        )
        collect_s = time.perf_counter() - start
        steps = sum(len(p.rewards) for p in paths)
        self.progress.episode += len(paths)
        self.progress.step += steps
        good = [p for p in paths if not p.unstable]
        if not good:
            raise ModemUserError(
                f"all {len(paths)} episodes of iteration {self.iteration} hit simulator "
                "instability; nothing to learn from"
            )
        returns = [discounted_sum(p.rewards, cfg.dapg.gamma) for p in good]
        advantages = [
            gae_advantages(p.rewards, self.baseline.predict(p.states), cfg.dapg.gamma,
                           cfg.dapg.gae_lambda, p.terminated)
            for p in good
        ]  # fmt: skip
        weight = demo_weight(cfg.dapg.lambda0, cfg.dapg.lambda1, self.iteration)
        step = dapg_update(
            self.policy,
            np.concatenate([p.states for p in good]),
            np.concatenate([p.actions for p in good]),
            np.concatenate(advantages),
            step_size=cfg.dapg.step_size,
            cg_iterations=cfg.dapg.cg_iterations,
            damping=cfg.dapg.cg_damping,
            demo_obs=self.demo_states,
            demo_act=self.demo_actions,
            demo_adv=weight if self.demo_states is not None else 0.0,
        )
        vf_before, vf_after = self.baseline.fit(
            [p.states for p in good], returns, epochs=cfg.dapg.vf_epochs,
            batch_size=cfg.dapg.vf_batch_size, rng=self.rng,
        )  # fmt: skip
        self.iteration += 1
        episode_returns = [float(p.rewards.sum()) for p in paths]
        logs = {
            "return_mean": float(np.mean(episode_returns)),
            "return_std": float(np.std(episode_returns)),
            "success_rate": float(np.mean([p.success for p in paths])),
            "policy_std": float(torch.exp(self.policy.log_std.detach()).mean()),
            "demo_weight": weight if self.demo_states is not None else 0.0,
            **step.logs(),
            "vf_error_before": vf_before,
            "vf_error_after": vf_after,
        }
        self.check_finite(logs, self.iteration)
        elapsed = time.perf_counter() - start
        return {
            "step": self.progress.step,
            "env_step": self.progress.step * cfg.action_repeat,
            "phase": "interact",
            "iteration": self.iteration,
            "episodes": len(paths),
            "unstable_episodes": len(paths) - len(good),
            **logs,
            "collect_steps_per_s": steps / max(collect_s, 1e-9),
            "collect_env_steps_per_s": steps * cfg.action_repeat / max(collect_s, 1e-9),
            "iteration_s": elapsed,
        }

    def run(self) -> dict[str, float]:
        cfg = self.cfg
        demos = "no demos (NPG)" if self.demos is None else f"{len(self.demos.episodes)} demos"
        self.start_run(
            demos,
            f"policy {sum(p.numel() for p in self.policy.trainable()):,} parameters",
            f"{cfg.dapg.trajectories} episodes per iteration on {cfg.dapg.workers} worker(s)",
        )
        if self.progress.phase == "start":
            self.initialise()
        if self.progress.phase == "bc":
            sampler = Sampler(cfg, self.env, cfg.dapg.workers)
            try:
                last_ckpt = self.progress.step
                while self.progress.step < cfg.steps:
                    row = self.run_iteration(sampler)
                    self.runlog.log("train", row)
                    self.print(
                        f"iteration {row['iteration']}: step {row['step']}/{cfg.steps}, return "
                        f"{row['return_mean']:.1f}, success {row['success_rate']:.2f}, std "
                        f"{row['policy_std']:.3f}, kl {row['kl']:.4f}, "
                        f"{row['collect_steps_per_s']:.0f} steps/s collecting, "
                        f"{row['iteration_s']:.1f} s"
                    )
                    if self.eval_due():
                        self.evaluate_agent(
                            MeanActionAgent(self.policy), self.progress.step, "interact",
                            plan=False,
                        )  # fmt: skip
                    if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                        self.checkpoint()
                        last_ckpt = self.progress.step
            finally:
                sampler.close()
        return self.close_run(
            lambda step, phase: self.evaluate_agent(
                MeanActionAgent(self.policy), step, phase, plan=False
            )
        )

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "config": to_dict(self.cfg),
            "progress": self.progress_state(),
            "policy": self.policy.state_dict(),
            "baseline": self.baseline.net.state_dict(),
            "baseline_optim": self.baseline.optim.state_dict(),
            "iteration": self.iteration,
            "numpy_rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.baseline.net.load_state_dict(state["baseline"])
        self.baseline.optim.load_state_dict(state["baseline_optim"])
        self.iteration = int(state["iteration"])
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        self.progress = self.restore_progress(state["progress"])

    # -- modem eval -------------------------------------------------------------------------
    @staticmethod
    def eval_agent(
        cfg: TrainConfig, env: ModemEnv, state: dict[str, Any], device: torch.device
    ) -> MeanActionAgent:
        """The checkpoint's policy, acting with its mean (DAPG runs on the CPU)."""
        spec = env.task_spec
        policy = build_policy(cfg, spec.state_dim, spec.action_dim)
        policy.load_state_dict(state["policy"])
        return MeanActionAgent(policy)
