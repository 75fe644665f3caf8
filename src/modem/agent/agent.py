"""The TD-MPC agent: world model + EMA target + optimisers + planner.

``update`` and ``bc_update`` do the optimisation steps around the pure losses of
:mod:`modem.agent.losses`; ``act`` plans (or runs the policy) for one observation.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from modem.agent.augment import random_shift_steps, shift_pad
from modem.agent.compiled import HotPaths, eager_notes, hot_paths
from modem.agent.handover import VALIDATION_COSTS, ValidationHandover
from modem.agent.heap import retain_freed_memory
from modem.agent.losses import (
    Batch,
    LossWeights,
    bc_loss,
    ema_update,
    frozen_image_features,
    policy_loss,
    tdmpc_loss,
)
from modem.agent.planner import (
    MPPIPlanner,
    PlannerConfig,
    elite_scores,
    head_value,
    linear_schedule,
)
from modem.agent.pretrained import FrozenImageEncoder
from modem.agent.world_model import ModelSizes, WorldModel


@dataclass(frozen=True)
class AnchorConfig:
    """Remedies that keep the demonstrations' head start (issue 11; docs/training.md). All off
    by default = the paper's MoDem. The frozen BC model (``TDMPCAgent.bc_model``: encoder +
    policy as they were after phase 1) is kept whenever one of them needs it.

    - ``bc_weight`` > 0: a BC term on the demo part of every batch in phases 2-3, TD3+BC's
      form (Fujimoto & Gu 2021): -Q / mean|Q| + bc_weight * ||pi(z_demo) - a_demo||^2 (TD3+BC's
      alpha = 2.5 is bc_weight = 0.4).
    - ``ibrl``: IBRL's rule (hengyuan-hu/ibrl rl/q_agent.py ``_act_ibrl``, ``update_critic``):
      the frozen BC policy proposes an action beside the planner's and beside pi(z') in the TD
      target; the one with the higher min-Q of the EMA target is taken.
    - ``mix_start`` / ``mix_steps``: MoDem-V2's handover (``mix_schedule``): each decision uses
      the learned planner with probability rising linearly 0 -> 1 from ``mix_start`` over
      ``mix_steps`` interaction steps, else the BC-centred planner (samples around the frozen
      BC policy's action, std ``bc_centre_std``, picked by min-Q; 0 = the BC action itself).
      ``mix_steps=0`` = off. ``mix_unit=episode``: one draw per episode (drawn at its first
      step), so an episode is acted by one of the two from start to end, not alternately.
      In training the BC controller's action gets Gaussian noise of std ``bc_noise``, or of
      the planner's ``min_std`` schedule when None (MoDem-V2).
    - ``handover_validation`` = N > 0 (ours, :class:`modem.agent.handover.ValidationHandover`):
      training keeps the schedule's share; evaluation acts with the controller that did better
      on N noise-free validation episodes (the trainer runs them at each evaluation), the
      planner only where a one-sided test puts it ahead at level ``handover_validation_alpha``;
      the frozen BC policy's side is measured once.
    """

    bc_weight: float = 0.0
    ibrl: bool = False
    mix_start: int = 0
    mix_steps: int = 0
    mix_unit: str = "step"  # step (MoDem-V2: a new draw every decision) | episode
    bc_centre_std: float = 0.1
    bc_noise: float | None = None  # the BC controller's training noise; None = min_std
    handover_validation: int = 0  # ours: deploy by N validation episodes (0 = off; handover.py)
    handover_validation_alpha: float = ValidationHandover.alpha  # ours: its test's level (same)
    handover_validation_keep: str = "last"  # ours: last | best, the planner deployed (same)
    handover_validation_cost: str = "full"  # ours: full | lean, what validation pays (same)
    handover_validation_metric: str = "success"  # ours: success | return, what it compares

    @property
    def needs_bc_model(self) -> bool:
        return self.ibrl or self.mix_steps > 0

    def planner_probability(self, step: int) -> float:
        """MoDem-V2's mix_schedule: P(act with the learned planner) at ``step``."""
        if self.mix_steps <= 0:
            return 1.0
        return linear_schedule(0.0, 1.0, self.mix_steps, step - self.mix_start)


@dataclass(frozen=True)
class AgentConfig:
    """Optimisation settings (REFERENCE.md, Losses)."""

    lr: float = 3e-4
    grad_clip: float = 10.0
    tau: float = 0.01
    target_every: int = 2  # EMA update every N model updates
    augment: bool = True
    precision: str = "fp32"  # fp32 | bf16 (autocast of convolutions and MLP hidden layers)
    sizes: ModelSizes = field(default_factory=ModelSizes)
    losses: LossWeights = field(default_factory=LossWeights)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    anchor: AnchorConfig = field(default_factory=AnchorConfig)
    # torch.compile the update's losses and the planner's inner loop (CUDA graphs on a GPU;
    # modem.agent.compiled says what stays eager); same results as eager to float rounding
    compile: bool = False


class TDMPCAgent:
    def __init__(
        self,
        *,
        action_dim: int,
        image_channels: int | None,
        image_size: int | None,
        state_dim: int | None,
        config: AgentConfig = AgentConfig(),
        device: torch.device | str = "cpu",
        seed: int = 0,
        frozen: FrozenImageEncoder | None = None,
    ) -> None:
        """``frozen``: a pretrained image encoder used instead of the learned conv stack (its
        weights never train; ``encoder=frozen:<path>``)."""
        self.cfg = config
        self.device = torch.device(device)
        if image_channels is not None and self.device.type == "cpu":
            retain_freed_memory()  # reuse the update's large blocks (modem.agent.heap)
        torch.manual_seed(seed)
        with torch.device("cpu"):  # initialised on the CPU: the same seeded weights on any device
            model = WorldModel(
                action_dim=action_dim,
                image_channels=image_channels,
                image_size=image_size,
                state_dim=state_dim,
                sizes=config.sizes,
                bf16=config.precision == "bf16",
                frozen=frozen,
            )
        self.model = model.to(self.device)
        self.copy_target()
        self.pad = shift_pad(image_size) if (image_size and config.augment) else 0
        model_params = [  # every trainable parameter but the policy's (a frozen encoder has none)
            p
            for name, p in self.model.named_parameters()
            if not name.startswith("policy.") and p.requires_grad
        ]
        self.optim = torch.optim.Adam(model_params, lr=config.lr)
        self.pi_optim = torch.optim.Adam(self.model.policy.parameters(), lr=config.lr)
        encoder_params = [p for p in self.model.encoder.parameters() if p.requires_grad]
        self.bc_optim = torch.optim.Adam(
            [*encoder_params, *self.model.policy.parameters()], lr=config.lr
        )
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        # the update's and the planner's pure functions, compiled with compile=true
        self.paths = hot_paths(config, self.device) if config.compile else HotPaths()
        self.compile_notes = eager_notes(config, frozen is not None) if config.compile else []
        self.planner = MPPIPlanner(
            self.model, action_dim, config.planner, self.generator,
            value_fn=self.paths.rollout_value, rollout_fn=self.paths.policy_rollout,
        )  # fmt: skip
        self.updates = 0
        # the model as it was after phase 1 (frozen): the BC policy of the anchoring remedies
        # and of the diagnosis; None before phase 1 or without one
        self.bc_model: WorldModel | None = None
        self.last_decision: dict[str, float] = {}  # share of BC actions in the last act call
        # evaluation only (modem eval controller=bc): every action is the frozen BC policy's own,
        # noise-free, whatever the handover's BC controller would do (BC-centred candidates
        # scored by Q with bc_centre_std > 0, IBRL's choice)
        self.act_frozen_bc = False
        self._episode_bc: torch.Tensor | None = None  # mix_unit=episode: this episode's draw
        # handover_validation: the rule that picks evaluation's controller, or None
        self.gate: ValidationHandover | None = (
            ValidationHandover(
                episodes=config.anchor.handover_validation,
                alpha=config.anchor.handover_validation_alpha,
                keep=config.anchor.handover_validation_keep,
                metric=config.anchor.handover_validation_metric,
                **VALIDATION_COSTS[config.anchor.handover_validation_cost],
            )
            if config.anchor.handover_validation > 0
            else None
        )

    def snapshot_bc(self) -> WorldModel:
        """Keep a frozen copy of the current model as the BC policy (called after phase 1)."""
        bc = copy.deepcopy(self.model)
        bc.requires_grad_(False)
        bc.eval()
        self.bc_model = bc
        return bc

    def copy_target(self) -> WorldModel:
        """A fresh EMA target = the current model (REFERENCE.md: copy it after phase 1)."""
        target = copy.deepcopy(self.model)
        target.requires_grad_(False)
        self.target = target
        return target

    @property
    def bc_acted_episode(self) -> bool | None:
        """With ``mix_unit=episode`` and one environment: whether the BC controller acted the
        current (or just finished) training episode; None otherwise."""
        if self.cfg.anchor.mix_unit != "episode" or self._episode_bc is None:
            return None
        return bool(self._episode_bc[0]) if len(self._episode_bc) == 1 else None

    @property
    def episode_controllers(self) -> list[bool] | None:
        """With ``mix_unit=episode``: for each training episode of the current (or just
        finished) batch, whether the BC controller acted it; None otherwise."""
        if self.cfg.anchor.mix_unit != "episode" or self._episode_bc is None:
            return None
        return [bool(b) for b in self._episode_bc]

    # -- acting ------------------------------------------------------------------------------
    def _obs_tensors(
        self, obs: dict[str, np.ndarray]
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        rgb = obs.get("rgb")
        state = obs.get("state")
        rgb_t = None if rgb is None else torch.from_numpy(rgb).to(self.device)[None]
        state_t = None if state is None else torch.from_numpy(state).to(self.device)[None]
        return rgb_t, state_t

    @torch.no_grad()
    def act(
        self,
        obs: dict[str, np.ndarray],
        *,
        step: int,
        first: bool,
        eval_mode: bool,
        plan: bool = True,
        policy_std: float = 0.0,
    ) -> np.ndarray:
        """Plan with MPPI (``plan``), or act with the policy (plus clipped noise ``policy_std``)."""
        rgb, state = self._obs_tensors(obs)
        z = self.model.encode(rgb, state)
        if plan:
            action = self._decide(rgb, state, z, step=step, first=first, eval_mode=eval_mode)[0]
        else:
            action = self.model.pi(z, policy_std)[0]
        return action.cpu().numpy().astype(np.float32)

    @torch.no_grad()
    def act_batch(
        self,
        observations: list[dict[str, np.ndarray]],
        *,
        step: int,
        first: bool,
        eval_mode: bool,
        plan: bool = True,
    ) -> np.ndarray:
        """Actions (N, A) for N environments side by side: one encoder pass and one batched
        planning call (each environment keeps its own samples, elites and warm start)."""
        rgb = state = None
        if "rgb" in observations[0]:
            rgb = torch.from_numpy(np.stack([o["rgb"] for o in observations])).to(self.device)
        if "state" in observations[0]:
            state = torch.from_numpy(np.stack([o["state"] for o in observations])).to(self.device)
        z = self.model.encode(rgb, state)
        if plan:
            actions = self._decide(rgb, state, z, step=step, first=first, eval_mode=eval_mode)
        else:
            actions = self.model.pi(z)
        return actions.cpu().numpy().astype(np.float32)

    def _decide(
        self,
        rgb: torch.Tensor | None,
        state: torch.Tensor | None,
        z: torch.Tensor,
        *,
        step: int,
        first: bool,
        eval_mode: bool,
    ) -> torch.Tensor:
        """Actions (N, A) for the N latents ``z``: the planner's, or, with the anchoring
        remedies (:class:`AnchorConfig`), the BC-centred planner's (handover schedule) and then
        IBRL's choice between that and the frozen BC policy's action."""
        anchor = self.cfg.anchor
        if self.act_frozen_bc and self.bc_model is not None:
            return self.bc_model.pi(self.bc_model.encode(rgb, state))
        if self.bc_model is None or not anchor.needs_bc_model:
            return self.planner.plan_batch(z, step=step, first=first, eval_mode=eval_mode)
        n = z.shape[0]
        use_bc = torch.zeros(n, dtype=torch.bool, device=z.device)
        p_plan = anchor.planner_probability(step)
        if self.gate is not None:
            p_plan = self.gate.planner_probability(p_plan, eval_mode=eval_mode)
        per_episode = anchor.mix_unit == "episode"
        if (
            per_episode
            and not first
            and self._episode_bc is not None
            and len(self._episode_bc) == n
        ):
            use_bc = self._episode_bc
        elif p_plan < 1.0:
            draw = torch.rand(n, device=z.device, generator=self._generator_on(z.device))
            use_bc = draw >= p_plan
        if per_episode and first:
            self._episode_bc = use_bc
        if not (anchor.ibrl or bool(use_bc.any())):  # the learned planner alone acts
            self.last_decision.update(bc_centred=0.0, bc_action=0.0)
            return self.planner.plan_batch(z, step=step, first=first, eval_mode=eval_mode)
        bc_action = self.bc_model.pi(self.bc_model.encode(rgb, state))  # (N, A)
        if bool(use_bc.all()):
            actions = self.bc_centred(z, bc_action, step=step, eval_mode=eval_mode)
        else:
            actions = self.planner.plan_batch(z, step=step, first=first, eval_mode=eval_mode)
            if bool(use_bc.any()):
                centred = self.bc_centred(z, bc_action, step=step, eval_mode=eval_mode)
                actions = torch.where(use_bc[:, None], centred, actions)
        took_bc = use_bc.float()
        if anchor.ibrl:  # IBRL: the higher value of the target network wins
            zt = self.target.encode(rgb, state)
            q_act, q_bc = self.ibrl_value(zt, actions), self.ibrl_value(zt, bc_action)
            pick_bc = q_bc > q_act
            actions = torch.where(pick_bc[:, None], bc_action, actions)
            self.last_decision["ibrl_bc"] = float(pick_bc.float().mean())
            took_bc = torch.maximum(took_bc, pick_bc.float())
        self.last_decision["bc_centred"] = float(use_bc.float().mean())
        self.last_decision["bc_action"] = float(took_bc.mean())
        return actions

    def ibrl_value(self, z: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The target network's value of ``actions`` (N, A) at ``z`` in IBRL's choice (N,):
        min(Q1, Q2) (IBRL, TD-MPC)."""
        return head_value(self.target, z, actions)[:, 0]

    @torch.no_grad()
    def bc_centred(
        self, z: torch.Tensor, bc_action: torch.Tensor, *, step: int, eval_mode: bool
    ) -> torch.Tensor:
        """MoDem-V2's BC branch of ``plan``: ``samples`` one-step candidates around the frozen
        BC policy's action (the first is that action itself), std ``bc_centre_std``, scored by
        min-Q of the learned model (MoDem-V2 scores them with the BC actor-critic's own Q on
        the frozen latents; we have one Q), one elite drawn by score; exploration noise
        ``min_std`` (or ``bc_noise``) in training. ``bc_centre_std=0``: the BC policy's action
        itself (plus that noise in training), as MoDem-V2 acts while seeding. Actions (N, A)."""
        pc = self.cfg.planner
        anchor = self.cfg.anchor
        n, a_dim = bc_action.shape
        gen = self._generator_on(z.device)
        explore = pc.min_std_at(step) if anchor.bc_noise is None else anchor.bc_noise
        if anchor.bc_centre_std == 0:
            if eval_mode:
                return bc_action
            noise = torch.randn(n, a_dim, device=z.device, generator=gen)
            return (bc_action + explore * noise).clamp(-1, 1)
        noise = torch.randn(n, pc.samples, a_dim, device=z.device, generator=gen)
        noise[:, 0] = 0.0
        cand = (bc_action[:, None] + anchor.bc_centre_std * noise).clamp(-1, 1)
        zs = z.repeat_interleave(pc.samples, dim=0)
        value = torch.min(*self.model.q(zs, cand.reshape(-1, a_dim))).view(n, pc.samples)
        _, elite_idx, score = elite_scores(value.nan_to_num(0.0), pc.elites, pc.temperature)
        choice = torch.multinomial(score, 1, generator=gen)[:, 0]
        rows = torch.arange(n, device=z.device)
        action = cand[rows, elite_idx[rows, choice]]
        if not eval_mode:
            noise = torch.randn(n, a_dim, device=z.device, generator=gen)
            action = action + explore * noise
        return action.clamp(-1, 1)

    def _generator_on(self, device: torch.device) -> torch.Generator | None:
        return self.generator if self.generator.device == device else None

    # -- learning ----------------------------------------------------------------------------
    def augment(self, batch: Batch, steps: int | None = None) -> Batch:
        """Image shift on the first ``steps`` (default all) observations (training only)."""
        if batch.rgb is None or self.pad == 0:
            return batch
        rgb = batch.rgb if steps is None else batch.rgb[:steps]
        return batch._replace(rgb=random_shift_steps(rgb, self.pad, self.generator))

    def update(
        self,
        batch: Batch,
        *,
        n_demo: int = 0,
        train_encoder: bool = True,
        train_policy: bool = True,
    ) -> tuple[np.ndarray, dict[str, float]]:
        """One world-model + policy update; returns new priorities (B,) and logs.

        ``n_demo``: the first rows of the batch that are demos (the BC terms of
        :class:`AnchorConfig` use them). ``train_encoder=False`` / ``train_policy=False`` keep
        the encoder / the policy as they are (MoDem-V2 ``freeze_bc`` during model pretraining).
        A frozen image encoder runs once on the batch; its features serve the model, the target
        and the BC model (:func:`~modem.agent.losses.frozen_image_features`).
        """
        anchor = self.cfg.anchor
        batch = self.augment(batch)
        self.model.train()
        image_features = frozen_image_features(self.model, batch)
        frozen = [] if train_encoder else [
            p for p in self.model.encoder.parameters() if p.requires_grad
        ]  # fmt: skip
        for p in frozen:
            p.requires_grad_(False)
        try:
            loss, priorities, latents, logs = tdmpc_loss(
                self.model,
                self.target,
                batch,
                self.cfg.losses,
                bc_model=self.bc_model if anchor.ibrl else None,
                image_features=image_features,
                terms=self.paths.tdmpc_terms,
            )
            self.optim.zero_grad(set_to_none=True)
            loss.backward()
        finally:
            for p in frozen:
                p.requires_grad_(True)
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for g in self.optim.param_groups for p in g["params"]], self.cfg.grad_clip
        )
        self.optim.step()

        if train_policy:
            demo = None
            if anchor.bc_weight > 0 and n_demo > 0:
                demo = (latents[0][:n_demo], batch.action[0, :n_demo])
            pi_loss, pi_logs = policy_loss(
                self.model, latents, self.cfg.losses.rho, demo=demo, bc_weight=anchor.bc_weight,
                terms=self.paths.policy_terms,
            )  # fmt: skip
            self.pi_optim.zero_grad(set_to_none=True)
            pi_loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.policy.parameters(), self.cfg.grad_clip)
            self.pi_optim.step()
            logs.update(pi_logs)

        self.updates += 1
        if self.updates % self.cfg.target_every == 0:
            ema_update(self.model, self.target, self.cfg.tau)
        self.model.eval()
        logs.update(grad_norm=float(grad_norm))
        return priorities.cpu().numpy(), logs

    def bc_update(
        self, batch: Batch, image_features: torch.Tensor | None = None
    ) -> dict[str, float]:
        """One behaviour-cloning step of encoder + policy (phase 1): only o_0 is used.
        ``image_features``: precomputed features of a frozen image encoder for o_0 (then
        ``batch.rgb`` is unused and not augmented)."""
        if image_features is None:
            batch = self.augment(batch, steps=1)
        self.model.train()
        loss, logs = bc_loss(self.model, batch, image_features)
        self.bc_optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(
            [p for g in self.bc_optim.param_groups for p in g["params"]], self.cfg.grad_clip
        )
        self.bc_optim.step()
        self.model.eval()
        return logs
