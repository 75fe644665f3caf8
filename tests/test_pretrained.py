"""The frozen pretrained encoder: torchvision-compatible ResNets, loading R3M and torchvision
checkpoints (made here, small and random: the real files cannot be downloaded), clear errors
for wrong files, R3M's preprocessing, and BC / MoDem runs on it (algo=bc-frozen and
encoder=frozen:<path>)."""

from __future__ import annotations

import copy
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from batches import random_batch
from modem.agent.agent import AgentConfig, AnchorConfig, TDMPCAgent
from modem.agent.build import build_agent
from modem.agent.losses import frozen_image_features, tdmpc_loss
from modem.agent.pretrained import (
    FrozenImageEncoder,
    ResNet,
    architecture_name,
    infer_architecture,
    load_resnet,
    read_resnet_state_dict,
)
from modem.agent.world_model import ModelSizes
from modem.config.train import TrainConfig, augment_images, check, derive
from modem.entry import evaluate_checkpoint, resume_run, train
from modem.errors import ModemUserError
from tiny import rows

TINY_ARCH = (False, (1, 1, 1, 1), 8)  # basic blocks, one per stage, width 8: 64-dim features


def tiny_resnet(seed: int = 0) -> ResNet:
    torch.manual_seed(seed)
    net = ResNet(*TINY_ARCH)
    for m in net.modules():  # non-trivial BatchNorm statistics, as a trained network has
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    return net


def save_torchvision(net: ResNet, path: Path) -> Path:
    state = dict(net.state_dict())
    state["fc.weight"] = torch.zeros(10, net.feature_dim)  # a classifier, dropped on load
    state["fc.bias"] = torch.zeros(10)
    torch.save(state, path)
    return path


def save_r3m(net: ResNet, folder: Path) -> Path:
    """R3M's layout: folder/model.pt = {"r3m": DataParallel state dict of the R3M module}."""
    folder.mkdir(parents=True, exist_ok=True)
    state = {f"module.convnet.{k}": v for k, v in net.state_dict().items()}
    state["module.lang_enc.weight"] = torch.zeros(3, 3)
    state["module.lang_rew.0.weight"] = torch.zeros(3, 3)
    torch.save({"r3m": state}, folder / "model.pt")
    (folder / "config.yaml").write_text("agent:\n  size: 18\n")
    return folder


def test_resnet_layouts_match_torchvision():
    """Key names and sizes of torchvision's resnet18/50 without the classifier (torchvision's
    published parameter counts are 11,689,512 and 25,557,032 with a 1000-way fc)."""
    r18, r50 = ResNet(False, (2, 2, 2, 2)), ResNet(True, (3, 4, 6, 3))
    n18 = sum(p.numel() for p in r18.parameters())
    n50 = sum(p.numel() for p in r50.parameters())
    assert n18 == 11_689_512 - (512 * 1000 + 1000)
    assert n50 == 25_557_032 - (2048 * 1000 + 1000)
    keys = r18.state_dict().keys()
    assert len(keys) == 122 - 2  # torchvision resnet18's state dict without fc.weight/fc.bias
    for key in ("conv1.weight", "bn1.running_var", "layer1.0.conv2.weight",
                "layer2.0.downsample.0.weight", "layer2.0.downsample.1.num_batches_tracked",
                "layer4.1.bn2.bias"):  # fmt: skip
        assert key in keys
    assert "layer1.0.downsample.0.weight" in r50.state_dict()  # 64 -> 256 channels
    assert r18.feature_dim == 512 and r50.feature_dim == 2048
    assert infer_architecture(r50.state_dict()) == (True, (3, 4, 6, 3), 64)
    assert architecture_name(*infer_architecture(r18.state_dict())) == "resnet18"
    assert architecture_name(True, (3, 4, 6, 3), 64) == "resnet50"
    assert architecture_name(False, (3, 4, 6, 3), 64) == "resnet34"


def test_r3m_and_torchvision_checkpoints_load_to_the_same_network(tmp_path):
    net = tiny_resnet()
    x = torch.rand(2, 3, 64, 64)
    expected = net.eval()(x)
    tv, desc_tv = load_resnet(save_torchvision(net, tmp_path / "resnet.pt"))
    r3m_dir = save_r3m(net, tmp_path / "r3m_18")
    r3m, desc_r3m = load_resnet(r3m_dir)  # the folder, as R3M distributes it
    r3m_file, _ = load_resnet(r3m_dir / "model.pt")  # or the file inside it
    for loaded in (tv, r3m, r3m_file):
        assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
        torch.testing.assert_close(loaded(x), expected)
    assert "torchvision format" in desc_tv and "r3m format" in desc_r3m
    assert "64-dim features" in desc_r3m
    state, fmt = read_resnet_state_dict(r3m_dir)
    assert fmt == "r3m" and not any("lang" in k or k.startswith("module.") for k in state)


def test_wrong_or_missing_files_fail_clearly(tmp_path):
    with pytest.raises(ModemUserError, match=r"no such file.*R3M model\.pt"):
        load_resnet(tmp_path / "absent.pt")
    with pytest.raises(ModemUserError, match="no such file"):
        load_resnet(tmp_path)  # a folder without model.pt
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(ModemUserError, match="not a readable weights-only torch file"):
        load_resnet(garbage)
    code = tmp_path / "code.pt"  # a pickle that would run code: refused, never executed
    code.write_bytes(pickle.dumps(ModemUserError("x")))
    with pytest.raises(ModemUserError, match="weights-only"):
        load_resnet(code)
    other = tmp_path / "other.pt"
    torch.save({"linear.weight": torch.zeros(2, 2)}, other)
    with pytest.raises(ModemUserError, match="has no ResNet weights"):
        load_resnet(other)
    broken = dict(tiny_resnet().state_dict())
    broken.pop("layer2.0.conv1.weight")
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(ModemUserError, match=r"missing \['layer2.0.conv1.weight'\]"):
        load_resnet(tmp_path / "broken.pt")
    with pytest.raises(ModemUserError, match="encoder=frozen:"):
        check(TrainConfig(algo="bc-frozen"))  # BC on a frozen encoder needs one
    with pytest.raises(ModemUserError, match="not allowed"):
        check(TrainConfig(encoder="r3m"))
    with pytest.raises(ModemUserError, match="needs image observations"):
        check(TrainConfig(encoder="frozen:x.pt", obs="state"))
    with pytest.raises(ModemUserError, match="no such file"):  # before any work starts
        check(TrainConfig(algo="bc-frozen", encoder=f"frozen:{tmp_path / 'absent.pt'}"))


def test_frozen_encoder_preprocesses_as_r3m_and_never_trains():
    net = tiny_resnet()
    enc = FrozenImageEncoder(net, frame_stack=2)
    frames = torch.randint(0, 256, (3, 3, 96, 96), dtype=torch.uint8)
    x = enc.preprocess(frames)
    assert x.shape == (3, 3, 224, 224)
    # a 224 px image is only normalised: channel means of a constant image are exact
    flat = torch.full((1, 3, 224, 224), 128, dtype=torch.uint8)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    torch.testing.assert_close(
        enc.preprocess(flat), (128 / 255 - mean) / std * torch.ones_like(x[:1])
    )
    stack = torch.randint(0, 256, (4, 6, 32, 32), dtype=torch.uint8)
    out = enc.train()(stack)  # train() must not put BatchNorm in training mode
    assert out.shape == (4, 2 * 64) and not out.requires_grad and not enc.resnet.training
    # per-frame features, oldest frame first
    first = enc.frame_features(stack[:, :3])
    torch.testing.assert_close(out[:, :64], first)


def test_agent_on_a_frozen_encoder_keeps_the_pretrained_weights(tmp_path):
    net = tiny_resnet()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    agent = TDMPCAgent(
        action_dim=2, image_channels=6, image_size=32, state_dim=3,
        frozen=FrozenImageEncoder(net, 2),
    )  # fmt: skip
    model_state = agent.model.state_dict()
    for k, v in before.items():  # the world model's orthogonal init left the ResNet alone
        torch.testing.assert_close(model_state[f"encoder.frozen.resnet.{k}"], v)
    frozen_ids = {id(p) for p in net.parameters()}
    for optim in (agent.optim, agent.bc_optim):
        params = [p for g in optim.param_groups for p in g["params"]]
        assert params and not any(id(p) in frozen_ids for p in params)
    batch = random_batch(h=3, b=4, images=True)
    agent.update(batch)
    agent.bc_update(batch)
    agent.bc_update(batch, image_features=torch.randn(4, 128))
    for k, v in before.items():  # weights and BatchNorm statistics unchanged by training
        torch.testing.assert_close(agent.model.state_dict()[f"encoder.frozen.resnet.{k}"], v)


# -- the checkpoint is read once per run (issue 12) --------------------------------------------
@pytest.fixture
def weight_reads(monkeypatch):
    """The paths torch.load reads, in order (every call in the process is seen)."""
    reads: list[Path] = []
    real_load = torch.load

    def counting_load(f, *args, **kwargs):
        reads.append(Path(f).resolve())
        return real_load(f, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting_load)
    return reads


def point_reach_frozen(ckpt: Path) -> TrainConfig:
    return TrainConfig(task="gym:ModemTestPointReach-v0", obs="rgb+state", image_size=32,
                       algo="tdmpc", demos=0, encoder=f"frozen:{ckpt}", mlp_dim=32, enc_dim=16,
                       latent_dim=8, tensorboard=False)  # fmt: skip


def build_for(cfg: TrainConfig) -> TDMPCAgent:
    from modem.runner import make_train_env

    env = make_train_env(cfg, cfg.seed)
    d = derive(cfg, env.task_spec.suite, env.task_spec.episode_length)
    return build_agent(cfg, d, env, torch.device("cpu"))


def resnet_state(agent: TDMPCAgent) -> dict[str, torch.Tensor]:
    return agent.model.encoder.frozen.resnet.state_dict()


def test_check_and_building_the_agent_read_the_checkpoint_once(tmp_path, weight_reads):
    ckpt = save_torchvision(tiny_resnet(), tmp_path / "rn.pt").resolve()
    cfg = point_reach_frozen(ckpt)
    check(cfg)  # the CLI checks twice (resolve, then train): the second reads nothing
    check(cfg)
    agent = build_for(cfg)
    assert weight_reads == [ckpt]
    for k, v in tiny_resnet().state_dict().items():
        torch.testing.assert_close(resnet_state(agent)[k], v, rtol=0, atol=0)
    build_for(cfg)  # the agent took the kept weights: another build reads the file again
    assert weight_reads == [ckpt, ckpt]


def test_a_checkpoint_changed_after_the_check_is_read_again(tmp_path, weight_reads):
    ckpt = save_torchvision(tiny_resnet(seed=0), tmp_path / "rn.pt").resolve()
    cfg = point_reach_frozen(ckpt)
    check(cfg)
    mtime = ckpt.stat().st_mtime_ns
    save_torchvision(tiny_resnet(seed=1), ckpt)  # the same size: only the time tells
    os.utime(ckpt, ns=(mtime + 10**9, mtime + 10**9))  # file times may be coarser than a save
    agent = build_for(cfg)
    assert weight_reads == [ckpt, ckpt]
    for k, v in tiny_resnet(seed=1).state_dict().items():
        torch.testing.assert_close(resnet_state(agent)[k], v, rtol=0, atol=0)
    check(cfg)
    save_r3m(ResNet(False, (1, 1, 1, 1), 16), tmp_path / "r3m")  # another file: read anew
    ckpt.unlink()
    with pytest.raises(ModemUserError, match="no such file"):  # nothing stale is served
        build_for(cfg)


def test_a_frozen_encoder_run_reads_its_checkpoint_once(tmp_path, weight_reads):
    ckpt = save_torchvision(tiny_resnet(), tmp_path / "rn.pt").resolve()
    cfg = TrainConfig(**{**vars(point_reach_frozen(ckpt)), "steps": 80, "seed_steps": 40,
                         "batch_size": 4, "horizon": 2, "samples": 8, "elites": 2,
                         "iterations": 1, "eval_every": 80, "eval_episodes": 1,
                         "checkpoint_every": 80, "run_dir": str(tmp_path / "run")})  # fmt: skip
    train(cfg)
    assert weight_reads.count(ckpt) == 1


# -- one ResNet pass per update (issue 12) ------------------------------------------------------
def frozen_agent(ibrl: bool = False) -> TDMPCAgent:
    config = AgentConfig(sizes=ModelSizes(latent_dim=8, mlp_dim=32, enc_dim=16),
                         anchor=AnchorConfig(ibrl=ibrl))  # fmt: skip
    agent = TDMPCAgent(action_dim=2, image_channels=6, image_size=32, state_dim=3, seed=0,
                       config=config, frozen=FrozenImageEncoder(tiny_resnet(), 2))  # fmt: skip
    for seed in range(3):  # the target's heads drift from the model's by EMA
        agent.update(random_batch(h=2, b=4, images=True, seed=seed))
    agent.snapshot_bc()
    for seed in range(3, 5):  # and the model from its BC snapshot
        agent.update(random_batch(h=2, b=4, images=True, seed=seed))
    return agent


def test_model_target_and_bc_model_hold_the_same_resnet():
    agent = frozen_agent()
    assert agent.updates == 5 and agent.bc_model is not None  # EMA updates included
    reference = resnet_state(agent)
    for net in (agent.target, agent.bc_model):
        assert net.encoder.frozen.resnet is not agent.model.encoder.frozen.resnet
        for k, v in net.encoder.frozen.resnet.state_dict().items():
            assert torch.equal(v, reference[k]), k
    head, target_head = agent.model.encoder.frozen_head, agent.target.encoder.frozen_head
    assert not torch.equal(head.weight, target_head.weight)  # what differs is what trains


def test_shared_frozen_features_give_the_per_network_loss_and_gradients():
    agent = frozen_agent()
    model, target, bc = agent.model, agent.target, agent.bc_model
    batch = agent.augment(random_batch(h=3, b=5, images=True, seed=7))
    model.train()
    results = []
    for feats in (None, frozen_image_features(model, batch)):  # each network's ResNet / shared
        model.zero_grad(set_to_none=True)
        torch.manual_seed(0)  # the same policy noise in the TD target
        loss, prio, latents, logs = tdmpc_loss(model, target, batch, bc_model=bc,
                                               image_features=feats)  # fmt: skip
        loss.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((loss.detach(), prio, torch.stack(latents), logs, grads))
    (loss0, prio0, lat0, logs0, g0), (loss1, prio1, lat1, logs1, g1) = results
    torch.testing.assert_close(loss1, loss0)
    torch.testing.assert_close(prio1, prio0)
    torch.testing.assert_close(lat1, lat0)
    assert logs1 == pytest.approx(logs0, rel=1e-5)
    assert g0.keys() == g1.keys() and "encoder.frozen_head.weight" in g0
    assert not any(k.startswith("encoder.frozen.") for k in g0)  # the ResNet gets no gradient
    for k in g0:
        torch.testing.assert_close(g1[k], g0[k], msg=k)
    # the features are those of the encoder run on the frames directly
    direct = model.encoder.frozen(batch.rgb[2])
    torch.testing.assert_close(frozen_image_features(model, batch)[2], direct)


@pytest.mark.parametrize("ibrl", [False, True])
def test_an_update_runs_the_resnet_once(ibrl):
    agent = frozen_agent(ibrl)
    calls: list[int] = []
    nets = [agent.model, agent.target, agent.bc_model]
    hooks = [
        net.encoder.frozen.resnet.register_forward_hook(lambda m, i, o: calls.append(len(i[0])))
        for net in nets
    ]
    h, b = 3, 6
    try:
        agent.update(random_batch(h=h, b=b, images=True, seed=11))
        assert calls == [(h + 1) * b * 2]  # one pass over every frame of o_0..o_H
        calls.clear()  # what each network running its own ResNet cost
        target = copy.deepcopy(agent.target)
        tdmpc_loss(agent.model, target, random_batch(h=h, b=b, images=True),
                   bc_model=agent.bc_model if ibrl else None)  # fmt: skip
        assert sum(calls) == ((3 if ibrl else 2) * h + 1) * b * 2
    finally:
        for hook in hooks:
            hook.remove()


POINT_REACH = "gym:ModemTestPointReach-v0"  # conftest: pixels + proprio, cheap to render
FROZEN_TINY = dict(
    task="mw-reach", obs="rgb+state", image_size=32, steps=200, seed_steps=100,
    pretrain_updates=5, demos=2, bc_updates=30, batch_size=16, samples=16, elites=4,
    iterations=1, mlp_dim=32, enc_dim=16, latent_dim=8, eval_every=100, eval_episodes=1,
    checkpoint_every=100, tensorboard=False, horizon_warmup=100, demo_fraction_steps=200,
)  # fmt: skip


def test_bc_frozen_runs_resumes_and_evaluates_without_the_original_file(
    tmp_path, point_reach_demos
):
    # on PointReach (conftest), not mw-reach: MuJoCo's CPU rendering took most of this test
    demos = point_reach_demos(tmp_path / "demos.hdf5", n=2, image_size=32)
    ckpt = save_r3m(tiny_resnet(), tmp_path / "r3m")
    cfg = TrainConfig(**{**FROZEN_TINY, "task": POINT_REACH}, algo="bc-frozen",
                      encoder=f"frozen:{ckpt}", demo_dir=str(demos), demo_source="scripted",
                      run_dir=str(tmp_path / "run"))  # fmt: skip
    assert not augment_images(cfg)  # fixed features, as R3M's BC
    run = train(cfg)
    evals = rows(run / "eval.csv")
    assert [e["phase"] for e in evals] == ["bc"]
    train_rows = rows(run / "train.csv")
    assert float(train_rows[0]["bc_loss"]) >= 0
    messages: list[str] = []
    (ckpt / "model.pt").unlink()  # resume and modem eval rebuild the ResNet from the run
    resume_run(run, log=messages.append)
    assert any("already complete" in m for m in messages)
    result = evaluate_checkpoint(run, episodes=1, log=messages.append)
    assert result["episodes"] == 1 and 0 <= result["success"] <= 1


def test_cached_feature_bc_matches_bc_on_images(tmp_path, demo_cache):
    """Phase 1 on precomputed features gives the same loss as BC through the frozen encoder."""
    from modem.trainer import Trainer

    ckpt = save_torchvision(tiny_resnet(), tmp_path / "rn.pt")
    cfg = TrainConfig(**{**FROZEN_TINY, "bc_updates": 1}, algo="bc-frozen",
                      encoder=f"frozen:{ckpt}", run_dir=str(tmp_path / "run"))  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run")
    ep = trainer.demos.episodes[0]
    enc = trainer.agent.model.encoder
    t = 3  # o_3 = frames 2, 3 (oldest first)
    rgb = torch.from_numpy(np.concatenate([ep.frames[2], ep.frames[3]]))[None]
    direct = enc(rgb, torch.from_numpy(ep.proprio[t])[None])
    feats = enc.frozen.frame_features(torch.from_numpy(ep.frames))
    cached = enc(None, torch.from_numpy(ep.proprio[t])[None], torch.cat([feats[2], feats[3]])[None])
    torch.testing.assert_close(direct, cached)
    t0 = 0  # the first stack repeats the first frame, as the env does at reset
    rgb0 = torch.from_numpy(np.concatenate([ep.frames[0], ep.frames[0]]))[None]
    torch.testing.assert_close(
        enc(rgb0, torch.from_numpy(ep.proprio[t0])[None]),
        enc(None, torch.from_numpy(ep.proprio[t0])[None], torch.cat([feats[0], feats[0]])[None]),
    )
    logs = trainer._bc_on_frozen_features()
    assert np.isfinite(logs["bc_loss"])


def test_modem_on_a_frozen_encoder_runs_all_three_phases(tmp_path, point_reach_demos):
    # on PointReach, not mw-reach: MuJoCo's CPU rendering took most of this test's time
    demos = point_reach_demos(tmp_path / "demos.hdf5", n=2, image_size=32)
    ckpt = save_torchvision(tiny_resnet(), tmp_path / "rn.pt")
    small = {**FROZEN_TINY, "batch_size": 4, "horizon": 2}  # 224 px ResNet passes are costly
    small["task"] = POINT_REACH
    cfg = TrainConfig(**small, algo="modem", encoder=f"frozen:{ckpt}",
                      demo_dir=str(demos), demo_source="scripted",
                      run_dir=str(tmp_path / "run"))  # fmt: skip
    assert augment_images(cfg)  # the paper's ablation keeps augmentation switchable (on)
    run = train(cfg)
    phases = [e["phase"] for e in rows(run / "eval.csv")]
    assert phases[0] == "bc" and "seed" in phases and int(rows(run / "eval.csv")[-1]["step"]) == 200


def test_bc_frozen_improves_on_its_untrained_head(tmp_path, demo_cache, point_reach_demos):
    """On PointReach (conftest; pixels + proprio) BC on the frozen features and proprio beats
    the same head untrained (bc_updates=0), from scripted demos heading for the origin."""
    demos = point_reach_demos(tmp_path / "demos.hdf5", n=5, image_size=32)
    ckpt = save_torchvision(tiny_resnet(), tmp_path / "rn.pt")
    common = dict(task=POINT_REACH, obs="rgb+state", image_size=32, demos=5, demo_dir=str(demos),
                  demo_source="scripted", algo="bc-frozen", encoder=f"frozen:{ckpt}",
                  batch_size=32, eval_episodes=10, tensorboard=False)  # fmt: skip
    returns = {}
    for updates in (0, 300):
        run = train(
            TrainConfig(**common, bc_updates=updates, run_dir=str(tmp_path / f"r{updates}"))
        )
        returns[updates] = float(rows(run / "eval.csv")[0]["return"])
    assert returns[300] > returns[0] + 50, returns
