"""Which controller evaluation acts with while MoDem-V2's clock hands training over from the
frozen BC policy to the learned planner: the one that does better on validation episodes (ours,
``handover_validation=N``; docs/training.md).

MoDem-V2's ``mix_schedule`` hands over on a fixed clock: P(planner) rises 0 -> 1 over
``mix_steps`` whatever the planner is worth by then. At small budgets the planner is often
still worse than the BC policy when the clock says it should act, and evaluation success falls
with every episode it takes over. The rules that compared the two controllers on their training
episodes are retired (modem.config.retired; their results:
docs/studies/2026-12-23-results-notebook.md section 5).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any


def planner_p_value(
    planner_success: float, bc_success: float, episodes: int, bc_episodes: int | None = None
) -> float:
    """One-sided p-value of "the planner's success rate is higher than the BC policy's", from
    their success rates over ``episodes`` episodes of the planner and ``bc_episodes`` (default
    the same) of the BC policy (Fisher's exact test)."""
    from scipy.stats import fisher_exact  # here: scipy.stats takes ~0.5 s to import

    n_bc = episodes if bc_episodes is None else bc_episodes
    k_planner, k_bc = round(planner_success * episodes), round(bc_success * n_bc)
    table = [[k_planner, episodes - k_planner], [k_bc, n_bc - k_bc]]
    return float(fisher_exact(table, alternative="greater").pvalue)


def return_p_value(planner: tuple[float, float, int], bc: tuple[float, float, int]) -> float:
    """One-sided p-value of "the planner's mean return is higher than the BC policy's", from
    each side's (mean, standard deviation, episodes) (Welch's t-test; 1 where neither side
    varies and the planner is not ahead, 0 where neither varies and it is)."""
    from scipy.stats import ttest_ind_from_stats

    (m1, s1, n1), (m2, s2, n2) = planner, bc
    if s1 == 0 and s2 == 0:
        return 0.0 if m1 > m2 else 1.0
    result = ttest_ind_from_stats(m1, s1, n1, m2, s2, n2, equal_var=False, alternative="greater")
    return float(result.pvalue)


# the checkpoint's key of a run's validation record (named for a rule retired since; kept, so
# that the checkpoints saved before still load)
CHECKPOINT_KEY = "handover_gate"

# handover_validation_cost: what each level sets in ValidationHandover (docstring)
VALIDATION_COSTS: dict[str, dict[str, Any]] = {
    "full": {},
    "lean": dict(every=2, screen=5, screen_margin=0.1, stage=5, pilot=5, fresh_layouts=True),
}


@dataclass
class ValidationHandover:
    """Deploy by validation (ours, ``handover_validation=N``; docs/training.md).

    The two controllers' training episodes are biased evidence for deployment twice: each
    side's layouts are drawn separately (reach-wall seed 1: the planner's last ten training
    episodes had low goals, the only ones it reaches) and each side acts with exploration noise
    (soccer seed 1: the BC policy fails its noisy training episodes, 0.19, and evaluates 0.40
    without noise). Here the comparison is the deployment
    itself: at each evaluation the trainer runs the learned planner (IBRL's choice included)
    and the frozen BC policy noise-free on the same N validation layouts (seeds of their own,
    neither the reported evaluation's nor training's), and evaluation acts with the planner
    where its validation success rate is the higher, else with the BC policy (ties: BC; the
    returns are recorded, not compared: soccer seed 1's 6K validation tied 0.30 / 0.30, the
    return, -82.6 against -83.0, picked the planner, and it evaluated 0.20 against BC's 0.40).
    The BC policy is frozen, so its validation is measured once. Training keeps the schedule's
    share of planner episodes (the clock). Costs N planner episodes per evaluation (and N BC
    episodes once). Not a published rule.

    "Higher" is a one-sided test (``alpha``; Fisher's exact test on the two success counts):
    the planner acts only where its count is higher with p <= alpha, i.e. where the
    validation is unlikely to be the same two controllers' noise. At 20 episodes a side, one
    success more is p = 0.5: sweep-into seed 1's 6K validation (9 / 20 against 8 / 20) handed
    over and evaluated 0.20 against BC's 0.35. ``alpha=1`` is the plain comparison (more
    successes: the planner).

    ``keep="best"`` deploys not the current planner but the best-validated one so far: the
    snapshot of the planner (its weights, kept by the trainer) from the evaluation whose
    validation was the highest among those the test put ahead of the BC policy; a newer
    planner replaces it when the test puts it ahead and its validation is at least as high
    (``consider``). The planner's validation swings from one evaluation to the next by more
    than its noise (door-unlock seed 1: 0.50, 0.85, 0.25, 0.80, 0.30, 0.75 at 1-6K), and
    ``keep="last"`` deploys whichever the last one was.

    What validation costs (issue 47: every validation episode is an episode in the
    environment, counted in a run's budget) is cut by ``VALIDATION_COSTS["lean"]``
    (``handover_validation_cost=lean``), screened over the archived runs by
    ``benchmarks/probes/validation_replay.py --rule screen:5:0.1+pilot:5+futility:5+every:2``:
    ``every`` = k validates at every k-th evaluation after phase 1 only (the others deploy what
    the last validation chose); ``screen`` = W validates only where the planner's last W
    training episodes (``record_training``) succeeded at least ``screen_margin`` more often
    than the BC controller's last W (a win is then possible; the training episodes are biased
    evidence for deployment, so they only decide whether to pay for the unbiased one);
    ``stage`` = b runs the planner's N episodes b at a time and stops once the decision cannot
    change (:meth:`futile`: even if every episode left succeeded, the planner would not pass
    the test, or with keep=best not reach the kept snapshot's validation); ``pilot`` = n also
    stops after the first n episodes unless their success rate is above the BC policy's
    validation; ``fresh_layouts`` validates each round on layouts of its own (round r:
    validation episodes r N .. r N + N - 1; round 0 is also the BC policy's), so that a pilot's
    first layouts are not the same ones every time.

    ``metric="return"`` (tasks whose episodes report no success: DMControl, ``gym:`` tasks)
    compares the two validations' returns instead: a one-sided Welch t-test on the mean
    returns (:func:`return_p_value`, each side's standard deviation recorded beside its mean),
    at the same ``alpha``; "at least as high" for keep=best compares mean returns, the pilot
    compares its mean return with the BC policy's, the screen the training episodes' mean
    returns (no margin: returns have no common scale), and futility never stops (returns are
    unbounded)."""

    episodes: int = 20
    alpha: float = 0.2
    bc: tuple[float, float] | None = None  # the BC policy's (success, return) on validation
    planner: tuple[float, float] | None = None  # the planner's, at the last evaluation
    forced: str | None = None  # "bc" | "planner": the controller a validation acts with
    keep: str = "last"  # last | best: the planner evaluation deploys
    best: tuple[float, float] | None = None  # keep=best: the deployed snapshot's validation
    best_step: int | None = None  # keep=best: the step its snapshot was taken at
    rounds: int = 0  # the planner's validations so far (fresh_layouts: round r's own layouts)
    every: int = 1  # validate at every ``every``-th evaluation after phase 1
    screen: int = 0  # > 0: validate only where the last ``screen`` training episodes say a win
    screen_margin: float = 0.0  # ... is possible: the planner's success >= the BC's + this
    stage: int = 0  # > 0: the planner's episodes this many at a time, stopped once futile
    pilot: int = 0  # > 0: stop after this many unless their success beats the BC policy's
    fresh_layouts: bool = False  # each round's validation on layouts of its own
    planner_episodes: int = 0  # the episodes the last planner validation ran (<= N)
    evaluations: int = 0  # evaluations after phase 1 so far (``every`` counts them)
    validated_now: bool = False  # whether the last evaluation validated
    planner_train: deque = field(default_factory=deque)  # ``screen``: training successes
    bc_train: deque = field(default_factory=deque)  # (metric=return: returns)
    metric: str = "success"  # success | return: what the two validations compare
    bc_std: float = 0.0  # metric=return: the std of each validation's returns
    planner_std: float = 0.0
    best_std: float = 0.0

    def __post_init__(self) -> None:
        if self.keep not in ("last", "best"):
            raise ValueError(f"keep={self.keep!r} must be last or best")
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes} must be >= 1")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha={self.alpha} must be in (0, 1]")
        if self.every < 1 or min(self.screen, self.stage, self.pilot) < 0:
            raise ValueError(f"every={self.every} must be >= 1, screen={self.screen}, "
                             f"stage={self.stage}, pilot={self.pilot} >= 0")  # fmt: skip
        if self.metric not in ("success", "return"):
            raise ValueError(f"metric={self.metric!r} must be success or return")

    @property
    def stopped_early(self) -> bool:
        """Whether the last planner validation stopped before N episodes (``stage`` /
        ``pilot``: it could no longer change the decision, or its pilot trailed)."""
        return 0 < self.planner_episodes < self.episodes

    def p_value(self) -> float:
        """One-sided p of "the planner succeeds more often" (Fisher's exact test on the two
        validations' success counts, the planner's over the episodes it ran); nan before both
        are measured."""
        if self.bc is None or self.planner is None:
            return float("nan")
        return self._p(self.planner, self.planner_episodes or self.episodes, self.planner_std)

    def score(self, record: tuple[float, float]) -> float:
        """What a validation record is compared by: its success rate, or (metric=return) its
        mean return."""
        return record[0] if self.metric == "success" else record[1]

    def _p(self, record: tuple[float, float], episodes: int, std: float) -> float:
        """The test's one-sided p of ``record`` (over ``episodes``, its returns' ``std``)
        against the BC policy's validation."""
        assert self.bc is not None
        if self.metric == "return":
            bc = (self.bc[1], self.bc_std, self.episodes)
            return return_p_value((record[1], std, episodes), bc)
        return planner_p_value(record[0], self.bc[0], episodes, self.episodes)

    def record_training(self, *, bc: bool, success: bool, episode_return: float = 0.0) -> None:
        """One phase-3 training episode's success (metric=return: its return) and whether the
        BC controller acted it (``screen``'s evidence)."""
        if self.screen:
            record = self.bc_train if bc else self.planner_train
            record.append(float(success) if self.metric == "success" else float(episode_return))
            while len(record) > self.screen:
                record.popleft()

    def screen_passes(self) -> bool:
        """``screen``: whether the planner's last training episodes make a win possible (its
        success at least the BC controller's, or without BC episodes its validation, plus
        ``screen_margin``); no planner episodes yet: no."""
        if not self.screen:
            return True
        if not self.planner_train:
            return False
        planner = sum(self.planner_train) / len(self.planner_train)
        if self.bc_train:
            ref = sum(self.bc_train) / len(self.bc_train)
        elif self.bc is not None:
            ref = self.score(self.bc)
        else:  # nothing to compare with yet: validate
            return True
        margin = self.screen_margin if self.metric == "success" else 0.0
        return planner >= ref + margin - 1e-9

    def validates_now(self) -> bool:
        """Called once per evaluation after phase 1: whether this one validates (every
        ``every``-th, where ``screen`` passes); sets ``validated_now``."""
        self.evaluations += 1
        due = (self.evaluations - 1) % self.every == 0
        self.validated_now = due and self.screen_passes()
        return self.validated_now

    def stop_after(self, successes: int, episodes: int) -> bool:
        """After ``successes`` of the planner's first ``episodes`` validation episodes this
        round: stop here? At a ``pilot`` whose success is not above the BC policy's
        validation, and at the end of a ``stage`` where it is ``futile``."""
        if episodes >= self.episodes:
            return True
        assert self.bc is not None
        if self.metric == "return":  # the trainer asks pilot_trails with the returns
            return False
        if self.pilot and episodes == self.pilot and successes / episodes <= self.bc[0]:
            return True
        return bool(self.stage) and episodes % self.stage == 0 and self.futile(successes, episodes)

    def pilot_trails(self, returns: list[float]) -> bool:
        """metric=return: after the ``pilot``'s episodes, whether their mean return is not
        above the BC policy's validation (then the validation stops)."""
        assert self.bc is not None
        return bool(self.pilot) and len(returns) == self.pilot and (
            sum(returns) / len(returns) <= self.bc[1])  # fmt: skip

    def futile(self, successes: int, episodes: int) -> bool:
        """After ``successes`` of the planner's first ``episodes`` validation episodes, whether
        the decision is already made: even with every one of the N - ``episodes`` left a
        success, the planner would not pass the test against the BC policy, or (keep=best, a
        snapshot kept) its validation would stay below the snapshot's, so that it would not be
        deployed whatever they give."""
        if self.metric == "return":  # returns are unbounded: the rest could always change it
            return False
        rate = (successes + self.episodes - episodes) / self.episodes
        if not self._ahead_of_bc((rate, 0.0), self.episodes):
            return True
        return self.keep == "best" and self.best is not None and rate < self.best[0]

    def _ahead_of_bc(
        self, record: tuple[float, float] | None, episodes: int, std: float = 0.0
    ) -> bool:
        """Whether a planner's validation ``record`` over ``episodes`` (its returns' ``std``)
        passes the test against the BC policy's (a tie keeps the BC policy)."""
        if self.bc is None or record is None or self.score(record) <= self.score(self.bc):
            return False
        return self._p(record, episodes, std) <= self.alpha

    def planner_better(self) -> bool:
        if self.stopped_early:  # stopped because it could no longer pass (futile)
            return False
        return self._ahead_of_bc(self.planner, self.episodes, self.planner_std)

    def layouts_first(self) -> int:
        """The first validation episode of this round's planner validation: 0, or with
        ``fresh_layouts`` round r's own, r N (the BC policy's are 0 ..)."""
        return self.rounds * self.episodes if self.fresh_layouts else 0

    def consider(self, step: int) -> bool:
        """After the current planner's validation at ``step``, once per round. keep=best: True
        (and it becomes the deployed one) where the test puts it ahead of the BC policy and its
        validation is at least the deployed snapshot's; the trainer then keeps its weights."""
        self.rounds += 1
        if self.keep != "best" or not self.planner_better():
            return False
        assert self.planner is not None
        if self.best is not None and self.score(self.planner) < self.score(self.best):
            return False
        self.best, self.best_step, self.best_std = self.planner, step, self.planner_std
        return True

    def deploys_planner(self) -> bool:
        """Whether evaluation acts with a planner (keep=best: the snapshot, once there is
        one)."""
        if self.keep != "best":
            return self.planner_better()
        return self.best is not None

    def planner_probability(self, scheduled: float, *, eval_mode: bool) -> float:
        """P(act with the learned planner): in evaluation the validation's choice (or the
        controller being validated), in training the schedule's."""
        if not eval_mode:
            return min(max(scheduled, 0.0), 1.0)
        if self.forced is not None:
            return float(self.forced == "planner")
        return float(self.deploys_planner())

    def eval_columns(self) -> dict[str, float]:
        """What the eval.csv row of an evaluation after a validation holds."""
        nan = float("nan")
        bc, planner = self.bc or (nan, nan), self.planner or (nan, nan)
        return {
            "validation_bc": bc[0], "validation_planner": planner[0],
            "validation_bc_return": bc[1], "validation_planner_return": planner[1],
            "validation_p": self.p_value(), "deployed_planner": float(self.deploys_planner()),
            **({"deployed_step": nan if self.best_step is None else float(self.best_step),
                "deployed_validation": nan if self.best is None else self.best[0]}
               if self.keep == "best" else {}),
            **({"validated": float(self.validated_now),
                "validation_planner_episodes": float(self.planner_episodes)}
               if self.every > 1 or self.screen or self.stage or self.pilot else {}),
        }  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        return {"bc": self.bc, "planner": self.planner, "best": self.best,
                "best_step": self.best_step, "rounds": self.rounds,
                "planner_episodes": self.planner_episodes,
                "evaluations": self.evaluations, "validated_now": self.validated_now,
                "planner_train": list(self.planner_train),
                "bc_train": list(self.bc_train), "bc_std": self.bc_std,
                "planner_std": self.planner_std, "best_std": self.best_std}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        def pair(value) -> tuple[float, float] | None:
            return None if value is None else (float(value[0]), float(value[1]))

        self.bc, self.planner, self.forced = pair(state["bc"]), pair(state["planner"]), None
        self.best, self.best_step = pair(state.get("best")), state.get("best_step")
        self.rounds = int(state.get("rounds", 0))  # checkpoints from before it: uncounted
        # checkpoints from before sequential validation: every validation ran N episodes
        self.planner_episodes = int(state.get("planner_episodes", self.episodes if self.planner
                                              else 0))  # fmt: skip
        self.evaluations = int(state.get("evaluations", self.rounds))
        self.validated_now = bool(state.get("validated_now", self.planner is not None))
        self.planner_train = deque(float(x) for x in state.get("planner_train", ()))
        self.bc_train = deque(float(x) for x in state.get("bc_train", ()))
        self.bc_std = float(state.get("bc_std", 0.0))
        self.planner_std = float(state.get("planner_std", 0.0))
        self.best_std = float(state.get("best_std", 0.0))
