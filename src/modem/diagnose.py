"""``modem diagnose``: what a MoDem / TD-MPC checkpoint does on its own demonstrations (issue 11).

Four groups of numbers, all from the checkpoint and the run's demos (docs/training.md,
"Diagnosing a run"):

1. BC action error: MSE of ``pi(h(o_t))`` to the demo action ``a_t`` over every demo step, for
   the current model and for the frozen phase-1 model (``bc_model``) when the checkpoint has
   one.
2. Demo-latent drift since phase 1: mean ``||h(o) - h_bc(o)|| / ||h_bc(o)||`` over the demo
   observations.
3. Planner statistics (:attr:`MPPIPlanner.last_stats`, means) on a sample of demo states,
   planned as one batch with ``first=True`` and no noise, and on the states of
   evaluation-like rollouts (the evaluation seeds, ``eval_mode=True``) of the planner, also
   where the run's validation deployed the BC policy (as ``modem eval controller=planner``).
4. On the sampled demo states, min(Q1, Q2) of the current model on the current latent for the
   demo action, the planned action, the policy's action and the phase-1 BC model's action; the
   predicted reward of the demo and of the planned action; the share of states where the demo
   action has the higher Q.

Demo observations are those the agent was trained on: ``o_t`` for t < T, the state part from
``states`` (obs=state) or ``proprio``, the image part frames t-k+1..t clamped at the first.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modem.agent.buffer import stack_indices
from modem.agent.handover import ValidationHandover
from modem.demos.format import DemoSet
from modem.errors import ModemUserError

ALGOS = ("modem", "tdmpc", "tdmpc-demos")
CHUNK = 256  # observations per encoder pass
PLAN_CHUNK = 64  # demo states per planning call (memory: states x samples latents)


# -- demo observations -----------------------------------------------------------------------
def demo_observations(
    demos: DemoSet, obs: str, frame_stack: int
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """The observations ``o_t`` (t < T) of every demo step and their actions: rgb uint8
    (N, 3k, S, S) or None, state float32 (N, D) or None, actions float32 (N, A)."""
    rgbs, states, actions = [], [], []
    k = frame_stack
    for ep in demos.episodes:
        steps = len(ep.actions)
        if "rgb" in obs:
            if ep.frames is None:
                raise ModemUserError(f"obs={obs} needs demo frames; these demos have none")
            stacked = ep.frames[stack_indices(steps, k)]  # (T, k, 3, S, S), oldest first
            rgbs.append(stacked.reshape(steps, 3 * k, *ep.frames.shape[2:]))
        if "state" in obs:
            source = ep.states if obs == "state" else ep.proprio
            states.append(np.asarray(source[:steps], dtype=np.float32))
        actions.append(np.asarray(ep.actions, dtype=np.float32))
    return (
        np.concatenate(rgbs) if rgbs else None,
        np.concatenate(states) if states else None,
        np.concatenate(actions),
    )


@torch.no_grad()
def encode(
    model: torch.nn.Module,
    rgb: np.ndarray | None,
    state: np.ndarray | None,
    device: torch.device,
    chunk: int = CHUNK,
) -> torch.Tensor:
    """Latents (N, Z) of N observations, ``chunk`` at a time."""
    n = len(rgb) if rgb is not None else len(state)  # type: ignore[arg-type]
    out = []
    for i in range(0, n, chunk):
        r = None if rgb is None else torch.from_numpy(rgb[i : i + chunk]).to(device)
        s = None if state is None else torch.from_numpy(state[i : i + chunk]).to(device)
        out.append(model.encode(r, s).float())
    return torch.cat(out)


# -- the measures ----------------------------------------------------------------------------
@torch.no_grad()
def bc_error(model: torch.nn.Module, z: torch.Tensor, actions: torch.Tensor) -> float:
    """Mean squared error of the policy's action ``pi(z)`` to ``actions`` (phase 1's loss)."""
    return float(torch.nn.functional.mse_loss(model.pi(z).float(), actions))


@torch.no_grad()
def latent_drift(z: torch.Tensor, z_ref: torch.Tensor) -> float:
    """Mean relative distance ``||z - z_ref|| / ||z_ref||`` over the rows."""
    distance = (z - z_ref).norm(dim=1)
    return float((distance / z_ref.norm(dim=1).clamp_min(1e-8)).mean())


@torch.no_grad()
def min_q(model: torch.nn.Module, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """min(Q1, Q2)(z, a): (N,)."""
    q1, q2 = model.q(z, a)
    return torch.min(q1, q2).float()[:, 0]


def _mean_stats(records: list[tuple[int, dict]]) -> dict[str, float]:
    """The state-weighted means of the numeric entries of ``last_stats`` records."""
    total = sum(n for n, _ in records)
    if not total:
        return {}
    keys = [k for k, v in records[0][1].items() if isinstance(v, (int, float))]
    return {k: sum(n * float(s[k]) for n, s in records) / total for k in keys}


@torch.no_grad()
def plan_states(agent, z: torch.Tensor, step: int) -> tuple[torch.Tensor, dict[str, float]]:
    """The planner's actions (N, A) for the latents ``z`` (first step, no noise) and the means
    of its statistics over them."""
    planner = agent.planner
    planner.record_stats = True
    actions, records = [], []
    for i in range(0, len(z), PLAN_CHUNK):
        part = z[i : i + PLAN_CHUNK]
        actions.append(planner.plan_batch(part, step=step, first=True, eval_mode=True))
        records.append((len(part), dict(planner.last_stats)))
    return torch.cat(actions).float(), _mean_stats(records)


class _RecordingAgent:
    """The agent, acting as in evaluation, keeping the planner's statistics of every call."""

    def __init__(self, agent) -> None:
        self.agent = agent
        self.records: list[tuple[int, dict]] = []
        agent.planner.record_stats = True

    def act_batch(self, observations, *, step: int, first: bool, eval_mode: bool, plan=True):
        planner = self.agent.planner
        planner.last_stats = {}
        actions = self.agent.act_batch(
            observations, step=step, first=first, eval_mode=eval_mode, plan=True
        )
        if planner.last_stats:  # none when every state went to the BC-centred planner
            self.records.append((len(observations), dict(planner.last_stats)))
        return actions


# -- the command -----------------------------------------------------------------------------
def _load(path: Path, log):
    """cfg, checkpoint state, run dir and checkpoint file of ``path`` (a run dir or a file)."""
    from modem.runlog import load_checkpoint, read_config_to_look_at

    if not path.exists():
        raise ModemUserError(f"no run directory or checkpoint at {path}")
    run_dir = path.parent if path.is_file() else path
    ckpt = path if path.is_file() else path / "checkpoint.pt"
    cfg, _ = read_config_to_look_at(run_dir, log, "diagnosed")
    if cfg.algo not in ALGOS:
        raise ModemUserError(
            f"modem diagnose reads MoDem / TD-MPC runs (algo {', '.join(ALGOS)}); "
            f"{run_dir} is algo={cfg.algo}"
        )
    if cfg.demos == 0:
        raise ModemUserError(
            f"{run_dir} was trained with demos=0: the diagnosis measures the agent on the "
            "run's demonstrations"
        )
    return cfg, load_checkpoint(ckpt), run_dir, ckpt


@torch.no_grad()
def diagnose(path: Path, states: int = 512, episodes: int = 2, log=None) -> dict[str, Any]:
    """Diagnose the checkpoint at ``path`` (a run directory or a checkpoint file) on its demos:
    prints a table, writes ``diagnose-<step>.json`` into the run directory, returns the dict."""
    from modem.agent.build import build_eval_agent
    from modem.config.train import derive
    from modem.demos.training import load_training_demos
    from modem.runner import _write, eval_episodes, make_eval_envs, pick_device

    log = _write if log is None else log
    if states < 1:
        raise ModemUserError(f"states={states} is not allowed; use 1 or more")
    if episodes < 0:
        raise ModemUserError(f"episodes={episodes} is not allowed; use 0 or more")
    cfg, state, run_dir, ckpt = _load(Path(path), log)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    envs = make_eval_envs(replace(cfg, eval_episodes=max(1, episodes)))
    spec = envs[0].task_spec
    device = pick_device(cfg.device)
    d = derive(cfg, spec.suite, spec.episode_length)
    agent = build_eval_agent(cfg, d, envs[0], device, state)
    model, bc = agent.model, agent.bc_model
    model.eval()
    step = int(state["progress"]["step"])
    demos = load_training_demos(cfg, log)
    assert demos is not None  # demos > 0 (checked in _load)

    rgb, obs_state, actions_np = demo_observations(demos, cfg.obs, spec.frame_stack)
    actions = torch.from_numpy(actions_np).to(device)
    z = encode(model, rgb, obs_state, device)
    z_bc = encode(bc, rgb, obs_state, device) if bc is not None else None
    n = len(z)
    pick = np.unique(np.linspace(0, n - 1, min(states, n)).round().astype(int))
    pick_t = torch.from_numpy(pick).to(device)
    zs, a_demo = z[pick_t], actions[pick_t]

    planned, demo_stats = plan_states(agent, zs, step)
    q_demo, q_plan = min_q(model, zs, a_demo), min_q(model, zs, planned)
    result: dict[str, Any] = {
        "checkpoint": str(ckpt),
        "task": cfg.task,
        "algo": cfg.algo,
        "step": step,
        "horizon": agent.cfg.planner.horizon_at(step),
        "demo_episodes": len(demos.episodes),
        "demo_steps": n,
        "demo_states": len(pick),
        "bc_error": bc_error(model, z, actions),
        "bc_error_phase1": None if z_bc is None else bc_error(bc, z_bc, actions),
        "latent_drift": None if z_bc is None else latent_drift(z, z_bc),
        "planner_demo": demo_stats,
        "q_demo": float(q_demo.mean()),
        "q_planned": float(q_plan.mean()),
        "q_policy": float(min_q(model, zs, model.pi(zs).float()).mean()),
        "q_bc": None,
        "q_demo_above_planned": float((q_demo > q_plan).float().mean()),
        "reward_demo": float(model.next(zs, a_demo)[1].float().mean()),
        "reward_planned": float(model.next(zs, planned)[1].float().mean()),
    }
    if bc is not None and z_bc is not None:
        result["q_bc"] = float(min_q(model, zs, bc.pi(z_bc[pick_t]).float()).mean())

    if agent.gate is not None:  # validation may have deployed the BC policy: plan anyway
        agent.gate = ValidationHandover(forced="planner")
    recorder = _RecordingAgent(agent)
    successes: list[float] = []
    returns: list[float] = []
    if episodes:
        successes, returns, _, _ = eval_episodes(recorder, envs, cfg, step, episodes)
    agent.planner.record_stats = False
    result["planner_rollouts"] = _mean_stats(recorder.records)
    result["rollout_episodes"] = episodes
    result["rollout_states"] = sum(k for k, _ in recorder.records)
    result["rollout_success"] = float(np.mean(successes)) if successes else None
    result["rollout_return"] = float(np.mean(returns)) if returns else None
    for env in envs:
        env.close()

    out = run_dir / f"diagnose-{step}.json"
    out.write_text(json.dumps(result, indent=2))
    log(format_table(result))
    log(f"written: {out}")
    return result


# -- the table -------------------------------------------------------------------------------
def _num(value: float | None, none: str = "n/a") -> str:
    if value is None:
        return none
    if not math.isfinite(value):
        return str(value)
    return f"{value:.4g}"


STAT_LABELS = {
    "value_std": "value std (samples of the last iteration)",
    "value_range": "value range (max - min)",
    "elite_value_std": "elite value std",
    "elite_from_policy": "elites from policy rollouts (share)",
    "chosen_from_policy": "chosen elite from a policy rollout (share)",
    "score_max": "max elite score (1/elites uniform, 1 one elite)",
}


def format_table(r: dict[str, Any]) -> str:
    """The printed form of a :func:`diagnose` result."""
    no_bc = "n/a (no phase-1 model in this checkpoint)"
    w = 50
    lines = [
        f"diagnosis of {r['checkpoint']}",
        f"  {r['task']}, algo={r['algo']}, step {r['step']}, planning horizon {r['horizon']}; "
        f"{r['demo_episodes']} demos, {r['demo_steps']} demo steps",
        "",
        "BC action error (MSE of pi(h(o)) to the demo action, all demo steps)",
        f"  {'current model':<{w}}{_num(r['bc_error'])}",
        f"  {'phase-1 model':<{w}}{_num(r['bc_error_phase1'], no_bc)}",
        f"{'demo-latent drift since phase 1':<{w + 2}}{_num(r['latent_drift'], no_bc)}",
        "  (mean ||h(o) - h_bc(o)|| / ||h_bc(o)|| over the demo observations)",
        "",
        f"{'planner statistics (means)':<{w + 2}}{'demo states':>12}{'rollouts':>12}",
        f"  {'states':<{w}}{r['demo_states']:>12}{r['rollout_states']:>12}",
    ]
    demo, roll = r["planner_demo"], r["planner_rollouts"]
    for key in dict.fromkeys([*demo, *roll]):
        label = STAT_LABELS.get(key, key)
        lines.append(f"  {label:<{w}}{_num(demo.get(key), '-'):>12}{_num(roll.get(key), '-'):>12}")
    rollouts = (
        f"success {_num(r['rollout_success'])}, return {_num(r['rollout_return'])} over "
        f"{r['rollout_episodes']} episodes"
        if r["rollout_episodes"]
        else "none (episodes=0)"
    )
    lines += [
        f"  {'rollouts (planner, evaluation seeds)':<{w}}{rollouts}",
        "",
        f"on {r['demo_states']} demo states, min(Q1, Q2) of the current model for the action of",
        f"  {'the demo':<{w}}{_num(r['q_demo'])}",
        f"  {'the planner':<{w}}{_num(r['q_planned'])}",
        f"  {'the policy pi(z)':<{w}}{_num(r['q_policy'])}",
        f"  {'the phase-1 BC model':<{w}}{_num(r['q_bc'], no_bc)}",
        f"  {'share of states with Q(demo) > Q(planned)':<{w}}{_num(r['q_demo_above_planned'])}",
        "predicted reward R(z, a)",
        f"  {'the demo action':<{w}}{_num(r['reward_demo'])}",
        f"  {'the planned action':<{w}}{_num(r['reward_planned'])}",
    ]
    return "\n".join(lines)
