"""torch.compile for the agent (``compile=true``, issue 13): the one module that knows of it.

It wraps pure functions that take their randomness as input, so that compiled and eager compute
the same (to float rounding) at the same seeds (``tests/test_compiled.py``):

- the update: the world-model loss (:func:`~modem.agent.losses.tdmpc_terms`) and the policy
  loss (:func:`~modem.agent.losses.policy_terms`), forward and backward;
- the planner's inner loop: the latent rollout and scoring of each MPPI iteration
  (:func:`~modem.agent.planner.rollout_value`), and its policy rollouts
  (:func:`~modem.agent.planner.policy_rollout`).

On CUDA, a function whose shapes are static is compiled with ``mode="reduce-overhead"`` (CUDA
graphs, as TD-MPC2's ``compile`` flag does for its update and planner: nicklashansen/tdmpc2
tdmpc2.py); each call then begins a new CUDA-graph step and copies its outputs out of the graphs'
memory pool, so that no tensor held outside is overwritten by the next replay. The planner's
shapes take a few values (the horizon grows over ``horizon_warmup``; training and evaluation
plan for different numbers of environments): one graph each. With ``bc_weight`` > 0 the number
of demo rows in a batch follows the demo-fraction schedule, so the policy loss gets the default
mode, as does everything on the CPU.

Eager (``eager_notes``): phase-1 BC updates, the optimiser steps and the EMA, acting with the
policy, the frozen image encoder's one ResNet pass per update (its features are an input of the
compiled loss), the BC-centred planner and IBRL's choice of action (a few Q evaluations per
decision: nothing to roll out).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from modem.agent import losses, planner

if TYPE_CHECKING:
    from modem.agent.agent import AgentConfig


@dataclass(frozen=True)
class HotPaths:
    """The functions the agent's update and planner call: eager (the defaults) or compiled."""

    tdmpc_terms: Callable[..., Any] = losses.tdmpc_terms
    policy_terms: Callable[..., Any] = losses.policy_terms
    rollout_value: Callable[..., torch.Tensor] = planner.rollout_value
    policy_rollout: Callable[..., torch.Tensor] = planner.policy_rollout
    modes: tuple[tuple[str, str], ...] = ()  # (function, torch.compile mode) when compiled


def compile_mode(device: torch.device, static_shapes: bool) -> str:
    """CUDA graphs (``reduce-overhead``) for static shapes on CUDA, else inductor's default."""
    return "reduce-overhead" if device.type == "cuda" and static_shapes else "default"


def hot_paths(config: AgentConfig, device: torch.device) -> HotPaths:
    """The compiled hot paths for an agent of ``config`` on ``device`` (compiled lazily: each
    graph on its first call, again for each new shape or setting it is called with)."""
    import torch._dynamo  # (1-2 s to import: only when compiling)

    anchor = config.anchor
    modes = {
        "tdmpc_terms": compile_mode(device, static_shapes=True),
        "policy_terms": compile_mode(device, static_shapes=anchor.bc_weight == 0),
        "rollout_value": compile_mode(device, static_shapes=True),
        "policy_rollout": compile_mode(device, static_shapes=True),
    }
    # one graph per horizon of the warm-up, per number of environments and per setting of the
    # update (encoder frozen or not, IBRL's BC model or not): more than dynamo's default 8
    limit = 2 * config.planner.horizon + 8
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, limit)
    # bf16: round where eager rounds (inductor otherwise keeps fused intermediates in float32,
    # which changes the planner's ranking of near-equal samples)
    bf16 = config.precision == "bf16"
    eager = HotPaths()
    functions = {name: _compile(getattr(eager, name), mode, bf16) for name, mode in modes.items()}
    return HotPaths(**functions, modes=tuple(modes.items()))


def eager_notes(config: AgentConfig, frozen_encoder: bool) -> list[str]:
    """One line for each feature of ``config`` that runs eager under compile=true."""
    notes = ["compile: phase-1 BC updates, optimiser steps and the EMA run eager"]
    if frozen_encoder:
        notes.append(
            "compile: the frozen image encoder's one ResNet pass per update runs eager; its "
            "features go into the compiled loss"
        )
    if config.anchor.mix_steps > 0:
        notes.append(
            "compile: the BC-centred planner (mix_steps) runs eager (one min-Q pass over its "
            "candidates); the learned planner it hands over to is compiled"
        )
    if config.anchor.ibrl:
        notes.append(
            "compile: IBRL's choice between the planner's and the BC action runs eager (two Q "
            "passes); its TD-target bootstrap is in the compiled loss"
        )
    return notes


def _compile(fn: Callable[..., Any], mode: str, bf16: bool) -> Callable[..., Any]:
    import torch._inductor

    options = dict(torch._inductor.list_mode_options(mode))  # torch.compile takes mode or options
    if bf16:
        options["emulate_precision_casts"] = True
    compiled = torch.compile(fn, options=options)
    if mode != "reduce-overhead":
        return compiled

    @functools.wraps(fn)
    def graphed(*args: Any, **kwargs: Any) -> Any:
        torch.compiler.cudagraph_mark_step_begin()
        return _copy_out(compiled(*args, **kwargs))

    return graphed


def _copy_out(value: Any) -> Any:
    """Tensors cloned out of the CUDA graphs' pool (in tuples, lists and dicts)."""
    if isinstance(value, torch.Tensor):
        return value.clone()
    if isinstance(value, tuple | list):
        return type(value)(_copy_out(v) for v in value)
    if isinstance(value, dict):
        return {k: _copy_out(v) for k, v in value.items()}
    return value
