"""FERM (Zhan et al. 2020, "A Framework for Efficient Robotic Manipulation"): contrastive
pretraining of the image encoder on the demos, then SAC from pixels with the demos in the
replay buffer and random-shift augmentation.

The run, top to bottom (:meth:`FERMRunner.run`):

1. ``phase_pretrain``: ``ferm.pretrain_updates`` CURL updates on the demo frames only (the
   replay buffer holds nothing else yet), the key encoder following by EMA (FERM's
   ``--warmup_cpc 1600 --warmup_cpc_ema``); then the untrained policy on the pretrained
   encoder is evaluated at step 0 (phase ``init``).
2. ``phase_seed``: ``seed_steps`` interaction steps with uniform random actions, no updates
   (FERM's ``--init_steps``).
3. ``phase_interact``: one SAC update before every interaction step (critic every update,
   actor and temperature every ``ferm.actor_update_every``, target EMA every
   ``ferm.target_update_every``; CURL every ``ferm.curl_every``), on uniform batches of the
   replay buffer, demos included; evaluation every ``eval_every`` steps, checkpoints every
   ``checkpoint_every``.

Differences from the FERM code, each for a reason:

- Encoder: MoDem's conv layout at the run's image size (:func:`conv_layout`; six stride-2
  layers at 224 px) instead of CURL's 4 layers of 3x3 convs with stride 1 after the first,
  whose flattened output at 224 px (32 x 105 x 105 = 353K features, a 17.6M-weight Linear)
  would dwarf everything else: both methods get the same observation and conv budget.
- Augmentation: MoDem's random shift (pad ``image_size/21`` px) instead of FERM's random
  84-of-100 px crop; the same observations and augmentation as MoDem (``augment=false`` to
  switch it off).
- One Adam optimiser for the CURL loss (encoder + W). CURL/FERM step two Adam optimisers over
  the encoder (``encoder_optimizer`` and ``cpc_optimizer``, whose parameters include it), which
  applies the contrastive gradient twice; with ``ferm.lr`` = 1e-3 it is one step here.
- Replay: the shared :class:`EpisodeBuffer` with horizon 1, whose priorities are never updated
  (uniform sampling, as FERM's buffer); it leaves the last transition of every episode out of
  sampling (it zeroes the last ``horizon`` start priorities), 1 in 100 on Meta-World.
- The CURL loss during RL is on (``ferm.curl_every=1``, curl_sac); FERM's released sim script
  runs rad_sac, without it: ``ferm.curl_every=0``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modem.agent.augment import random_shift, shift_pad
from modem.agent.buffer import EpisodeBuffer, sample_mixed
from modem.agent.build import buffer_spec
from modem.agent.losses import Batch
from modem.baselines.curl import Bilinear, info_nce
from modem.baselines.sac import (
    Actor,
    Critic,
    actor_loss,
    alpha_loss,
    critic_loss,
    critic_target,
    sample_squashed,
    soft_update,
    weight_init,
)
from modem.config.train import TrainConfig, augment_images, to_dict
from modem.demos.training import add_demos, load_training_demos
from modem.envs import ModemEnv, TaskSpec
from modem.runner import Runner, _write

# CURL/FERM's Adam betas: actor and critic (--actor_beta/--critic_beta 0.9), temperature
# (--alpha_beta 0.5); the encoder/CURL optimiser uses PyTorch's default (0.9, 0.999).
ACTOR_CRITIC_BETAS = (0.9, 0.999)
ALPHA_BETAS = (0.5, 0.999)


def _f(value: torch.Tensor) -> float:
    """A logged scalar."""
    return float(value.detach())


@dataclass(frozen=True)
class FERMConfig:
    """What the FERM agent needs (the ``ferm.*`` settings, plus two shared ones)."""

    batch_size: int = 128
    lr: float = 1e-3
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    gamma: float = 0.99
    critic_tau: float = 0.01
    encoder_tau: float = 0.05
    actor_update_every: int = 2
    target_update_every: int = 2
    curl_every: int = 1
    feature_dim: int = 50
    hidden: int = 1024
    num_channels: int = 32  # conv channels (shared setting num_channels)
    augment: bool = True  # random shift of the training images (shared setting augment)
    bf16: bool = False  # bf16 autocast of the convolutions (shared setting precision=bf16)

    @classmethod
    def from_train(cls, cfg: TrainConfig) -> FERMConfig:
        own = {k: v for k, v in asdict(cfg.ferm).items() if k != "pretrain_updates"}
        return cls(
            **own,
            num_channels=cfg.num_channels,
            augment=augment_images(cfg),
            bf16=cfg.precision == "bf16",
        )


class FERMAgent:
    """Critic (pixel encoder + two Q MLPs) and its EMA target, actor on the critic's conv
    features, learned temperature, CURL's W; their optimisers and one torch generator for
    every random draw (shifts, policy noise), so that a checkpoint restores them all."""

    def __init__(
        self,
        *,
        action_dim: int,
        image_channels: int,
        image_size: int,
        state_dim: int | None,
        config: FERMConfig = FERMConfig(),
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.cfg = config
        self.device = torch.device(device)
        self.action_dim = action_dim
        torch.manual_seed(seed)
        c = config
        q = state_dim or 0
        self.critic = Critic(
            image_channels, image_size, c.num_channels, c.feature_dim, q, c.hidden, action_dim,
            bf16=c.bf16,
        )  # fmt: skip
        self.critic.apply(weight_init)
        self.actor = Actor(self.critic.encoder.conv_dim, c.feature_dim, q, c.hidden, action_dim)
        self.actor.apply(weight_init)
        self.curl = Bilinear(c.feature_dim)
        for net in (self.critic, self.actor, self.curl):
            net.to(self.device)
        self.critic.encoder.conv.to(memory_format=torch.channels_last)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(
            math.log(c.init_temperature), device=self.device, requires_grad=True
        )
        self.target_entropy = -float(action_dim)  # CURL/FERM: -|A|
        self.critic_optim = torch.optim.Adam(
            self.critic.parameters(), lr=c.lr, betas=ACTOR_CRITIC_BETAS
        )
        self.actor_optim = torch.optim.Adam(
            self.actor.parameters(), lr=c.lr, betas=ACTOR_CRITIC_BETAS
        )
        self.alpha_optim = torch.optim.Adam([self.log_alpha], lr=c.alpha_lr, betas=ALPHA_BETAS)
        self.curl_optim = torch.optim.Adam(
            [*self.critic.encoder.parameters(), *self.curl.parameters()], lr=c.lr
        )
        self.pad = shift_pad(image_size) if c.augment else 0
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.updates = 0  # SAC updates done (pretraining updates are not counted)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def parameter_count(self) -> int:
        nets = (self.critic, self.actor, self.curl)
        return sum(p.numel() for net in nets for p in net.parameters()) + 1

    # -- acting ------------------------------------------------------------------------------
    @torch.no_grad()
    def act_batch(
        self,
        observations: list[dict[str, np.ndarray]],
        *,
        step: int = 0,
        first: bool = False,
        eval_mode: bool,
        plan: bool = True,
    ) -> np.ndarray:
        """Actions (N, A) for N observations: tanh of the mean (``eval_mode``) or a sample of
        the squashed Gaussian. ``step``, ``first`` and ``plan`` are unused (no planner)."""
        rgb = torch.from_numpy(np.stack([o["rgb"] for o in observations])).to(self.device)
        state = None
        if "state" in observations[0]:
            state = torch.from_numpy(np.stack([o["state"] for o in observations])).to(self.device)
        mu, log_std = self.actor(self.critic.encoder.conv_features(rgb), state)
        action = torch.tanh(mu) if eval_mode else sample_squashed(mu, log_std, self.generator)[0]
        return action.cpu().numpy().astype(np.float32)

    def act(self, obs: dict[str, np.ndarray], *, eval_mode: bool) -> np.ndarray:
        """The action (A,) for one observation."""
        return self.act_batch([obs], eval_mode=eval_mode)[0]

    # -- learning ----------------------------------------------------------------------------
    def shift(self, rgb: torch.Tensor) -> torch.Tensor:
        """A random shift of each image (training only; identity with ``augment=false``)."""
        return random_shift(rgb, self.pad, self.generator)

    def curl_step(
        self, anchor: torch.Tensor, positive: torch.Tensor, *, ema: bool
    ) -> dict[str, float]:
        """One InfoNCE step of the critic's encoder and W: queries from the encoder on
        ``anchor``, keys from the EMA encoder on ``positive``; with ``ema``, the key encoder
        then follows (pretraining; during RL it moves with the critic target)."""
        queries = self.critic.encoder(anchor)
        with torch.no_grad():
            keys = self.critic_target.encoder(positive)
        loss, accuracy = info_nce(queries, keys, self.curl.W)
        self.curl_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.curl_optim.step()
        if ema:
            soft_update(self.critic.encoder, self.critic_target.encoder, self.cfg.encoder_tau)
        return {"curl_loss": _f(loss), "curl_accuracy": _f(accuracy)}

    def pretrain_update(self, batch: Batch) -> dict[str, float]:
        """One contrastive update on o_0 of ``batch``: two independent shifts of each frame."""
        rgb = batch.rgb[0]
        return self.curl_step(self.shift(rgb), self.shift(rgb), ema=True)

    def update(self, batch: Batch) -> dict[str, float]:
        """One SAC update on (o_0, a_0, r_0, o_1) of ``batch`` (+ CURL every ``curl_every``)."""
        c = self.cfg
        rgb, next_rgb = self.shift(batch.rgb[0]), self.shift(batch.rgb[1])
        state = next_state = None
        if batch.state is not None:
            state, next_state = batch.state[0], batch.state[1]
        action, reward = batch.action[0], batch.reward[0]
        logs: dict[str, float] = {}

        # critic: soft TD target from the target critic and a fresh action at o_1
        with torch.no_grad():
            mu, log_std = self.actor(self.critic.encoder.conv_features(next_rgb), next_state)
            next_action, next_log_pi = sample_squashed(mu, log_std, self.generator)
            tq1, tq2 = self.critic_target(next_rgb, next_state, next_action)
            target = critic_target(reward, tq1, tq2, next_log_pi, self.alpha, c.gamma)
        q1, q2 = self.critic(rgb, state, action)
        loss = critic_loss(q1, q2, target)
        self.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optim.step()
        logs.update(critic_loss=_f(loss), q=_f(q1.mean()), target_q=_f(target.mean()))

        # actor and temperature, on detached encoder features
        if self.updates % c.actor_update_every == 0:
            with torch.no_grad():
                conv = self.critic.encoder.conv_features(rgb)
                features = self.critic.encoder.head(conv)
            mu, log_std = self.actor(conv, state)
            pi, log_pi = sample_squashed(mu, log_std, self.generator)
            pq1, pq2 = self.critic.q(features, state, pi)
            loss_pi = actor_loss(self.alpha.detach(), log_pi, pq1, pq2)
            self.actor_optim.zero_grad(set_to_none=True)
            loss_pi.backward()
            self.actor_optim.step()
            loss_alpha = alpha_loss(self.log_alpha, log_pi.detach(), self.target_entropy)
            self.alpha_optim.zero_grad(set_to_none=True)
            loss_alpha.backward()
            self.alpha_optim.step()
            logs.update(
                actor_loss=_f(loss_pi),
                alpha_loss=_f(loss_alpha),
                entropy=_f(-log_pi.mean()),
                log_std=_f(log_std.mean()),
            )

        # target critic (Q heads with critic_tau, encoder = CURL key encoder with encoder_tau)
        if self.updates % c.target_update_every == 0:
            soft_update(self.critic.q1, self.critic_target.q1, c.critic_tau)
            soft_update(self.critic.q2, self.critic_target.q2, c.critic_tau)
            soft_update(self.critic.encoder, self.critic_target.encoder, c.encoder_tau)

        # CURL: anchor = the critic's shift of o_0, positive = another shift (CURL sample_cpc)
        if c.curl_every and self.updates % c.curl_every == 0:
            logs.update(self.curl_step(rgb, self.shift(batch.rgb[0]), ema=False))
        self.updates += 1
        logs["alpha"] = _f(self.alpha)
        return logs

    # -- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Tensors, numbers and dicts only (checkpoints load with ``weights_only=True``)."""
        return {
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor": self.actor.state_dict(),
            "curl": self.curl.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "critic_optim": self.critic_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "alpha_optim": self.alpha_optim.state_dict(),
            "curl_optim": self.curl_optim.state_dict(),
            "updates": self.updates,
            "generator": self.generator.get_state(),
        }

    def load_networks(self, state: dict[str, Any]) -> None:
        """The networks and the temperature only (enough to act: ``modem eval``)."""
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor.load_state_dict(state["actor"])
        self.curl.load_state_dict(state["curl"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.load_networks(state)
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.alpha_optim.load_state_dict(state["alpha_optim"])
        self.curl_optim.load_state_dict(state["curl_optim"])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])


def build_ferm_agent(cfg: TrainConfig, spec: TaskSpec, device: torch.device) -> FERMAgent:
    if not spec.has_rgb:
        raise ValueError("FERM needs image observations")
    return FERMAgent(
        action_dim=spec.action_dim,
        image_channels=3 * spec.frame_stack,
        image_size=spec.image_size,
        state_dim=spec.state_dim if spec.has_state else None,
        config=FERMConfig.from_train(cfg),
        device=device,
        seed=cfg.seed,
    )


class _Mean:
    """Running means of logged scalars (one train.csv row per episode)."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, logs: dict[str, float]) -> None:
        for k, v in logs.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
            self.counts[k] = self.counts.get(k, 0) + 1

    def result(self) -> dict[str, float]:
        return {k: s / self.counts[k] for k, s in self.sums.items()}


class FERMRunner(Runner):
    """A FERM run: one replay buffer (demos first, then every training episode), sampled
    uniformly (its priorities are never updated, so all stay at 1)."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, log=_write, *, resume: bool = False):
        super().__init__(cfg, run_dir, log)
        spec = self.env.task_spec
        self.agent = build_ferm_agent(cfg, spec, self.device)
        capacity = cfg.steps + cfg.demos * spec.episode_length
        frames_path = str(run_dir / "replay_frames.npy")
        # horizon 1: (o_0, a_0, r_0, o_1) transitions
        self.replay = EpisodeBuffer(
            replace(buffer_spec(cfg, self.env, capacity, frames_path), horizon=1), reopen=resume
        )
        if not resume:  # on resume the demos come back with the replay buffer
            demos = load_training_demos(cfg, log)
            assert demos is not None  # check() requires demos for algo=ferm
            add_demos(self.replay, demos, cfg.obs)
        self.rng = np.random.default_rng(cfg.seed)

    @staticmethod
    def eval_agent(
        cfg: TrainConfig, env: ModemEnv, state: dict[str, Any], device: torch.device
    ) -> FERMAgent:
        """The agent of a checkpoint, for ``modem eval`` (deterministic: tanh of the mean)."""
        agent = build_ferm_agent(cfg, env.task_spec, device)
        agent.load_networks(state["agent"])
        return agent

    def sample(self) -> Batch:
        batch, _ = sample_mixed(
            self.replay, None, self.cfg.ferm.batch_size, 0.0, self.rng, self.device, 1
        )
        return batch

    def evaluate(self, step: int, phase: str) -> dict[str, float]:
        return self.evaluate_agent(self.agent, step, phase, plan=False)

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "config": to_dict(self.cfg),
            "progress": self.progress_state(),
            "agent": self.agent.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": self.rng.bit_generator.state,
            "replay": self.replay.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.replay.load_state_dict(state["replay"])
        self.progress = self.restore_progress(state["progress"])

    def checkpoint(self) -> None:
        self.replay.flush()
        super().checkpoint()

    # -- the phases ------------------------------------------------------------------------
    def phase_pretrain(self) -> None:
        """Contrastive pretraining of the encoder on the demos, then the step-0 evaluation."""
        n = self.cfg.ferm.pretrain_updates
        self.print(f"pretraining the encoder: {n} contrastive updates on the demos")
        means = _Mean()
        start = time.perf_counter()
        for i in range(n):
            logs = self.agent.pretrain_update(self.sample())
            self.check_finite(logs, i)
            means.add(logs)
        seconds = time.perf_counter() - start
        row = {"step": 0, "phase": "pretrain", **means.result(), "pretrain_s": seconds}
        if n:
            row["update_ms"] = 1000 * seconds / n
            last = {f"last_{k}": v for k, v in logs.items()}
            row.update(last)
        self.runlog.log("train", row)
        self.progress.phase = "pretrain"
        self.evaluate(0, "init")
        self.checkpoint()

    def phase_seed(self, bar) -> None:
        """``seed_steps`` interaction steps with uniform random actions, no updates."""
        cfg = self.cfg
        if self.progress.step < min(cfg.seed_steps, cfg.steps):
            self.print(f"seeding {cfg.seed_steps} steps with random actions")
        last_ckpt = self.progress.step
        bar.set_postfix(phase="seed")
        shape = self.env.action_space.shape
        while self.progress.step < min(cfg.seed_steps, cfg.steps):
            ret, success = self.run_episode(lambda obs, t: self.rng.uniform(-1, 1, shape))
            bar.update(self.progress.step - bar.n)
            self.log_episode(ret, success, "seed", {})
            if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                self.checkpoint()
                last_ckpt = self.progress.step
        self.progress.phase = "seed"
        self.checkpoint()

    def interact_episode(self) -> tuple[float, bool, dict[str, float]]:
        """One training episode with the stochastic policy and one SAC update before every
        step; returns its return, success and the mean of the update logs."""
        means = _Mean()
        update_s = 0.0

        def act(obs: dict[str, np.ndarray], t: int) -> np.ndarray:
            nonlocal update_s
            start = time.perf_counter()
            logs = self.agent.update(self.sample())
            update_s += time.perf_counter() - start
            self.check_finite(logs, self.agent.updates)
            means.add(logs)
            return self.agent.act(obs, eval_mode=False)

        ret, success = self.run_episode(act)
        logs = means.result()
        logs["update_ms"] = 1000 * update_s / max(1, means.counts.get("critic_loss", 0))
        logs["updates"] = self.agent.updates
        logs["wall_s"] = round(self.wall_s(), 1)
        return ret, success, logs

    def phase_interact(self, bar) -> None:
        """SAC: one update before every interaction step; evaluations and checkpoints."""
        cfg = self.cfg
        if self.progress.step < cfg.steps:
            self.print("interactive learning: SAC with one update per step")
        last_ckpt = self.progress.step
        bar.set_postfix(phase="interact", **self.score_postfix())
        while self.progress.step < cfg.steps:
            ret, success, logs = self.interact_episode()
            bar.update(self.progress.step - bar.n)
            self.log_episode(ret, success, "interact", logs)
            if self.eval_due():
                self.evaluate(self.progress.step, "interact")
                bar.set_postfix(phase="interact", **self.score_postfix())
            if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                self.checkpoint()
                last_ckpt = self.progress.step

    def run(self) -> dict[str, float]:
        from modem.progress import progress_bar

        cfg = self.cfg
        self.start_run(f"{self.agent.parameter_count():,} parameters", f"device {self.device}")
        if self.progress.phase == "start":
            self.phase_pretrain()
        with progress_bar(cfg.steps, self.progress.step) as bar:
            if self.progress.phase == "pretrain":
                self.phase_seed(bar)
            if self.progress.phase == "seed":
                self.phase_interact(bar)
        return self.close_run(self.evaluate)
