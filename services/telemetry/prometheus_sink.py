"""Prometheus metrics of the learner, on a dedicated ``CollectorRegistry`` per server.

``LearnerMetrics`` owns the metric families; ``PrometheusSink`` is one run's view of them
(labels ``run``, ``algorithm``, ``task``, plus ``loss`` or ``sigma`` where they apply; never a
step). ``MetricsServer`` serves ``/metrics`` over HTTP on 127.0.0.1 unless told otherwise.

A run's series are retired (removed from ``/metrics``) by ``PrometheusSink.retire``, which the
learner calls some time after the run ends (docs/reliability.md, "Series of finished runs"), so
the number of series stays bounded however many runs one learner trains. A retired sink
ignores what it is told. The learner-wide series (``a2pr_learner_*``, stream bytes) stay.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server
from prometheus_client.metrics import MetricWrapperBase

from services.records import CheckpointInfo, EvalKind, EvalResult, TrainingProgress

RUN_LABELS = ("run", "algorithm", "task")
LATENCY_BUCKETS = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800, float("inf"))


def is_loss(name: str) -> bool:
    """Whether a training metric is a loss (goes to ``a2pr_train_loss``): its name ends in ``_loss``."""
    return name.endswith("_loss")


class LearnerMetrics:
    """The learner's metric families, registered on ``registry``."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.steps = Counter("a2pr_train_steps", "Gradient steps trained.", RUN_LABELS, registry=r)
        self.steps_per_second = Gauge(
            "a2pr_train_steps_per_second", "Gradient steps per second over the last interval.", RUN_LABELS, registry=r
        )
        self.loss = Gauge(
            "a2pr_train_loss",
            "Latest training loss by name (metrics whose name ends in _loss).",
            (*RUN_LABELS, "loss"),
            registry=r,
        )
        self.train_metric = Gauge(
            "a2pr_train_metric",
            "Latest training scalar that is not a loss (lmbda, positive_adv_frac, ...) by name.",
            (*RUN_LABELS, "metric"),
            registry=r,
        )
        self.normalized_score = Gauge(
            "a2pr_eval_normalized_score",
            "D4RL-normalized score of the latest evaluated checkpoint.",
            RUN_LABELS,
            registry=r,
        )
        self.q_estimate = Gauge(
            "a2pr_eval_q_estimate",
            "Mean critic estimate Q(s, pi(s)) at the latest value evaluation.",
            RUN_LABELS,
            registry=r,
        )
        self.mc_true_value = Gauge(
            "a2pr_eval_mc_true_value",
            "Mean Monte-Carlo discounted return at the latest value evaluation.",
            RUN_LABELS,
            registry=r,
        )
        self.value_error = Gauge(
            "a2pr_eval_value_error",
            "Mean value-estimation error (estimate - true) at the latest value evaluation.",
            RUN_LABELS,
            registry=r,
        )
        self.abs_value_error = Gauge(
            "a2pr_eval_abs_value_error",
            "Mean absolute value-estimation error mean(|estimate - true|) over the states of the latest value "
            "evaluation (the paper's figure; |value_error| when the evaluator gave no per-state figure).",
            RUN_LABELS,
            registry=r,
        )
        self.noisy_score = Gauge(
            "a2pr_eval_noisy_normalized_score",
            "Normalized score under Gaussian observation noise of std sigma.",
            (*RUN_LABELS, "sigma"),
            registry=r,
        )
        self.latency = Histogram(
            "a2pr_eval_latency_seconds",
            "Seconds from a checkpoint being written to its result being reported.",
            RUN_LABELS,
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.episodes = Counter(
            "a2pr_eval_episodes", "Evaluation episodes reported by evaluators.", RUN_LABELS, registry=r
        )
        self.skipped = Counter(
            "a2pr_eval_skipped_checkpoints", "Checkpoints evaluators passed over.", RUN_LABELS, registry=r
        )
        self.checkpoints = Counter("a2pr_checkpoints_written", "Checkpoint files written.", RUN_LABELS, registry=r)
        self.active_runs = Gauge("a2pr_learner_active_runs", "Runs training now.", registry=r)
        self.stream_bytes = Counter(
            "a2pr_checkpoint_stream_bytes", "Checkpoint bytes sent to stream consumers.", registry=r
        )
        self.watchers = Gauge("a2pr_learner_watchers", "Open WatchRun and StreamCheckpoints streams.", registry=r)

    def sink(self, run_id: str, algorithm: str, task: str) -> PrometheusSink:
        return PrometheusSink(self, run_id, algorithm, task)


class PrometheusSink:
    """One run's metrics."""

    def __init__(self, metrics: LearnerMetrics, run_id: str, algorithm: str, task: str) -> None:
        self.m = metrics
        self.labels = {"run": run_id, "algorithm": algorithm, "task": task}
        # Counters exist at 0 from the start, so rate()/increase() see their first increment.
        for counter in (metrics.steps, metrics.checkpoints, metrics.skipped):
            counter.labels(**self.labels)
        self._last_step: int | None = None
        self._written_at: dict[int, float] = {}
        self._lock = threading.Lock()
        # Every series of this run: (family, the values of its labels after RUN_LABELS).
        self._series: set[tuple[MetricWrapperBase, tuple[str, ...]]] = {
            (counter, ()) for counter in (metrics.steps, metrics.checkpoints, metrics.skipped)
        }
        self.retired = False

    def _child(self, family: MetricWrapperBase, *extra: str) -> Any:
        """The run's series of ``family`` (with ``extra`` label values), remembered for retire()."""
        with self._lock:
            self._series.add((family, extra))
        return family.labels(*self.labels.values(), *extra)

    def retire(self) -> None:
        """Remove every series of this run from /metrics; later updates are ignored."""
        with self._lock:
            self.retired = True
            series, self._series = self._series, set()
        for family, extra in series:
            try:
                family.remove(*self.labels.values(), *extra)
            except KeyError:  # never set
                pass

    def on_metrics(self, progress: TrainingProgress) -> None:
        if self.retired:
            return
        with self._lock:
            delta = progress.step - self._last_step if self._last_step is not None else 0
            self._last_step = progress.step
        if delta > 0:
            self._child(self.m.steps).inc(delta)
        self._child(self.m.steps_per_second).set(progress.steps_per_second)
        for name, value in progress.metrics.items():
            if is_loss(name):
                self._child(self.m.loss, name).set(value)
            else:
                self._child(self.m.train_metric, name).set(value)

    def start_counting_at(self, step: int) -> None:
        """Steps before ``step`` were trained earlier (a resumed run) and are not counted."""
        with self._lock:
            self._last_step = step

    def on_checkpoint(self, info: CheckpointInfo) -> None:
        if self.retired:
            return
        with self._lock:
            self._written_at[info.step] = info.written_at
        self._child(self.m.checkpoints).inc()

    def checkpoint_written_at(self, step: int, written_at: float) -> None:
        """Tell the sink when a checkpoint it did not see being written was written."""
        with self._lock:
            self._written_at.setdefault(step, written_at)

    def on_eval(self, result: EvalResult) -> None:
        if self.retired:
            return
        if result.kind is EvalKind.RETURNS and result.normalized_score is not None:
            self._child(self.m.normalized_score).set(result.normalized_score)
        elif result.kind is EvalKind.VALUE:
            if result.q_estimate_mean is not None:
                self._child(self.m.q_estimate).set(result.q_estimate_mean)
            if result.mc_true_mean is not None:
                self._child(self.m.mc_true_value).set(result.mc_true_mean)
            if result.value_error_mean is not None:
                self._child(self.m.value_error).set(result.value_error_mean)
            absolute = result.extra.get("value_abs_error_mean")
            if absolute is None and result.value_error_mean is not None:
                absolute = abs(result.value_error_mean)
            if absolute is not None:
                self._child(self.m.abs_value_error).set(absolute)
        elif result.kind is EvalKind.NOISY and result.normalized_score is not None:
            self._child(self.m.noisy_score, f"{result.noise_sigma:g}").set(result.normalized_score)
        if result.kind is not EvalKind.VALUE and result.episodes > 0:
            self._child(self.m.episodes).inc(result.episodes)
        with self._lock:
            written = self._written_at.get(result.step)
        if written is not None:
            self._child(self.m.latency).observe(max(0.0, time.time() - written))

    def on_skipped(self, steps: Sequence[int]) -> None:
        if steps and not self.retired:
            self._child(self.m.skipped).inc(len(steps))

    def close(self) -> None:
        """The run's telemetry is closed (it ended and lingered, or the learner stops): retired."""
        self.retire()


class MetricsServer:
    """``/metrics`` of one registry over HTTP (prometheus-client's server, in a daemon thread)."""

    def __init__(self, registry: CollectorRegistry, host: str = "127.0.0.1", port: int = 9101) -> None:
        self._httpd, self._thread = start_http_server(port, addr=host, registry=registry)
        self.host = host
        self.port = int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)
