"""FERM (algo=ferm): the InfoNCE, SAC and temperature maths on hand-made numbers, then runs at
tiny sizes on the PointReach env of conftest (numpy-rendered, so fast): run directory,
checkpoint round trip, resume after a crash equal to an uninterrupted run, ``modem eval``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from modem.baselines.curl import curl_logits, info_nce
from modem.baselines.ferm import FERMAgent, FERMConfig, FERMRunner
from modem.baselines.sac import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    alpha_loss,
    bounded_log_std,
    critic_target,
    sample_squashed,
    soft_update,
    squashed_log_prob,
)
from modem.cli import main
from modem.config.train import TrainConfig, check, from_dict
from modem.entry import evaluate_checkpoint, resume_run, train
from modem.errors import ModemUserError
from tiny import rows

TASK = "gym:ModemTestPointReach-v0"  # registered by conftest: 20 steps, dense reward -distance
TINY = dict(
    task=TASK, algo="ferm", obs="rgb+state", image_size=32, demos=2, demo_source="scripted",
    steps=100, seed_steps=40, num_channels=4, eval_every=40, eval_episodes=2, checkpoint_every=40,
    tensorboard=False, threads=1,
) | {"ferm.pretrain_updates": 5, "ferm.batch_size": 8, "ferm.hidden": 16,
     "ferm.feature_dim": 8}  # fmt: skip


@pytest.fixture(scope="module")
def point_demos(point_reach_demos, tmp_path_factory) -> str:
    """Two scripted PointReach demos at 32 px (conftest)."""
    return str(point_reach_demos(tmp_path_factory.mktemp("demos") / "point.hdf5", 2, 32))


@pytest.fixture(autouse=True)
def keep_torch_threads():
    """The runs here use threads=1 (torch.set_num_threads); later tests get their count back."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def config(point_demos: str, tmp_path: Path, **changes) -> TrainConfig:
    """TINY with ``changes`` (``ferm__<key>`` stands for ``ferm.<key>``)."""
    changes = {k.replace("__", "."): v for k, v in changes.items()}
    return from_dict({**TINY, **changes, "demo_dir": point_demos, "run_dir": str(tmp_path / "r")})


# -- the maths -------------------------------------------------------------------------------
def test_info_nce_is_the_cross_entropy_with_the_diagonal_as_labels():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    k = torch.tensor([[2.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    w = torch.tensor([[1.0, 0.5], [0.0, 1.0]])
    logits = [[float(q[i] @ w @ k[j]) for j in range(3)] for i in range(3)]  # by hand
    expected = np.mean(
        [-(logits[i][i] - math.log(sum(math.exp(x) for x in logits[i]))) for i in range(3)]
    )
    loss, accuracy = info_nce(q, k, w)
    assert float(loss) == pytest.approx(expected, rel=1e-6)
    rows_max = curl_logits(q, k, w).max(dim=1).values
    assert torch.allclose(rows_max, torch.zeros(3))  # each row shifted by its maximum
    assert 0.0 <= float(accuracy) <= 1.0


def test_info_nce_is_lower_for_matching_keys_than_for_shuffled_ones():
    g = torch.Generator().manual_seed(0)
    z = 3 * F.normalize(torch.randn(32, 8, generator=g), dim=1)  # equal norms: with W = I the
    keys = z + 0.05 * torch.randn(32, 8, generator=g)  # own key scores highest
    w = torch.eye(8)
    matched, acc = info_nce(z, keys, w)
    shuffled, _ = info_nce(z, keys[torch.randperm(32, generator=g)], w)
    assert float(matched) < float(shuffled) - 1.0
    assert float(acc) > 0.9


def test_soft_td_target_on_hand_made_numbers():
    r = torch.tensor([1.0, 0.0])
    q1, q2 = torch.tensor([2.0, -1.0]), torch.tensor([3.0, -2.0])
    log_pi = torch.tensor([-1.0, 0.5])
    target = critic_target(r, q1, q2, log_pi, alpha=0.1, gamma=0.9)
    # r + gamma * (min(Q1', Q2') - alpha * log pi)
    assert target.tolist() == pytest.approx([1 + 0.9 * (2 + 0.1), 0 + 0.9 * (-2 - 0.05)])
    done = critic_target(r, q1, q2, log_pi, alpha=0.1, gamma=0.9, not_done=0.0)
    assert done.tolist() == pytest.approx([1.0, 0.0])


@pytest.mark.parametrize(("entropy", "grows"), [(-5.0, True), (1.0, False)])
def test_temperature_rises_when_entropy_is_below_target_and_falls_above(entropy, grows):
    log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
    optim = torch.optim.Adam([log_alpha], lr=1e-2, betas=(0.5, 0.999))
    log_pi = torch.full((16,), -entropy)  # entropy estimate -log pi
    for _ in range(5):
        optim.zero_grad()
        alpha_loss(log_alpha, log_pi, target_entropy=-2.0).backward()
        optim.step()
    assert (float(log_alpha.detach().exp()) > 0.1) == grows


def test_squashed_gaussian_log_prob_matches_a_numeric_change_of_variables():
    mu = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    log_std = torch.tensor([[-0.5, 0.4]], dtype=torch.float64)
    u = torch.tensor([[0.8, -2.5]], dtype=torch.float64)
    # density of a = tanh(u): N(u; mu, std) / |d tanh/du|, the derivative by central differences
    h = 1e-6
    dtanh = (torch.tanh(u + h) - torch.tanh(u - h)) / (2 * h)
    normal = torch.distributions.Normal(mu, log_std.exp())
    numeric = (normal.log_prob(u) - dtanh.log()).sum(-1)
    assert torch.allclose(squashed_log_prob(u, mu, log_std), numeric, atol=1e-6)
    # and it stays finite where tanh saturates (1 - tanh(u)^2 underflows to 0 in float32)
    far = squashed_log_prob(torch.tensor([[30.0]]), torch.tensor([[30.0]]), torch.zeros(1, 1))
    assert torch.isfinite(far).all()


def test_sampled_actions_are_squashed_and_log_std_bounded():
    g = torch.Generator().manual_seed(0)
    a, log_pi = sample_squashed(torch.full((64, 3), 5.0), torch.zeros(64, 3), g)
    assert a.abs().max() <= 1 and log_pi.shape == (64,)
    bounded = bounded_log_std(torch.tensor([-1e3, 0.0, 1e3]))
    assert bounded.tolist() == pytest.approx([LOG_STD_MIN, (LOG_STD_MIN + LOG_STD_MAX) / 2, 2.0])


def test_ema_update():
    source, target = nn.Linear(2, 2), nn.Linear(2, 2)
    before = [p.detach().clone() for p in target.parameters()]
    soft_update(source, target, tau=0.25)
    for old, new, src in zip(before, target.parameters(), source.parameters(), strict=True):
        assert torch.allclose(new, 0.75 * old + 0.25 * src)


def test_sac_update_moves_the_critic_toward_its_target_and_uses_the_schedules():
    from modem.agent.losses import Batch

    cfg = FERMConfig(batch_size=8, hidden=16, feature_dim=8, num_channels=4, lr=1e-2)
    agent = FERMAgent(action_dim=2, image_channels=6, image_size=32, state_dim=3, config=cfg)
    g = torch.Generator().manual_seed(0)
    batch = Batch(
        rgb=torch.randint(0, 256, (2, 8, 6, 32, 32), dtype=torch.uint8, generator=g),
        state=torch.randn(2, 8, 3, generator=g),
        action=torch.rand(1, 8, 2, generator=g) * 2 - 1,
        reward=torch.ones(1, 8),
        weight=torch.ones(8),
    )
    actor_before = [p.detach().clone() for p in agent.actor.parameters()]
    target_q_before = [p.detach().clone() for p in agent.critic_target.q1.parameters()]
    logs = [agent.update(batch) for _ in range(30)]
    assert "actor_loss" in logs[0] and "actor_loss" not in logs[1]  # actor every 2nd update
    assert all("curl_loss" in row for row in logs)  # CURL every update (ferm.curl_every=1)
    assert logs[-1]["critic_loss"] < logs[0]["critic_loss"]
    assert agent.updates == 30
    changed = any(
        not torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters(), strict=True)
    )
    assert changed
    assert not torch.equal(target_q_before[0], next(agent.critic_target.q1.parameters()))
    # the actor never trains the shared conv weights: its loss does not reach them
    agent.critic_optim.zero_grad(set_to_none=True)
    conv = agent.critic.encoder.conv_features(batch.rgb[0]).detach()
    mu, _ = agent.actor(conv, batch.state[0])
    mu.sum().backward()
    assert all(p.grad is None for p in agent.critic.encoder.parameters())


def test_bf16_convolutions_give_float32_features_and_finite_updates():
    from modem.agent.losses import Batch

    cfg = FERMConfig(batch_size=4, hidden=8, feature_dim=4, num_channels=4, bf16=True)
    agent = FERMAgent(action_dim=2, image_channels=3, image_size=32, state_dim=None, config=cfg)
    rgb = torch.randint(0, 256, (2, 4, 3, 32, 32), dtype=torch.uint8)
    assert agent.critic.encoder(rgb[0]).dtype == torch.float32
    batch = Batch(rgb, None, torch.zeros(1, 4, 2), torch.zeros(1, 4), torch.ones(4))
    logs = agent.update(batch)
    assert all(math.isfinite(v) for v in logs.values())


def test_replay_sampling_is_uniform_without_priority_updates(point_demos, tmp_path):
    runner = FERMRunner(config(point_demos, tmp_path), tmp_path / "r")
    n = len(runner.replay)
    assert n == 2 * 20  # the two demos, nothing else yet
    idx, weights = runner.replay.sample_indices(20_000, np.random.default_rng(0))
    assert np.all(weights == 1)  # all priorities equal: no importance correction
    counts = np.bincount(idx % 20, minlength=20)
    starts = counts[:19]  # horizon 1: the buffer keeps the last step of each episode out
    assert counts[19] == 0
    assert starts.min() > 0.85 * starts.mean() and starts.max() < 1.15 * starts.mean()


# -- runs ------------------------------------------------------------------------------------
def test_a_ferm_run_writes_its_run_directory_and_evaluates(point_demos, tmp_path):
    run = train(config(point_demos, tmp_path))
    for name in ("config.yaml", "eval.csv", "train.csv", "checkpoint.pt", "replay_frames.npy"):
        assert (run / name).is_file(), name
    evals = rows(run / "eval.csv")
    assert [(e["step"], e["phase"]) for e in evals] == [
        ("0", "init"), ("60", "interact"), ("80", "interact"), ("100", "final")
    ]  # fmt: skip
    train_rows = rows(run / "train.csv")
    assert train_rows[0]["phase"] == "pretrain" and float(train_rows[0]["curl_loss"]) > 0
    interact = [r for r in train_rows if r["phase"] == "interact"]
    assert len(interact) == 3 and int(interact[-1]["updates"]) == 60  # one per step
    for key in ("critic_loss", "actor_loss", "alpha", "entropy", "curl_loss", "update_ms"):
        assert math.isfinite(float(interact[-1][key])), key

    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["progress"]["phase"] == "interact" and state["progress"]["step"] == 100
    # checkpoint round trip: a fresh runner loaded from it holds the same agent
    fresh = FERMRunner(config(point_demos, tmp_path), run, resume=True)
    fresh.load_state_dict(state)
    for a, b in zip(
        fresh.agent.state_dict()["critic"].values(), state["agent"]["critic"].values(), strict=True
    ):
        assert torch.equal(a, b)
    assert fresh.agent.updates == 60 and len(fresh.replay) == 140
    assert fresh.complete

    # modem eval: the deterministic policy of the checkpoint
    result = evaluate_checkpoint(run, episodes=2)
    assert result["step"] == 100 and result["episodes"] == 2
    assert main(["eval", f"checkpoint={run / 'checkpoint.pt'}", "episodes=1"]) == 0
    agent = FERMRunner.eval_agent(fresh.cfg, fresh.env, state, torch.device("cpu"))
    obs, _ = fresh.env.reset(seed=0)
    first = agent.act_batch([obs, obs], step=0, first=True, eval_mode=True)
    assert first.shape == (2, 2) and np.allclose(first[0], first[1])
    assert np.allclose(first, agent.act_batch([obs], step=0, first=True, eval_mode=True)[0])


def test_resume_after_a_crash_continues_to_the_same_result(point_demos, tmp_path, monkeypatch):
    """A run that dies in the middle of an episode, past its step-40 checkpoint and after rows
    were logged at step 60, and is then resumed, ends with exactly the networks and logs of
    the same run done in one go (episode seeds, RNG states, replay, optimisers)."""
    whole = train(config(point_demos, tmp_path / "whole"))

    class Killed(Exception):
        pass

    original = FERMAgent.update

    def dies_at_update_30(self, batch):
        if self.updates == 30:  # in the episode from step 60 to 80
            raise Killed
        return original(self, batch)

    monkeypatch.setattr(FERMAgent, "update", dies_at_update_30)
    cut = tmp_path / "cut" / "r"
    with pytest.raises(Killed):
        train(config(point_demos, tmp_path / "cut"))
    assert torch.load(cut / "checkpoint.pt", weights_only=True)["progress"]["step"] == 40
    assert "60" in [r["step"] for r in rows(cut / "eval.csv")]  # logged after the checkpoint
    monkeypatch.setattr(FERMAgent, "update", original)
    resume_run(cut)

    a = torch.load(whole / "checkpoint.pt", weights_only=True)
    b = torch.load(cut / "checkpoint.pt", weights_only=True)
    untimed = [{k: v for k, v in s["progress"].items() if k != "wall_s"} for s in (a, b)]
    assert untimed[0] == untimed[1]
    for part in ("critic", "actor", "critic_target"):
        for (name, x), y in zip(a["agent"][part].items(), b["agent"][part].values(), strict=True):
            assert torch.equal(x, y), f"{part}.{name}"

    def phases(run: Path, log: str) -> list[tuple[str, str]]:
        return [(r["step"], r["phase"]) for r in rows(run / log)]

    assert phases(cut, "eval.csv") == phases(whole, "eval.csv")
    assert phases(cut, "train.csv") == phases(whole, "train.csv")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"obs": "state"}, "algo=ferm learns from pixels"),
        ({"demos": 0}, "learns from demonstrations"),
        ({"ferm.batch_size": 1}, "ferm.batch_size=1 is not allowed"),
        ({"ferm.critic_tau": 0.0}, "ferm.critic_tau=0.0 is not allowed"),
        ({"ferm.gamma": 1.0}, "ferm.gamma=1.0 is not allowed"),
        ({"ferm.lr": -1.0}, "ferm.lr=-1.0 is not allowed"),
        ({"ferm.curl_every": -1}, "ferm.curl_every=-1 is not allowed"),
    ],
)
def test_bad_ferm_settings_fail_before_any_work(changes, message):
    with pytest.raises(ModemUserError, match=message):
        check(from_dict({**TINY, **changes}))


def test_ferm_learns_to_reach_on_point_reach(point_demos, tmp_path):
    """A short run (pixels + proprio) ends clearly above its own step-0 evaluation."""
    cfg = config(
        point_demos, tmp_path, steps=1200, seed_steps=200, ferm__pretrain_updates=50,
        ferm__batch_size=64, ferm__hidden=64, ferm__feature_dim=16, eval_every=400,
        eval_episodes=10, checkpoint_every=10_000,
    )  # fmt: skip
    run = train(cfg)
    evals = rows(run / "eval.csv")
    start, end = float(evals[0]["return"]), float(evals[-1]["return"])
    curve = [(e["step"], float(e["return"]), float(e["success"])) for e in evals]
    # seeds 1-3 went from -283, -209, -141 at step 0 to -9, -15, -9 (success 1.0) at 1200
    assert end > start + 0.3 * abs(start), curve
    assert float(evals[-1]["success"]) >= 0.7, curve
