"""The training loop shared by ``a2pr train``, the learner service and the suites.

``SeedLoop`` is the one loop, over N seed slots (``Trainer.run`` is N=1, ``MultiSeedTrainer`` in
``a2pr_core.multiseed`` N>1): it samples batches, steps the algorithm, and on the evaluation
protocol's schedule reports averaged losses, writes checkpoints atomically and (optionally)
evaluates in-process. A ``Trainer`` is one seed's slot: it resumes from the newest checkpoint in
its output directory, so a killed run continues from its last checkpoint with its optimizer, RNG
and target-network state.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from a2pr_core.algos import Algorithm, build_algorithm
from a2pr_core.checkpoint import checkpoint_bytes, checkpoint_path, list_checkpoints, load_checkpoint, save_checkpoint
from a2pr_core.config import ALGO_CONFIGS, AlgoConfig, TrainConfig, config_to_dict
from a2pr_core.data.dataset import Dataset, DatasetError, ObservationNormalizer, TransitionBuffer, validate_arrays
from a2pr_core.data.paths import atomic_path
from a2pr_core.envs.tasks import make_env, parse_task
from a2pr_core.evaluation import (
    EvalKind,
    EvalReport,
    evaluate_returns,
    evaluation_plan,
    monte_carlo_values,
    value_report,
)
from a2pr_core.policy import Policy
from a2pr_core.precision import configure_matmul_precision, flushing_denormals
from a2pr_core.threads import configure_threads

log = logging.getLogger(__name__)


class TrainingCallbacksBase:
    """No-op callbacks; subclass and override what you need. They run on the training thread."""

    def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
        """Averaged losses and diagnostics over the last ``log_every`` steps, plus steps/s."""

    def on_checkpoint(self, step: int, path: Path) -> None:
        """A checkpoint was written (atomically) at ``path``."""

    def on_eval(self, step: int, report: EvalReport) -> None:
        """An in-process evaluation finished."""


TrainingCallbacks = TrainingCallbacksBase


@dataclass
class TrainResult:
    final_step: int
    stopped: bool
    checkpoint: Path | None
    evaluations: list[EvalReport] = field(default_factory=list)

    def score_history(self) -> list[tuple[int, float]]:
        return [(r.step, r.metrics["normalized_score"]) for r in self.evaluations if r.kind == EvalKind.RETURNS]

    @property
    def final_score(self) -> float | None:
        hist = self.score_history()
        return hist[-1][1] if hist else None


def environment_info(env_id: str) -> tuple[int, int, float]:
    """(obs_dim, act_dim, max_action) of an environment."""
    env = make_env(env_id)
    try:
        if not isinstance(env.action_space, gym.spaces.Box) or env.observation_space.shape is None:
            raise ValueError(
                f"{env_id}: expected a Box action space and a shaped observation space, "
                f"got {env.action_space} and {env.observation_space}"
            )
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        high = np.asarray(env.action_space.high, dtype=np.float64)
        low = np.asarray(env.action_space.low, dtype=np.float64)
        if not np.allclose(high, -low) or not np.allclose(high, high.flat[0]):
            raise DatasetError(f"{env_id}: action space must be symmetric and uniform, got [{low}, {high}]")
        return obs_dim, act_dim, float(high.flat[0])
    finally:
        env.close()


class MetricsWindow:
    """Sums of the update's metric tensors between two logs: adding never syncs the device;
    ``close`` hands over the sums, their counts and the steps/s of the window, and starts anew."""

    def __init__(self, step: int) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, int] = {}
        self._start, self._step = time.perf_counter(), step

    def add(self, out: dict[str, torch.Tensor]) -> None:
        for k, v in out.items():
            if k in self.sums:
                self.sums[k] = self.sums[k] + v
                self.counts[k] += 1
            else:
                self.sums[k], self.counts[k] = v, 1

    def close(self, step: int) -> tuple[dict[str, torch.Tensor], dict[str, int], float]:
        now = time.perf_counter()
        rate = (step - self._step) / max(now - self._start, 1e-9)
        sums, counts = self.sums, self.counts
        self.sums, self.counts = {}, {}
        self._start, self._step = now, step
        return sums, counts, rate


class Trainer:
    """Train one algorithm on one dataset, evaluate on the task's environment, checkpoint."""

    def __init__(
        self,
        config: TrainConfig,
        dataset: Dataset,
        out_dir: str | Path,
        callbacks: Sequence[TrainingCallbacksBase] = (),
        evaluate: bool = True,
        progress: bool = False,
        algo_config: AlgoConfig | None = None,
    ) -> None:
        # ``algo_config``: the caller's ``config.algo_config()``, already resolved (None: resolve it here).
        self.config = config
        self.out_dir = Path(out_dir)
        self.callbacks = list(callbacks)
        self.evaluate = evaluate
        self.progress = progress
        configure_threads(config.threads)
        configure_matmul_precision(config.matmul_precision)
        self.device = torch.device(config.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device: {config.device!r} requested but CUDA is not available")
        task = parse_task(config.task)
        self.env_id = str(dataset.metadata.get("env_id") or task.env_id)
        self.ref_min_score = float(dataset.metadata.get("ref_min_score", task.env.ref_min_score))
        self.ref_max_score = float(dataset.metadata.get("ref_max_score", task.env.ref_max_score))
        obs_dim, act_dim, max_action = environment_info(self.env_id)
        validate_arrays(
            {
                k: getattr(dataset, k)
                for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
            },
            str(dataset.metadata.get("source", "dataset")),
            obs_dim=obs_dim,
            act_dim=act_dim,
        )
        if algo_config is not None and not isinstance(algo_config, ALGO_CONFIGS[config.algo]):
            raise TypeError(f"algo_config: a {type(algo_config).__name__} for algo {config.algo!r}")
        self.algo_config = algo_config if algo_config is not None else config.algo_config()
        self.normalizer = (
            ObservationNormalizer.from_observations(dataset.observations)
            if self.algo_config.normalize_states
            else ObservationNormalizer.identity(obs_dim)
        )
        self.dataset = dataset
        self.buffer = TransitionBuffer(dataset, self.normalizer, self.device)
        self.algorithm: Algorithm = build_algorithm(
            config.algo, self.algo_config, obs_dim, act_dim, max_action, self.device, config.seed
        )
        self.algorithm.prepare(dataset, self.env_id, config.steps)
        self.ckpt_dir = self.out_dir / "checkpoints"
        self.step = 0
        self.evaluations: list[EvalReport] = []
        self._resume()

    # -- resume -----------------------------------------------------------------------------
    def _resume(self) -> None:
        self._resume_from_checkpoint()
        # The steps after the checkpoint are trained (and logged) again: drop their old records.
        for name in ("metrics.jsonl", "evals.jsonl"):
            drop_records_after(self.out_dir / name, self.step)

    def _resume_from_checkpoint(self) -> None:
        # Temporaries of writes a crash interrupted (atomic_path: ".NAME.XXXX.tmp"): this run owns
        # its directory, so any left now are torn and can go.
        if self.ckpt_dir.is_dir():
            for torn in self.ckpt_dir.glob(".step_*.tmp"):
                log.info("removing %s, left by an interrupted checkpoint write", torn)
                torn.unlink(missing_ok=True)
        for step, path in reversed(list_checkpoints(self.ckpt_dir)):
            try:
                ckpt = load_checkpoint(path, self.device)
            except ValueError as exc:
                log.warning("skipping unreadable checkpoint %s: %s", path, exc)
                continue
            if ckpt.algo != self.config.algo or ckpt.train_config.get("seed") != self.config.seed:
                raise ValueError(
                    f"{path}: checkpoint of algo={ckpt.algo} seed={ckpt.train_config.get('seed')} does not "
                    f"match this run (algo={self.config.algo} seed={self.config.seed}); use another --out"
                )
            ours = config_to_dict(self.algo_config)
            changed = sorted(k for k in ours.keys() | ckpt.algo_config.keys() if ours.get(k) != ckpt.algo_config.get(k))
            if changed:
                shown = ", ".join(f"{k}={ckpt.algo_config.get(k)!r} (now {ours.get(k)!r})" for k in changed)
                raise ValueError(
                    f"{path}: checkpoint trained with other {self.config.algo} hyperparameters: {shown}; "
                    f"resuming would mix two runs. Use another --out, or delete {self.out_dir} to start again"
                )
            tensors, meta = ckpt.algorithm.train_state()
            self.algorithm.load_train_state(tensors, meta)
            self.step = step
            log.info("resumed from %s at step %d", path, step)
            evals_file = self.out_dir / "evals.jsonl"
            if evals_file.exists():
                for line in evals_file.read_text().splitlines():
                    try:
                        rec = json.loads(line)
                    except ValueError:
                        continue  # a torn last line from a crash
                    if rec["step"] <= step:
                        self.evaluations.append(EvalReport(**rec))
            return

    # -- the loop ---------------------------------------------------------------------------
    def policy(self) -> Policy:
        alg = self.algorithm
        return Policy(alg.actor, alg.networks.get("critic"), self.normalizer, self.device, alg.reward_scale)

    def run(
        self, stop_event: threading.Event | None = None, evaluate_on_stop: Callable[[], bool] | None = None
    ) -> TrainResult:
        """Train to ``config.steps`` (or until ``stop_event``): ``SeedLoop`` with this one seed."""
        return SeedLoop([self]).run(stop_event, progress=self.progress, evaluate_on_stop=evaluate_on_stop)[0]

    def write_config(self) -> None:
        """``OUT/config.json``: the resolved train and algorithm configs and the env (atomic)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.out_dir / "config.json") as tmp:
            tmp.write_text(
                json.dumps(
                    {
                        "train": config_to_dict(self.config),
                        "algo": config_to_dict(self.algo_config),
                        "env_id": self.env_id,
                    },
                    indent=2,
                )
            )

    def save(self) -> Path:
        data = checkpoint_bytes(
            self.algorithm,
            step=self.step,
            train_config=self.config,
            normalizer=self.normalizer,
            env_id=self.env_id,
            ref_min_score=self.ref_min_score,
            ref_max_score=self.ref_max_score,
        )
        path = save_checkpoint(checkpoint_path(self.ckpt_dir, self.step), data)
        keep = self.config.keep_checkpoints
        if keep:
            for _, old in list_checkpoints(self.ckpt_dir)[:-keep]:
                old.unlink(missing_ok=True)
        for cb in self.callbacks:
            cb.on_checkpoint(self.step, path)
        return path

    def run_evaluations(self) -> list[EvalReport]:
        """The protocol's in-process evaluations at the current step."""
        cfg = self.config
        plan = evaluation_plan(cfg, self.step)
        policy = self.policy()
        reports: list[EvalReport] = []
        if plan.episodes:
            for sigma in (0.0, *plan.noise_sigmas):  # clean returns, then each noisy-state test
                reports.append(
                    evaluate_returns(
                        policy,
                        self.env_id,
                        plan.episodes,
                        plan.seed,
                        self.ref_min_score,
                        self.ref_max_score,
                        step=self.step,
                        noise_sigma=sigma,
                    )
                )
        samples = []
        gamma = float(self.algo_config.gamma)
        if plan.mc_states:
            samples += monte_carlo_values(policy, self.env_id, gamma, range(plan.mc_states), plan.seed)
        if plan.mc_dataset_states and self.dataset.qpos is not None and self.dataset.qvel is not None:
            rows = plan.dataset_rows(len(self.dataset))
            samples += monte_carlo_values(
                policy, self.env_id, gamma, rows, plan.seed, (self.dataset.qpos, self.dataset.qvel)
            )
        if samples:
            reports.append(value_report(self.step, samples))
        with (self.out_dir / "evals.jsonl").open("a") as fh:
            for r in reports:
                fh.write(json.dumps(_report_dict(r)) + "\n")
        self.evaluations.extend(reports)
        for r in reports:
            for cb in self.callbacks:
                cb.on_eval(self.step, r)
        return reports


class _OneSeed:
    """The steps of one seed: its own algorithm on its own buffer, exactly as trained alone."""

    def __init__(self, trainer: Trainer) -> None:
        self.algorithm, self.buffer = trainer.algorithm, trainer.buffer

    def step(self) -> dict[str, torch.Tensor]:
        return self.algorithm.update(self.buffer.sample(self.algorithm.config.batch_size, self.algorithm.generator))

    @staticmethod
    def means(sums: dict[str, torch.Tensor], counts: dict[str, int]) -> list[dict[str, float]]:
        return [{k: float(sums[k]) / counts[k] for k in sums}]  # the one sync per window

    def export(self) -> None:
        """The seed's ``Algorithm`` is the one stepped: nothing to write back."""


class _StackedSeeds:
    """The steps of S seeds taken together (``StackedAlgorithm``), on the first seed's buffer."""

    def __init__(self, trainers: Sequence[Trainer]) -> None:
        from a2pr_core.stacked import StackedAlgorithm

        self.stacked = StackedAlgorithm([t.algorithm for t in trainers])
        self.buffer = trainers[0].buffer

    def step(self) -> dict[str, torch.Tensor]:
        return self.stacked.update(self.stacked.sample(self.buffer))

    def means(self, sums: dict[str, torch.Tensor], counts: dict[str, int]) -> list[dict[str, float]]:
        per_seed = {k: (v / counts[k]).tolist() for k, v in sums.items()}  # the one sync per window
        return [{k: float(v[i]) for k, v in per_seed.items()} for i in range(len(self.stacked.algorithms))]

    def export(self) -> None:
        self.stacked.export()


class SeedLoop:
    """The one training loop, over N seed slots (``Trainer``s of one config, one seed each, at
    the same step): ``Trainer.run`` is N=1, ``MultiSeedTrainer.run`` (``a2pr train --seeds``,
    stacked suites) N>1. One seed is stepped on its own algorithm; several are stepped together
    (``StackedAlgorithm``) and written back into each slot's algorithm before every checkpoint
    and evaluation. The schedule, the metrics window, the checkpoints, the evaluations, the stop
    and the progress bar are the same code for every N, and each slot writes the files of a
    single-seed run (config.json, metrics.jsonl, evals.jsonl, checkpoints/)."""

    def __init__(self, trainers: Sequence[Trainer]) -> None:
        self.trainers = list(trainers)
        if not self.trainers:
            raise ValueError("trainers: expected at least one seed slot")
        steps = {t.step for t in self.trainers}
        if len(steps) != 1:
            raise ValueError(f"seed slots at different steps {[t.step for t in self.trainers]}")
        self.step = self.trainers[0].step
        self.steps: _OneSeed | _StackedSeeds = (
            _OneSeed(self.trainers[0]) if len(self.trainers) == 1 else _StackedSeeds(self.trainers)
        )
        self._last_rate: float | None = None

    def run(
        self,
        stop_event: threading.Event | None = None,
        progress: bool = False,
        evaluate_on_stop: Callable[[], bool] | None = None,
    ) -> list[TrainResult]:
        """Train to the config's steps, or until ``stop_event``: then checkpoint at the step
        reached and, when ``evaluate_on_stop()`` says so (a stop asked for, not a shutdown),
        evaluate that checkpoint as the run's last one (slots that evaluate in process)."""
        cfg = self.trainers[0].config
        n = len(self.trainers)
        for t in self.trainers:
            t.write_config()
        bar = None
        if progress:
            from tqdm import tqdm

            desc = f"{cfg.algo} {cfg.task}" + (
                f" seeds {','.join(str(t.config.seed) for t in self.trainers)}" if n > 1 else ""
            )
            bar = tqdm(total=cfg.steps, initial=self.step, unit="step", dynamic_ncols=True, desc=desc)
        window = MetricsWindow(self.step)
        last_ckpt: list[Path | None] = [None] * n
        stopped = False
        evaluated_at = -1
        files = [(t.out_dir / "metrics.jsonl").open("a") for t in self.trainers]
        try:
            while self.step < cfg.steps:
                if stop_event is not None and stop_event.is_set():
                    stopped = True
                    break
                with flushing_denormals(cfg.flush_denormal):
                    out = self.steps.step()
                window.add(out)
                self.step += 1
                for t in self.trainers:
                    t.step = self.step
                if bar is not None:
                    bar.update(1)
                final = self.step == cfg.steps
                if self.step % cfg.log_every == 0 or final:
                    sums, counts, rate = window.close(self.step)
                    for t, fh, metrics in zip(self.trainers, files, self.steps.means(sums, counts)):
                        metrics["steps_per_second"] = rate
                        fh.write(json.dumps({"step": self.step, **metrics}) + "\n")
                        fh.flush()
                        for cb in t.callbacks:
                            cb.on_metrics(self.step, metrics)
                    self._last_rate = rate
                    if bar is not None:
                        bar.set_postfix(self._postfix(), refresh=False)
                checkpoint = self.step % cfg.checkpoint_every == 0 or final
                evaluate = evaluation_plan(cfg, self.step).due(final) and any(t.evaluate for t in self.trainers)
                if checkpoint or evaluate:
                    self.steps.export()
                if checkpoint:
                    last_ckpt = [t.save() for t in self.trainers]
                if evaluate:
                    evaluated_at = self.step
                    for t in self.trainers:
                        if t.evaluate:
                            t.run_evaluations()
                    if bar is not None:
                        bar.set_postfix(self._postfix(), refresh=True)
            if stopped:
                self.steps.export()
                for i, t in enumerate(self.trainers):
                    ckpts = list_checkpoints(t.ckpt_dir)
                    if last_ckpt[i] is None or not ckpts or ckpts[-1][0] != self.step:
                        last_ckpt[i] = t.save()
                if evaluate_on_stop is not None and evaluated_at != self.step and evaluate_on_stop():
                    for t in self.trainers:
                        if t.evaluate:
                            t.run_evaluations()
        finally:
            for fh in files:
                fh.close()
            if bar is not None:
                bar.close()
        results = []
        for i, t in enumerate(self.trainers):
            path = last_ckpt[i]
            if path is None and list_checkpoints(t.ckpt_dir):
                path = list_checkpoints(t.ckpt_dir)[-1][1]
            results.append(TrainResult(self.step, stopped, path, list(t.evaluations)))
        return results

    def _postfix(self) -> dict[str, str]:
        """steps/s (and seed-steps/s for N>1), the latest score and Q error (the mean over seeds)."""
        post: dict[str, str] = {}
        if self._last_rate is not None:
            post["steps/s"] = f"{self._last_rate:.1f}"
            if len(self.trainers) > 1:
                post["seed-steps/s"] = f"{self._last_rate * len(self.trainers):.1f}"
        for key, kind, metric in (
            ("score", EvalKind.RETURNS, "normalized_score"),
            ("Q err", EvalKind.VALUE, "value_error_mean"),
        ):
            latest = [
                rs[-1].metrics[metric] for t in self.trainers if (rs := [r for r in t.evaluations if r.kind == kind])
            ]
            if latest:
                post[key] = f"{sum(latest) / len(latest):.1f}"
        return post


def _report_dict(r: EvalReport) -> dict[str, Any]:
    def clean(x: float) -> float | None:
        return None if isinstance(x, float) and not math.isfinite(x) else x

    return {
        "step": r.step,
        "kind": r.kind,
        "metrics": {k: clean(v) for k, v in r.metrics.items()},
        "noise_sigma": r.noise_sigma,
        "details": r.details,
    }


def drop_records_after(path: Path, step: int) -> None:
    """Rewrite the JSON-lines file ``path`` (atomically) without its records past ``step`` and
    without a torn line: a run resumed from the checkpoint at ``step`` writes those steps again,
    and each step must be there once. A file that needs no change is left alone."""
    if not path.exists():
        return
    lines = path.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a torn last line from a crash
        if isinstance(rec, dict) and isinstance(rec.get("step"), int) and rec["step"] <= step:
            keep.append(line)
    if len(keep) == len(lines):
        return
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{line}\n" for line in keep))
    log.info("%s: dropped %d record(s) past step %d (they are trained again)", path, len(lines) - len(keep), step)
