"""The evaluation protocol is computed once, in the core: ``evaluation_plan`` from a TrainConfig
(or its dict, as a checkpoint carries it), with one enum of kinds."""

from __future__ import annotations

from a2pr_core.config import TrainConfig, config_to_dict
from a2pr_core.evaluation import (
    EvalKind,
    EvaluationPlan,
    dataset_rows,
    evaluation_plan,
    is_scheduled,
)


def test_the_plan_of_a_config_and_of_its_dict_are_one() -> None:
    cfg = TrainConfig(
        task="hopper-random", seed=3, eval_episodes=4, mc_states=2, mc_dataset_states=5, noise_sigmas=(0.0, 0.1, 1.0)
    )
    plan = evaluation_plan(cfg, 300)
    assert plan == evaluation_plan(config_to_dict(cfg), 300)
    assert plan == EvaluationPlan(
        step=300, seed=3, episodes=4, noise_sigmas=(0.1, 1.0), mc_states=2, mc_dataset_states=5, every=5000
    )
    assert plan.kinds() == [
        (EvalKind.RETURNS, 0.0),
        (EvalKind.NOISY, 0.1),
        (EvalKind.NOISY, 1.0),
        (EvalKind.VALUE, 0.0),
    ]
    # A dict missing keys (an older checkpoint) takes TrainConfig's defaults.
    assert evaluation_plan({}, 7) == evaluation_plan(TrainConfig(), 7)


def test_value_kind_with_dataset_states_only_and_no_episodes() -> None:
    plan = evaluation_plan(
        TrainConfig(task="hopper-random", eval_episodes=0, mc_states=0, mc_dataset_states=3, noise_sigmas=(0.5,)), 10
    )
    assert plan.kinds() == [(EvalKind.VALUE, 0.0)]
    assert evaluation_plan(TrainConfig(task="hopper-random", mc_states=0), 10).kinds() == [(EvalKind.RETURNS, 0.0)]


def test_dataset_rows_depend_on_seed_and_step_only() -> None:
    plan = evaluation_plan(TrainConfig(task="hopper-random", seed=3, mc_dataset_states=5), 300)
    rows = plan.dataset_rows(1000)
    assert rows == dataset_rows(3, 300, 5, 1000) and len(set(rows)) == 5 and all(0 <= r < 1000 for r in rows)
    assert rows != dataset_rows(3, 301, 5, 1000) and rows != dataset_rows(4, 300, 5, 1000)
    assert sorted(dataset_rows(3, 300, 50, 10)) == list(range(10))  # capped at the dataset's rows
    assert dataset_rows(3, 300, 0, 10) == []


def test_schedule() -> None:
    assert [s for s in range(0, 25, 5) if is_scheduled(s, False, 10)] == [0, 10, 20]
    assert not is_scheduled(15, False, 0) and is_scheduled(15, True, 0)


def test_the_plan_carries_the_schedule_both_the_learner_and_the_evaluators_follow() -> None:
    cfg = TrainConfig(task="hopper-random", eval_every=10)
    assert [s for s in range(0, 25, 5) if evaluation_plan(cfg, s).due(False)] == [0, 10, 20]
    assert evaluation_plan(config_to_dict(cfg), 15).due(True)  # the last checkpoint, always
    assert not evaluation_plan(TrainConfig(task="hopper-random", eval_every=0), 15).due(False)
    # An older checkpoint's dict without the key: TrainConfig's default schedule.
    assert evaluation_plan({}, TrainConfig.eval_every).due(False) and not evaluation_plan({}, 1).due(False)
