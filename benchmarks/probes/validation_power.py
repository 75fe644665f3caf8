"""How often deploy-by-validation's rule hands over, for controllers of known success rates
(issue 11, docs/results.md section 5, "Deploying by validation"). Exact, no simulation.

    python benchmarks/probes/validation_power.py [--episodes 20 40] [--bc-episodes 100]
        [--alpha 1 0.2]
        [--pairs 0.4:0.3 0.4:0.4 0.3:0.45 0.3:0.5 0.4:0.6 0.3:0.6]

A pair ``b:p`` is a BC policy that succeeds with probability b per validation episode and a
planner with p. Each side's success count over ``episodes`` validation layouts is binomial
(``--bc-episodes``: the BC side over that many instead, as the retired
``handover_validation_bc`` did; independent episodes; the real validation draws both on the
same layouts, which correlates them, so this is the case without that help); the rule is
:class:`modem.agent.handover.ValidationHandover`'s (a higher rate, and Fisher's one-sided p
at most ``--alpha``: :func:`~modem.agent.handover.planner_p_value`). Prints, per episodes
and pair, P(deploy the planner) and the expected success of what evaluation acts with minus
b (the expected gain of one evaluation over always keeping BC).
"""

from __future__ import annotations

import argparse

from scipy.stats import binom

from modem.agent.handover import planner_p_value


def deploy_probability(
    bc_rate: float, planner_rate: float, episodes: int, alpha: float, bc_episodes: int | None = None
) -> float:
    """P(the rule deploys the planner) when the planner runs ``episodes`` validation episodes
    and the BC policy ``bc_episodes`` (default the same)."""
    n_bc = bc_episodes or episodes
    total = 0.0
    for k_planner in range(episodes + 1):
        for k_bc in range(n_bc + 1):
            if k_bc / n_bc >= k_planner / episodes:
                break  # the planner needs the higher rate
            if planner_p_value(k_planner / episodes, k_bc / n_bc, episodes, n_bc) <= alpha:
                total += binom.pmf(k_planner, episodes, planner_rate) * binom.pmf(
                    k_bc, n_bc, bc_rate
                )
    return float(total)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, nargs="+", default=[20, 40])
    parser.add_argument("--bc-episodes", type=int, nargs="+", default=[0],
                        help="the BC side's episodes (0: the same as the planner's)")  # fmt: skip
    parser.add_argument("--alpha", type=float, nargs="+", default=[1.0, 0.2])
    pairs = ["0.4:0.3", "0.4:0.4", "0.3:0.45", "0.3:0.5", "0.4:0.6", "0.3:0.6"]
    parser.add_argument("--pairs", nargs="+", default=pairs, help="BC:planner success rates")
    args = parser.parse_args()
    pairs = [tuple(float(x) for x in pair.split(":")) for pair in args.pairs]
    head = " | ".join(f"alpha {a:g}: P(planner) / gain" for a in args.alpha)
    print(f"| episodes: planner / BC | BC | planner | {head} |")
    print("|---|---|---|" + "---|" * len(args.alpha))
    for episodes in args.episodes:
        for bc_episodes in args.bc_episodes:
            n_bc = bc_episodes or episodes
            for bc_rate, planner_rate in pairs:
                cells = []
                for alpha in args.alpha:
                    p = deploy_probability(bc_rate, planner_rate, episodes, alpha, n_bc)
                    cells.append(f"{p:.2f} / {p * (planner_rate - bc_rate):+.3f}")
                row = f"| {episodes} / {n_bc} | {bc_rate:.2f} | {planner_rate:.2f} |"
                print(f"{row} {' | '.join(cells)} |")


if __name__ == "__main__":
    main()
