"""DAPG (algo=dapg): the NPG maths against direct linear algebra and hand-computed values, the
demo term, worker-count independence, and whole runs at tiny sizes on PointReach (conftest),
a 2-D point that must reach the origin (dense reward): learning, BC init from scripted demos,
checkpoint / resume, ``modem eval``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modem.baselines.dapg import DAPGRunner, MeanActionAgent, Sampler, build_policy
from modem.baselines.npg import (
    GaussianMLP,
    behaviour_clone,
    cg_solve,
    dapg_update,
    demo_weight,
    discounted_sum,
    fisher_vector_product,
    gae_advantages,
    mean_action,
    surrogate_gradient,
)
from modem.cli import main
from modem.config.train import TrainConfig, check, from_dict
from modem.entry import evaluate_checkpoint, resume_run, train
from modem.errors import ModemUserError
from modem.runlog import load_checkpoint
from modem.runner import make_train_env
from tiny import rows

TASK = "gym:ModemTestPointReach-v0"  # registered by conftest; 20 interaction steps an episode
TINY = dict(
    task=TASK, algo="dapg", obs="state", demos=0, steps=400, eval_every=200, eval_episodes=2,
    checkpoint_every=100, tensorboard=False, threads=1,
) | {"dapg.trajectories": 5, "dapg.workers": 1}  # fmt: skip


def tiny_policy(seed: int = 0) -> GaussianMLP:
    policy = GaussianMLP(3, 2, (4,), init_log_std=-0.5, seed=seed)
    with torch.no_grad():  # a last layer of normal size, so the mean depends on the state
        policy.layers[-1].weight.mul_(100)
    return policy


def batch(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)), rng.normal(size=(n, 2)), rng.normal(size=n)


# -- maths ------------------------------------------------------------------------------------
def test_conjugate_gradient_solves_an_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(8, 8))
    a = m @ m.T + 0.5 * np.eye(8)
    b = rng.normal(size=8)
    x = cg_solve(lambda v: a @ v, b, x0=b.copy(), iterations=30, residual_tol=1e-20)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
    few = cg_solve(lambda v: a @ v, b, iterations=2)  # fewer steps: nearer, not there
    assert 0 < np.linalg.norm(a @ few - b) < np.linalg.norm(b)


def explicit_fisher(policy: GaussianMLP, obs: np.ndarray) -> np.ndarray:
    """(1/N) sum_i J_i' diag(1/sigma^2) J_i for the mean, 2 I for log_std (the Fisher of a
    Gaussian with state-independent std), from per-sample Jacobians."""
    params = policy.trainable()
    dim = sum(p.numel() for p in params)
    n_std = policy.act_dim
    fisher = np.zeros((dim, dim))
    inv_var = torch.exp(-2 * policy.log_std.detach()).double().numpy()
    for s in torch.from_numpy(obs.astype(np.float32)):
        rows_ = []
        for k in range(policy.act_dim):
            grads = torch.autograd.grad(policy(s[None])[0, k], params, allow_unused=True)
            pairs = zip(grads, params, strict=True)
            flat = [torch.zeros_like(p) if g is None else g for g, p in pairs]
            rows_.append(torch.cat([g.reshape(-1) for g in flat]).double().numpy())
        jac = np.stack(rows_)
        fisher += jac.T @ (inv_var[:, None] * jac)
    fisher /= len(obs)
    fisher[-n_std:, -n_std:] += 2 * np.eye(n_std)
    return fisher


def test_npg_step_is_the_direct_solve_and_its_kl_is_half_the_step_size():
    policy = tiny_policy()
    obs, act, adv = batch(60)
    fvp = fisher_vector_product(policy, torch.from_numpy(obs.astype(np.float32)), damping=0.0)
    dim = policy.flat().size
    fisher = np.stack([fvp(e) for e in np.eye(dim)])
    np.testing.assert_allclose(fisher, explicit_fisher(policy, obs), rtol=1e-4, atol=1e-6)

    damping, step_size = 1e-4, 1e-3
    white = (adv - adv.mean()) / (adv.std() + 1e-6)
    g = surrogate_gradient(policy, torch.from_numpy(obs.astype(np.float32)),
                           torch.from_numpy(act.astype(np.float32)),
                           torch.from_numpy(white.astype(np.float32)))  # fmt: skip
    direct = np.linalg.solve(fisher + damping * np.eye(dim), g)
    alpha = np.sqrt(step_size / (g @ direct))
    expected = policy.flat() + alpha * direct
    step = dapg_update(policy, obs, act, adv, step_size=step_size, cg_iterations=4 * dim,
                       damping=damping)  # fmt: skip
    moved = policy.flat() - (expected - alpha * direct)
    np.testing.assert_allclose(policy.flat(), expected, rtol=1e-3, atol=1e-5)
    assert step.alpha == pytest.approx(alpha, rel=1e-3)
    # the normalised step: 0.5 alpha^2 d'(F + damping I)d = step_size / 2, the second-order KL
    # in the damped metric (the undamped one is a little smaller)
    damped = fisher + damping * np.eye(dim)
    assert 0.5 * moved @ damped @ moved == pytest.approx(step_size / 2, rel=1e-3)
    assert 0.5 * moved @ fisher @ moved <= step_size / 2
    assert step.surrogate_gain > 0
    # measured KL: on a linear-Gaussian policy (well conditioned, KL nearly quadratic)
    linear = GaussianMLP(3, 2, (), init_log_std=-0.5, seed=0)
    step = dapg_update(linear, obs, act, adv, step_size=step_size, cg_iterations=50)
    assert step.kl == pytest.approx(step_size / 2, rel=0.05)


def test_surrogate_gradient_is_the_policy_gradient():
    """d/dtheta mean(ratio * w) at theta_old = mean(grad log pi * w)."""
    policy = tiny_policy()
    obs, act, w = (torch.from_numpy(x.astype(np.float32)) for x in batch(20))
    logp = policy.log_prob(obs, act)
    expected = torch.autograd.grad((logp * w).mean(), policy.trainable())
    flat = torch.cat([e.reshape(-1) for e in expected]).double().numpy()
    np.testing.assert_allclose(surrogate_gradient(policy, obs, act, w), flat, rtol=1e-5)


def test_gae_and_returns_on_hand_made_rewards():
    rewards, values = np.array([1.0, 0.0, 2.0]), np.array([0.5, 1.0, 1.5])
    np.testing.assert_allclose(discounted_sum(rewards, 0.9), [2.62, 1.8, 2.0])
    # deltas: 1 + .9*1 - .5 = 1.4; 0 + .9*1.5 - 1 = .35; then 2 + .9*1.5 - 1.5 = 1.85
    # (truncated: bootstrap with V(s_2)) or 2 - 1.5 = .5 (terminated); gamma*lambda = .72
    np.testing.assert_allclose(
        gae_advantages(rewards, values, 0.9, 0.8, terminated=False),
        [1.4 + 0.72 * (0.35 + 0.72 * 1.85), 0.35 + 0.72 * 1.85, 1.85],
    )
    np.testing.assert_allclose(
        gae_advantages(rewards, values, 0.9, 0.8, terminated=True),
        [1.4 + 0.72 * (0.35 + 0.72 * 0.5), 0.35 + 0.72 * 0.5, 0.5],
    )
    # lambda = 1 with zero values: the discounted returns; lambda = 0: the TD errors
    np.testing.assert_allclose(
        gae_advantages(rewards, np.zeros(3), 0.9, 1.0, terminated=True),
        discounted_sum(rewards, 0.9),
    )
    np.testing.assert_allclose(gae_advantages(rewards, values, 0.9, 0.0, False), [1.4, 0.35, 1.85])


def test_demo_weight_schedule_and_its_pull_toward_the_demos():
    assert demo_weight(0.01, 0.95, 0) == pytest.approx(0.01)
    assert demo_weight(0.01, 0.95, 10) == pytest.approx(0.01 * 0.95**10)
    assert demo_weight(0.1, 1.0, 50) == pytest.approx(0.1)
    obs, act, adv = batch(50)
    demo_obs, demo_act, _ = batch(30, seed=1)
    demo_t = (torch.from_numpy(demo_obs.astype(np.float32)),
              torch.from_numpy(demo_act.astype(np.float32)))  # fmt: skip

    def demo_ll(policy: GaussianMLP) -> float:
        with torch.no_grad():
            return float(policy.log_prob(*demo_t).mean())

    changes = {}
    for weight in (0.0, 1e3):
        policy = tiny_policy()
        before = demo_ll(policy)
        dapg_update(policy, obs, act, adv, step_size=0.01, demo_obs=demo_obs,
                    demo_act=demo_act, demo_adv=weight)  # fmt: skip
        changes[weight] = demo_ll(policy) - before
    assert changes[1e3] > 0 and changes[1e3] > changes[0.0]  # the demo term is imitation


def test_numpy_mean_action_equals_the_torch_policy():
    policy = tiny_policy()
    policy.set_transforms(np.ones(3), 2 * np.ones(3), 0.1 * np.ones(2), 0.5 * np.ones(2))
    state = np.array([0.3, -1.0, 2.0], dtype=np.float32)
    with torch.no_grad():
        expected = policy(torch.from_numpy(state)[None])[0].numpy()
    np.testing.assert_allclose(mean_action(policy.numpy_weights(), state), expected, rtol=1e-5)


def test_behaviour_cloning_fits_the_demos_and_sets_the_std():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(400, 3))
    actions = np.tanh(states[:, :2] * [0.5, -0.5]) * 0.3 + [0.1, -0.2]
    policy = GaussianMLP(3, 2, (32, 32), seed=0)
    logs = behaviour_clone(policy, states, actions, epochs=20, batch_size=32, lr=1e-3, rng=rng)
    assert logs["bc_loss_after"] < 0.1 * logs["bc_loss_before"]
    np.testing.assert_allclose(torch.exp(policy.log_std).detach(), actions.std(0), rtol=1e-5)
    tiny = GaussianMLP(3, 2, (4,), min_log_std=-3.0)
    behaviour_clone(tiny, states, np.zeros_like(actions) + 0.5, epochs=0, batch_size=8, lr=1e-3,
                    rng=rng)  # fmt: skip
    assert torch.all(tiny.log_std == -3.0)  # zero action spread: log std clamped at the floor


def test_rollouts_do_not_depend_on_the_worker_count():
    """Spawned workers (each with its own env) give exactly the in-process episodes."""
    cfg = TrainConfig(task="gym:Pendulum-v1", obs="state", seed=3)
    env = make_train_env(cfg, cfg.seed)
    weights = build_policy(cfg, env.task_spec.state_dim, env.task_spec.action_dim).numpy_weights()
    paths = {}
    for workers in (1, 2):
        sampler = Sampler(cfg, env, workers)
        try:
            paths[workers] = sampler.collect(weights, first=7, count=3)
        finally:
            sampler.close()
    assert len(paths[2]) == 3
    for a, b in zip(paths[1], paths[2], strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
    assert not np.array_equal(paths[1][0].actions, paths[1][1].actions)  # own seed per episode


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"obs": "rgb+state"}, "algo=dapg is state-based"),
        ({"dapg.trajectories": 0}, "dapg.trajectories=0 is not allowed"),
        ({"dapg.step_size": 0.0}, "dapg.step_size=0.0 is not allowed"),
        ({"dapg.gamma": 1.5}, r"dapg.gamma=1.5 is not allowed; it must be in \[0, 1\]"),
        ({"dapg.lambda0": -1.0}, "dapg.lambda0=-1.0 is not allowed"),
        ({"dapg.init_log_std": -5.0}, "below dapg.min_log_std"),
    ],
)
def test_bad_dapg_values_fail_before_any_work(changes, message):
    with pytest.raises(ModemUserError, match=message):
        check(from_dict({**TINY, **changes}))


# -- whole runs -------------------------------------------------------------------------------
def test_npg_improves_on_its_start(tmp_path):
    cfg = from_dict({**TINY, "steps": 6000, "dapg.trajectories": 20, "eval_every": 6000,
                     "eval_episodes": 10, "checkpoint_every": 6000,
                     "run_dir": str(tmp_path / "r")})  # fmt: skip
    run = train(cfg)
    evals = rows(run / "eval.csv")
    assert [(e["phase"], e["step"]) for e in evals] == [("init", "0"), ("interact", "6000")]
    assert float(evals[-1]["return"]) > float(evals[0]["return"]) + 50  # ~ -185 -> ~ -40
    its = [r for r in rows(run / "train.csv") if r.get("iteration")]
    assert [int(r["iteration"]) for r in its] == list(range(1, 16))
    first, last = its[0], its[-1]
    assert float(last["return_mean"]) > float(first["return_mean"])
    assert float(last["policy_std"]) < float(first["policy_std"])  # exploration shrinks
    kls = [float(r["kl"]) for r in its]
    assert 0.005 < np.median(kls) < 0.1  # about step_size / 2 = 0.025
    for key in ("collect_steps_per_s", "iteration_s", "success_rate", "vf_error_after"):
        assert float(last[key]) >= 0


def test_dapg_with_demos_starts_from_bc_and_anneals_the_demo_term(tmp_path, point_reach_demos):
    demos = point_reach_demos(tmp_path / "demos.hdf5", 5)  # conftest: scripted, state only
    common = {**TINY, "steps": 300, "eval_every": 10_000, "eval_episodes": 5}
    # 100 steps of data: more BC epochs than the reference's 5 (human demos have 25 x 200)
    with_demos = train(from_dict({**common, "demos": 5, "demo_dir": str(demos),
                                  "demo_source": "scripted", "dapg.bc_epochs": 100,
                                  "run_dir": str(tmp_path / "d")}))  # fmt: skip
    without = train(from_dict({**common, "run_dir": str(tmp_path / "n")}))
    init = {name: float(rows(run / "eval.csv")[0]["return"])
            for name, run in (("bc", with_demos), ("npg", without))}  # fmt: skip
    assert init["bc"] > init["npg"] + 50  # BC on the demos already heads for the origin
    train_rows = rows(with_demos / "train.csv")
    bc = [r for r in train_rows if r["phase"] == "bc"]
    assert len(bc) == 1 and float(bc[0]["bc_loss_after"]) < float(bc[0]["bc_loss_before"])
    its = [r for r in train_rows if r.get("iteration")]
    for r in its:
        assert float(r["demo_weight"]) == pytest.approx(0.01 * 0.95 ** (int(r["iteration"]) - 1))
    assert all(float(r["demo_weight"]) == 0 for r in rows(without / "train.csv") if r["iteration"])


def test_resume_repeats_the_uninterrupted_run(tmp_path, monkeypatch):
    whole = train(from_dict({**TINY, "run_dir": str(tmp_path / "whole")}))
    calls = {"n": 0}
    collect = Sampler.collect

    def dies_once(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # killed while collecting iteration 3 (2 checkpointed)
            raise RuntimeError("killed")
        return collect(self, *args, **kwargs)

    monkeypatch.setattr(Sampler, "collect", dies_once)
    with pytest.raises(RuntimeError, match="killed"):
        train(from_dict({**TINY, "run_dir": str(tmp_path / "cut")}))
    state = load_checkpoint(tmp_path / "cut" / "checkpoint.pt")
    assert state["progress"]["step"] == 200 and state["iteration"] == 2
    resume_run(tmp_path / "cut")
    a = load_checkpoint(whole / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "cut" / "checkpoint.pt")
    untimed = [{k: v for k, v in s["progress"].items() if k != "wall_s"} for s in (a, b)]
    assert untimed[0] == untimed[1] and a["iteration"] == b["iteration"] == 4
    for key in ("policy", "baseline"):
        for name, tensor in a[key].items():
            assert torch.equal(tensor, b[key][name]), f"{key}.{name}"

    def curve(run: Path) -> list[tuple[str, str, str]]:
        return [(r["step"], r["phase"], r["return"]) for r in rows(run / "eval.csv")]

    assert curve(whole) == curve(tmp_path / "cut")  # no repeated or missing evaluation
    steps = [int(r["step"]) for r in rows(tmp_path / "cut" / "train.csv") if r["iteration"]]
    assert steps == [100, 200, 300, 400]
    resumed = DAPGRunner(from_dict(TINY), tmp_path / "cut", resume=True)
    resumed.load_state_dict(b)
    assert resumed.complete


def test_modem_eval_uses_the_mean_action_of_the_checkpoint(tmp_path):
    run = train(from_dict({**TINY, "run_dir": str(tmp_path / "r")}))
    result = evaluate_checkpoint(run, episodes=2)
    last = rows(run / "eval.csv")[-1]
    assert result["step"] == 400 and result["episodes"] == 2
    assert result["return"] == pytest.approx(float(last["return"]), rel=1e-5)  # same seeds
    cfg = from_dict(TINY)
    env = make_train_env(cfg, 0)
    state = load_checkpoint(run / "checkpoint.pt")
    agent = DAPGRunner.eval_agent(cfg, env, state, torch.device("cpu"))
    assert isinstance(agent, MeanActionAgent)
    obs = [env.reset(seed=s)[0] for s in range(3)]
    actions = agent.act_batch(obs, step=0, first=True, eval_mode=True)
    again = agent.act_batch(obs, step=0, first=True, eval_mode=True)
    assert actions.shape == (3, 2) and np.array_equal(actions, again)  # deterministic
    assert main(["eval", f"checkpoint={run / 'checkpoint.pt'}", "episodes=1"]) == 0


def test_dapg_trains_on_dense_rewards_unless_told_otherwise():
    from modem.config.train import env_reward
    from modem.runlog import run_reward_type

    assert env_reward(TrainConfig(algo="dapg", obs="state")) == "dense"  # the DAPG paper's
    assert env_reward(TrainConfig(algo="dapg", obs="state", reward="sparse")) == "sparse"
    assert env_reward(TrainConfig(algo="modem")) is None  # the suite's default (REFERENCE.md)
    assert run_reward_type(TrainConfig(algo="modem", task="mw-reach")) == "sparse"
    assert run_reward_type(TrainConfig(algo="dapg", obs="state", task="adroit-door")) == "dense"
    assert run_reward_type(TrainConfig(algo="modem", task="walker-run")) == "dense"
    with pytest.raises(ModemUserError, match="demos keep the rewards"):
        check(TrainConfig(algo="modem", reward="dense"))
    with pytest.raises(ModemUserError, match="reward='shaped' is not allowed"):
        check(TrainConfig(algo="dapg", obs="state", reward="shaped"))
