"""compile=true (modem.agent.compiled): the compiled update and planner compute what eager does.

Compiling costs seconds to tens of seconds per graph on a CPU (inductor builds C++ kernels, then
caches them on disk), so the default test compiles the smallest graphs (state input, horizon 1,
tiny MLPs, no policy sequences); the agent's other features are compared in the slow test.
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch._dynamo.utils import counters

from batches import random_batch
from modem.agent.agent import AgentConfig, AnchorConfig, TDMPCAgent
from modem.agent.build import build_agent
from modem.agent.compiled import compile_mode, hot_paths
from modem.agent.planner import PlannerConfig
from modem.agent.pretrained import FrozenImageEncoder, ResNet
from modem.agent.world_model import ModelSizes
from modem.config.train import TrainConfig, check, derive
from modem.errors import ModemUserError

pytestmark = pytest.mark.filterwarnings(  # raised inside torch._dynamo's imports
    "ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"
)
SIZES = ModelSizes(latent_dim=8, mlp_dim=16, enc_dim=16, num_channels=4)
SMALLEST = PlannerConfig(samples=16, elites=4, iterations=2, horizon=1, policy_fraction=0.0)


def make_agent(compile: bool, config: AgentConfig, *, images: bool, frozen: bool) -> TDMPCAgent:
    torch.manual_seed(0)  # the tiny ResNet's weights
    encoder = FrozenImageEncoder(ResNet(False, (1, 1, 1, 1), 8), 2) if frozen else None
    agent = TDMPCAgent(action_dim=2, image_channels=6 if images else None,
                       image_size=32 if images else None, state_dim=3,
                       config=replace(config, compile=compile), frozen=encoder)  # fmt: skip
    if config.anchor.needs_bc_model:
        agent.snapshot_bc()
    return agent


def run(agent: TDMPCAgent, *, images: bool, n_demo: int = 0, envs: int = 1) -> list:
    """(name, value) of two updates (priorities, logs), the parameters after them, and the
    actions planned at three steps (a new episode, its next step, an evaluation step)."""
    torch.manual_seed(1)
    horizon = agent.cfg.planner.horizon
    batch = random_batch(h=horizon, b=8, images=images, seed=0)
    out: list = []
    for i in range(2):
        priorities, logs = agent.update(batch, n_demo=n_demo)
        out += [(f"priorities {i}", priorities), *((f"{k} {i}", v) for k, v in logs.items())]
    params = torch.cat([p.detach().flatten() for p in agent.model.parameters()])
    out.append(("parameters", params.numpy()))
    rng = np.random.default_rng(0)
    obs = [{"state": rng.standard_normal(3).astype(np.float32)} for _ in range(envs)]
    if images:
        for o in obs:
            o["rgb"] = rng.integers(0, 256, (6, 32, 32), dtype=np.uint8)
    steps = ((0, True, False), (5, False, False), (5, False, True))  # (step, first, eval)
    for i, (step, first, eval_mode) in enumerate(steps):
        actions = agent.act_batch(obs, step=step, first=first, eval_mode=eval_mode)
        out.append((f"action {i}", actions))
    return out


def assert_same(eager: list, compiled: list, rtol: float, atol: float) -> None:
    assert [name for name, _ in compiled] == [name for name, _ in eager]
    for (name, want), (_, got) in zip(eager, compiled, strict=True):
        np.testing.assert_allclose(got, want, rtol=rtol, atol=atol, err_msg=name)


def compare(config: AgentConfig, *, images=False, frozen=False, n_demo=0, envs=1,
            rtol=1e-5, atol=1e-6) -> TDMPCAgent:  # fmt: skip
    counters.clear()
    eager = run(make_agent(False, config, images=images, frozen=frozen), images=images,
                n_demo=n_demo, envs=envs)  # fmt: skip
    agent = make_agent(True, config, images=images, frozen=frozen)
    compiled = run(agent, images=images, n_demo=n_demo, envs=envs)
    assert_same(eager, compiled, rtol, atol)
    assert not counters["graph_break"], dict(counters["graph_break"])  # one graph per function
    return agent


@pytest.mark.slow  # ~76 s with a cold inductor cache (a fresh CI machine): -m slow
def test_compiled_update_and_plan_equal_eager_smallest_graphs():
    agent = compare(AgentConfig(sizes=SIZES, planner=SMALLEST))
    assert dict(agent.paths.modes) == dict.fromkeys(
        ("tdmpc_terms", "policy_terms", "rollout_value", "policy_rollout"), "default"
    )  # the CPU: no CUDA graphs


FEATURES = {  # (AgentConfig settings, planner settings, compare options)
    # conv encoder, horizon 2 (1 at step 0: a second graph), the 5% policy sequences, two envs
    "images": ({}, {}, dict(images=True, envs=2)),
    "bf16": (dict(precision="bf16"), {}, dict(images=True, rtol=1e-3, atol=1e-4)),
    "frozen encoder": ({}, {}, dict(images=True, frozen=True)),
    # IBRL, the BC term, and the BC-centred planner (eager) handing over to the
    # policy-centred learned planner
    "anchored": (
        dict(anchor=AnchorConfig(bc_weight=1.0, ibrl=True, mix_steps=10)),
        dict(centre="policy"),
        dict(n_demo=3, envs=2),
    ),
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("feature", FEATURES)
def test_compiled_features_equal_eager(feature):
    settings, planner, options = FEATURES[feature]
    planner = PlannerConfig(samples=40, elites=4, iterations=2, horizon=2, horizon_warmup=2,
                            **planner)  # fmt: skip
    compare(AgentConfig(sizes=SIZES, planner=planner, **settings), **options)


def test_cuda_graphs_only_for_static_shapes_on_cuda():
    assert compile_mode(torch.device("cuda"), static_shapes=True) == "reduce-overhead"
    assert compile_mode(torch.device("cuda"), static_shapes=False) == "default"
    assert compile_mode(torch.device("cpu"), static_shapes=True) == "default"
    # the demo rows of bc_weight follow the demo-fraction schedule: no CUDA graphs there
    anchored = AgentConfig(anchor=AnchorConfig(bc_weight=1.0))
    modes = dict(hot_paths(anchored, torch.device("cuda")).modes)  # compiled lazily: no GPU
    assert modes == {
        "tdmpc_terms": "reduce-overhead",
        "policy_terms": "default",
        "rollout_value": "reduce-overhead",
        "policy_rollout": "reduce-overhead",
    }


def test_compile_key_reaches_the_agent_and_is_checked():
    cfg = TrainConfig(task="mw-reach", obs="state", compile=True, algo="tdmpc", demos=0,
                      mlp_dim=16, enc_dim=16, latent_dim=8)  # fmt: skip
    spec = SimpleNamespace(action_dim=4, frame_stack=2, has_rgb=False, image_size=None,
                           has_state=True, state_dim=39)  # fmt: skip
    lines: list[str] = []
    env = SimpleNamespace(task_spec=spec)
    agent = build_agent(
        cfg, derive(cfg, "metaworld", 100), env, torch.device("cpu"), log=lines.append
    )
    assert agent.cfg.compile and agent.paths.modes
    assert lines[0].startswith("compile: tdmpc_terms mode=default")
    assert any("run eager" in line for line in lines)
    check(cfg)
    with pytest.raises(ModemUserError, match="compile=true compiles the TD-MPC agent's update"):
        check(replace(cfg, algo="dapg"))
