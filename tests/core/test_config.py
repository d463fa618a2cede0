"""Configs are validated at parse time with errors naming the field, the value and the choices."""

import dataclasses

import pytest

from a2pr_core.config import (
    A2PRConfig,
    ConfigError,
    IQLConfig,
    TD3BCConfig,
    TrainConfig,
    config_to_dict,
    resolve_algo_config,
)
from a2pr_core.presets import A2PR_TASK_PRESETS


@pytest.mark.parametrize("task", sorted(A2PR_TASK_PRESETS))
def test_every_table_row_is_a_preset(task):
    cfg = resolve_algo_config("a2pr", task)
    row = A2PR_TASK_PRESETS[task]
    assert (cfg.w1, cfg.w2, cfg.gamma, cfg.alpha) == (row["w1"], row["w2"], row["gamma"], row["alpha"])


def test_preset_values_from_the_paper_table():
    c = resolve_algo_config("a2pr", "halfcheetah-medium-expert-v2")
    assert (c.w1, c.w2, c.gamma, c.alpha) == (1.0, 15.0, 0.99, 40.0)
    c = resolve_algo_config("a2pr", "hopper-medium")
    assert (c.w1, c.w2, c.gamma, c.alpha) == (1.0, 0.4, 0.995, 2.5)


@pytest.mark.parametrize("task", ["hopper-expert", "maze", "maze-wide", "halfcheetah-mixed", None])
def test_a_task_outside_the_table_gets_the_authors_script_defaults(task):
    """ltlhuuu/A2PR utils/config.py, typed here from that file (not from our presets):
    --vae_weight 1.0, --mask 0.5, --discount 0.99, --alpha 2.5. A2PR.__init__'s mask=1.0 never
    runs: main.py always passes the parsed --mask."""
    c = resolve_algo_config("a2pr", task)
    assert (c.w1, c.w2, c.gamma, c.alpha) == (1.0, 0.5, 0.99, 2.5)
    assert A2PRConfig().w2 == 0.5


def test_override_wins_over_the_preset():
    c = resolve_algo_config("a2pr", "hopper-medium", {"w2": 3, "variant": "paper"})
    assert c.w2 == 3.0 and isinstance(c.w2, float) and c.variant == "paper" and c.gamma == 0.995


def test_a_run_config_resolves_its_algorithm_config_once(monkeypatch):
    """The typed algorithm config is resolved when the run's config is validated and handed
    on as that object: asking again neither rebuilds it nor sees a later change to the presets."""
    import pickle

    from a2pr_core import config as config_module

    calls = []
    real = config_module.resolve_algo_config
    monkeypatch.setattr(config_module, "resolve_algo_config", lambda *a: calls.append(a) or real(*a))
    cfg = TrainConfig(task="hopper-medium", overrides={"w2": 0.4})
    first = cfg.algo_config()
    assert first is cfg.algo_config() and first.w2 == 0.4 and len(calls) == 1
    again = pickle.loads(pickle.dumps(cfg))  # what a run process receives
    assert again == cfg and again.algo_config() == first and len(calls) == 1
    moved = dataclasses.replace(cfg, dataset="hopper-medium")  # a new config is validated anew
    assert moved.algo_config() == first and len(calls) == 2


def test_defaults_match_the_spec():
    c = A2PRConfig()
    assert (c.actor_lr, c.critic_lr, c.value_lr, c.vae_lr) == (3e-4, 3e-4, 3e-4, 1e-3)
    assert (c.batch_size, c.tau, c.policy_noise, c.noise_clip, c.policy_freq) == (256, 0.005, 0.2, 0.5, 2)
    assert c.advantage_threshold == 0.0 and c.variant == "official" and c.arch == "official"
    assert TD3BCConfig().alpha == 2.5
    i = IQLConfig()
    assert (i.expectile, i.beta, i.max_exp_adv, i.tau) == (0.7, 3.0, 100.0, 0.005)


@pytest.mark.parametrize(
    "kwargs, field, words",
    [
        ({"algo": "sac"}, "algo", ["a2pr", "td3bc", "iql"]),
        ({"task": "pendulum-medium"}, "task", ["hopper", "medium-replay"]),
        ({"steps": 0}, "steps", ["> 0"]),
        ({"steps": "100"}, "steps", ["integer", "'100'"]),
        ({"seed": -1}, "seed", [">= 0"]),
        ({"device": "gpu0"}, "device", ["cuda"]),
        ({"threads": True}, "threads", ["integer"]),
        ({"matmul_precision": "bf16"}, "matmul_precision", ["highest", "medium", "'bf16'"]),
        ({"noise_sigmas": [float("nan")]}, "noise_sigmas[0]", ["finite"]),
        ({"overrides": {"actor_lr": -0.1}}, "overrides.actor_lr", ["> 0", "-0.1"]),
        ({"overrides": {"variant": "fast"}}, "overrides.variant", ["official", "paper"]),
        ({"overrides": {"lr": 1.0}}, "overrides.lr", ["accepted fields", "actor_lr"]),
        ({"overrides": {"use_aapc": "no"}}, "overrides.use_aapc", ["true or false"]),
    ],
)
def test_bad_values_name_field_and_choices(kwargs, field, words):
    with pytest.raises(ConfigError) as info:
        TrainConfig(**kwargs)
    assert info.value.field == field
    for w in words:
        assert w in str(info.value)


def test_config_is_frozen_and_roundtrips():
    c = resolve_algo_config("a2pr", "walker2d-medium")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.alpha = 1.0  # type: ignore[misc]  # assigning a frozen field on purpose
    assert A2PRConfig.from_dict(config_to_dict(c)) == c
    tc = TrainConfig(noise_sigmas=[0.1, 1])
    assert tc.noise_sigmas == (0.1, 1.0)
    assert TrainConfig.from_dict(config_to_dict(tc)) == tc
