"""MPPI in the latent space of the world model (REFERENCE.md, Planner; TD-MPC's ``plan``).

Batched over samples: only the horizon and the iterations are Python loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    """``start`` -> ``end`` linearly over ``duration`` steps, then ``end``."""
    mix = min(max(step / duration, 0.0), 1.0) if duration > 0 else 1.0
    return (1.0 - mix) * start + mix * end


@dataclass(frozen=True)
class PlannerConfig:
    """Defaults are REFERENCE.md's; ``iterations`` is per suite (Adroit 8, Meta-World 4,
    DMControl 6, humanoid 8)."""

    samples: int = 512
    elites: int = 64
    iterations: int = 6
    policy_fraction: float = 0.05  # 5% extra sequences from the policy (25 of 512)
    horizon: int = 5
    horizon_warmup: int = 25_000  # horizon grows linearly from 1 to `horizon` over these steps
    temperature: float = 0.5
    momentum: float = 0.1
    max_std: float = 2.0
    min_std_start: float = 0.1
    min_std_end: float = 0.05
    min_std_steps: int = 12_500
    gamma: float = 0.99
    policy_std: float = 0.05  # noise of the policy sequences and of pi at the horizon

    def horizon_at(self, step: int) -> int:
        return int(min(self.horizon, linear_schedule(1, self.horizon, self.horizon_warmup, step)))

    def min_std_at(self, step: int) -> float:
        return linear_schedule(self.min_std_start, self.min_std_end, self.min_std_steps, step)


class MPPIPlanner:
    """``plan(z, step, first, eval_mode)`` -> action (A,). ``model`` provides ``next(z, a)``,
    ``q(z, a)`` and ``pi(z, std)`` (a :class:`~modem.agent.world_model.WorldModel`)."""

    def __init__(
        self,
        model: torch.nn.Module,
        action_dim: int,
        config: PlannerConfig,
        generator: torch.Generator | None = None,
    ) -> None:
        self.model = model
        self.action_dim = action_dim
        self.cfg = config
        self.generator = generator
        self._prev_mean: torch.Tensor | None = None

    def _randn(self, *shape: int, device: torch.device) -> torch.Tensor:
        if self.generator is not None and self.generator.device == device:
            return torch.randn(*shape, device=device, generator=self.generator)
        return torch.randn(*shape, device=device)

    @torch.no_grad()
    def value(self, z: torch.Tensor, actions: torch.Tensor, horizon: int) -> torch.Tensor:
        """Discounted predicted rewards + gamma^H min Q at the end: (N, 1) for z (N, Z),
        actions (H, N, A)."""
        g, discount = torch.zeros(z.shape[0], 1, device=z.device), 1.0
        for t in range(horizon):
            z, reward = self.model.next(z, actions[t])
            g = g + discount * reward
            discount *= self.cfg.gamma
        q1, q2 = self.model.q(z, self.model.pi(z, self.cfg.policy_std))
        return g + discount * torch.min(q1, q2)

    @torch.no_grad()
    def plan(self, z: torch.Tensor, *, step: int, first: bool, eval_mode: bool) -> torch.Tensor:
        """Plan from one latent state ``z`` (1, Z) or (Z,)."""
        cfg = self.cfg
        z = z.reshape(1, -1)
        dev = z.device
        horizon = cfg.horizon_at(step)
        num_pi = int(cfg.policy_fraction * cfg.samples)
        pi_actions = None
        if num_pi > 0:
            pi_actions = torch.empty(horizon, num_pi, self.action_dim, device=dev)
            zp = z.repeat(num_pi, 1)
            for t in range(horizon):
                pi_actions[t] = self.model.pi(zp, cfg.policy_std)
                zp, _ = self.model.next(zp, pi_actions[t])

        z_all = z.repeat(cfg.samples + num_pi, 1)
        mean = torch.zeros(horizon, self.action_dim, device=dev)
        std = torch.full((horizon, self.action_dim), cfg.max_std, device=dev)
        if not first and self._prev_mean is not None and self._prev_mean.shape[0] > 1:
            n = min(horizon - 1, self._prev_mean.shape[0] - 1)
            mean[:n] = self._prev_mean[1 : n + 1]
        min_std = cfg.min_std_at(step)
        for _ in range(cfg.iterations):
            noise = self._randn(horizon, cfg.samples, self.action_dim, device=dev)
            actions = (mean[:, None] + std[:, None] * noise).clamp(-1, 1)
            if pi_actions is not None:
                actions = torch.cat([actions, pi_actions], dim=1)
            value = self.value(z_all, actions, horizon).nan_to_num_(0.0)
            elite_idx = torch.topk(value.squeeze(1), cfg.elites, dim=0).indices
            elite_value, elite_actions = value[elite_idx], actions[:, elite_idx]
            score = torch.exp(cfg.temperature * (elite_value - elite_value.max()))
            score = score / score.sum()
            new_mean = (score[None] * elite_actions).sum(dim=1) / (score.sum() + 1e-9)
            new_std = torch.sqrt(
                (score[None] * (elite_actions - new_mean[:, None]) ** 2).sum(dim=1)
                / (score.sum() + 1e-9)
            ).clamp(min_std, cfg.max_std)
            mean = cfg.momentum * mean + (1 - cfg.momentum) * new_mean
            std = new_std

        # one elite, drawn by score; its first action (plus noise in training)
        choice = torch.multinomial(score.squeeze(1), 1, generator=self._gen_for(dev)).item()
        self._prev_mean = mean
        action = elite_actions[0, choice]
        if not eval_mode:
            action = action + std[0] * self._randn(self.action_dim, device=dev)
        return action.clamp(-1, 1)

    def _gen_for(self, device: torch.device) -> torch.Generator | None:
        if self.generator is not None and self.generator.device == device:
            return self.generator
        return None
