"""A performance gate on the handover from the BC policy to the learned planner (ours).

MoDem-V2's ``mix_schedule`` hands over on a fixed clock: P(planner) rises 0 -> 1 over
``mix_steps`` whatever the planner is worth by then. At small budgets the planner is often
still worse than the BC policy when the clock says it should act (docs/results.md section 5),
and evaluation success falls with every episode it takes over. The gate compares the two
controllers on what the training episodes show: the mean return of the last ``window``
episodes acted by each (with ``mix_unit=episode`` an episode is acted by one of them from start
to end). While the planner's mean trails the BC policy's (both with at least ``min_episodes``
episodes), evaluation acts with the BC policy and training keeps at most ``floor`` of its
episodes for the planner, so the model goes on learning from its own behaviour and the gate
can reopen; otherwise the schedule holds. This is policy selection by online returns, not a
published rule: say so where it is used.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any


@dataclass
class HandoverGate:
    window: int = 10  # episodes per controller in the comparison
    min_episodes: int = 5  # below this for either controller, the gate stays open
    floor: float = 0.5  # training: the planner's share while the gate is closed
    bc_returns: deque = field(default_factory=deque)
    planner_returns: deque = field(default_factory=deque)

    def record(self, *, bc: bool, episode_return: float) -> None:
        """One training episode's return, and whether the BC policy acted it."""
        returns = self.bc_returns if bc else self.planner_returns
        returns.append(float(episode_return))
        while len(returns) > self.window:
            returns.popleft()

    @property
    def closed(self) -> bool:
        """True while the planner's recent mean return trails the BC policy's."""
        if min(len(self.bc_returns), len(self.planner_returns)) < self.min_episodes:
            return False
        bc = sum(self.bc_returns) / len(self.bc_returns)
        planner = sum(self.planner_returns) / len(self.planner_returns)
        return planner < bc

    def planner_probability(self, scheduled: float, *, eval_mode: bool) -> float:
        """P(act with the learned planner) given the schedule's ``scheduled``."""
        if not self.closed:
            return scheduled
        return 0.0 if eval_mode else min(scheduled, self.floor)

    def state_dict(self) -> dict[str, Any]:
        return {"bc": list(self.bc_returns), "planner": list(self.planner_returns)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.bc_returns = deque(float(r) for r in state["bc"])
        self.planner_returns = deque(float(r) for r in state["planner"])
