"""The evaluator process: follow the learner's runs, evaluate their checkpoints on the Ray
pool, report the results back.

One follower thread per run reads its checkpoint stream (``StreamCheckpoints`` with
``latest_only``) into a one-slot mailbox; the main loop takes the waiting checkpoint that
arrived first, evaluates it on the pool and reports it (``ReportEvaluation``).

- Skip policy: a mailbox holds one checkpoint. A newer one replaces a waiting one, which is
  recorded as skipped (as are the steps the learner itself passed over); the run's final
  checkpoint is the last of its stream, so it is never replaced and always evaluated.
  Checkpoints off the evaluation schedule (``step % eval_every != 0`` and not final) are
  ignored, not skipped. A final checkpoint (``final``: the run's last step, or the one a
  stopped run wrote) whose evaluation fails is reported skipped, so the run's WatchRun
  streams, which wait for its final results, end.
- Idempotency: when it starts following a run, the evaluator reads what the learner has
  recorded (``WatchRun`` with history) and evaluates only the kinds that are missing; the
  learner itself records a result once per (run, step, kind, sigma).
- Reconnects: a failed stream or call is retried with exponential backoff (0.5 s to 10 s);
  streams resume after the last step seen; unreported results wait and are sent again.

What the driver knows of each followed run (``RunFollow``, its mailbox slot ``Waiting``, the
plan of its checkpoints, its dataset states) is in ``services.evaluator.follow``.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from a2pr_core.checkpoint import CheckpointError, read_checkpoint_meta
from a2pr_core.evaluation import evaluation_plan
from services.evaluator.actors import NOISY, RETURNS, VALUE
from services.evaluator.follow import (
    LearnerAPI,
    RunFollow,
    Waiting,
    grpc_code,
    grpc_details,
    load_dataset_states,
    plan_from_meta,
    plan_keys,
)
from services.evaluator.metrics import EvaluatorMetrics, sigma_label
from services.evaluator.pool import EvalPlan, EvaluatorPool, init_ray
from services.records import (
    CheckpointBlob,
    EvalKind,
    RunInfo,
    RunState,
    eval_result_from_report,
    sigma_key,
)

log = logging.getLogger(__name__)

ACTIVE_STATES = (RunState.PENDING, RunState.RUNNING, RunState.STOPPING)
BACKOFF_MIN_S = 0.5
BACKOFF_MAX_S = 10.0
# Results and skipped steps per ReportEvaluation call (the learner takes up to 1,000 results).
REPORT_BATCH = 500


class EvaluatorDriver:
    """Follows runs on one learner and evaluates their checkpoints on one pool."""

    def __init__(
        self,
        client: LearnerAPI,
        pool: EvaluatorPool,
        metrics: EvaluatorMetrics | None = None,
        runs: Sequence[str] | None = None,
        discover_s: float = 1.0,
        history_s: float = 1.5,
        max_steps: int | None = None,
        data_dir: str | os.PathLike[str] | None = None,
        name: str | None = None,
    ) -> None:
        self.client = client
        self.pool = pool
        self.metrics = metrics or EvaluatorMetrics()
        self.only_runs = list(runs) if runs else None
        self.discover_s = discover_s
        self.history_s = history_s
        self.max_steps = max_steps
        self.data_dir = data_dir
        self.name = name or f"ray-evaluator@{socket.gethostname()}:{os.getpid()}"
        self.stop_event = threading.Event()
        self._cond = threading.Condition()
        self.follows: dict[str, RunFollow] = {}
        self._done_runs: set[str] = set()
        self._last_discover = 0.0
        self._discover_backoff = BACKOFF_MIN_S
        self._report_retry_at = 0.0
        self._report_backoff = BACKOFF_MIN_S
        self._busy = False
        self.metrics_url: str | None = None
        self.metrics.pool_size.set(pool.ready_count)

    # --------------------------------------------------------------------------- discovery

    def discover(self) -> None:
        """Start following every active run (or the runs asked for) not followed yet, and ended
        runs whose last checkpoint still lacks results."""
        runs = self.client.list()
        for run in runs:
            if self.only_runs is not None and run.run_id not in self.only_runs:
                continue
            follow = self.follows.get(run.run_id)
            if follow is not None and follow.thread is not None and follow.thread.is_alive():
                continue
            if follow is not None and follow.stream_done and run.state not in ACTIVE_STATES:
                continue  # followed to its end
            if follow is None and run.state not in ACTIVE_STATES and not self._needs_final(run):
                continue
            self._follow(run, follow)
        self.metrics.followed_runs.set(sum(1 for f in self.follows.values() if f.thread and f.thread.is_alive()))

    @staticmethod
    def _expected_kinds(run: RunInfo) -> set[tuple[str, float]]:
        """(kind, sigma_key) the protocol asks of each checkpoint of ``run`` (from its config)."""
        return set(plan_keys(evaluation_plan(run.train_config, run.last_checkpoint_step)))

    def _needs_final(self, run: RunInfo) -> bool:
        if run.last_checkpoint_step < 0:
            return False
        latest = {(r.kind.value, sigma_key(r.kind, r.noise_sigma)): r.step for r in run.latest_evaluations}
        return any(latest.get(k, -1) < run.last_checkpoint_step for k in self._expected_kinds(run))

    def _follow(self, run: RunInfo, follow: RunFollow | None) -> None:
        if follow is None:
            follow = RunFollow(run.run_id, run.spec.algorithm, run.spec.task)
            # A run with no recorded result has no history to read (a new run: no delay).
            follow.recorded = self._recorded(run.run_id) if run.latest_evaluations else set()
            want = self._expected_kinds(run)
            by_step: dict[int, set[tuple[str, float]]] = {}
            for step, kind, sigma in follow.recorded:
                by_step.setdefault(step, set()).add((kind, sigma))
            # Resume after the newest checkpoint with every kind recorded (a partly evaluated
            # one is streamed again and only its missing kinds are evaluated).
            done_steps = [step for step, kinds in by_step.items() if want <= kinds]
            follow.next_step = max(done_steps) + 1 if done_steps else 0
            self.follows[run.run_id] = follow
        follow.stream_done = False
        log.info(
            "following run %s (%s on %s) from step %d", run.run_id, follow.algorithm, follow.task, follow.next_step
        )
        # Counters exist at 0 from the start, so rate()/increase() see their first increment.
        for counter in (self.metrics.skipped, self.metrics.errors, self.metrics.retries):
            counter.labels(*follow.labels)
        follow.thread = threading.Thread(
            target=self._follow_stream, args=(follow,), name=f"follow-{run.run_id}", daemon=True
        )
        follow.thread.start()

    def _recorded(self, run_id: str) -> set[tuple[int, str, float]]:
        """What the learner has recorded for the run: its history, read for ``history_s``."""
        out: set[tuple[int, str, float]] = set()
        try:
            for event in self.client.watch(run_id, include_history=True, timeout=self.history_s):
                r = getattr(event, "evaluation", None)
                if r is not None:
                    out.add(r.key)
        except Exception as exc:  # DEADLINE_EXCEEDED ends the read; anything else: start empty
            if grpc_code(exc) != "DEADLINE_EXCEEDED":
                log.warning(
                    "run %s: could not read recorded evaluations (%s); the learner drops duplicates",
                    run_id,
                    grpc_code(exc) or exc,
                )
        return out

    # ---------------------------------------------------------------------------- streams

    def _follow_stream(self, follow: RunFollow) -> None:
        backoff = BACKOFF_MIN_S
        while not self.stop_event.is_set():
            try:
                for blob in self.client.stream_checkpoints(follow.run_id, from_step=follow.next_step, latest_only=True):
                    backoff = BACKOFF_MIN_S
                    self.offer(follow, blob)
                    follow.next_step = blob.step + 1
                    if self.stop_event.is_set():
                        return
                follow.stream_done = True
                log.info("run %s: checkpoint stream ended after step %d", follow.run_id, follow.next_step - 1)
                return
            except Exception as exc:
                if self.stop_event.is_set():
                    return
                code = grpc_code(exc)
                if code in ("NOT_FOUND", "INVALID_ARGUMENT", "PERMISSION_DENIED"):
                    log.error(
                        "run %s: checkpoint stream refused (%s: %s); not following it",
                        follow.run_id,
                        code,
                        grpc_details(exc),
                    )
                    follow.stream_done = True
                    return
                self.metrics.reconnects.inc()
                log.warning(
                    "run %s: checkpoint stream broke (%s); reconnecting in %.1f s from step %d",
                    follow.run_id,
                    code or type(exc).__name__,
                    backoff,
                    follow.next_step,
                )
                self.stop_event.wait(backoff)
                backoff = min(backoff * 2, BACKOFF_MAX_S)

    def offer(self, follow: RunFollow, blob: CheckpointBlob) -> None:
        """A checkpoint arrived: put it in the run's mailbox (skip policy, see the module)."""
        try:
            meta = read_checkpoint_meta(blob.data)
        except CheckpointError as exc:
            log.error("run %s step %d: unreadable checkpoint (%s)", follow.run_id, blob.step, exc)
            self.metrics.errors.labels(*follow.labels).inc()
            return
        follow.algorithm = follow.algorithm or str(meta.get("algo", ""))
        follow.task = follow.task or str(meta.get("task", ""))
        # The schedule is the plan's, read from the checkpoint's train config as the learner reads its own.
        skipped = [
            s for s in blob.skipped_steps if plan_from_meta(meta, s).due(False) and not self._done(follow, s, meta)
        ]
        if not plan_from_meta(meta, blob.step).due(blob.final) or self._done(follow, blob.step, meta):
            self._note_skipped(follow, skipped)
            return
        with self._cond:
            old = follow.waiting
            if old is not None:
                skipped.append(old.blob.step)
            follow.waiting = Waiting(blob, meta, time.time())
            self._note_skipped(follow, skipped)
            self._cond.notify_all()

    def _note_skipped(self, follow: RunFollow, steps: Sequence[int]) -> None:
        if not steps:
            return
        with self._cond:
            follow.skipped.extend(steps)
            follow.skipped_all.extend(steps)
        self.metrics.skipped.labels(*follow.labels).inc(len(steps))
        log.info("run %s: skipping checkpoints %s to catch up", follow.run_id, list(steps))

    def _missing(self, follow: RunFollow, step: int, meta: dict[str, Any]) -> list[tuple[str, float]]:
        plan = plan_from_meta(meta, step)
        return [(k.value, s) for k, s in plan.kinds() if (step, k.value, sigma_key(k, s)) not in follow.recorded]

    def _done(self, follow: RunFollow, step: int, meta: dict[str, Any]) -> bool:
        return not self._missing(follow, step, meta)

    # ------------------------------------------------------------------------- evaluation

    def _take(self, timeout: float) -> tuple[RunFollow, Waiting] | None:
        with self._cond:
            ready = [f for f in self.follows.values() if f.waiting is not None]
            if not ready:
                self._cond.wait(timeout)
                ready = [f for f in self.follows.values() if f.waiting is not None]
            if not ready:
                return None
            follow = min(ready, key=lambda f: f.waiting.received_at)  # type: ignore[union-attr]  # ready holds only follows whose waiting is set
            waiting, follow.waiting = follow.waiting, None
            assert waiting is not None
            self._busy = True
            return follow, waiting

    def _dataset_states(self, follow: RunFollow, meta: dict[str, Any], step: int) -> dict[int, Any] | None:
        return load_dataset_states(follow, meta, step, self.data_dir)

    def evaluate(self, follow: RunFollow, waiting: Waiting) -> None:
        """Evaluate one checkpoint's missing kinds and report them."""
        blob, meta = waiting.blob, waiting.meta
        missing = self._missing(follow, blob.step, meta)
        if not missing:
            return
        base = plan_from_meta(meta, blob.step)
        kinds = {k for k, _ in missing}
        plan = EvalPlan(
            episodes=base.episodes if kinds & {RETURNS, NOISY} else 0,
            mc_states=base.mc_states if VALUE in kinds else 0,
            noise_sigmas=tuple(s for k, s in missing if k == NOISY),
            dataset_states=self._dataset_states(follow, meta, blob.step) if VALUE in kinds else None,
            seed=base.seed,
            max_steps=self.max_steps,
            returns=RETURNS in kinds,
        )
        labels = follow.labels
        try:
            out = self.pool.evaluate(follow.run_id, blob.data, plan, step=blob.step)
        except Exception as exc:  # e.g. Ray itself failing; keep the driver alive
            log.exception("run %s step %d: evaluation failed: %s", follow.run_id, blob.step, exc)
            self.metrics.errors.labels(*labels).inc()
            if blob.final:  # the run's watchers wait for its final checkpoint: record it skipped
                self._note_skipped(follow, [blob.step])
                self.flush(force=True)
            return
        self.metrics.errors.labels(*labels).inc(out.errors)
        self.metrics.retries.labels(*labels).inc(out.retries)
        self.metrics.actor_restarts.inc(out.actors_replaced)
        self.metrics.pool_size.set(self.pool.ready_count)  # a replacement Ray has not scheduled is not counted
        for kind, sigma in out.failed:
            self.metrics.failed.labels(*labels, kind, sigma_label(kind, sigma)).inc()
        self.metrics.env_steps.labels(*labels).inc(out.env_steps)
        self.metrics.evaluation_seconds.labels(*labels).observe(out.seconds)
        if out.seconds > 0:
            self.metrics.episodes_per_second.labels(*labels).set(out.episodes / out.seconds)
            self.metrics.env_steps_per_second.labels(*labels).set(out.env_steps / out.seconds)
        written_at = blob.info.written_at if blob.info is not None and blob.info.written_at else waiting.received_at
        results = []
        for report in out.reports:
            if (report.kind, report.noise_sigma) not in missing:
                continue
            count = report.metrics.get("states" if report.kind == VALUE else "episodes", 0.0)
            self.metrics.episodes.labels(*labels, report.kind, sigma_label(report.kind, report.noise_sigma)).inc(count)
            seconds = out.kind_seconds.get((report.kind, report.noise_sigma), out.seconds)
            results.append((eval_result_from_report(report, self.name, seconds), written_at))
        follow.evaluated.append(blob.step)
        if blob.final and not results:  # every kind failed: the final checkpoint is recorded skipped
            self._note_skipped(follow, [blob.step])
        log.info(
            "run %s step %d: %s in %.2f s (%d episodes/rollouts, %d env steps)",
            follow.run_id,
            blob.step,
            ", ".join(_summary(r) for r in out.reports) or "nothing",
            out.seconds,
            out.episodes,
            out.env_steps,
        )
        with self._cond:
            follow.unreported.extend(results)
        self.flush(force=True)

    def flush(self, force: bool = False) -> None:
        """Report results and skipped steps that are waiting; on failure retry later with backoff."""
        now = time.monotonic()
        if not force and now < self._report_retry_at:
            return
        for follow in list(self.follows.values()):
            with self._cond:
                results = list(follow.unreported[:REPORT_BATCH])
                skipped = list(follow.skipped[:REPORT_BATCH])
            if not results and not skipped:
                continue
            try:
                recorded, duplicates = self.client.report(
                    follow.run_id, [r for r, _ in results], skipped_steps=skipped, evaluator=self.name
                )
            except Exception as exc:
                if grpc_code(exc) in ("INVALID_ARGUMENT", "NOT_FOUND"):
                    # Retrying cannot help: drop the batch (a learner without the run, or a
                    # result it refuses), say so, and go on with the rest.
                    log.error(
                        "run %s: the learner refused %d results and %d skipped steps (%s: %s); dropping them",
                        follow.run_id,
                        len(results),
                        len(skipped),
                        grpc_code(exc),
                        grpc_details(exc),
                    )
                    self.metrics.errors.labels(*follow.labels).inc()
                    with self._cond:
                        follow.unreported = follow.unreported[len(results) :]
                        follow.skipped = follow.skipped[len(skipped) :]
                    continue
                self._report_retry_at = now + self._report_backoff
                log.warning(
                    "run %s: reporting %d results failed (%s); retrying in %.1f s",
                    follow.run_id,
                    len(results),
                    grpc_code(exc) or exc,
                    self._report_backoff,
                )
                self._report_backoff = min(self._report_backoff * 2, BACKOFF_MAX_S)
                self.metrics.reconnects.inc()
                return
            self._report_backoff = BACKOFF_MIN_S
            reported_at = time.time()
            with self._cond:
                follow.unreported = follow.unreported[len(results) :]
                follow.skipped = follow.skipped[len(skipped) :]
                for result, written_at in results:
                    follow.recorded.add(result.key)
                    labels = (*follow.labels, result.kind.value, sigma_label(result.kind.value, result.noise_sigma))
                    self.metrics.results.labels(*labels).inc()
                    latency = max(0.0, reported_at - written_at)
                    self.metrics.latency.labels(*labels).observe(latency)
                    follow.latencies.append((result.step, result.kind.value, result.noise_sigma, latency))
                    del follow.latencies[:-1000]
            if duplicates:
                log.info("run %s: %d of %d results were already recorded", follow.run_id, duplicates, len(results))

    # ------------------------------------------------------------------------------ loop

    def step(self, timeout: float = 0.5) -> bool:
        """One turn of the main loop; True if a checkpoint was evaluated."""
        now = time.monotonic()
        if now - self._last_discover >= self._discover_backoff_s():
            self._last_discover = now
            try:
                self.discover()
                self._discover_backoff = BACKOFF_MIN_S
            except Exception as exc:
                self.metrics.reconnects.inc()
                log.warning(
                    "listing runs failed (%s); retrying in %.1f s", grpc_code(exc) or exc, self._discover_backoff
                )
                self._discover_backoff = min(self._discover_backoff * 2, BACKOFF_MAX_S)
        self.flush()
        taken = self._take(timeout)
        if taken is None:
            return False
        try:
            self.evaluate(*taken)
        finally:
            with self._cond:
                self._busy = False
        return True

    def _discover_backoff_s(self) -> float:
        return max(self.discover_s, self._discover_backoff)

    def idle(self) -> bool:
        """No checkpoint waiting, nothing unreported, every followed stream ended."""
        with self._cond:
            return not self._busy and all(
                f.waiting is None and not f.unreported and not f.skipped and f.stream_done
                for f in self.follows.values()
            )

    def run(self, stop_event: threading.Event | None = None) -> None:
        """Loop until ``stop_event`` (or ``self.stop_event``) is set."""
        stop = stop_event or self.stop_event
        try:
            while not stop.is_set():
                self.step()
        finally:
            self.stop_event.set()
            with self._cond:
                self._cond.notify_all()
            try:
                self.flush(force=True)
            except Exception:
                pass

    def close(self) -> None:
        self.stop_event.set()
        for follow in self.follows.values():
            if follow.thread is not None:
                follow.thread.join(timeout=5)


def _summary(r: Any) -> str:
    m = r.metrics
    if r.kind == EvalKind.VALUE:
        return f"value error {m['value_error_mean']:+.2f}"
    if r.kind == EvalKind.NOISY:
        return f"noisy({r.noise_sigma:g}) score {m['normalized_score']:.1f}"
    return f"score {m['normalized_score']:.1f}"


def run_evaluator(
    learner_address: str,
    ray_address: str | None = None,
    num_actors: int = 2,
    metrics_port: int | None = None,
    stop_event: threading.Event | None = None,
    runs: list[str] | None = None,
    metrics_host: str = "127.0.0.1",
    max_steps: int | None = None,
    data_dir: str | os.PathLike[str] | None = None,
    ray_temp_dir: str | None = None,
    on_ready: Callable[[EvaluatorDriver], None] | None = None,
    pool: EvaluatorPool | None = None,
    ready_timeout: float = 120.0,
) -> None:
    """Run the evaluator until ``stop_event`` is set (or forever): follow the runs on the learner
    at ``learner_address`` (all active runs, or ``runs``), evaluate their checkpoints on
    ``num_actors`` Ray actors (local Ray with that many CPUs unless ``ray_address``), and serve
    ``/metrics`` on ``metrics_port`` (None: no endpoint; 0: a free port). ``on_ready`` gets the
    driver once it starts following (tests read ``driver.metrics_url`` there). ``pool``: use this
    pool (and its Ray) instead of starting one; it is left open. Actors not up within
    ``ready_timeout`` seconds (a loaded machine: each imports torch and MuJoCo) do not stop the
    evaluator: it follows the learner at once and they join the pool when they answer."""
    import ray

    from services.learner.client import LearnerClient
    from services.telemetry.prometheus_sink import MetricsServer

    own_pool = pool is None
    started_ray = own_pool and not ray.is_initialized()
    if pool is None:
        init_ray(ray_address, num_cpus=None if ray_address else num_actors, temp_dir=ray_temp_dir)
        pool = EvaluatorPool(num_actors)
    metrics = EvaluatorMetrics()
    server = MetricsServer(metrics.registry, host=metrics_host, port=metrics_port) if metrics_port is not None else None
    client = LearnerClient(learner_address)
    driver = EvaluatorDriver(client, pool, metrics, runs=runs, max_steps=max_steps, data_dir=data_dir)
    driver.metrics_url = server.url if server is not None else None
    try:
        try:
            pool.wait_ready(timeout=ready_timeout)
        except ray.exceptions.GetTimeoutError:
            log.warning(
                "evaluator %s: %d of %d actors up after %.0f s; the others join the pool when they answer",
                driver.name,
                pool.ready_count,
                pool.size,
                ready_timeout,
            )
        metrics.pool_size.set(pool.ready_count)
        log.info(
            "evaluator %s: %d actors, learner %s%s",
            driver.name,
            pool.size,
            learner_address,
            f", metrics {server.url}" if server else "",
        )
        if on_ready is not None:
            on_ready(driver)
        driver.run(stop_event)
    finally:
        driver.stop_event.set()
        client.close()
        driver.close()
        if own_pool:
            pool.close()
        if server is not None:
            server.close()
        if started_ray:
            ray.shutdown()
