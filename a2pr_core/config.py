"""Frozen, validated configuration for algorithms and training runs.

Every config is a frozen dataclass whose fields carry their documentation and constraints in
``metadata``; ``__post_init__`` validates types and ranges so that a bad value fails at parse
time with a message naming the field, the value and what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Union

from a2pr_core.envs.tasks import parse_task
from a2pr_core.precision import MATMUL_PRECISIONS
from a2pr_core.presets import a2pr_preset


class ConfigError(ValueError):
    """A configuration value is wrong. The message names the field, the value and what is accepted.

    Field names and values are echoed truncated (``short``), so a hostile 16 KB key comes back
    as its first characters and its length.
    """

    def __init__(self, field_name: str, message: str) -> None:
        super().__init__(f"{short_name(field_name)}: {message}")
        self.field = field_name
        self.message = message


def short(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters plus its length when longer."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def short_name(name: str, limit: int = 96) -> str:
    """A field name as echoed in messages: cut to ``limit`` characters plus its length when longer."""
    return name if len(name) <= limit else f"{name[:limit]}... ({len(name)} characters)"


def _f(default: Any, doc: str, **constraints: Any) -> Any:
    """A dataclass field with its documentation and constraints (positive, min, max, choices...)."""
    meta = {"doc": doc, **constraints}
    if isinstance(default, (list, dict, set)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def _check_type(name: str, value: Any, annotation: Any) -> Any:
    """Check ``value`` against a (simple) annotation and return it, coerced where lossless."""
    origin = typing.get_origin(annotation)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(name, f"expected a number, got {short(value)} ({type(value).__name__})")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(name, f"expected a finite number, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(name, f"expected an integer, got {short(value)} ({type(value).__name__})")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(name, f"expected true or false, got {short(value)} ({type(value).__name__})")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(name, f"expected a string, got {short(value)} ({type(value).__name__})")
        return value
    if origin is tuple:
        (item_type, _ellipsis) = typing.get_args(annotation)
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ConfigError(name, f"expected a list, got {short(value)}")
        return tuple(_check_type(f"{name}[{i}]", v, item_type) for i, v in enumerate(value))
    if origin is Union:
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _check_type(name, value, inner[0])
    if origin in (dict, Mapping) or annotation in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(name, f"expected a mapping, got {short(value)}")
        return dict(value)
    return value


def _check_constraints(name: str, value: Any, meta: Mapping[str, Any]) -> None:
    if "max_length" in meta and len(value) > meta["max_length"]:
        raise ConfigError(name, f"at most {meta['max_length']} characters, got {short(value)}")
    if "max_items" in meta and len(value) > meta["max_items"]:
        raise ConfigError(name, f"at most {meta['max_items']} values, got {len(value)}")
    items = list(enumerate(value)) if isinstance(value, tuple) else [(None, value)]
    whole = name
    for i, v in items:
        if v is None:
            continue
        name = whole if i is None else f"{whole}[{i}]"
        if "choices" in meta and v not in meta["choices"]:
            raise ConfigError(name, f"expected one of {list(meta['choices'])}, got {short(v)}")
        if meta.get("positive") and not v > 0:
            raise ConfigError(name, f"expected a value > 0, got {v!r}")
        if "min" in meta and v < meta["min"]:
            raise ConfigError(name, f"expected a value >= {meta['min']}, got {v!r}")
        if "max" in meta and v > meta["max"]:
            raise ConfigError(name, f"expected a value <= {meta['max']}, got {v!r}")
        if "pattern" in meta and not re.fullmatch(meta["pattern"], v):
            raise ConfigError(name, f"expected {meta['pattern_doc']}, got {short(v)}")


class _Validated:
    """Mixin: type- and range-check every field of a frozen dataclass after construction."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]  # the mixin is only used on dataclasses
            value = _check_type(f.name, getattr(self, f.name), hints[f.name])
            _check_constraints(f.name, value, f.metadata)
            object.__setattr__(self, f.name, value)
        self._validate_relations()

    def _validate_relations(self) -> None:
        """Constraints between fields; subclasses override."""

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]  # a dataclass, as above

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Any:
        unknown = sorted(set(values) - set(cls.field_names()))
        if unknown:
            raise ConfigError(unknown[0], f"unknown field for {cls.__name__}; accepted fields: {cls.field_names()}")
        return cls(**values)


# --------------------------------------------------------------------------------------------
# Algorithms
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class A2PRConfig(_Validated):
    """A2PR on TD3 (Liu et al., "Adaptive Advantage-Guided Policy Regularization for Offline RL",
    ICML 2024; docs/algorithm.md section 2).

    Each step: TD3 twin-critic update with policy smoothing; V regression onto
    ``min(r + gamma (1-d) min_i Q_i(s', a'), y)`` (official) or ``min_i Q_i(s, a)`` (paper);
    the advantage-guided VAE (EPBL) ``L = mean(w1 1(A(s,a) > eps_A) (recon - a)^2) + 0.5 KL``;
    every ``policy_freq`` steps the actor (AAPC)
    ``L_pi = -lambda mean(Q1(s, pi)) + mean(weight (pi - a_tilde)^2)``, ``lambda = alpha / mean|Q1(s, pi)|``,
    where ``a_tilde`` is the higher-advantage of the dataset action and the VAE's action and
    ``weight = w2 * (1(A_vae >= eps_A) OR 1(A_data > eps_A))`` (official: 0 or w2) or ``w2`` (paper).
    """

    name: ClassVar[str] = "a2pr"

    variant: str = _f(
        "official",
        "official: the authors' code (default; produced the paper's tables); paper: the paper's equations.",
        choices=("official", "paper"),
    )
    arch: str = _f(
        "official",
        "official: actor 3x256, Q and V 4x256, VAE 750-750; paper: actor 2x256, Q and V 3x256, VAE 750-750.",
        choices=("official", "paper"),
    )
    gamma: float = _f(0.99, "Discount factor.", min=0.0, max=1.0)
    tau: float = _f(0.005, "Soft target update rate.", positive=True, max=1.0)
    actor_lr: float = _f(3e-4, "Actor learning rate (Adam).", positive=True)
    critic_lr: float = _f(3e-4, "Twin critics' learning rate (Adam).", positive=True)
    value_lr: float = _f(3e-4, "Value network's learning rate (Adam).", positive=True)
    vae_lr: float = _f(1e-3, "VAE learning rate (Adam).", positive=True)
    batch_size: int = _f(256, "Transitions per gradient step.", positive=True)
    policy_noise: float = _f(0.2, "Std of the target policy smoothing noise (times max_action).", min=0.0)
    noise_clip: float = _f(0.5, "Clip of the smoothing noise (times max_action).", min=0.0)
    policy_freq: int = _f(2, "Actor and target updates every this many critic updates.", positive=True)
    alpha: float = _f(2.5, "Q-term scale: lambda = alpha / mean|Q1(s, pi(s))|.", positive=True)
    w1: float = _f(1.0, "VAE reconstruction weight on positive-advantage samples (code: vae_weight).", min=0.0)
    w2: float = _f(0.5, "Policy-constraint weight (code: mask; 0.5 is main.py's default).", min=0.0)
    advantage_threshold: float = _f(0.0, "eps_A: advantage a sample must clear to be imitated.")
    use_epbl: bool = _f(True, "False is the 'without EPBL' ablation: no VAE, a_tilde = dataset action.")
    advantage_weighted_vae: bool = _f(True, "False is the 'base VAE' ablation: f = w1 on every sample.")
    use_aapc: bool = _f(
        True, "False is the 'without AAPC' ablation: always constrain toward a_tilde with weight w2, no advantage test."
    )
    normalize_states: bool = _f(True, "Normalize observations with the dataset mean and std (+1e-3).")


@dataclass(frozen=True)
class TD3BCConfig(_Validated):
    """TD3+BC (Fujimoto & Gu, "A Minimalist Approach to Offline RL", NeurIPS 2021).

    ``L_pi = -lambda mean(Q1(s, pi)) + mean((pi - a)^2)``, ``lambda = alpha / mean|Q1(s, pi)|``;
    critics as TD3. Actor and twin critics 256-256.
    """

    name: ClassVar[str] = "td3bc"

    gamma: float = _f(0.99, "Discount factor.", min=0.0, max=1.0)
    tau: float = _f(0.005, "Soft target update rate.", positive=True, max=1.0)
    actor_lr: float = _f(3e-4, "Actor learning rate (Adam).", positive=True)
    critic_lr: float = _f(3e-4, "Twin critics' learning rate (Adam).", positive=True)
    batch_size: int = _f(256, "Transitions per gradient step.", positive=True)
    policy_noise: float = _f(0.2, "Std of the target policy smoothing noise.", min=0.0)
    noise_clip: float = _f(0.5, "Clip of the smoothing noise.", min=0.0)
    policy_freq: int = _f(2, "Actor and target updates every this many critic updates.", positive=True)
    alpha: float = _f(2.5, "Q-term scale: lambda = alpha / mean|Q1(s, pi(s))|.", positive=True)
    normalize_states: bool = _f(True, "Normalize observations with the dataset mean and std (+1e-3).")


@dataclass(frozen=True)
class IQLConfig(_Validated):
    """IQL (Kostrikov, Nair & Levine, "Offline RL with Implicit Q-Learning", ICLR 2022), as its
    authors' Gym-MuJoCo code computes it (ikostrikov/implicit_q_learning; docs/algorithm.md
    section 4). Each step, in their order:

    - V: ``L_V = mean(|tau - 1(u < 0)| u^2)``, ``u = min_i Q_target_i(s, a) - V(s)``;
    - actor (with the new V and the target critics): ``L_pi = -mean(min(exp(beta (min_i
      Q_target_i(s, a) - V(s))), max_exp_adv) log pi(a|s))``, pi a Gaussian with mean
      ``tanh(mu(s))`` and a learned state-independent log-std in [-5, 2]; its learning rate
      decays from ``actor_lr`` to 0 on a cosine over the run's steps;
    - Q (with the new V): ``L_Q = MSE(Q1, y) + MSE(Q2, y)``, ``y = r + gamma (1 - d) V(s')``;
    - ``Q_target <- tau Q + (1 - tau) Q_target``.

    Networks 256-256 with orthogonal(sqrt 2) weights and zero biases; dataset actions clipped to
    ``+-(1 - 1e-5) max_action``; on hopper, halfcheetah and walker2d the rewards are multiplied by
    ``1000 / (max - min episode return of the dataset)``. Evaluation acts with the mean.

    ``variant="deterministic"`` is a2pr's earlier IQL, kept so that results made with it can be
    made again: a deterministic ``max_action tanh`` actor trained by
    ``mean(min(exp(beta A), max_exp_adv) |pi(s) - a|^2)`` with A from the V before its step, the
    order V, Q (``(MSE + MSE) / 2``), target, actor, and torch's default initialization. Its
    results were also made with ``actor_lr_schedule="constant"``, ``reward_scaling="none"`` and
    ``normalize_states=True``.
    """

    name: ClassVar[str] = "iql"

    variant: str = _f(
        "authors",
        "authors: the IQL authors' Gaussian policy and step order (default); deterministic: a2pr's earlier "
        "deterministic-actor IQL.",
        choices=("authors", "deterministic"),
    )
    gamma: float = _f(0.99, "Discount factor.", min=0.0, max=1.0)
    tau: float = _f(0.005, "Soft target update rate of the critics.", positive=True, max=1.0)
    actor_lr: float = _f(3e-4, "Actor learning rate (Adam), the cosine schedule's start.", positive=True)
    actor_lr_schedule: str = _f(
        "cosine",
        "cosine: the actor's learning rate decays to 0 over the run's steps (the authors'); constant.",
        choices=("cosine", "constant"),
    )
    critic_lr: float = _f(3e-4, "Twin critics' learning rate (Adam).", positive=True)
    value_lr: float = _f(3e-4, "Value network's learning rate (Adam).", positive=True)
    batch_size: int = _f(256, "Transitions per gradient step.", positive=True)
    expectile: float = _f(0.7, "Expectile tau of the value loss.", positive=True, max=1.0)
    beta: float = _f(3.0, "Inverse temperature of the advantage weights (the authors' temperature).", min=0.0)
    max_exp_adv: float = _f(100.0, "Clip of exp(beta * A).", positive=True)
    reward_scaling: str = _f(
        "authors",
        "authors: on hopper, halfcheetah and walker2d, rewards times 1000 / (max - min episode return); "
        "none: rewards as they are.",
        choices=("authors", "none"),
    )
    normalize_states: bool = _f(
        False, "Normalize observations with the dataset mean and std (+1e-3); the authors' IQL does not."
    )


@dataclass(frozen=True)
class A2PRSACConfig(A2PRConfig):
    """A2PR on the SAC framework (the paper's TD3-vs-SAC comparison): the same V, EPBL and AAPC,
    with a tanh-Gaussian actor and entropy-regularized twin critics (Haarnoja et al., 2018).

    Critic target ``y = r + gamma (1-d) (min_i Q'_i(s', a') - temp * log pi(a'|s'))``, ``a' ~ pi``;
    actor ``L = -lambda mean(Q1(s, a_pi)) + temp * mean(log pi(a_pi|s)) + mean(weight (a_pi - a_tilde)^2)``
    with ``a_pi ~ pi(s)`` reparameterized and ``a_tilde``/``weight`` from AAPC on ``a_pi``;
    the temperature is tuned toward ``target_entropy`` (default ``-act_dim``). Evaluation uses the
    mean action ``max_action * tanh(mu(s))``. ``policy_noise``/``noise_clip`` are unused here;
    ``policy_freq`` defaults to 1 (SAC updates the actor every step).
    """

    name: ClassVar[str] = "a2pr_sac"

    policy_freq: int = _f(1, "Actor update every this many critic updates (SAC: 1).", positive=True)
    temperature_lr: float = _f(3e-4, "Learning rate of the entropy temperature (Adam).", positive=True)
    init_temperature: float = _f(0.1, "Initial entropy temperature.", positive=True)
    target_entropy: float = _f(0.0, "Target entropy; 0 means -act_dim (SAC's default).", max=1e6)


AlgoConfig = A2PRConfig | TD3BCConfig | IQLConfig | A2PRSACConfig

ALGO_CONFIGS: dict[str, type[_Validated]] = {
    "a2pr": A2PRConfig,
    "td3bc": TD3BCConfig,
    "iql": IQLConfig,
    "a2pr_sac": A2PRSACConfig,
}
ALGORITHMS: tuple[str, ...] = tuple(ALGO_CONFIGS)


def check_algorithm(algo: Any) -> str:
    if not isinstance(algo, str) or algo.lower() not in ALGO_CONFIGS:
        raise ConfigError("algo", f"unknown algorithm {short(algo)}; accepted: {list(ALGORITHMS)}")
    return algo.lower()


def resolve_algo_config(algo: str, task: str | None, overrides: Mapping[str, Any] | None = None) -> AlgoConfig:
    """The algorithm's config for ``task``: defaults, then the task preset, then ``overrides``."""
    algo = check_algorithm(algo)
    cls = ALGO_CONFIGS[algo]
    values: dict[str, Any] = {}
    if task is not None:
        try:
            task = parse_task(task).name
        except ValueError as exc:
            raise ConfigError("task", str(exc).removeprefix("task: ")) from None
        if algo in ("a2pr", "a2pr_sac"):
            values.update(a2pr_preset(task))
    values.update(dict(overrides or {}))
    try:
        return cls.from_dict(values)
    except ConfigError as exc:
        if exc.field in (overrides or {}):
            raise ConfigError(f"overrides.{exc.field}", exc.message) from None
        raise


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-ready dict of a config dataclass (tuples become lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else (dict(v) if isinstance(v, Mapping) else v)
    return out


def algo_config_from_dict(algo: str, values: Mapping[str, Any]) -> AlgoConfig:
    return ALGO_CONFIGS[check_algorithm(algo)].from_dict(values)


# --------------------------------------------------------------------------------------------
# Training runs
# --------------------------------------------------------------------------------------------

_DEVICE_PATTERN = r"cpu|cuda(:\d+)?|mps"

#: What a run's dataset may be on a learner (StartTraining, ``a2pr submit``, ``a2pr up``): the
#: learner reads only its own data directory. The flags' help (the ``api_doc`` of
#: ``TrainConfig.dataset``), the proto's ``TrainingSpec.dataset`` comment and the learner's error
#: all say this sentence; ``tests/services/test_cli_help.py`` keeps them equal.
API_DATASET_NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._+-]{0,254}"  # and no "..": the sentence below
API_DATASET_NAMES = (
    "a file name in the learner's data directory (.hdf5, .h5 or .npz, the suffix optional; letters, digits, "
    "'.', '_', '+', '-'; no path separators, no '..', no minari: ids) or a dataset factory name"
)


@dataclass(frozen=True)
class TrainConfig(_Validated):
    """One training run: what to train, on what, for how long, and the evaluation protocol
    (docs/algorithm.md section 5).

    The one definition of every run setting: each field's metadata holds its doc (and, where a
    learner accepts less than ``a2pr train``, its ``api_doc``), bounds and choices; the CLI flags
    of ``a2pr train``/``submit``/``up`` are generated from it (``services.cli.options``), the
    learner validates a spec by building one, and ``tests/proto/test_spec_drift.py`` fails when
    the proto's ``TrainingSpec`` gains or lacks a field. ``process=True`` marks the settings of
    the process that trains (the learner's own for its runs, so not in the API).
    """

    algo: str = _f("a2pr", "Algorithm.", choices=ALGORITHMS)
    task: str = _f(
        "hopper-medium-replay", "Task preset and evaluation environment, e.g. hopper-medium-replay.", max_length=128
    )
    dataset: str = _f(
        "",
        "Dataset: a file path (.hdf5, .h5, .npz), minari:<dataset-id> (read from MINARI_DATASETS_PATH), or a "
        "dataset factory name; empty means the task's name.",
        max_length=255,
        api_doc=f"Dataset: {API_DATASET_NAMES}; empty means the task's name.",
    )
    dataset_size: int = _f(
        0,
        "Transitions of a factory dataset made on demand (0: the factory's default "
        "size); files and Minari datasets are used whole.",
        min=0,
        max=100_000_000,
    )
    steps: int = _f(1_000_000, "Gradient steps.", positive=True, max=100_000_000)
    seed: int = _f(
        0, "Seed of networks, sampling and evaluation environments (env seeds seed+100...).", min=0, max=2**31 - 1
    )
    device: str = _f(
        "cpu",
        "Torch device: cpu, cuda, cuda:N or mps.",
        pattern=_DEVICE_PATTERN,
        pattern_doc="cpu, cuda, cuda:N or mps",
        process=True,
    )
    threads: int = _f(
        1,
        "Torch intra-op threads. 1 is safe on small shared machines (see docs/performance.md, 'Threads').",
        positive=True,
        max=256,
        process=True,
    )
    matmul_precision: str = _f(
        "highest",
        "Float32 matmul precision: highest (exact float32), high (TF32 on "
        "CUDA), medium (also bfloat16 matmuls on CPUs with AMX/AVX512-BF16); see "
        "docs/performance.md, 'Reduced-precision matmuls'.",
        choices=MATMUL_PRECISIONS,
        process=True,
    )
    flush_denormal: bool = _f(
        True,
        "Flush float denormals to zero during training steps on the CPU (FTZ/DAZ): 1.1-1.5x "
        "faster where Adam moments decay into denormals, bit-identical parameters in the checks "
        "of docs/performance.md ('Denormals').",
        process=True,
    )
    eval_every: int = _f(5000, "Evaluate every this many steps (0: only at the end).", min=0)
    eval_episodes: int = _f(10, "Episodes per evaluation.", min=0, max=10_000)
    checkpoint_every: int = _f(5000, "Checkpoint every this many steps (the last step always).", positive=True)
    log_every: int = _f(1000, "Report training metrics every this many steps.", positive=True)
    mc_states: int = _f(
        10, "States from the initial-state distribution for Monte-Carlo true Q (0: off).", min=0, max=10_000
    )
    mc_dataset_states: int = _f(0, "Dataset states restored from qpos/qvel for Monte-Carlo true Q.", min=0, max=10_000)
    noise_sigmas: tuple[float, ...] = _f(
        (), "Distinct observation-noise std devs for noisy-state evaluations (empty: none).", min=0.0, max_items=32
    )
    keep_checkpoints: int = _f(0, "Keep only the newest N checkpoints (0: keep all).", min=0)
    overrides: dict[str, Any] = _f(
        {},
        "Explicit hyperparameter overrides on top of the task preset, by the algorithm config's field name.",
        max_items=64,
    )

    def _validate_relations(self) -> None:
        try:
            parse_task(self.task)
        except ValueError as exc:
            raise ConfigError("task", str(exc).removeprefix("task: ")) from None
        if len(set(self.noise_sigmas)) != len(self.noise_sigmas):
            raise ConfigError("noise_sigmas", f"expected distinct values, got {list(self.noise_sigmas)}")
        # Validates the overrides against the algorithm's fields, and keeps what it resolved:
        # every later ``algo_config()`` of this config returns that one (frozen) object.
        object.__setattr__(self, "_algo_config", resolve_algo_config(self.algo, self.task, self.overrides))

    @classmethod
    def api_fields(cls) -> list[dataclasses.Field]:
        """The fields a client may set for a run (all but the training process's own)."""
        return [f for f in dataclasses.fields(cls) if not f.metadata.get("process")]

    def algo_config(self) -> AlgoConfig:
        """The algorithm's config: the task preset under ``overrides``, resolved once, when this
        config was validated (``dataclasses.replace`` validates, hence resolves, anew)."""
        resolved = self.__dict__.get("_algo_config")
        return resolved if resolved is not None else resolve_algo_config(self.algo, self.task, self.overrides)

    @property
    def dataset_name(self) -> str:
        return self.dataset or parse_task(self.task).name
