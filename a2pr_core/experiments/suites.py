"""Suite definitions: grids of arm (algorithm + overrides) x task x seed, per profile.

Definitions are data. A suite names the paper's figure or table it reproduces and the claim
it tests; the report checks the claim on whatever numbers the runs produced.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from a2pr_core.config import TrainConfig


@dataclass(frozen=True)
class Profile:
    """How big every run of a suite is."""

    name: str
    steps: int
    seeds: tuple[int, ...]
    dataset_size: int | None  # None: the factory default (1M like D4RL; mixed 100k; maze 100k)
    eval_every: int
    eval_episodes: int
    mc_states: int
    suites: tuple[str, ...] | None = None
    """The suites this profile runs, in order (None: every suite)."""


PROFILES: dict[str, Profile] = {
    # Sized so that each suite fits in about an hour on a 2-core machine (see RESULTS.md for
    # what such short runs can and cannot show).
    "quick": Profile(
        "quick", steps=10_000, seeds=(0, 1, 2), dataset_size=100_000, eval_every=1_000, eval_episodes=5, mc_states=5
    ),
    # The paper's protocol: 1M steps, 5 seeds, 1M-transition datasets, evaluation every 5k steps.
    "paper": Profile(
        "paper",
        steps=1_000_000,
        seeds=(0, 1, 2, 3, 4),
        dataset_size=None,
        eval_every=5_000,
        eval_episodes=10,
        mc_states=10,
    ),
    # What this machine kind (2 cores) finishes in a few tens of core-hours, each cell one
    # run: 100k steps (10% of the paper's), 3 seeds, the factory's full-size datasets, the
    # paper's evaluation protocol. Its cells are the parts of BUDGET_STAGES that fit each
    # stage's allowance; `a2pr suite plan --profile budget` computes the ledger from measured
    # rates, and tests/core/experiments/test_budget.py checks that these suites and their budget
    # tasks are what the ledger chooses (docs/results.md).
    "budget": Profile(
        "budget",
        steps=100_000,
        seeds=(0, 1, 2),
        dataset_size=None,
        eval_every=5_000,
        eval_episodes=10,
        mc_states=10,
        suites=("maze", "maze-behind", "mixed", "locomotion"),
    ),
}


@dataclass(frozen=True)
class BudgetUnit:
    """A part of a suite the budget prices and takes or drops whole: the suite's cells on
    ``tasks`` (None: the suite's tasks in the budget profile) for the arms ``arms`` (None: all)."""

    suite: str
    tasks: tuple[str, ...] | None = None
    arms: tuple[str, ...] | None = None
    label: str = ""

    @property
    def name(self) -> str:
        return self.label or self.suite


@dataclass(frozen=True)
class BudgetStage:
    """One allowance of the budget profile: ``units`` in priority order, of which the longest
    prefix that fits ``core_hours`` (and the per-cell limit) is run; the rest are dropped whole,
    never their steps or seeds."""

    name: str
    core_hours: float
    units: tuple[BudgetUnit, ...]


def _kind(kind: str) -> tuple[str, ...]:
    return tuple(f"{e}-{kind}" for e in _ENVS)


_ENVS = ("hopper", "halfcheetah", "walker2d")
# The maze's three behaviour spreads on the default layout (a2pr_core/data/factory/maze_data.py
# MAZE_VARIANTS), as tasks; the maze-behind layout is a suite of its own.
MAZE_BUDGET_TASKS = ("maze-tight", "maze", "maze-wide")
BUDGET_STAGES: tuple[BudgetStage, ...] = (
    # The side studies first (30 core-hours): the maze's three spreads and the mixed data,
    # with the IQL of the time (arm iql-deterministic); locomotion, ablation and threshold did
    # not fit after them.
    BudgetStage(
        "side studies",
        30.0,
        (
            BudgetUnit("maze"),
            BudgetUnit("mixed", arms=("a2pr", "td3bc", "iql-deterministic"), label="mixed"),
            BudgetUnit("locomotion", _kind("medium-replay") + _kind("random"), ("a2pr", "td3bc"), "locomotion"),
            BudgetUnit("ablation"),
            BudgetUnit("threshold"),
        ),
    ),
    # The mixed suite's IQL arm again, as IQL's authors compute it (9 cells).
    BudgetStage("authors' IQL", 3.0, (BudgetUnit("mixed", arms=("iql",), label="mixed iql"),)),
    # The paper's headline (45 core-hours): the maze that can decide its claim, then the
    # locomotion table by dataset kind in this order.
    BudgetStage(
        "main table",
        45.0,
        (
            BudgetUnit("maze-behind"),
            *(
                BudgetUnit("locomotion", _kind(k), label=f"locomotion {k}")
                for k in ("medium-replay", "medium", "random", "medium-expert")
            ),
        ),
    ),
)


@dataclass(frozen=True)
class Arm:
    """One compared method: an algorithm and its overrides, under a label."""

    label: str
    algo: str
    overrides: tuple[tuple[str, Any], ...] = ()
    note: str = ""
    """Why the arm is there, where the report shows it beside a claim that does not compare it."""


@dataclass(frozen=True)
class Suite:
    name: str
    reproduces: str
    claim: str
    arms: tuple[Arm, ...]
    tasks: tuple[str, ...]
    # Multiplies the profile's steps in the quick profile only (cheap suites run longer).
    quick_steps_factor: float = 1.0
    noise_sigmas: tuple[float, ...] = ()
    record_trajectories: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    profile_tasks: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """(profile name, tasks) pairs: that profile runs these tasks instead of ``tasks``."""
    claim_arms: tuple[str, ...] | None = None
    """The arms the claim compares (None: every arm); the others are reported beside them."""

    def tasks_for(self, profile: Profile) -> tuple[str, ...]:
        return dict(self.profile_tasks).get(profile.name, self.tasks)

    def cells(self, profile: Profile, tasks: tuple[str, ...] | None = None) -> list[Cell]:
        """The cells of ``profile`` (on ``tasks`` instead of the profile's, when given)."""
        steps = profile.steps
        if profile.name == "quick":
            steps = max(1000, int(steps * self.quick_steps_factor))
        return [
            Cell(self.name, arm, task, seed, steps, profile, self.noise_sigmas)
            for task in (self.tasks_for(profile) if tasks is None else tasks)
            for arm in self.arms
            for seed in profile.seeds
        ]


@dataclass(frozen=True)
class Cell:
    """One training run of a suite."""

    suite: str
    arm: Arm
    task: str
    seed: int
    steps: int
    profile: Profile
    noise_sigmas: tuple[float, ...] = ()

    @property
    def key(self) -> str:
        return f"{self.arm.label}/{self.task}/s{self.seed}"

    def train_config(self) -> TrainConfig:
        p = self.profile
        return TrainConfig(
            algo=self.arm.algo,
            task=self.task,
            dataset=self.task,
            steps=self.steps,
            seed=self.seed,
            eval_every=min(p.eval_every, self.steps),
            eval_episodes=p.eval_episodes,
            # At every evaluation: a cell killed outright loses at most one evaluation interval
            # (5k steps, ~4 min of an A2PR budget cell); a stop asked for loses nothing.
            checkpoint_every=min(p.eval_every, self.steps),
            log_every=min(1000, self.steps),
            mc_states=p.mc_states,
            noise_sigmas=self.noise_sigmas,
            keep_checkpoints=2,
            overrides=dict(self.arm.overrides),
        )


A2PR = Arm("a2pr", "a2pr")
TD3BC = Arm("td3bc", "td3bc")
IQL = Arm("iql", "iql")
# a2pr's IQL before it became the authors' (deterministic actor, constant actor lr, raw rewards,
# normalized states): the mixed suite's first IQL cells were trained with it, under the label "iql".
IQL_DETERMINISTIC = Arm(
    "iql-deterministic",
    "iql",
    (
        ("variant", "deterministic"),
        ("actor_lr_schedule", "constant"),
        ("reward_scaling", "none"),
        ("normalize_states", True),
    ),
    "a2pr's IQL before it followed IQL's authors (a deterministic actor, a constant actor learning rate, raw "
    "rewards, normalized states), the mixed suite's first IQL cells; the claim is checked against `iql`, the "
    "authors' IQL",
)

SUITES: dict[str, Suite] = {
    s.name: s
    for s in (
        Suite(
            "maze",
            "the paper's multiple-target maze trajectory figure",
            "A2PR reaches the reward-4 goal in >= 80% of the episodes recorded over the last 10% of training; "
            "TD3+BC in <= 30%",
            (A2PR, TD3BC),
            ("maze",),
            quick_steps_factor=1.0,
            record_trajectories=True,
            # The three behaviour spreads fixed before any budget run (docs/results.md, "Maze variants").
            profile_tasks=(("budget", MAZE_BUDGET_TASKS),),
        ),
        Suite(
            "maze-behind",
            "the paper's multiple-target maze trajectory figure, on a layout whose data leads away from the "
            "reward-4 goal",
            "A2PR reaches the reward-4 goal in >= 80% of the episodes recorded over the last 10% of training; "
            "TD3+BC in <= 30%",
            (A2PR, TD3BC),
            # Fixed before any run of it (docs/results.md, "A maze that can decide its claim").
            ("maze-behind",),
            quick_steps_factor=1.0,
            record_trajectories=True,
        ),
        Suite(
            "mixed",
            "the paper's mixed low-quality dataset figure (99% random + 1% expert)",
            "A2PR's normalized score >= 1.5x TD3+BC's and > IQL's on each environment",
            (A2PR, TD3BC, IQL, IQL_DETERMINISTIC),
            tuple(f"{e}-mixed" for e in _ENVS),
            quick_steps_factor=0.5,
            # Against the authors' IQL; the earlier IQL's cells stay beside it.
            claim_arms=("a2pr", "td3bc", "iql"),
        ),
        Suite(
            "locomotion",
            "the paper's main D4RL table (Gym-MuJoCo), with its value-estimation figure and noisy-state "
            "appendix read from the same runs",
            "A2PR's normalized score >= TD3+BC's and >= IQL's on each task",
            (A2PR, TD3BC, IQL),
            tuple(f"{e}-{k}" for e in _ENVS for k in ("random", "medium", "medium-replay", "medium-expert")),
            quick_steps_factor=0.2,
            # The paper's noisy-state test (N(0, 1) on every observation) at every evaluation.
            noise_sigmas=(1.0,),
            # The kinds the budget's "main table" stage fits (BUDGET_STAGES).
            profile_tasks=(("budget", _kind("medium-replay") + _kind("medium")),),
        ),
        Suite(
            "ablation",
            "the paper's ablation figure",
            "full A2PR >= each ablation",
            (
                A2PR,
                Arm("without-epbl", "a2pr", (("use_epbl", False),)),
                Arm("base-vae", "a2pr", (("advantage_weighted_vae", False),)),
                Arm("without-aapc", "a2pr", (("use_aapc", False),)),
            ),
            ("halfcheetah-medium",),
            quick_steps_factor=0.5,
            profile_tasks=(("budget", ("hopper-medium-replay",)),),
        ),
        Suite(
            "threshold",
            "the paper's advantage-threshold table",
            "eps_A = 0 is among the best thresholds",
            tuple(Arm(f"eps{e:+g}", "a2pr", (("advantage_threshold", e),)) for e in (-0.5, -0.1, 0.0, 0.1, 0.5)),
            ("halfcheetah-medium",),
            quick_steps_factor=0.4,
        ),
        Suite(
            "value",
            "the paper's value-estimation figure",
            "A2PR's mean absolute value-estimation error <= TD3+BC's",
            (A2PR, TD3BC, IQL),
            ("halfcheetah-medium",),
            quick_steps_factor=0.7,
        ),
        Suite(
            "noise",
            "the paper's noisy-state appendix",
            "A2PR under noise >= TD3+BC under noise",
            (A2PR, TD3BC),
            ("halfcheetah-medium",),
            quick_steps_factor=1.0,
            noise_sigmas=(1.0,),
        ),
        Suite(
            "sac",
            "the paper's TD3-vs-SAC framework comparison",
            "A2PR on SAC is competitive with A2PR on TD3 (reported, both numbers)",
            (A2PR, Arm("a2pr-sac", "a2pr_sac")),
            ("hopper-medium-replay", "halfcheetah-medium"),
            quick_steps_factor=0.5,
        ),
        Suite(
            "official-vs-paper",
            "what the variant switch costs",
            "reported, not a claim of the paper",
            (A2PR, Arm("a2pr-paper-variant", "a2pr", (("variant", "paper"),))),
            ("hopper-medium-replay", "halfcheetah-medium"),
            quick_steps_factor=0.5,
        ),
    )
}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise ValueError(f"suite: unknown suite {name!r}; accepted: {sorted(SUITES)}")
    return SUITES[name]


def profile_suites(profile: Profile) -> list[str]:
    """The suites ``profile`` runs, in its order."""
    return list(profile.suites) if profile.suites is not None else list(SUITES)


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise ValueError(f"profile: unknown profile {name!r}; accepted: {sorted(PROFILES)}")
    return PROFILES[name]
