"""Published normalized scores, typed as literal data with their source, for the report to put
beside ours under the same task and arm names.

Only numbers transcribed from a table are here. What is and is not comparable:

- Comparable: the scale (D4RL normalized score, ``100 * (return - random) / (expert - random)``
  with D4RL's reference returns, the ones a2pr uses for its own datasets), the task names and
  the protocol's averaging (final evaluations, several seeds).
- Not comparable: the data (D4RL's -v2 files against a2pr's own D4RL-style datasets collected
  on Gymnasium's v5 environments, docs/datasets.md), the length (1M gradient steps against the
  profile's steps), the seeds (5 or 10 against 3) and each paper's own evaluation count. A gap
  between the columns is expected and says nothing by itself about an implementation.

A2PR's main table (Liu et al., ICML 2024, Table 2) is ``A2PR_2024``, with the baselines' columns
as that table prints them (``A2PR_TABLE2_BASELINES``: TD3+BC's equal TD3BC_2021; its IQL column
differs from IQL's own paper by 0.1 on two tasks and adds the random datasets), transcribed from
``docs/results/paper_table2.csv`` (the table as a file; ``tests/core/experiments/test_paper_numbers.py``
checks these literals against it).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperSource:
    arm: str  # the arm label of ours the numbers stand beside
    citation: str
    protocol: str
    scores: dict[str, float]  # task -> mean normalized score


TD3BC_2021 = PaperSource(
    arm="td3bc",
    citation="Fujimoto & Gu, A Minimalist Approach to Offline Reinforcement Learning, NeurIPS 2021, Table 1 (D4RL -v2)",
    protocol="1M steps, final evaluation (10 episodes), 5 seeds",
    scores={
        "halfcheetah-random": 11.0,
        "hopper-random": 8.5,
        "walker2d-random": 1.6,
        "halfcheetah-medium": 48.3,
        "hopper-medium": 59.3,
        "walker2d-medium": 83.7,
        "halfcheetah-medium-replay": 44.6,
        "hopper-medium-replay": 60.9,
        "walker2d-medium-replay": 81.8,
        "halfcheetah-medium-expert": 90.7,
        "hopper-medium-expert": 98.0,
        "walker2d-medium-expert": 110.1,
    },
)

IQL_2022 = PaperSource(
    arm="iql",
    citation=(
        "Kostrikov, Nair & Levine, Offline Reinforcement Learning with Implicit Q-Learning, ICLR 2022, "
        "Table 1 (D4RL -v2)"
    ),
    protocol="1M steps, final evaluation (10 episodes), 10 seeds; no random datasets",
    scores={
        "halfcheetah-medium": 47.4,
        "hopper-medium": 66.3,
        "walker2d-medium": 78.3,
        "halfcheetah-medium-replay": 44.2,
        "hopper-medium-replay": 94.7,
        "walker2d-medium-replay": 73.9,
        "halfcheetah-medium-expert": 86.7,
        "hopper-medium-expert": 91.5,
        "walker2d-medium-expert": 109.6,
    },
)

A2PR_2024 = PaperSource(
    arm="a2pr",
    citation=(
        "Liu, Li, Lan, Gao, Pan & Xu, Adaptive Advantage-Guided Policy Regularization for Offline "
        "Reinforcement Learning, ICML 2024, Table 2 (D4RL -v2)"
    ),
    protocol="1M steps, mean over the final 10 evaluations and 5 seeds",
    scores={
        "halfcheetah-random": 31.77,
        "hopper-random": 31.55,
        "walker2d-random": 5.0,
        "halfcheetah-medium": 68.61,
        "hopper-medium": 100.79,
        "walker2d-medium": 89.73,
        "halfcheetah-medium-replay": 56.58,
        "hopper-medium-replay": 101.54,
        "walker2d-medium-replay": 94.42,
        "halfcheetah-medium-expert": 98.25,
        "hopper-medium-expert": 112.11,
        "walker2d-medium-expert": 114.62,
    },
)
# The standard errors beside A2PR_2024's means in the same table.
A2PR_2024_SE: dict[str, float] = {
    "halfcheetah-random": 0.63,
    "hopper-random": 0.29,
    "walker2d-random": 1.1,
    "halfcheetah-medium": 0.37,
    "hopper-medium": 0.32,
    "walker2d-medium": 0.60,
    "halfcheetah-medium-replay": 1.33,
    "hopper-medium-replay": 0.90,
    "walker2d-medium-replay": 1.54,
    "halfcheetah-medium-expert": 3.20,
    "hopper-medium-expert": 0.32,
    "walker2d-medium-expert": 0.78,
}
# A2PR's Table 2 as it prints the baselines it is compared with (quoted from their papers).
A2PR_TABLE2_BASELINES: dict[str, dict[str, float]] = {
    "td3bc": dict(TD3BC_2021.scores),
    "iql": {
        "halfcheetah-random": 11.2,
        "hopper-random": 7.9,
        "walker2d-random": 5.9,
        "halfcheetah-medium": 47.4,
        "hopper-medium": 66.2,
        "walker2d-medium": 78.3,
        "halfcheetah-medium-replay": 44.2,
        "hopper-medium-replay": 94.7,
        "walker2d-medium-replay": 73.8,
        "halfcheetah-medium-expert": 86.7,
        "hopper-medium-expert": 91.5,
        "walker2d-medium-expert": 109.6,
    },
}

PAPER_SOURCES: tuple[PaperSource, ...] = (TD3BC_2021, IQL_2022, A2PR_2024)


def table2(task: str, arm: str) -> float:
    """A2PR's Table 2 number for ``task`` under ``arm`` (a2pr, td3bc, iql); NaN where it has none."""
    if arm == "a2pr":
        return A2PR_2024.scores.get(task, float("nan"))
    return A2PR_TABLE2_BASELINES.get(arm, {}).get(task, float("nan"))


def paper_scores(task: str, arm: str) -> list[tuple[float, PaperSource]]:
    """Every published score for ``task`` under ``arm``'s name, with its source."""
    return [(src.scores[task], src) for src in PAPER_SOURCES if src.arm == arm and task in src.scores]
