"""MoDem's Algorithm 1 as three named phases, read top to bottom:

1. ``phase_1_pretrain_policy``: behaviour cloning of encoder + policy on the demos.
2. ``phase_2_seed``: seeding episodes with the BC policy plus noise (uniform random actions for
   TD-MPC), then model pretraining updates on seed data + oversampled demos.
3. ``phase_3_interact``: planning with MPPI, one update per interaction step (done at episode
   ends, as the reference), annealed oversampling, periodic evaluation and checkpoints.

The baselines TD-MPC, TD-MPC with demos and BC are configurations of the same loop
(``algo=tdmpc|tdmpc-demos|bc|bc-frozen``); DAPG and FERM are runners of their own
(:mod:`modem.baselines`) on the same :class:`~modem.runner.Runner` base. Every episode
``i`` is reset with seed ``seed * 1_000_003 + i`` and evaluation episode ``j`` with
``10**9 + seed * 1000 + j``, so a resumed run replays the same layouts without env RNG state.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modem.agent.agent import AgentConfig, AnchorConfig, TDMPCAgent
from modem.agent.buffer import BufferSpec, EpisodeBuffer, sample_mixed, stack_indices
from modem.agent.losses import Batch, LossWeights
from modem.agent.planner import PlannerConfig, linear_schedule
from modem.agent.pretrained import (
    FrozenImageEncoder,
    ResNet,
    frozen_encoder_path,
    infer_architecture,
    load_resnet,
)
from modem.agent.world_model import ModelSizes
from modem.config.train import Derived, TrainConfig, augment_images, derive, to_dict
from modem.demos.format import DemoSet
from modem.envs import ModemEnv
from modem.errors import ModemUserError
from modem.runlog import load_checkpoint
from modem.runner import (  # noqa: F401 - re-exported: the run machinery lives in modem.runner
    EVAL_SEED_BASE,
    Progress,
    Runner,
    _write,
    eval_episodes,
    make_eval_envs,
    make_train_env,
    pick_device,
    summarize,
    write_video,
)


# -- setup -----------------------------------------------------------------------------------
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
) -> TDMPCAgent:
    """The agent of ``cfg``; ``model_state`` (a saved model) is loaded into it when given, and
    ``bc_state`` (a saved phase-1 model) as its frozen BC model."""
    spec = env.task_spec
    agent_cfg = AgentConfig(
        lr=cfg.lr,
        augment=augment_images(cfg),
        precision=cfg.precision,
        sizes=ModelSizes(
            latent_dim=d.latent_dim,
            mlp_dim=cfg.mlp_dim,
            enc_dim=cfg.enc_dim,
            num_channels=cfg.num_channels,
        ),
        losses=LossWeights(),
        q_pairs=cfg.q_pairs,
        planner=PlannerConfig(
            samples=cfg.samples,
            elites=cfg.elites,
            iterations=d.iterations,
            horizon=cfg.horizon,
            horizon_warmup=cfg.horizon_warmup,
            centre=cfg.plan_centre,
            centre_std=cfg.plan_centre_std,
            value_min_w=cfg.value_min_w,
            value_mean_w=cfg.value_mean_w,
            value_std_w=cfg.value_std_w,
        ),
        anchor=AnchorConfig(
            bc_weight=cfg.bc_weight,
            bc_encoder=cfg.bc_encoder,
            ibrl=cfg.ibrl,
            mix_start=cfg.seed_steps if cfg.mix_start is None else cfg.mix_start,
            mix_steps=cfg.mix_steps,
            mix_unit=cfg.mix_unit,
            bc_centre_std=cfg.bc_centre_std,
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
        frozen=load_frozen_encoder(cfg, env, model_state, log),
    )
    if model_state is not None:
        agent.model.load_state_dict(model_state)
    if bc_state is not None:
        agent.snapshot_bc().load_state_dict(bc_state)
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


def demo_cache_path(cfg: TrainConfig, source: str) -> Path:
    import os

    root = Path(cfg.demo_dir or os.environ.get("MODEM_CACHE", "~/.cache/modem")).expanduser()
    if cfg.demo_dir and root.suffix == ".hdf5":
        return root
    if not cfg.demo_dir:
        root = root / "demos"
    name = f"{source}-{cfg.image_size}px" if "rgb" in cfg.obs else f"{source}-state"
    return root / cfg.task / f"{name}.hdf5"


def load_training_demos(cfg: TrainConfig, log=_write) -> DemoSet | None:
    """The demos of the run: from ``demo_dir`` or the cache, collected there when missing."""
    if cfg.demos == 0:
        return None
    from modem.demos.format import load_demos, save_demos
    from modem.demos.sources import collect, default_source

    source = cfg.demo_source or default_source(cfg.task)
    path = demo_cache_path(cfg, source)
    size = cfg.image_size if "rgb" in cfg.obs else None
    if path.is_file():
        demos = load_demos(path, image_size=size, max_episodes=cfg.demos)
        if len(demos.episodes) >= cfg.demos:
            log(f"demos: {cfg.demos} from {path}")
            return _checked(demos, cfg, path)
    log(f"demos: collecting {cfg.demos} with source={source} into {path}")
    demos = collect(cfg.task, n=cfg.demos, source=source, image_size=size, data=cfg.data_dir)
    save_demos(demos, path)
    return _checked(demos, cfg, path)


def _checked(demos: DemoSet, cfg: TrainConfig, path: Path) -> DemoSet:
    from modem.demos.check import validate

    validate(demos, cfg.task, origin=str(path))
    if "rgb" in cfg.obs and demos.episodes[0].frames is None:
        raise ModemUserError(f"{path} has no frames, but obs={cfg.obs} needs images")
    return demos


def add_demos(buffer: EpisodeBuffer, demos: DemoSet, obs: str) -> None:
    for ep in demos.episodes:
        states = ep.states if obs == "state" else ep.proprio
        frames = ep.frames if "rgb" in obs else None
        buffer.add_episode(frames, states if "state" in obs else None, ep.actions, ep.rewards)


# -- the run ---------------------------------------------------------------------------------
class Trainer(Runner):
    """MoDem, TD-MPC (with or without demos) and end-to-end BC: the three phases."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, log=_write, *, resume: bool = False):
        super().__init__(cfg, run_dir, log)
        spec = self.env.task_spec
        self.d = derive(cfg, spec.suite, spec.episode_length)
        model_state = None  # a resumed run rebuilds a frozen encoder from its own checkpoint
        if resume and frozen_encoder_path(cfg.encoder):
            model_state = load_checkpoint(run_dir / "checkpoint.pt")["model"]
        self.agent = build_agent(cfg, self.d, self.env, self.device, model_state, log)
        self.demos = load_training_demos(cfg, log) if cfg.algo != "tdmpc" else None
        self.demo_buffer: EpisodeBuffer | None = None
        if self.demos is not None and (self.d.phases.oversample or self.d.phases.bc_pretrain):
            self.demo_buffer = EpisodeBuffer(
                buffer_spec(cfg, self.env, cfg.demos * spec.episode_length)
            )
            add_demos(self.demo_buffer, self.demos, cfg.obs)
        capacity = cfg.steps + (
            cfg.demos * spec.episode_length if self.d.phases.demos_in_replay else 0
        )
        frames_path = str(run_dir / "replay_frames.npy") if spec.has_rgb else None
        if cfg.algo in ("bc", "bc-frozen"):  # phase 1 only: no interaction data to store
            capacity, frames_path = spec.episode_length, None
        self.replay = EpisodeBuffer(
            buffer_spec(cfg, self.env, capacity, frames_path), reopen=resume
        )
        if self.d.phases.demos_in_replay and self.demos is not None and not resume:
            add_demos(self.replay, self.demos, cfg.obs)
        self.rng = np.random.default_rng(cfg.seed)

    # -- schedules -------------------------------------------------------------------------
    def demo_fraction(self, step: int) -> float:
        if self.demo_buffer is None or not self.d.phases.oversample:
            return 0.0
        if self.cfg.oversample_schedule == "constant":
            return self.cfg.demo_fraction_end
        return linear_schedule(
            self.d.demo_fraction_start,
            self.cfg.demo_fraction_end,
            self.cfg.demo_fraction_steps,
            step,
        )

    def updates(self, count: int, step: int, *, pretrain: bool = False) -> dict[str, float]:
        """``count`` model updates on mixed demo/replay batches; priorities written back.
        ``pretrain`` (phase 2) with ``freeze_pretrain``: encoder and policy stay as BC left
        them (MoDem-V2 ``freeze_bc``)."""
        frozen = pretrain and self.cfg.freeze_pretrain
        logs: dict[str, float] = {}
        for i in range(count):
            fraction = self.demo_fraction(step + i)
            batch, idx = sample_mixed(
                self.replay if len(self.replay) else None,
                self.demo_buffer,
                self.cfg.batch_size,
                fraction,
                self.rng,
                self.device,
            )
            n_demo = len(idx.get("demos", ()))
            priorities, logs = self.agent.update(
                batch, n_demo=n_demo, train_encoder=not frozen, train_policy=not frozen
            )
            self.check_finite(logs, step + i)
            if "demos" in idx:
                self.demo_buffer.update_priorities(idx["demos"], priorities[:n_demo])
            if "replay" in idx:
                self.replay.update_priorities(idx["replay"], priorities[n_demo:])
        logs["demo_fraction"] = self.demo_fraction(step)
        return logs

    # -- evaluation ------------------------------------------------------------------------
    def evaluate(self, step: int, phase: str, *, plan: bool = True) -> dict[str, float]:
        """``eval_episodes`` episodes planning without noise (``plan``) or with the policy."""
        return self.evaluate_agent(self.agent, step, phase, plan=plan)

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        a = self.agent
        return {
            "config": to_dict(self.cfg),
            "progress": vars(self.progress).copy(),
            "model": a.model.state_dict(),
            "target": a.target.state_dict(),
            "optim": a.optim.state_dict(),
            "pi_optim": a.pi_optim.state_dict(),
            "bc_optim": a.bc_optim.state_dict(),
            "agent_updates": a.updates,
            "agent_rng": a.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": self.rng.bit_generator.state,
            "replay": self.replay.state_dict(),
            "demo_buffer": None if self.demo_buffer is None else self.demo_buffer.state_dict(),
            "bc_model": None if a.bc_model is None else a.bc_model.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        a = self.agent
        a.model.load_state_dict(state["model"])
        a.target.load_state_dict(state["target"])
        a.optim.load_state_dict(state["optim"])
        a.pi_optim.load_state_dict(state["pi_optim"])
        a.bc_optim.load_state_dict(state["bc_optim"])
        if state.get("bc_model") is not None:  # checkpoints before issue 11 have none
            a.snapshot_bc().load_state_dict(state["bc_model"])
        a.updates = int(state["agent_updates"])
        a.generator.set_state(state["agent_rng"])
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        if self.cfg.algo not in ("bc", "bc-frozen"):  # BC runs keep no interaction data
            self.replay.load_state_dict(state["replay"])
        if self.demo_buffer is not None and state["demo_buffer"] is not None:
            self.demo_buffer.load_state_dict(state["demo_buffer"])
        self.progress = Progress(**state["progress"])

    @property
    def complete(self) -> bool:
        if self.cfg.algo in ("bc", "bc-frozen"):  # the BC policy's evaluation is the result
            return self.progress.phase != "start"
        return self.progress.phase == "interact"

    def checkpoint(self) -> None:
        self.replay.flush()
        super().checkpoint()

    # -- the three phases ------------------------------------------------------------------
    def phase_1_pretrain_policy(self) -> None:
        """BC of encoder + policy on the demos; the EMA target is copied afterwards."""
        if self.d.phases.bc_pretrain:
            assert self.demo_buffer is not None
            self.print(f"phase 1: policy pretraining, {self.d.bc_updates} BC updates")
            if self.agent.model.encoder.frozen is not None and not augment_images(self.cfg):
                logs = self._bc_on_frozen_features()
            else:
                logs = {}
                for i in range(self.d.bc_updates):
                    batch, _ = sample_mixed(  # BC uses (o_0, a_0) only: gather one step
                        None, self.demo_buffer, self.cfg.batch_size, 1.0, self.rng, self.device, 1
                    )
                    logs = self.agent.bc_update(batch)
                    self.check_finite(logs, i)
            self.runlog.log("train", {"step": 0, "phase": "bc", **logs})
            if self.cfg.copy_target_after_bc:
                self.agent.copy_target()  # fixes the reference's random target encoder
            self.agent.snapshot_bc()  # the BC policy, frozen: remedies and diagnosis use it
            # the BC policy alone (no planning): the level the later phases must beat
            self.evaluate(0, "bc", plan=False)
        self.progress.phase = "bc"
        self.checkpoint()

    def _bc_on_frozen_features(self) -> dict[str, float]:
        """Phase 1 with a frozen image encoder and no augmentation: the features of every demo
        observation are computed once, then the same BC updates (uniform (o_t, a_t) batches,
        as from the demo buffer) train the rest of the encoder and the policy on them."""
        assert self.demos is not None
        frozen = self.agent.model.encoder.frozen
        assert frozen is not None
        k = self.env.task_spec.frame_stack
        feats, states, actions = [], [], []
        self.print(f"phase 1: frozen-encoder features of {len(self.demos.episodes)} demos")
        for ep in self.demos.episodes:
            assert ep.frames is not None
            frame_feats = frozen.frame_features(torch.from_numpy(ep.frames).to(self.device))
            steps = len(ep.actions)  # stack of o_t: frames t-k+1..t, clamped at the first
            idx = stack_indices(steps, k)
            feats.append(frame_feats[torch.from_numpy(idx).to(self.device)].flatten(1))
            if "state" in self.cfg.obs:
                proprio = ep.states if self.cfg.obs == "state" else ep.proprio
                states.append(torch.from_numpy(proprio[:steps]))
            actions.append(torch.from_numpy(ep.actions))
        all_feats = torch.cat(feats)
        all_states = torch.cat(states).to(self.device) if states else None
        all_actions = torch.cat(actions).to(self.device)
        logs: dict[str, float] = {}
        ones = torch.ones(self.cfg.batch_size, device=self.device)
        for i in range(self.d.bc_updates):
            pick = torch.from_numpy(self.rng.integers(0, len(all_feats), self.cfg.batch_size))
            pick = pick.to(self.device)
            batch = Batch(
                rgb=None,
                state=None if all_states is None else all_states[pick][None],
                action=all_actions[pick][None],
                reward=torch.zeros(1, len(pick), device=self.device),
                weight=ones,
            )
            logs = self.agent.bc_update(batch, image_features=all_feats[pick])
            self.check_finite(logs, i)
        return logs

    def phase_2_seed(self, bar) -> None:
        """Seeding episodes, then the model pretraining updates."""
        cfg = self.cfg
        if self.progress.phase == "bc":
            how = "BC policy + noise" if self.d.phases.bc_seeding else "random actions"
            self.print(f"phase 2: seeding {cfg.seed_steps} steps ({how})")
        last_ckpt = self.progress.step
        bar.set_postfix(phase="seed")
        while self.progress.step < min(cfg.seed_steps, cfg.steps):
            if self.d.phases.bc_seeding:

                def act(obs, t):
                    return self.agent.act(
                        obs, step=0, first=t == 0, eval_mode=False, plan=False, policy_std=0.05
                    )
            else:

                def act(obs, t):
                    return self.rng.uniform(-1, 1, self.env.action_space.shape)

            ret, success = self.run_episode(act)
            bar.update(self.progress.step - bar.n)
            self.log_episode(ret, success, "seed", {})
            if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                self.checkpoint()
                last_ckpt = self.progress.step
        if self.d.phases.bc_pretrain and not self.d.phases.bc_init:
            # BC seeding without BC initialisation: the BC policy only collected the seed data
            self.print("phase 2: the BC policy seeded; the agent starts afresh (bc_pretrain=false)")
            bc_model = self.agent.bc_model
            self.agent = build_agent(self.cfg, self.d, self.env, self.device)
            self.agent.bc_model = bc_model  # kept for the diagnosis (remedies need bc_init)
        updates = self.d.pretrain_updates if len(self.replay) else 0
        self.print(f"phase 2: {updates} model pretraining updates")
        logs = self.updates(updates, self.progress.step, pretrain=True) if updates else {}
        self.runlog.log("train", {"step": self.progress.step, "phase": "pretrain", **logs})
        self.progress.phase = "seed"
        self.checkpoint()
        self.evaluate(self.progress.step, "seed")

    def phase_3_interact(self, bar) -> None:
        """Plan, act, update (one per step), evaluate, checkpoint, until ``steps``."""
        cfg = self.cfg
        self.print("phase 3: interactive learning")
        last_ckpt = self.progress.step
        bar.set_postfix(phase="interact", success=f"{self.progress.last_success:.2f}")
        while self.progress.step < cfg.steps:
            start_step = self.progress.step

            bc_shares: list[float] = []

            def act(obs, t, start_step=start_step, bc_shares=bc_shares):
                action = self.agent.act(obs, step=start_step + t, first=t == 0, eval_mode=False)
                if "bc_action" in self.agent.last_decision:
                    bc_shares.append(self.agent.last_decision["bc_action"])
                return action

            ret, success = self.run_episode(act)
            logs = self.updates(self.progress.step - start_step, start_step)
            if bc_shares:  # the share of this episode's actions that were the BC policy's
                logs["bc_action_share"] = float(np.mean(bc_shares))
            bar.update(self.progress.step - bar.n)
            self.log_episode(ret, success, "interact", logs)
            if self.eval_due():
                self.evaluate(self.progress.step, "interact")
                bar.set_postfix(phase="interact", success=f"{self.progress.last_success:.2f}")
            if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                self.checkpoint()
                last_ckpt = self.progress.step
        self.progress.phase = "interact"
        self.checkpoint()

    def run(self) -> dict[str, float]:
        from tqdm import tqdm

        cfg = self.cfg
        spec = self.env.task_spec
        self.print(
            f"{cfg.task} ({spec.suite}), algo={cfg.algo}, obs={cfg.obs}, "
            f"{self.agent.model.parameter_count():,} parameters, device {self.device}, "
            f"run dir {self.run_dir}"
        )
        self._steps_at_start = self.progress.step
        if self.progress.phase == "start":
            self.phase_1_pretrain_policy()
        if cfg.algo in ("bc", "bc-frozen"):  # the BC policy's evaluation ends the run
            self.runlog.close()
            return self.last_eval
        with tqdm(
            total=cfg.steps, initial=self.progress.step, unit="step", dynamic_ncols=True
        ) as bar:
            if self.progress.phase == "bc":
                self.phase_2_seed(bar)
            if self.progress.phase == "seed":
                self.phase_3_interact(bar)
        final = self.last_eval
        if self.progress.last_eval_step != self.progress.step or not final:
            final = self.evaluate(self.progress.step, "final")  # unless just evaluated there
        self.runlog.close()
        return final


# -- entry points ----------------------------------------------------------------------------
def _save_config(cfg: TrainConfig, run_dir: Path) -> None:
    from omegaconf import OmegaConf

    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(OmegaConf.create(to_dict(cfg)), run_dir / "config.yaml")


def _read_config(run_dir: Path) -> TrainConfig:
    from omegaconf import OmegaConf

    from modem.config.train import from_dict

    path = run_dir / "config.yaml"
    if not path.is_file():
        raise ModemUserError(f"{run_dir} is not a run directory (no config.yaml)")
    return from_dict(OmegaConf.to_container(OmegaConf.load(path), resolve=True))


def _finish(run_dir: Path, log) -> Path:
    png = plot_eval(run_dir)
    log(f"done: {run_dir}" + (f"; eval curve {png}" if png else ""))
    return run_dir


def make_runner(cfg: TrainConfig, run_dir: Path, log=_write, *, resume: bool = False) -> Runner:
    """The runner of ``cfg.algo``: :class:`Trainer` (MoDem and its TD-MPC / BC configurations)
    or a baseline of :mod:`modem.baselines`."""
    from modem.baselines import runner_class

    cls = runner_class(cfg.algo)
    return (
        cls(cfg, run_dir, log, resume=resume)
        if cls is not None
        else Trainer(cfg, run_dir, log, resume=resume)
    )


def train(cfg: TrainConfig, user_keys: frozenset[str] = frozenset(), log=_write) -> Path:
    """Run (or, with ``cfg.resume``, continue) a training run; returns its run directory."""
    from modem.config.train import apply_preset, check
    from modem.runlog import default_run_dir

    if cfg.resume:
        return resume_run(Path(cfg.resume), log=log)
    cfg = apply_preset(cfg, set(user_keys))
    check(cfg)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg.task, cfg.algo, cfg.seed)
    if (run_dir / "checkpoint.pt").exists():
        raise ModemUserError(
            f"{run_dir} already holds a run; continue it with resume={run_dir} "
            "or choose another run_dir"
        )
    _save_config(cfg, run_dir)
    make_runner(cfg, run_dir, log).run()
    return _finish(run_dir, log)


def resume_run(run_dir: Path, log=_write) -> Path:
    """Continue a run from its last checkpoint (any kill, SIGKILL included)."""
    cfg = _read_config(run_dir)
    state = load_checkpoint(run_dir / "checkpoint.pt")
    trainer = make_runner(cfg, run_dir, log, resume=True)
    trainer.load_state_dict(state)
    step = trainer.progress.step
    if trainer.complete:
        log(f"{run_dir} is already complete (step {step}); nothing to resume")
        return run_dir
    logged = [int(float(r["step"])) for r in trainer.runlog.train.rows()]
    reached = max(logged, default=step)
    trainer.runlog.train.truncate_after(step)
    trainer.runlog.eval.truncate_after(step)
    log(
        f"resuming {run_dir} at step {step} (phase {trainer.progress.phase} done); "
        f"{max(0, reached - step)} steps logged after the checkpoint are redone"
    )
    trainer.run()
    return _finish(run_dir, log)


def plot_eval(run_dir: Path) -> Path | None:
    """eval.csv -> eval.png (success, or return for dense tasks, with the 95% CI)."""
    from modem.runlog import CsvLog

    rows = CsvLog(run_dir / "eval.csv").rows()
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = _read_config(run_dir)
    sparse = any(float(r["success"]) > 0 for r in rows) or cfg.task.startswith(("mw-", "adroit-"))
    key = "success" if sparse else "return"
    bc_rows = [r for r in rows if r["phase"] == "bc"]
    rows = [r for r in rows if r["phase"] != "bc"]
    fig, ax = plt.subplots(figsize=(6, 4))
    if rows:
        steps = np.array([float(r["step"]) for r in rows])
        y = np.array([float(r[key]) for r in rows])
        lo = np.array([float(r[f"{key}_ci_low"]) for r in rows])
        hi = np.array([float(r[f"{key}_ci_high"]) for r in rows])
        ax.plot(steps, y, marker="o", label=f"{cfg.algo} (planning)")
        ax.fill_between(steps, lo, hi, alpha=0.25)
    if bc_rows:  # the BC policy after phase 1, as a reference level
        bc = float(bc_rows[-1][key])
        ax.axhline(bc, color="grey", linestyle="--", label=f"BC policy after phase 1: {bc:.2f}")
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("interaction steps")
    ax.set_ylabel(f"eval {key}")
    ax.set_title(f"{cfg.task}, algo={cfg.algo}, seed {cfg.seed}")
    ax.grid(alpha=0.3)
    out = run_dir / "eval.png"
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def evaluate_checkpoint(
    path: Path, episodes: int, video: bool = False, log=_write, *, plan: bool = True
) -> dict:
    """Load a run's checkpoint and evaluate it for ``episodes`` episodes: planning, or with
    ``plan=False`` the policy alone (DAPG and FERM have no planner: the same either way)."""
    run_dir = path.parent if path.is_file() else path
    ckpt = path if path.is_file() else path / "checkpoint.pt"
    cfg = _read_config(run_dir)
    state = load_checkpoint(ckpt)
    if video and "rgb" not in cfg.obs:
        raise ModemUserError(f"video=true needs an image run; {run_dir} has obs={cfg.obs}")
    envs = make_eval_envs(replace(cfg, eval_episodes=episodes))
    from modem.baselines import runner_class

    cls = runner_class(cfg.algo)
    device = pick_device(cfg.device)
    if cls is not None:
        agent = cls.eval_agent(cfg, envs[0], state, device)
    else:
        d = derive(cfg, envs[0].task_spec.suite, envs[0].task_spec.episode_length)
        agent = build_agent(
            cfg, d, envs[0], device, model_state=state["model"], bc_state=state.get("bc_model")
        )
        agent.target.load_state_dict(state["target"])  # IBRL's choice reads the target's Q
    step = int(state["progress"]["step"])
    plan = plan and cfg.algo not in ("bc", "bc-frozen")  # BC runs have only their policy
    successes, returns, frames = eval_episodes(agent, envs, cfg, step, episodes, video, plan=plan)
    result = {
        "step": step,
        "episodes": episodes,
        **summarize("success", successes),
        **summarize("return", returns),
    }
    if frames:
        result["video"] = str(write_video(frames, run_dir / f"eval-{step}.gif"))
    log(
        f"{ckpt}: success {result['success']:.2f} [{result['success_ci_low']:.2f}, "
        f"{result['success_ci_high']:.2f}], return {result['return']:.1f} "
        f"[{result['return_ci_low']:.1f}, {result['return_ci_high']:.1f}] over {episodes} "
        "episodes" + ("" if plan else ", policy only")
    )
    return result
