"""MoDem's Algorithm 1 as three named phases, read top to bottom:

1. ``phase_1_pretrain_policy``: behaviour cloning of encoder + policy on the demos.
2. ``phase_2_seed``: seeding episodes with the BC policy plus noise (uniform random actions for
   TD-MPC), then model pretraining updates on seed data + oversampled demos.
3. ``phase_3_interact``: planning with MPPI, one update per interaction step (done at episode
   ends, as the reference; ``updates_per_step`` raises it), annealed oversampling, periodic
   evaluation and checkpoints.

The baselines TD-MPC, TD-MPC with demos and BC are configurations of the same loop
(``algo=tdmpc|tdmpc-demos|bc|bc-frozen``); DAPG and FERM are runners of their own
(:mod:`modem.baselines`) on the same :class:`~modem.runner.Runner` base. Every episode
``i`` is reset with seed ``seed * 1_000_003 + i`` and evaluation episode ``j`` with
``10**9 + seed * 1000 + j``, so a resumed run replays the same layouts without env RNG state.
Evaluation (and validation) draws from random streams of its own, seeded by the run's seed and
the step, and leaves training's streams as it found them (``evaluation_streams``): how often
and how much a run evaluates never changes its training.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modem.agent.buffer import (
    EpisodeBuffer,
    replay_storage,
    sample_mixed,
    stack_indices,
    storage_bytes,
)
from modem.agent.build import buffer_spec, build_agent
from modem.agent.handover import CHECKPOINT_KEY, ValidationHandover
from modem.agent.losses import Batch
from modem.agent.planner import linear_schedule
from modem.agent.pretrained import frozen_encoder_path
from modem.config.train import TrainConfig, augment_images, derive, to_dict
from modem.demos.training import add_demos, load_training_demos
from modem.runlog import load_checkpoint, write_failed
from modem.runner import Runner, _write, eval_episodes, eval_width, policy_noise

SEED_POLICY_STD = 0.05  # phase 2: std of the BC policy's exploration noise (REFERENCE.md)
EVAL_STREAM = 7  # the evaluation streams' key in their seed sequence (seed, step, EVAL_STREAM)
RESEED_STREAM = 11  # the key of the streams a checkpoint from another kind of device restarts


def stream_seed(seed: int, step: int, stream: int) -> int:
    """The seed of a random stream of its own, from the run's seed, the step and its key."""
    return int(np.random.SeedSequence([seed, step, stream]).generate_state(1)[0])


def device_rng_states(generator: torch.Generator) -> dict[str, Any]:
    """The checkpoint's random states that live on the agent's device: its generator's, the
    kind of device it is on (a CPU and a CUDA generator's states do not convert) and, on a GPU,
    torch's CUDA generator (``WorldModel.pi``'s noise draws from it)."""
    cuda = generator.device.type == "cuda"
    return {
        "agent_rng": generator.get_state(),
        "rng_device": generator.device.type,
        "cuda_rng": torch.cuda.get_rng_state(generator.device) if cuda else None,
    }


def acting_weights(agent: Any) -> dict[str, dict[str, torch.Tensor]]:
    """The agent's acting weights (model and target), cloned: a snapshot that later updates do
    not change, which ``load_acting_weights`` puts back."""
    return {name: {k: v.detach().clone() for k, v in getattr(agent, name).state_dict().items()}
            for name in ("model", "target")}  # fmt: skip


def load_acting_weights(agent: Any, weights: dict[str, dict[str, torch.Tensor]]) -> None:
    """Put ``acting_weights``' snapshot (e.g. a checkpoint's ``deployed_weights``) back."""
    agent.model.load_state_dict(weights["model"])
    agent.target.load_state_dict(weights["target"])


class BCShares:
    """The BC policy's shares of a phase-3 episode's (or batch's) actions, one per act call
    (``agent.last_decision``), for train.csv's bc_action_share and ibrl_bc_share."""

    def __init__(self) -> None:
        self.bc_action: list[float] = []  # the share of the actions that were the BC policy's
        self.ibrl_bc: list[float] = []  # ... that IBRL took from it over the controller's

    def record(self, decision: dict[str, float]) -> None:
        """One act call's shares, those it has."""
        if "bc_action" in decision:
            self.bc_action.append(decision["bc_action"])
        if "ibrl_bc" in decision:
            self.ibrl_bc.append(decision["ibrl_bc"])

    def logs(self) -> dict[str, float]:
        """The mean of each share recorded at least once."""
        means = {"bc_action_share": self.bc_action, "ibrl_bc_share": self.ibrl_bc}
        return {key: float(np.mean(values)) for key, values in means.items() if values}


def _std(values: list[float]) -> float:
    """The sample standard deviation (n - 1) of ``values``; 0 for fewer than two."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


# -- the run ---------------------------------------------------------------------------------
class Trainer(Runner):
    """MoDem, TD-MPC (with or without demos) and end-to-end BC: the three phases."""

    checks_stop_signal = True  # phases 2 and 3 stop at an episode's end after a stop signal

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
        # handover_validation_keep=best: the deployed planner's weights ("model", "target")
        self.deployed_weights: dict[str, dict[str, torch.Tensor]] | None = None
        demo_spec = None
        if self.demos is not None and (self.d.phases.oversample or self.d.phases.bc_pretrain):
            demo_spec = buffer_spec(cfg, self.env, cfg.demos * spec.episode_length)
        capacity = cfg.steps + (
            cfg.demos * spec.episode_length if self.d.phases.demos_in_replay else 0
        )
        frames_path = str(run_dir / "replay_frames.npy") if spec.has_rgb else None
        if self.d.phases.bc_only:  # phase 1 only: no interaction data to store
            capacity, frames_path = spec.episode_length, None
        replay_spec = buffer_spec(cfg, self.env, capacity, frames_path)
        needed = storage_bytes(replay_spec) + (storage_bytes(demo_spec) if demo_spec else 0)
        storage, where = replay_storage(cfg.replay_device, self.device, needed)
        self.print(where)
        if demo_spec is not None:
            self.demo_buffer = EpisodeBuffer(demo_spec, storage=storage)
            add_demos(self.demo_buffer, self.demos, cfg.obs)
        try:  # the frames file's blocks are reserved now: a disk too small fails here
            self.replay = EpisodeBuffer(replay_spec, reopen=resume, storage=storage)
        except OSError as exc:
            assert frames_path is not None
            if not resume:  # a new run's frames file, not yet holding anything
                Path(frames_path).unlink(missing_ok=True)
            raise write_failed(Path(frames_path), exc) from None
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
        """Model updates on mixed demo/replay batches; priorities written back. ``count``
        updates in phase 2 (``pretrain``), ``updates_per_step`` per interaction step of the
        ``count`` steps from ``step`` in phase 3 (the demo share follows the step).
        ``pretrain`` with ``freeze_pretrain``: encoder and policy stay as BC left them
        (MoDem-V2 ``freeze_bc``)."""
        frozen = pretrain and self.cfg.freeze_pretrain
        per_step = 1 if pretrain else self.cfg.updates_per_step
        logs: dict[str, float] = {}
        for i in range(count * per_step):
            at = step + i // per_step  # the interaction step this update belongs to
            fraction = self.demo_fraction(at)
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
            self.check_finite(logs, at)
            if "demos" in idx:
                self.demo_buffer.update_priorities(idx["demos"], priorities[:n_demo])
            if "replay" in idx:
                self.replay.update_priorities(idx["replay"], priorities[n_demo:])
        logs["demo_fraction"] = self.demo_fraction(step)
        return logs

    # -- evaluation ------------------------------------------------------------------------
    def evaluate(self, step: int, phase: str, *, plan: bool = True) -> dict[str, float]:
        """``eval_episodes`` episodes planning without noise (``plan``) or with the policy;
        with ``handover_validation``, after phase 1, the validation first (``validate``)."""
        gate = self.agent.gate
        validated = isinstance(gate, ValidationHandover) and plan and phase != "bc"
        own_stream = self.cfg.handover_validation_cost != "full"
        if not validated or not own_stream:  # the evaluation draws after the validation, as before
            with self.evaluation_streams(step):
                if not validated:
                    return self.evaluate_agent(self.agent, step, phase, plan=plan)
                self.validate(step, gate)
                columns = gate.eval_columns()
                with self.deployed_planner(gate):
                    return self.evaluate_agent(self.agent, step, phase, plan=plan, columns=columns)
        # handover_validation_cost=lean: the evaluation draws from a stream of its own, whatever
        # the validation took
        assert isinstance(gate, ValidationHandover)
        with self.evaluation_streams(step):
            self.validate(step, gate)
        columns = gate.eval_columns()
        with self.evaluation_streams(step, EVAL_STREAM + 1), self.deployed_planner(gate):
            return self.evaluate_agent(self.agent, step, phase, plan=plan, columns=columns)

    def record_training(self, bc_acted: bool | None, success: bool, episode_return: float) -> None:
        """A phase-3 training episode's success and return for handover_validation_cost=lean's
        screen (``ValidationHandover.record_training``), where one controller acted it."""
        gate = self.agent.gate
        if isinstance(gate, ValidationHandover) and bc_acted is not None:
            gate.record_training(bc=bc_acted, success=success, episode_return=episode_return)

    @contextmanager
    def deployed_planner(self, gate: ValidationHandover) -> Iterator[None]:
        """``handover_validation_keep=best``: the agent acts with the kept snapshot's weights
        (model and target) inside, and with training's own again afterwards."""
        if gate.keep != "best" or not gate.deploys_planner() or self.deployed_weights is None:
            yield
            return
        current = acting_weights(self.agent)
        load_acting_weights(self.agent, self.deployed_weights)
        try:
            yield
        finally:
            load_acting_weights(self.agent, current)

    @contextmanager
    def evaluation_streams(self, step: int, stream: int = EVAL_STREAM) -> Iterator[None]:
        """Evaluation's own random streams: the agent's generator (the planner's samples, the
        handover's draws) and torch's global one (policy noise) are seeded from (seed, step)
        for the evaluation and set back to training's state afterwards, so that evaluating
        (``eval_every``, ``eval_episodes``, ``handover_validation``) never changes what
        training draws. Ours: the reference's evaluation draws from training's streams."""
        generator = self.agent.generator
        saved = generator.get_state()
        cuda = [generator.device.index or 0] if generator.device.type == "cuda" else []
        seed = stream_seed(self.cfg.seed, step, stream)
        with torch.random.fork_rng(devices=cuda):
            torch.default_generator.manual_seed(seed)
            if cuda:
                torch.cuda.manual_seed(seed)
            generator.manual_seed(seed)
            try:
                yield
            finally:
                generator.set_state(saved)

    def validate(self, step: int, gate: ValidationHandover) -> None:
        """``handover_validation``: the frozen BC policy (once: it does not change) and the
        learned planner, each noise-free on validation layouts (the same ones, or with
        ``fresh_layouts`` this round's own); the better one is the controller the next
        evaluations act with (ValidationHandover). With handover_validation_cost=lean only
        where it is due and a win possible, the planner's episodes stopped once the decision
        is made. Their steps count in the budget."""
        if not gate.validates_now():  # counts this evaluation (``every``)
            self.print(f"validation at step {step}: none (not due, or the training episodes "
                       "make no win possible); evaluation acts with the last validation's "
                       "choice")  # fmt: skip
            return
        if gate.bc is None:
            successes, returns = self._validation_episodes(step, gate, "bc", gate.episodes, 0)
            gate.bc = (float(np.mean(successes)), float(np.mean(returns)))
            gate.bc_std = _std(returns)
        successes, returns = [], []
        while len(successes) < gate.episodes:
            count = min(gate.stage or gate.episodes, gate.episodes - len(successes))
            if gate.pilot and len(successes) < gate.pilot:
                count = min(count, gate.pilot - len(successes))
            first = gate.layouts_first() + len(successes)
            more = self._validation_episodes(step, gate, "planner", count, first)
            successes += more[0]
            returns += more[1]
            if gate.stop_after(round(sum(successes)), len(successes)) or (
                gate.metric == "return" and gate.pilot_trails(returns)
            ):
                break
        gate.planner = (float(np.mean(successes)), float(np.mean(returns)))
        gate.planner_std = _std(returns)
        gate.planner_episodes = len(successes)
        (bc, bc_ret), (pl, pl_ret) = gate.bc, gate.planner
        if gate.metric == "return":  # the returns are compared: say them first
            bc, bc_ret, pl, pl_ret = bc_ret, bc, pl_ret, pl
        if gate.consider(step):  # keep=best: this planner is the one to deploy from now on
            self.deployed_weights = acting_weights(self.agent)
        if not gate.deploys_planner():
            chosen = "BC policy"
        elif gate.keep == "best":
            assert gate.best is not None
            success, ret = gate.best
            kept = f"{success:.2f}" if gate.metric == "success" else f"return {ret:.1f}"
            chosen = f"planner of step {gate.best_step} (validated {kept})"
        else:
            chosen = "planner"
        ran = gate.planner_episodes
        sides = ran if gate.episodes == ran else f"{ran} / {gate.episodes}"
        stopped = f" (stopped after {ran} of {gate.episodes})" if gate.stopped_early else ""
        other = "return" if gate.metric == "success" else "success"
        self.print(
            f"validation at step {step}: planner {pl:.2f} ({other} {pl_ret:.1f}), BC policy "
            f"{bc:.2f} ({bc_ret:.1f}) over {sides} episodes{stopped}, p = {gate.p_value():.3f} "
            f"(alpha {gate.alpha:g}, {gate.metric}): evaluation acts with the {chosen}"
        )

    def _validation_episodes(
        self,
        step: int,
        gate: ValidationHandover,
        controller: str,
        count: int,
        first: int,
    ) -> tuple[list[float], list[float]]:
        """``count`` noise-free validation episodes from layout ``first`` on with the frozen BC
        policy or the current planner (``controller``); their steps go to the budget's
        ``validation_steps``. Returns successes and returns."""
        gate.forced = controller
        try:
            successes, returns, _, taken = eval_episodes(
                self.agent, self.evaluation_envs, self.cfg, step, count, plan=True,
                log=self.print, width=eval_width(self.cfg), layouts="validation", first=first,
            )  # fmt: skip
        finally:
            gate.forced = None
        self.progress.validation_steps += taken  # part of the budget (modem.budget)
        return successes, returns

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        a = self.agent
        return {
            "config": to_dict(self.cfg),
            "progress": self.progress_state(),
            "model": a.model.state_dict(),
            "target": a.target.state_dict(),
            "optim": a.optim.state_dict(),
            "pi_optim": a.pi_optim.state_dict(),
            "bc_optim": a.bc_optim.state_dict(),
            "agent_updates": a.updates,
            **device_rng_states(a.generator),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": self.rng.bit_generator.state,
            "replay": self.replay.state_dict(),
            "demo_buffer": None if self.demo_buffer is None else self.demo_buffer.state_dict(),
            "bc_model": None if a.bc_model is None else a.bc_model.state_dict(),
            CHECKPOINT_KEY: None if a.gate is None else a.gate.state_dict(),
            "deployed_weights": self.deployed_weights,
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
        if a.gate is not None and state.get(CHECKPOINT_KEY) is not None:
            a.gate.load_state_dict(state[CHECKPOINT_KEY])
        self.deployed_weights = state.get("deployed_weights")
        a.updates = int(state["agent_updates"])
        self.restore_device_rng(state)
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        if not self.d.phases.bc_only:  # BC runs keep no interaction data
            self.replay.load_state_dict(state["replay"])
        if self.demo_buffer is not None and state["demo_buffer"] is not None:
            self.demo_buffer.load_state_dict(state["demo_buffer"])
        self.progress = self.restore_progress(state["progress"])

    def restore_device_rng(self, state: dict[str, Any]) -> None:
        """The agent's generator and, on a GPU, torch's CUDA generator (``pi``'s noise) as saved;
        a checkpoint saved on another kind of device (CPU <-> CUDA: their generators' states
        differ) reseeds them from (seed, step) instead, and says so."""
        generator = self.agent.generator
        saved_on = state.get("rng_device", "cpu")  # checkpoints before issue 50: the CPU's
        if saved_on == generator.device.type:
            generator.set_state(state["agent_rng"])
            if state.get("cuda_rng") is not None:
                torch.cuda.set_rng_state(state["cuda_rng"], generator.device)
            return
        step = int(state["progress"]["step"])
        seed = stream_seed(self.cfg.seed, step, RESEED_STREAM)
        generator.manual_seed(seed)
        if generator.device.type == "cuda":
            torch.cuda.manual_seed(seed)
        self.print(
            f"checkpoint saved on {saved_on}, resumed on {generator.device.type}: the agent's "
            f"random streams are reseeded from (seed, step {step}); the run goes on, but no "
            "longer draws what an uninterrupted run would"
        )

    @property
    def complete(self) -> bool:
        if self.d.phases.bc_only and self.progress.phase == "bc":
            return True  # the phase-1 evaluation is a BC run's result (older BC runs end here)
        return super().complete

    def discard_unsaved_logs(self) -> None:
        """As the base, and the phase-2 pretraining row when the checkpoint predates it."""
        unseeded = self.progress.phase in ("start", "bc")
        super().discard_unsaved_logs(drop_train=lambda r: unseeded and r["phase"] == "pretrain")

    def checkpoint(self) -> None:
        try:
            self.replay.flush()
        except OSError as exc:
            raise write_failed(self.run_dir / "replay_frames.npy", exc) from None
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
                        None, self.demo_buffer, self.d.bc_batch_size, 1.0, self.rng, self.device, 1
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
        ones = torch.ones(self.d.bc_batch_size, device=self.device)
        for i in range(self.d.bc_updates):
            pick = torch.from_numpy(self.rng.integers(0, len(all_feats), self.d.bc_batch_size))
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
        until = min(cfg.seed_steps, cfg.steps)
        while self.progress.step < until:
            if self.workers is not None:  # num_envs > 1: a batch of episodes side by side
                self._seed_side_by_side(until)
            else:
                ret, success = self.run_episode(self._seeding_act(batched=False))
                self.log_episode(ret, success, "seed", {})
            bar.update(self.progress.step - bar.n)
            if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                self.checkpoint()
                last_ckpt = self.progress.step
            self.stop_if_signalled()
        if self.d.phases.bc_pretrain and not self.d.phases.bc_init:
            # BC seeding without BC initialisation: the BC policy only collected the seed data
            self.print("phase 2: the BC policy seeded; the agent starts afresh (bc_pretrain=false)")
            bc_model = self.agent.bc_model
            frozen = self.agent.model.encoder.frozen  # the same pretrained encoder, not re-read
            self.agent = build_agent(self.cfg, self.d, self.env, self.device, frozen=frozen)
            self.agent.bc_model = bc_model  # kept for the diagnosis (remedies need bc_init)
        updates = self.d.pretrain_updates if len(self.replay) else 0
        self.print(f"phase 2: {updates} model pretraining updates")
        logs = self.updates(updates, self.progress.step, pretrain=True) if updates else {}
        self.runlog.log("train", {"step": self.progress.step, "phase": "pretrain", **logs})
        self.evaluate(self.progress.step, "seed")  # before the checkpoint, as at every boundary
        self.progress.phase = "seed"
        self.checkpoint()

    def phase_3_interact(self, bar) -> None:
        """Plan, act, update (``updates_per_step`` per step), evaluate, checkpoint, until
        ``steps``."""
        cfg = self.cfg
        self.print("phase 3: interactive learning")
        last_ckpt = self.progress.step
        bar.set_postfix(phase="interact", **self.score_postfix())
        while self.progress.step < cfg.steps:
            if self.workers is not None:  # num_envs > 1: a batch of episodes side by side
                self._interact_side_by_side(bar)
            else:
                start_step = self.progress.step
                shares = BCShares()
                act = self._interaction_act(start_step, shares, batched=False)
                ret, success = self.run_episode(act)
                self.record_training(self.agent.bc_acted_episode, success, ret)
                logs = self.updates(self.progress.step - start_step, start_step)
                logs.update(shares.logs())
                if self.agent.bc_acted_episode is not None:  # mix_unit=episode: which acted
                    logs["bc_episode"] = float(self.agent.bc_acted_episode)
                bar.update(self.progress.step - bar.n)
                self.log_episode(ret, success, "interact", logs)
                if self.eval_due():
                    self.evaluate(self.progress.step, "interact")
                    bar.set_postfix(phase="interact", **self.score_postfix())
            if self.progress.step - last_ckpt >= cfg.checkpoint_every:
                self.checkpoint()
                last_ckpt = self.progress.step
            self.stop_if_signalled()

    # -- how the training episodes act -----------------------------------------------------
    def _seeding_act(self, *, batched: bool) -> Callable[[Any, int], np.ndarray]:
        """Phase 2's ``act(obs, t)``: the BC policy plus clipped noise of ``SEED_POLICY_STD``
        (bc_seeding; in the model's policy, or ``policy_noise`` on a batch) or uniform random
        actions. ``batched``: actions (N, A) for ``run_episodes``' N observations."""
        a_dim = self.env.task_spec.action_dim

        def act(obs, t: int) -> np.ndarray:
            if not self.d.phases.bc_seeding:
                return self.rng.uniform(-1, 1, (len(obs), a_dim) if batched else (a_dim,))
            if not batched:
                return self.agent.act(obs, step=0, first=t == 0, eval_mode=False, plan=False,
                                      policy_std=SEED_POLICY_STD)  # fmt: skip
            actions = self.agent.act_batch(obs, step=0, first=t == 0, eval_mode=False, plan=False)
            return policy_noise(actions, SEED_POLICY_STD)

        return act

    def _interaction_act(
        self, start_step: int, shares: BCShares, *, batched: bool
    ) -> Callable[[Any, int], np.ndarray]:
        """Phase 3's ``act(obs, t)``: the agent's controller at step ``start_step + t``, each
        call's BC shares added to ``shares``. ``batched``: actions (N, A) for
        ``run_episodes``' N observations, planned in one call."""

        def act(obs, t: int) -> np.ndarray:
            decide = self.agent.act_batch if batched else self.agent.act
            actions = decide(obs, step=start_step + t, first=t == 0, eval_mode=False)
            shares.record(self.agent.last_decision)
            return actions

        return act

    # -- num_envs > 1: batches of episodes side by side in the environment workers --------
    def _seed_side_by_side(self, until: int) -> None:
        """One batch of seeding episodes: the BC policy plus clipped noise (one batched policy
        call per step) or uniform random actions."""
        act = self._seeding_act(batched=True)
        for episode in self.run_episodes(act, self.episodes_to_run(until)):
            if episode.dropped is not None:
                self.log_dropped(episode)
            self.log_episode(episode.ret, episode.success, "seed", {}, step=episode.end_step)

    def _interact_side_by_side(self, bar) -> None:
        """One batch of phase-3 episodes planned together (one batched planning call per step,
        at the step count of the batch's first episode), then, episode by episode in index
        order, ``updates_per_step`` updates per interaction step, its train.csv row and the
        evaluation when due, as ``num_envs=1`` does after each episode."""
        start_step = self.progress.step
        shares = BCShares()  # the batch's, step by step: every episode of it logs them
        act = self._interaction_act(start_step, shares, batched=True)
        step = start_step
        episodes = self.run_episodes(act, self.episodes_to_run(self.cfg.steps))
        controllers = self.agent.episode_controllers  # the batch's, before an evaluation acts
        if controllers is not None and len(controllers) != len(episodes):
            controllers = None
        for k, episode in enumerate(episodes):
            if controllers is not None:
                self.record_training(controllers[k], episode.success, episode.ret)
            logs = self.updates(episode.steps, step)
            step = episode.end_step
            logs.update(shares.logs())
            if controllers is not None:  # mix_unit=episode: which acted
                logs["bc_episode"] = float(controllers[k])
            if episode.dropped is not None:
                self.log_dropped(episode)
            self.log_episode(episode.ret, episode.success, "interact", logs, step=step)
            if self.eval_due(step):
                self.evaluate(step, "interact")
                bar.set_postfix(phase="interact", **self.score_postfix())
        bar.update(self.progress.step - bar.n)

    def run(self) -> dict[str, float]:
        from modem.progress import progress_bar

        cfg = self.cfg
        parameters = self.agent.model.parameter_count()
        self.start_run(f"{parameters:,} parameters", f"device {self.device}")
        if self.progress.phase == "start":
            self.phase_1_pretrain_policy()
        if self.d.phases.bc_only:  # the BC policy's evaluation is the result
            return self.close_run(self.evaluate)
        with progress_bar(cfg.steps, self.progress.step) as bar:
            if self.progress.phase == "bc":
                self.phase_2_seed(bar)
            if self.progress.phase == "seed":
                self.phase_3_interact(bar)
        return self.close_run(self.evaluate)
