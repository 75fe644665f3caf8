"""A performance gate on the handover from the BC policy to the learned planner, and a
handover driven by the same evidence (both ours).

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
published rule: say so where it is used. :class:`SystematicDraws` spreads a clock's planner
episodes evenly instead of drawing each on its own (``mix_draw=systematic``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class ControllerReturns:
    """The returns of the last ``window`` training episodes acted by each controller; with
    ``keep_all_bc``, every episode of the BC controller (right where it does not change: the
    frozen BC action with fixed noise, whose last ``window`` episodes would only add noise)."""

    window: int = 10
    bc_returns: deque = field(default_factory=deque)
    planner_returns: deque = field(default_factory=deque)
    keep_all_bc: bool = False

    def record(self, *, bc: bool, episode_return: float) -> None:
        """One training episode's return, and whether the BC policy acted it."""
        returns = self.bc_returns if bc else self.planner_returns
        returns.append(float(episode_return))
        while len(returns) > self.window and not (bc and self.keep_all_bc):
            returns.popleft()

    def state_dict(self) -> dict[str, Any]:
        return {"bc": list(self.bc_returns), "planner": list(self.planner_returns)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.bc_returns = deque(float(r) for r in state["bc"])
        self.planner_returns = deque(float(r) for r in state["planner"])


@dataclass
class HandoverGate(ControllerReturns):
    window: int = 10  # episodes per controller in the comparison
    min_episodes: int = 5  # below this for either controller, the gate stays open
    floor: float = 0.5  # training: the planner's share while the gate is closed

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

    def log_values(self) -> dict[str, float]:
        """What train.csv logs of the gate after each training episode."""
        return {"handover_gate_closed": float(self.closed)}


@dataclass
class EvidenceHandover(ControllerReturns):
    """The handover driven by the training episodes' evidence instead of a clock (ours).

    Choosing between the frozen BC controller and the learned planner, episode by episode, is a
    two-armed bandit whose arms change (the planner learns). With ``p`` the probability that the
    planner's mean return is the higher one, under a normal approximation of the difference of
    the two controllers' means over their last ``window`` training episodes (Welch's standard
    error), training acts with the planner with probability ``p`` kept in [explore,
    1 - explore] (probability matching, as Thompson sampling does, with a floor so that both
    controllers keep being measured), and evaluation acts with the more likely better one.
    Before each controller has ``min_episodes`` episodes: evaluation acts with the BC policy
    and training gives the planner max(schedule, explore) of the episodes, to gather the
    evidence. The schedule (``mix_steps``) then plays no part: where the planner is better
    sooner than the clock says (coffee-push, results.md section 5) it takes over sooner, and
    where it is worse (adroit-door) it does not take over. Not a published rule: say so where
    it is used.

    ``training="clock"``: the evidence chooses only the controller that evaluation acts with;
    training keeps the schedule's share of planner episodes, kept in [explore, 1 - explore]
    (train on the clock, deploy by the evidence). The planner then gets as many episodes to
    learn from as under the clock (no lock-in on the BC controller when the evidence is slow,
    results.md section 5, shelf-place seed 1), while evaluation keeps the BC policy where the
    planner is not yet the more likely better one (adroit-door under the clock)."""

    window: int = 20  # episodes per controller in the comparison
    min_episodes: int = 5  # below this for either controller: no evidence yet
    explore: float = 0.2  # training: each controller's least share of the episodes
    training: str = "evidence"  # evidence (probability matching) | clock (the schedule's share)

    def __post_init__(self) -> None:
        if self.min_episodes < 2 or not 0.0 <= self.explore <= 0.5:
            raise ValueError(f"min_episodes={self.min_episodes} (>= 2), explore={self.explore}")
        if self.training not in ("evidence", "clock"):
            raise ValueError(f"training={self.training!r}: use evidence or clock")

    def p_better(self) -> float | None:
        """P(the planner's mean return > the BC policy's), None without enough episodes."""
        if min(len(self.bc_returns), len(self.planner_returns)) < self.min_episodes:
            return None
        (m_bc, v_bc), (m_pl, v_pl) = _mean_var(self.bc_returns), _mean_var(self.planner_returns)
        se = math.sqrt(v_bc / len(self.bc_returns) + v_pl / len(self.planner_returns))
        if se == 0.0:
            return 0.5 if m_pl == m_bc else float(m_pl > m_bc)
        return 0.5 * math.erfc(-(m_pl - m_bc) / (se * math.sqrt(2.0)))  # the normal CDF

    def planner_probability(self, scheduled: float, *, eval_mode: bool) -> float:
        """P(act with the learned planner); ``scheduled`` counts only before the evidence."""
        p = self.p_better()
        if eval_mode:
            return 0.0 if p is None else float(p > 0.5)
        if self.training == "clock":
            return min(max(scheduled, self.explore), 1.0 - self.explore)
        if p is None:
            return max(scheduled, self.explore)
        return min(max(p, self.explore), 1.0 - self.explore)

    def log_values(self) -> dict[str, float]:
        p = self.p_better()
        return {"handover_p_better": float("nan") if p is None else p}


def _mean_var(values: deque) -> tuple[float, float]:
    """Mean and sample variance (n - 1) of at least two values."""
    n = len(values)
    mean = sum(values) / n
    return mean, sum((v - mean) ** 2 for v in values) / (n - 1)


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


# handover_validation_cost: what each level sets in ValidationHandover (docstring)
VALIDATION_COSTS: dict[str, dict[str, Any]] = {
    "full": {},
    "lean": dict(every=2, screen=5, screen_margin=0.1, stage=5, pilot=5, fresh_layouts=True),
}


@dataclass
class ValidationHandover:
    """Deploy by validation (ours, ``handover_validation=N``; docs/results.md section 5).

    The rules above compare the two controllers on their training episodes, which are biased
    evidence for deployment twice: each side's layouts are drawn separately (reach-wall seed 1:
    the planner's last ten training episodes had low goals, the only ones it reaches) and each
    side acts with exploration noise (soccer seed 1: the BC policy fails its noisy training
    episodes, 0.19, and evaluates 0.40 without noise). Here the comparison is the deployment
    itself: at each evaluation the trainer runs the learned planner (IBRL's choice included)
    and the frozen BC policy noise-free on the same N validation layouts (seeds of their own,
    neither the reported evaluation's nor training's), and evaluation acts with the planner
    where its validation success rate is the higher, else with the BC policy (ties: BC; the
    returns are recorded, not compared: soccer seed 1's 6K validation tied 0.30 / 0.30, the
    return, -82.6 against -83.0, picked the planner, and it evaluated 0.20 against BC's 0.40).
    The BC policy is frozen, so its validation is measured once. Training keeps the schedule's
    share of planner episodes (the clock, as ``remedies=vetted``). Costs N planner episodes
    per evaluation (and N BC episodes once). Not a published rule.

    "Higher" is a one-sided test (``alpha``; Fisher's exact test on the two success counts):
    the planner acts only where its count is higher with p <= alpha, i.e. where the
    validation is unlikely to be the same two controllers' noise. At 20 episodes a side, one
    success more is p = 0.5: sweep-into seed 1's 6K validation (9 / 20 against 8 / 20) handed
    over and evaluated 0.20 against BC's 0.35. ``alpha=1`` is the plain comparison (more
    successes: the planner).

    The BC policy's validation holds for every evaluation of a run, so its noise is shared by
    all of them. ``bc_episodes`` (None = ``episodes``) measures it on more layouts (the first
    ``episodes`` of them the planner's); its episodes are cheap (no planning) and run once.
    Replayed over 7 real runs with 100 (results.md section 5) it was no better: at equal
    safety the same mean gain, so it is off in ``remedies=validated``.

    ``keep="best"`` deploys not the current planner but the best-validated one so far: the
    snapshot of the planner (its weights, kept by the trainer) from the evaluation whose
    validation was the highest among those the test put ahead of the BC policy; a newer
    planner replaces it when the test puts it ahead and its validation is at least as high
    (``consider``). The planner's validation swings from one evaluation to the next by more
    than its noise (door-unlock seed 1: 0.50, 0.85, 0.25, 0.80, 0.30, 0.75 at 1-6K), and
    ``keep="last"`` deploys whichever the last one was.

    The kept snapshot's validation is the highest of several noisy ones, so it overstates the
    snapshot (the winner's curse: at 20K steps the kept planner's validation was 0.12 above
    its evaluation on average, docs/results.md section 5). ``retest`` (with ``keep="best"``)
    measures it again at every evaluation: each evaluation's validation runs on layouts of
    its own (round r: validation episodes r N .. r N + N - 1; round 0 is the BC policy's),
    the kept snapshot beside the current planner on them; the snapshot's record pools all its
    validations (``best``, over ``best_episodes``), the current planner replaces it where
    the test puts the planner ahead of the BC policy and it does at least as well as the
    snapshot on this round's layouts, and evaluation deploys the snapshot only while its
    pooled record passes the test against the BC policy. Costs N more planner episodes per
    evaluation once a snapshot is kept.

    What validation costs (issue 47: every validation episode is an episode in the
    environment, counted in a run's budget) is cut by ``VALIDATION_COSTS["lean"]``
    (``handover_validation_cost=lean``), screened over the archived runs by
    ``benchmarks/validation_replay.py --rule screen:5:0.1+pilot:5+futility:5+every:2``:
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
    validation episodes r N .. r N + N - 1, as ``retest``), so that a pilot's first layouts are
    not the same ones every time.

    ``metric="return"`` (tasks whose episodes report no success: DMControl, ``gym:`` tasks)
    compares the two validations' returns instead: a one-sided Welch t-test on the mean
    returns (:func:`return_p_value`, each side's standard deviation recorded beside its mean),
    at the same ``alpha``; "at least as high" for keep=best compares mean returns, the pilot
    compares its mean return with the BC policy's, the screen the training episodes' mean
    returns (no margin: returns have no common scale), and futility never stops (returns are
    unbounded). Not with ``retest``."""

    episodes: int = 20
    alpha: float = 0.2
    bc_episodes: int | None = None  # the BC policy's validation episodes (None: ``episodes``)
    bc: tuple[float, float] | None = None  # the BC policy's (success, return) on validation
    planner: tuple[float, float] | None = None  # the planner's, at the last evaluation
    forced: str | None = None  # "bc" | "planner": the controller a validation acts with
    keep: str = "last"  # last | best: the planner evaluation deploys
    best: tuple[float, float] | None = None  # keep=best: the deployed snapshot's validation
    best_step: int | None = None  # keep=best: the step its snapshot was taken at
    retest: bool = False  # keep=best: validate the kept snapshot again at every evaluation
    best_episodes: int = 0  # keep=best: the validation episodes ``best`` pools
    kept_now: tuple[float, float] | None = None  # retest: the snapshot's validation this round
    rounds: int = 0  # the planner's validations so far (retest: round r's own layouts)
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
        if self.retest and self.keep != "best":
            raise ValueError("retest=True re-validates the kept snapshot: it needs keep='best'")
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes} must be >= 1")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha={self.alpha} must be in (0, 1]")
        if self.bc_episodes is not None and self.bc_episodes < 1:
            raise ValueError(f"bc_episodes={self.bc_episodes} must be >= 1 (or None)")
        if self.every < 1 or min(self.screen, self.stage, self.pilot) < 0:
            raise ValueError(f"every={self.every} must be >= 1, screen={self.screen}, "
                             f"stage={self.stage}, pilot={self.pilot} >= 0")  # fmt: skip
        if self.metric not in ("success", "return"):
            raise ValueError(f"metric={self.metric!r} must be success or return")
        if self.metric == "return" and self.retest:
            raise ValueError("retest pools success counts: metric='return' is not supported")
        if self.retest and (self.stage or self.pilot):
            raise ValueError("stage / pilot stop the planner's validation early; retest pools "
                             "the kept snapshot's validations: one or the other")  # fmt: skip

    @property
    def n_bc(self) -> int:
        """The BC policy's validation episodes."""
        return self.episodes if self.bc_episodes is None else self.bc_episodes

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
            return return_p_value((record[1], std, episodes), (self.bc[1], self.bc_std, self.n_bc))
        return planner_p_value(record[0], self.bc[0], episodes, self.n_bc)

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
        ``retest`` or ``fresh_layouts`` round r's own, r N (the BC policy's are 0 ..)."""
        return self.rounds * self.episodes if self.retest or self.fresh_layouts else 0

    def kept_better(self) -> bool:
        """retest: whether the kept snapshot's pooled validation passes the test against the
        BC policy's (one-sided Fisher test on the two success counts, at ``alpha``)."""
        return self._ahead_of_bc(self.best, self.best_episodes)

    def consider(self, step: int) -> bool:
        """After the current planner's validation at ``step`` (and, with ``retest``, the kept
        snapshot's, ``kept_now``), once per round. keep=best: True (and it becomes the
        deployed one) where the test puts it ahead of the BC policy and its validation is at
        least the deployed snapshot's (retest: the snapshot's on this round's layouts, and a
        snapshot whose pooled record no longer passes the test is replaced by any planner
        that does); the trainer then keeps its weights. retest: the snapshot's validation this
        round is first pooled into its record."""
        self.rounds += 1
        if self.keep != "best":
            return False
        if self.retest and self.best is not None and self.kept_now is not None:
            n, m = self.best_episodes, self.episodes
            (b, b_ret), (k, k_ret) = self.best, self.kept_now
            self.best = ((b * n + k * m) / (n + m), (b_ret * n + k_ret * m) / (n + m))
            self.best_episodes = n + m
        if not self.planner_better():
            return False
        assert self.planner is not None
        if self.best is not None:
            rival = self.kept_now if self.retest and self.kept_now is not None else self.best
            if self.score(self.planner) < self.score(rival) and (
                not self.retest or self.kept_better()
            ):
                return False
        self.best, self.best_step, self.best_episodes = self.planner, step, self.episodes
        self.best_std = self.planner_std
        return True

    def deploys_planner(self) -> bool:
        """Whether evaluation acts with a planner (keep=best: the snapshot, once there is one;
        with retest, while its pooled record passes the test)."""
        if self.keep != "best":
            return self.planner_better()
        return self.kept_better() if self.retest else self.best is not None

    def planner_probability(self, scheduled: float, *, eval_mode: bool) -> float:
        """P(act with the learned planner): in evaluation the validation's choice (or the
        controller being validated), in training the schedule's."""
        if not eval_mode:
            return min(max(scheduled, 0.0), 1.0)
        if self.forced is not None:
            return float(self.forced == "planner")
        return float(self.deploys_planner())

    def record(self, *, bc: bool, episode_return: float) -> None:
        """Training episodes are not this rule's evidence."""

    def log_values(self) -> dict[str, float]:
        return {}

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
            **({"deployed_episodes": float(self.best_episodes) if self.best else nan,
                "retest_kept": nan if self.kept_now is None else self.kept_now[0]}
               if self.retest else {}),
            **({"validated": float(self.validated_now),
                "validation_planner_episodes": float(self.planner_episodes)}
               if self.every > 1 or self.screen or self.stage or self.pilot else {}),
        }  # fmt: skip

    def state_dict(self) -> dict[str, Any]:
        return {"bc": self.bc, "planner": self.planner, "best": self.best,
                "best_step": self.best_step, "best_episodes": self.best_episodes,
                "kept_now": self.kept_now, "rounds": self.rounds,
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
        self.kept_now = pair(state.get("kept_now"))
        # checkpoints from before retest: one validation behind the snapshot, rounds uncounted
        self.best_episodes = int(state.get("best_episodes", self.episodes if self.best else 0))
        self.rounds = int(state.get("rounds", 0))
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


@dataclass
class SystematicDraws:
    """Which controller acts each training episode, drawn systematically (ours,
    ``mix_draw=systematic``): one uniform ``offset`` in [0, 1), then an episode goes to the
    planner whenever the running sum of P(planner) over the training episodes so far passes
    the next integer (systematic sampling, as in a particle filter's systematic resampling).
    After k episodes the planner has acted floor(S_k) or ceil(S_k) of them, S_k the sum of their
    P(planner), in every run, where independent draws (``mix_draw=random``) scatter: over the
    50 phase-3 episodes of guarded's quick clock, which expects 24.7 planner episodes, seeds
    1-3 drew 14 to 29 (docs/results.md section 5). Each episode's own chance is still its
    P(planner). The offset comes from a stream of its own (the run's seed), not from the
    agent's generator."""

    offset: float
    total: float = 0.0  # the running sum of P(planner) over the training episodes so far

    def __post_init__(self) -> None:
        if not 0.0 <= self.offset < 1.0:
            raise ValueError(f"offset={self.offset} must lie in [0, 1)")

    @classmethod
    def from_seed(cls, seed: int) -> SystematicDraws:
        return cls(offset=float(np.random.default_rng([seed, 0x5D]).random()))

    def planner_episodes(self, p_planner: float, n: int = 1) -> list[bool]:
        """For ``n`` episodes that start now, each with P(planner) ``p_planner``: whether the
        planner acts each (in order)."""
        if not 0.0 <= p_planner <= 1.0:
            raise ValueError(f"p_planner={p_planner} must lie in [0, 1]")
        chosen = []
        for _ in range(n):
            before = math.floor(self.offset + self.total)
            self.total += p_planner
            chosen.append(math.floor(self.offset + self.total) > before)
        return chosen

    def state_dict(self) -> dict[str, float]:
        return {"offset": self.offset, "total": self.total}

    def load_state_dict(self, state: dict[str, float]) -> None:
        self.offset, self.total = float(state["offset"]), float(state["total"])
