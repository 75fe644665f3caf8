"""The agent and its replay buffers, built from a :class:`~modem.config.train.TrainConfig` and
a task's spec: what MoDem's trainer, FERM, ``modem eval`` and ``modem diagnose`` share."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from modem.agent.agent import AgentConfig, AnchorConfig, TDMPCAgent
from modem.agent.buffer import BufferSpec
from modem.agent.handover import CHECKPOINT_KEY
from modem.agent.planner import PlannerConfig
from modem.agent.pretrained import (
    FrozenImageEncoder,
    ResNet,
    frozen_encoder_path,
    infer_architecture,
    load_resnet,
)
from modem.agent.world_model import ModelSizes
from modem.config.train import Derived, TrainConfig, augment_images
from modem.suites import scored_by_success

if TYPE_CHECKING:
    from modem.envs import ModemEnv


def load_frozen_encoder(
    cfg: TrainConfig, env: ModemEnv, model_state: dict[str, Any] | None = None, log=None
) -> FrozenImageEncoder | None:
    """The frozen ResNet of ``encoder=frozen:<path>`` (None for the conv encoder): read from the
    path, or, given a saved ``model_state``, rebuilt from it (resume and ``modem eval`` do not
    need the original file)."""
    path = frozen_encoder_path(cfg.encoder)
    if path is None:
        return None
    prefix = "encoder.frozen.resnet."
    if model_state is not None and any(k.startswith(prefix) for k in model_state):
        state = {k[len(prefix) :]: v for k, v in model_state.items() if k.startswith(prefix)}
        resnet = ResNet(*infer_architecture(state))
    else:
        resnet, description = load_resnet(path)
        if log is not None:
            log(f"frozen image encoder: {description}")
    return FrozenImageEncoder(resnet, env.task_spec.frame_stack)


def build_agent(
    cfg: TrainConfig,
    d: Derived,
    env: ModemEnv,
    device: torch.device,
    model_state: dict[str, Any] | None = None,
    log=None,
    bc_state: dict[str, Any] | None = None,
    frozen: FrozenImageEncoder | None = None,
) -> TDMPCAgent:
    """The agent of ``cfg``; ``model_state`` (a saved model) is loaded into it when given, and
    ``bc_state`` (a saved phase-1 model) as its frozen BC model. ``frozen``: the pretrained
    image encoder to use (else it is read from ``cfg.encoder``'s file, or ``model_state``)."""
    spec = env.task_spec
    agent_cfg = AgentConfig(
        lr=cfg.lr,
        augment=augment_images(cfg),
        precision=cfg.precision,
        compile=cfg.compile,
        sizes=ModelSizes(
            latent_dim=d.latent_dim,
            mlp_dim=cfg.mlp_dim,
            enc_dim=cfg.enc_dim,
            num_channels=cfg.num_channels,
        ),
        planner=PlannerConfig(
            samples=cfg.samples,
            elites=cfg.elites,
            iterations=d.iterations,
            horizon=cfg.horizon,
            horizon_warmup=cfg.horizon_warmup,
            centre=cfg.plan_centre,
            centre_std=cfg.plan_centre_std,
        ),
        anchor=AnchorConfig(
            bc_weight=cfg.bc_weight,
            ibrl=cfg.ibrl,
            mix_start=cfg.seed_steps if cfg.mix_start is None else cfg.mix_start,
            mix_steps=cfg.mix_steps,
            mix_unit=cfg.mix_unit,
            bc_centre_std=cfg.bc_centre_std,
            bc_noise=cfg.bc_noise,
            handover_validation=cfg.handover_validation,
            handover_validation_alpha=cfg.handover_validation_alpha,
            handover_validation_keep=cfg.handover_validation_keep,
            handover_validation_cost=cfg.handover_validation_cost,
            # validation compares success counts where episodes report success, else returns
            handover_validation_metric="success" if scored_by_success(cfg.task) else "return",
        ),
    )
    agent = TDMPCAgent(
        action_dim=spec.action_dim,
        image_channels=3 * spec.frame_stack if spec.has_rgb else None,
        image_size=spec.image_size if spec.has_rgb else None,
        state_dim=spec.state_dim if spec.has_state else None,
        config=agent_cfg,
        device=device,
        seed=cfg.seed,
        frozen=frozen if frozen is not None else load_frozen_encoder(cfg, env, model_state, log),
    )
    if log is not None and cfg.compile:
        log("compile: " + ", ".join(f"{name} mode={mode}" for name, mode in agent.paths.modes))
        for note in agent.compile_notes:
            log(note)
    if model_state is not None:
        agent.model.load_state_dict(model_state)
    if bc_state is not None:
        agent.snapshot_bc().load_state_dict(bc_state)
    return agent


def build_eval_agent(
    cfg: TrainConfig, d: Derived, env: ModemEnv, device: torch.device, state: dict[str, Any]
) -> TDMPCAgent:
    """The agent of a saved run (``state``: its checkpoint) as it evaluated: its model, its
    frozen BC model, its target network (IBRL's choice reads the target's Q) and its
    validation record (``handover_validation`` chooses from it the controller that evaluation
    acts with; without it evaluation would act with the BC policy). What ``modem eval`` and
    ``modem diagnose`` load."""
    agent = build_agent(
        cfg, d, env, device, model_state=state["model"], bc_state=state.get("bc_model")
    )
    agent.target.load_state_dict(state["target"])
    if agent.gate is not None and state.get(CHECKPOINT_KEY) is not None:
        agent.gate.load_state_dict(state[CHECKPOINT_KEY])
    return agent


def buffer_spec(
    cfg: TrainConfig, env: ModemEnv, capacity: int, frames_path: str | None = None
) -> BufferSpec:
    spec = env.task_spec
    return BufferSpec(
        capacity=capacity,
        episode_length=spec.episode_length,
        action_dim=spec.action_dim,
        state_dim=spec.state_dim if spec.has_state else None,
        image_size=spec.image_size if spec.has_rgb else None,
        frame_stack=spec.frame_stack,
        horizon=cfg.horizon,
        frames_path=frames_path,
    )
