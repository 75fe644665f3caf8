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


def elite_scores(
    value: torch.Tensor, elites: int, temperature: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The top ``elites`` of ``value`` (N, S) per row and their normalised scores
    exp(temperature * (v - max v)): elite values, elite indices and scores, each (N, E)."""
    elite_value, elite_idx = torch.topk(value, elites, dim=1)
    score = torch.exp(temperature * (elite_value - elite_value.max(1, True).values))
    return elite_value, elite_idx, score / score.sum(1, keepdim=True)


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
    # Where the first iteration's samples come from: "zero" = N(warm-start mean, max_std) plus
    # the policy_fraction policy sequences (TD-MPC / MoDem); "policy" = every sample is a
    # rollout of the policy in the latent model with clipped noise ``centre_std`` (MoDem-V2,
    # facebookresearch/modemv2 algorithm/tdmpc.py ``plan``: the learned trajectories start from
    # the actor's rollouts, min_std 0.1 in its scripts); later iterations refit mean and std
    # to the elites as usual.
    centre: str = "zero"
    centre_std: float = 0.1
    # The value of a sequence from the Q heads at its end: TD-MPC takes min(Q1, Q2) (weights
    # 1, 0, 0); with an ensemble (several pairs of Q heads) MoDem-V2 scores every head's return
    # G_k and takes min_w * min_k G_k + mean_w * mean_k G_k + std_w * std_k G_k (its scripts:
    # 0, 1, -10: an uncertainty penalty).
    value_min_w: float = 1.0
    value_mean_w: float = 0.0
    value_std_w: float = 0.0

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
        # ``record_stats``: after each plan, ``last_stats`` holds the last iteration's spread of
        # sample values, the share of elites (and of the chosen elite) that came from policy
        # rollouts, and the elite score concentration (``modem diagnose``); off while training
        self.record_stats = False
        self.last_stats: dict = {}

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
        cfg = self.cfg
        end_action = self.model.pi(z, cfg.policy_std)
        if (cfg.value_min_w, cfg.value_mean_w, cfg.value_std_w) == (1.0, 0.0, 0.0) and len(
            getattr(self.model, "q_heads", ())
        ) <= 2:
            q1, q2 = self.model.q(z, end_action)
            return g + discount * torch.min(q1, q2)
        returns = g + discount * self.model.q_all(z, end_action)  # (K, N, 1), every head
        value = cfg.value_min_w * returns.min(0).values + cfg.value_mean_w * returns.mean(0)
        if cfg.value_std_w:
            value = value + cfg.value_std_w * returns.std(0)
        return value

    @torch.no_grad()
    def plan(self, z: torch.Tensor, *, step: int, first: bool, eval_mode: bool) -> torch.Tensor:
        """Plan from one latent state ``z`` (1, Z) or (Z,): the action (A,)."""
        return self.plan_batch(z.reshape(1, -1), step=step, first=first, eval_mode=eval_mode)[0]

    @torch.no_grad()
    def policy_rollouts(
        self, z: torch.Tensor, count: int, horizon: int, std: float
    ) -> torch.Tensor:
        """``count`` rollouts of the policy (plus clipped noise ``std``) in the latent model from
        each of the N states ``z`` (N, Z): actions (H, N, count, A)."""
        n = z.shape[0]
        out = torch.empty(horizon, n, count, self.action_dim, device=z.device)
        zp = z.repeat_interleave(count, dim=0)
        for t in range(horizon):
            action_t = self.model.pi(zp, std)
            out[t] = action_t.view(n, count, self.action_dim)
            if t + 1 < horizon:
                zp, _ = self.model.next(zp, action_t)
        return out

    @torch.no_grad()
    def plan_batch(
        self, z: torch.Tensor, *, step: int, first: bool, eval_mode: bool
    ) -> torch.Tensor:
        """Plan from N latent states ``z`` (N, Z) at once, each with its own samples, elites and
        warm start (N environments side by side): actions (N, A). N = 1 is TD-MPC's planner.
        With ``record_stats`` set, ``last_stats`` holds what the diagnosis reads (see there)."""
        cfg = self.cfg
        n, dev, a_dim = z.shape[0], z.device, self.action_dim
        horizon = cfg.horizon_at(step)
        centred = cfg.centre == "policy"
        num_pi = 0 if centred else int(cfg.policy_fraction * cfg.samples)
        per_state = cfg.samples + num_pi
        pi_actions = self.policy_rollouts(z, num_pi, horizon, cfg.policy_std) if num_pi else None

        z_all = z.repeat_interleave(per_state, dim=0)  # (N * per_state, Z)
        mean = torch.zeros(horizon, n, a_dim, device=dev)
        std = torch.full((horizon, n, a_dim), cfg.max_std, device=dev)
        prev = self._prev_mean
        if not first and prev is not None and prev.shape[0] > 1 and prev.shape[1] == n:
            k = min(horizon - 1, prev.shape[0] - 1)
            mean[:k] = prev[1 : k + 1]
        min_std = cfg.min_std_at(step)
        for i in range(cfg.iterations):
            if centred and i == 0:  # MoDem-V2: start from the policy's own rollouts
                actions = self.policy_rollouts(z, cfg.samples, horizon, cfg.centre_std)
            else:
                noise = self._randn(horizon, n, cfg.samples, a_dim, device=dev)
                actions = (mean[:, :, None] + std[:, :, None] * noise).clamp(-1, 1)
            if pi_actions is not None:
                actions = torch.cat([actions, pi_actions], dim=2)  # (H, N, per_state, A)
            flat = actions.reshape(horizon, n * per_state, a_dim)
            value = self.value(z_all, flat, horizon).nan_to_num_(0.0).view(n, per_state)
            elite_value, elite_idx, score = elite_scores(value, cfg.elites, cfg.temperature)
            index = elite_idx[None, :, :, None].expand(horizon, n, cfg.elites, a_dim)
            elite_actions = actions.gather(2, index)  # (H, N, E, A)
            weight = score[None, :, :, None]
            total = score.sum(1)[None, :, None] + 1e-9
            new_mean = (weight * elite_actions).sum(dim=2) / total
            spread = (weight * (elite_actions - new_mean[:, :, None]) ** 2).sum(dim=2) / total
            new_std = torch.sqrt(spread).clamp(min_std, cfg.max_std)
            mean = (
                new_mean
                if (centred and i == 0)
                else (cfg.momentum * mean + (1 - cfg.momentum) * new_mean)
            )
            std = new_std

        # per state: one elite, drawn by score; its first action (plus noise in training)
        choice = torch.multinomial(score, 1, generator=self._gen_for(dev))[:, 0]  # (N,)
        self._prev_mean = mean
        action = elite_actions[0, torch.arange(n, device=dev), choice]  # (N, A)
        if self.record_stats:
            from_policy = elite_idx >= cfg.samples  # the policy_fraction sequences
            if centred and cfg.iterations == 1:
                from_policy = torch.ones_like(from_policy)
            chosen = elite_idx[torch.arange(n, device=dev), choice]
            self.last_stats = {
                "value_std": float(value.std(dim=1).mean()),
                "value_range": float((value.max(1).values - value.min(1).values).mean()),
                "elite_value_std": float(elite_value.std(dim=1).mean()),
                "elite_from_policy": float(from_policy.float().mean()),
                "chosen_from_policy": float(from_policy.gather(1, choice[:, None]).float().mean()),
                "chosen_index": chosen.cpu().tolist(),
                "score_max": float(score.max(1).values.mean()),
            }
        if not eval_mode:
            action = action + std[0] * self._randn(n, a_dim, device=dev)
        return action.clamp(-1, 1)

    def _gen_for(self, device: torch.device) -> torch.Generator | None:
        if self.generator is not None and self.generator.device == device:
            return self.generator
        return None
