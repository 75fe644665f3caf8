"""MPPI in the latent space of the world model (REFERENCE.md, Planner; TD-MPC's ``plan``).

Batched over samples: only the horizon and the iterations are Python loops.
"""

from __future__ import annotations

from collections.abc import Callable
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

    def horizon_at(self, step: int) -> int:
        return int(min(self.horizon, linear_schedule(1, self.horizon, self.horizon_warmup, step)))

    def min_std_at(self, step: int) -> float:
        return linear_schedule(self.min_std_start, self.min_std_end, self.min_std_steps, step)


def rollout_value(
    model: torch.nn.Module,
    z: torch.Tensor,
    actions: torch.Tensor,
    end_noise: torch.Tensor | None,
    *,
    gamma: float,
    policy_std: float,
) -> torch.Tensor:
    """The inner loop of an MPPI iteration: the latent rollout of the N states ``z`` (N, Z)
    under ``actions`` (H, N, A) and its score, the discounted predicted rewards + gamma^H times
    the value at the end, where pi acts with noise ``policy_std * end_noise`` (``end_noise``
    (N, A), or None): min(Q1, Q2). (N, 1). Tensors in, tensors out: compiled with
    compile=true."""
    g, discount = torch.zeros(z.shape[0], 1, device=z.device), 1.0
    for t in range(actions.shape[0]):
        z, reward = model.next(z, actions[t])
        g = g + discount * reward
        discount *= gamma
    end_action = model.pi(z, policy_std, end_noise)
    return head_value(model, z, end_action, start=g, discount=discount)


def head_value(
    model: torch.nn.Module,
    z: torch.Tensor,
    action: torch.Tensor,
    *,
    start: torch.Tensor | float = 0.0,
    discount: float = 1.0,
) -> torch.Tensor:
    """``start + discount * min(Q1, Q2)(z, action)`` (N, 1): the planner's value at the
    horizon and IBRL's choice (``TDMPCAgent.ibrl_value``) share it."""
    q1, q2 = model.q(z, action)
    return start + discount * torch.min(q1, q2)


def policy_rollout(
    model: torch.nn.Module,
    z: torch.Tensor,
    count: int,
    horizon: int,
    std: float,
    noise: list[torch.Tensor] | None,
) -> torch.Tensor:
    """``count`` rollouts of the policy in the latent model from each of the N states ``z``
    (N, Z), with pi's noise ``std * noise[t]`` (N * count, A) at step t (None: no noise):
    actions (H, N, count, A). Tensors in, tensors out: compiled with compile=true."""
    n = z.shape[0]
    steps = []
    zp = z.repeat_interleave(count, dim=0)
    for t in range(horizon):
        action_t = model.pi(zp, std, None if noise is None else noise[t])
        steps.append(action_t.view(n, count, -1))
        if t + 1 < horizon:
            zp, _ = model.next(zp, action_t)
    return torch.stack(steps)


class MPPIPlanner:
    """``plan(z, step, first, eval_mode)`` -> action (A,). ``model`` provides ``next(z, a)``,
    ``q(z, a)`` and ``pi(z, std, noise)`` (a :class:`~modem.agent.world_model.WorldModel`).
    ``value_fn`` / ``rollout_fn``: :func:`rollout_value` and :func:`policy_rollout`, or their
    compiled forms (:mod:`modem.agent.compiled`)."""

    def __init__(
        self,
        model: torch.nn.Module,
        action_dim: int,
        config: PlannerConfig,
        generator: torch.Generator | None = None,
        *,
        value_fn: Callable[..., torch.Tensor] = rollout_value,
        rollout_fn: Callable[..., torch.Tensor] = policy_rollout,
    ) -> None:
        self.model = model
        self.action_dim = action_dim
        self.cfg = config
        self.generator = generator
        self.value_fn = value_fn
        self.rollout_fn = rollout_fn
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

    def _pi_noise(self, rows: int, std: float, device: torch.device) -> torch.Tensor | None:
        """pi's noise draws (rows, A), from the global generator as ``pi`` would draw them."""
        if std <= 0:
            return None
        return torch.randn(rows, self.action_dim, device=device)

    @torch.no_grad()
    def value(self, z: torch.Tensor, actions: torch.Tensor, horizon: int) -> torch.Tensor:
        """Discounted predicted rewards + gamma^H min Q at the end (:func:`rollout_value`):
        (N, 1) for z (N, Z), actions (H, N, A)."""
        cfg = self.cfg
        return self.value_fn(
            self.model, z, actions[:horizon], self._pi_noise(z.shape[0], cfg.policy_std, z.device),
            gamma=cfg.gamma, policy_std=cfg.policy_std,
        )  # fmt: skip

    @torch.no_grad()
    def plan(self, z: torch.Tensor, *, step: int, first: bool, eval_mode: bool) -> torch.Tensor:
        """Plan from one latent state ``z`` (1, Z) or (Z,): the action (A,)."""
        return self.plan_batch(z.reshape(1, -1), step=step, first=first, eval_mode=eval_mode)[0]

    @torch.no_grad()
    def policy_rollouts(
        self, z: torch.Tensor, count: int, horizon: int, std: float
    ) -> torch.Tensor:
        """``count`` rollouts of the policy (plus clipped noise ``std``) in the latent model from
        each of the N states ``z`` (N, Z): actions (H, N, count, A) (:func:`policy_rollout`)."""
        rows = z.shape[0] * count
        noise = None if std <= 0 else [self._pi_noise(rows, std, z.device) for _ in range(horizon)]
        return self.rollout_fn(self.model, z, count, horizon, std, noise)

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
