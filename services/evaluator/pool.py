"""A pool of Ray evaluator actors and the evaluation of one checkpoint over it.

The checkpoint's bytes go into Ray's object store once (``ray.put``) and every item refers to
them; a worker fetches them only if it has not loaded that checkpoint yet. The checkpoint's
work (N return episodes, M Monte-Carlo start states, N noisy episodes per sigma) is split into
items that are handed to idle actors one at a time and merged back into one ``EvalReport`` per
kind (and sigma). Fault tolerance as RLlib's ``FaultTolerantActorManager``: an actor that dies
(or hangs past ``item_timeout_s``) is replaced and its item retried; an item that keeps failing
fails its kind only, and the sweep goes on. Work goes only to actors that have answered: a
replacement Ray cannot schedule yet (no CPU free, e.g. its node is gone) stays out of the pool
until its first call returns, and the retried item runs on a live actor meanwhile.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from a2pr_core.checkpoint import read_checkpoint_meta
from a2pr_core.evaluation import DEFAULT_BATCH, EvalReport, returns_report, value_report
from services.evaluator.actors import NOISY, RETURNS, VALUE, EvaluatorWorker, ItemResult, WorkItem

log = logging.getLogger(__name__)

# Environment of every evaluator actor: torch and OpenMP with one thread per actor (one CPU).
ACTOR_ENV_VARS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
#: Ray waits 30 s for a new head's GCS to write its port; on a 2-core machine with both cores busy
#: it took longer, and `a2pr up` went on without evaluators. 120 s unless the caller set it.
RAY_START_ENV_VARS = {"RAY_gcs_server_port_wait_time_s": "120"}
#: Ray also waits a fixed 30 s (not configurable) for a new node's raylet to register with the
#: GCS, and raises when it has not; on a loaded 2-core machine that happened once in a hundred
#: starts. A local start that timed out is cleaned up (the processes it started are killed) and
#: tried again, up to this many times in all.
LOCAL_START_ATTEMPTS = 3


def init_ray(address: str | None = None, num_cpus: int | None = None, temp_dir: str | None = None) -> None:
    """Connect to a Ray cluster at ``address``, or start a local one bound to 127.0.0.1
    (``num_cpus``, no dashboard, its own temp dir). A no-op if Ray is already initialized.

    A local Ray is on loopback only if ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` was set before
    Ray was imported (the ``a2pr`` entry point does it); otherwise this refuses to start one
    rather than listen on every interface. The caller's SIGINT/SIGTERM handlers survive
    ``ray.init`` (it installs its own, which exit with status 15 and a crash-style dump).
    """
    import ray

    if ray.is_initialized():
        return
    for k, v in {**ACTOR_ENV_VARS, **RAY_START_ENV_VARS}.items():
        os.environ.setdefault(k, v)
    if not address:
        from ray._private import ray_constants

        if ray_constants.ENABLE_RAY_CLUSTER:
            raise RuntimeError(
                "a local Ray would listen on every interface: set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 "
                f"before ray is imported (it was {os.environ.get('RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER')!r} "
                "when ray read it), or join a cluster with an address"
            )
    handlers = _main_thread_signal_handlers()
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            kwargs: dict[str, Any] = {"num_cpus": num_cpus, "include_dashboard": False, "log_to_driver": False}
            if temp_dir:
                kwargs["_temp_dir"] = temp_dir
            _start_local_ray(ray, kwargs)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _start_local_ray(ray: Any, kwargs: dict[str, Any], attempts: int = LOCAL_START_ATTEMPTS) -> None:
    """``ray.init(**kwargs)`` for a new local node, tried again when the node's raylet did not
    register in Ray's fixed 30 s: the processes the failed try started (gcs_server, raylet, the
    reaper; Ray keeps no handle on them once ``Node()`` raised) are killed first, so a retry
    starts clean and nothing is left listening."""
    for attempt in range(1, attempts + 1):
        before = _descendants(os.getpid())
        try:
            ray.init(**kwargs)
            return
        except Exception as exc:
            if "timed out during startup" not in str(exc):
                raise
            started = _descendants(os.getpid()) - before
            _kill(started)
            if attempt == attempts:
                raise RuntimeError(
                    f"a local Ray node did not start: its raylet did not register in Ray's 30 s, {attempts} "
                    "times (the machine is overloaded?); start Ray yourself (`ray start --head`) and pass "
                    "its address"
                ) from exc
            log.warning(
                "local Ray did not start (try %d of %d: %s); killed the %d processes it started, trying again",
                attempt,
                attempts,
                exc,
                len(started),
            )


def _descendants(root: int) -> set[int]:
    """The pids below ``root`` in the process tree, from /proc (empty where there is none)."""
    parents: dict[int, int] = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return set()
    for name in entries:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses, so split after its last ')'.
        fields = stat[stat.rfind(b")") + 2 :].split()
        parents[int(name)] = int(fields[1])
    found: set[int] = set()
    frontier = [root]
    while frontier:
        pid = frontier.pop()
        for child, parent in parents.items():
            if parent == pid and child not in found:
                found.add(child)
                frontier.append(child)
    return found


def _kill(pids: set[int], wait_s: float = 10.0) -> None:
    """SIGKILL ``pids`` and reap those that are this process's children."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    deadline = time.monotonic() + wait_s
    for pid in pids:
        while time.monotonic() < deadline:
            try:
                done, _ = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:  # not our child, or already reaped
                break
            if done:
                break
            time.sleep(0.05)


def _main_thread_signal_handlers() -> dict[int, Any]:
    """SIGINT's and SIGTERM's Python handlers, to put back after ``ray.init`` (main thread only:
    elsewhere signals cannot be set and Ray does not set them either)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(sig) is not None}


class _RemoteWorker(EvaluatorWorker):
    """The worker as a Ray actor: the checkpoint arrives as a boxed object ref, fetched from
    the object store only when the worker has not cached that checkpoint."""

    def run_ref(self, item: WorkItem, boxed: list[Any]) -> ItemResult:
        import ray

        return self.run(item, lambda: ray.get(boxed[0]))


@dataclass(frozen=True)
class EvalPlan:
    """What to evaluate for one checkpoint (docs/algorithm.md section 5)."""

    # Return episodes with the deterministic policy (0: none).
    episodes: int = 10
    # Initial states for Monte-Carlo true Q (0: none).
    mc_states: int = 10
    # Observation-noise sigmas; each gets ``episodes`` noisy episodes.
    noise_sigmas: tuple[float, ...] = ()
    # Dataset row -> (qpos, qvel): Monte-Carlo true Q from these dataset states too.
    dataset_states: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None
    # Evaluation seed (the run's seed: env seeds seed + 100 + i).
    seed: int = 0
    # Cut rollouts after this many steps (tests, benchmarks); None: the env's own limit.
    max_steps: int | None = None
    # Run the noise-free return episodes (False: only the noisy ones, e.g. when the returns
    # result is already recorded).
    returns: bool = True

    def kinds(self) -> list[tuple[str, float]]:
        """(kind, sigma) of every report this plan produces."""
        out: list[tuple[str, float]] = []
        if self.episodes:
            if self.returns:
                out.append((RETURNS, 0.0))
            out += [(NOISY, float(s)) for s in self.noise_sigmas if s > 0]
        if self.mc_states or self.dataset_states:
            out.append((VALUE, 0.0))
        return out


def _split(indices: Sequence[int], parts: int) -> list[tuple[int, ...]]:
    parts = max(1, min(parts, len(indices)))
    return [
        tuple(int(i) for i in chunk)
        for chunk in np.array_split(np.asarray(indices, dtype=np.int64), parts)
        if len(chunk)
    ]


def plan_items(run_id: str, step: int, plan: EvalPlan, parts: int) -> list[WorkItem]:
    """The checkpoint's work as items, each kind split into ``parts`` slices."""
    items: list[WorkItem] = []

    def add(kind: str, indices: Sequence[int], sigma: float = 0.0, states: Any = None) -> None:
        for chunk in _split(indices, parts):
            sub = {i: states[i] for i in chunk} if states is not None else None
            items.append(WorkItem(run_id, step, kind, chunk, plan.seed, sigma, sub, plan.max_steps, len(items)))

    if plan.mc_states:
        add(VALUE, range(plan.mc_states))
    if plan.dataset_states:
        add(VALUE, sorted(plan.dataset_states), states=plan.dataset_states)
    if plan.episodes:
        if plan.returns:
            add(RETURNS, range(plan.episodes))
        for sigma in plan.noise_sigmas:
            if sigma > 0:
                add(NOISY, range(plan.episodes), float(sigma))
    return items


@dataclass
class CheckpointEvaluation:
    """The outcome of one checkpoint's evaluation over the pool."""

    run_id: str
    step: int
    reports: list[EvalReport] = field(default_factory=list)
    # (kind, sigma) -> why that kind could not be completed.
    failed: dict[tuple[str, float], str] = field(default_factory=dict)
    episodes: int = 0
    env_steps: int = 0
    seconds: float = 0.0
    # Item attempts that failed (and were retried or given up), actors replaced.
    errors: int = 0
    retries: int = 0
    actors_replaced: int = 0
    # Rollout seconds summed over items: wall clock and CPU inside the actors.
    actor_seconds: float = 0.0
    actor_cpu_seconds: float = 0.0
    # Seconds of actor work per kind (wall clock inside the actors).
    kind_seconds: dict[tuple[str, float], float] = field(default_factory=dict)


def merge_results(
    run_id: str, step: int, results: Sequence[ItemResult], ref_min_score: float, ref_max_score: float
) -> list[EvalReport]:
    """One report per (kind, sigma) from item results: episodes and samples in index order,
    initial-state samples before dataset-state samples (as the learner's inline evaluation)."""
    groups: dict[tuple[str, float], list[ItemResult]] = {}
    for r in results:
        groups.setdefault((r.item.kind, r.item.noise_sigma if r.item.kind == NOISY else 0.0), []).append(r)
    reports: list[EvalReport] = []
    for (kind, sigma), rs in groups.items():
        if kind == VALUE:
            samples = sorted((s for r in rs for s in r.samples), key=lambda s: (s.source != "initial", s.index))
            reports.append(value_report(step, samples))
        else:
            episodes = sorted((e for r in rs for e in r.episodes), key=lambda e: e.index)
            reports.append(returns_report(step, episodes, ref_min_score, ref_max_score, sigma))
    order = {RETURNS: 0, VALUE: 1, NOISY: 2}
    return sorted(reports, key=lambda r: (order[r.kind], r.noise_sigma))


class EvaluatorPool:
    """``num_actors`` Ray actors (one CPU each) running ``EvaluatorWorker``; Ray must be
    initialized (``init_ray``)."""

    def __init__(
        self,
        num_actors: int = 2,
        base_seed: int = 0,
        max_retries: int = 3,
        item_timeout_s: float = 600.0,
        batch: int = DEFAULT_BATCH,
        actor_options: Mapping[str, Any] | None = None,
    ) -> None:
        import ray

        if num_actors < 1:
            raise ValueError(f"num_actors: expected an integer >= 1, got {num_actors}")
        self._ray = ray
        self.base_seed = int(base_seed)
        self.max_retries = int(max_retries)
        self.item_timeout_s = float(item_timeout_s)
        self.batch = int(batch)
        options: dict[str, Any] = {"num_cpus": 1, "max_restarts": 0, "runtime_env": {"env_vars": dict(ACTOR_ENV_VARS)}}
        options.update(actor_options or {})
        self._cls = ray.remote(**options)(_RemoteWorker)
        self._actors: list[Any] = []
        # Whether each actor has answered (only those get work), and the probe (a ``describe``
        # call) of each one that has not: its return is the actor joining the pool.
        self._ready: list[bool] = []
        self._probes: dict[Any, int] = {}
        # Starts in a row that died before answering, per slot: past ``max_retries`` the slot
        # is left empty until the next evaluation (an actor that cannot start is not retried forever).
        self._start_failures: list[int] = []
        for i in range(num_actors):
            self._actors.append(None)
            self._ready.append(False)
            self._start_failures.append(0)
            self._launch(i)
        self.actors_replaced_total = 0

    def _start(self, index: int) -> Any:
        return self._cls.remote(index, self.base_seed, self.batch)

    def _launch(self, index: int) -> None:
        """Start the actor of slot ``index``; it gets work once its probe has returned."""
        for obj in [obj for obj, i in self._probes.items() if i == index]:
            del self._probes[obj]
        self._actors[index] = self._start(index)
        self._ready[index] = False
        self._probes[self._actors[index].describe.remote()] = index

    @property
    def size(self) -> int:
        return len(self._actors)

    @property
    def ready_count(self) -> int:
        """Actors that have answered and get work (a replacement not scheduled yet does not)."""
        return sum(self._ready)

    @property
    def actors(self) -> list[Any]:
        """The actor handles, by worker index (for tests that kill one); a replacement that Ray
        has not scheduled yet is among them."""
        return list(self._actors)

    def wait_ready(self, timeout: float = 120.0) -> list[dict[str, Any]]:
        """Block until every actor answers; returns their ``describe()``."""
        described = list(self._ray.get([a.describe.remote() for a in self._actors], timeout=timeout))
        self._ready[:] = [True] * len(self._actors)
        self._start_failures[:] = [0] * len(self._actors)
        self._probes.clear()
        return described

    def _replace(self, index: int) -> None:
        try:
            self._ray.kill(self._actors[index])
        except Exception:  # already dead
            pass
        self._launch(index)
        self.actors_replaced_total += 1

    def _joined(self, obj: Any, out: CheckpointEvaluation) -> int | None:
        """A probe returned: the slot's actor joins the pool (its index), or it died before it
        answered and is replaced (None)."""
        ray = self._ray
        index = self._probes.pop(obj)
        try:
            ray.get(obj)
        except Exception as exc:  # RayActorError: died (or its constructor raised) before it answered
            out.errors += 1
            self._start_failures[index] += 1
            if self._start_failures[index] > self.max_retries:
                log.error(
                    "actor %d died before it answered %d times in a row (%s); leaving its slot empty",
                    index,
                    self._start_failures[index],
                    exc,
                )
                try:
                    ray.kill(self._actors[index])
                except Exception:
                    pass
                return None
            log.warning("actor %d died before it answered (%s); replacing it", index, type(exc).__name__)
            self._replace(index)
            out.actors_replaced += 1
            return None
        self._ready[index] = True
        self._start_failures[index] = 0
        log.info("actor %d is up and joins the pool (%d of %d ready)", index, self.ready_count, self.size)
        return index

    def evaluate(
        self,
        run_id: str,
        checkpoint: bytes,
        plan: EvalPlan,
        step: int | None = None,
        items_per_kind: int | None = None,
    ) -> CheckpointEvaluation:
        """Evaluate one checkpoint (its bytes) with ``plan``: one report per kind that every
        item of completed; kinds whose items failed ``max_retries + 1`` times are in ``failed``."""
        ray = self._ray
        t0 = time.perf_counter()
        meta = read_checkpoint_meta(checkpoint)
        step = int(meta["step"]) if step is None else int(step)
        out = CheckpointEvaluation(run_id, step)
        items = plan_items(run_id, step, plan, items_per_kind or self.size)
        if not items:
            return out
        ref = ray.put(checkpoint)
        queue: deque[tuple[WorkItem, int]] = deque((it, 0) for it in items)
        inflight: dict[Any, tuple[int, WorkItem, int, float]] = {}
        # Only actors that have answered get work; the others join when their probe returns.
        for i in range(self.size):  # slots left empty by an actor that could not start: try again
            if not self._ready[i] and i not in self._probes.values():
                self._start_failures[i] = 0
                self._replace(i)
                out.actors_replaced += 1
        idle = [i for i in range(self.size) if self._ready[i]]
        if not idle:
            log.warning("%s step %d: no evaluator actor is up yet; waiting for one", run_id, step)
        done: list[ItemResult] = []
        recorded: set[int] = set()
        failed_items: dict[tuple[str, float], str] = {}
        try:
            while queue or inflight:
                while queue and idle:
                    index = idle.pop(0)
                    item, attempt = queue.popleft()
                    obj = self._actors[index].run_ref.remote(item, [ref])
                    inflight[obj] = (index, item, attempt, time.monotonic())
                if queue and not inflight and not self._probes:  # every slot empty: nothing can run it
                    for queued, _attempt in queue:
                        key = (queued.kind, queued.noise_sigma if queued.kind == NOISY else 0.0)
                        failed_items.setdefault(key, "no evaluator actor could be started")
                    log.error("%s step %d: no evaluator actor could be started", run_id, step)
                    queue.clear()
                    break
                ready, _ = ray.wait(list(self._probes) + list(inflight), num_returns=1, timeout=1.0)
                if not ready:
                    now = time.monotonic()
                    for index, item, _attempt, started in inflight.values():
                        if now - started > self.item_timeout_s:
                            log.warning(
                                "%s step %d item %d on actor %d: no answer after %.0f s, killing the actor",
                                run_id,
                                step,
                                item.item_id,
                                index,
                                now - started,
                            )
                            ray.kill(self._actors[index])
                    continue
                for obj in ready:
                    if obj in self._probes:
                        joined = self._joined(obj, out)
                        if joined is not None:
                            idle.append(joined)
                        continue
                    index, item, attempt, _ = inflight.pop(obj)
                    try:
                        result: ItemResult = ray.get(obj)
                    except ray.exceptions.RayActorError as exc:
                        out.errors += 1
                        log.warning(
                            "%s step %d: actor %d died running item %d (%s); replacing it",
                            run_id,
                            step,
                            index,
                            item.item_id,
                            type(exc).__name__,
                        )
                        self._replace(index)  # it joins when it answers: the item goes to a live actor
                        out.actors_replaced += 1
                        self._retry(out, queue, failed_items, item, attempt, f"actor died: {type(exc).__name__}")
                        continue
                    except Exception as exc:  # the item itself raised (e.g. a corrupt checkpoint)
                        out.errors += 1
                        cause = getattr(exc, "cause", None) or exc
                        log.warning(
                            "%s step %d item %d (%s) failed on actor %d: %s",
                            run_id,
                            step,
                            item.item_id,
                            item.kind,
                            index,
                            cause,
                        )
                        self._retry(out, queue, failed_items, item, attempt, f"{type(cause).__name__}: {cause}")
                    else:
                        if item.item_id in recorded:  # cannot happen: an item is queued or in flight, once
                            log.error("%s step %d: item %d answered twice; ignored", run_id, step, item.item_id)
                            idle.append(index)
                            continue
                        recorded.add(item.item_id)
                        done.append(result)
                        out.episodes += len(result.episodes) + len(result.samples)
                        out.env_steps += result.env_steps
                        out.actor_seconds += result.seconds
                        out.actor_cpu_seconds += result.cpu_seconds
                        k = (item.kind, item.noise_sigma)
                        out.kind_seconds[k] = out.kind_seconds.get(k, 0.0) + result.seconds + result.load_seconds
                    idle.append(index)
        finally:
            for obj in inflight:
                ray.cancel(obj, force=False)
            del ref
        good = [
            r for r in done if (r.item.kind, r.item.noise_sigma if r.item.kind == NOISY else 0.0) not in failed_items
        ]
        out.reports = merge_results(run_id, step, good, float(meta["ref_min_score"]), float(meta["ref_max_score"]))
        out.failed = failed_items
        out.seconds = time.perf_counter() - t0
        return out

    def _retry(
        self,
        out: CheckpointEvaluation,
        queue: deque[tuple[WorkItem, int]],
        failed: dict[tuple[str, float], str],
        item: WorkItem,
        attempt: int,
        why: str,
    ) -> None:
        key = (item.kind, item.noise_sigma if item.kind == NOISY else 0.0)
        if key in failed:
            return
        if attempt < self.max_retries:
            out.retries += 1
            queue.append((item, attempt + 1))
        else:
            failed[key] = why
            log.error(
                "%s step %d: %s evaluation (sigma %g) failed after %d attempts: %s",
                item.run_id,
                item.step,
                item.kind,
                item.noise_sigma,
                attempt + 1,
                why,
            )
            # The kind is lost: drop its other queued items.
            for queued in list(queue):
                q = queued[0]
                if (q.kind, q.noise_sigma if q.kind == NOISY else 0.0) == key:
                    queue.remove(queued)

    def close(self) -> None:
        for actor in self._actors:
            try:
                self._ray.kill(actor)
            except Exception:
                pass
        self._actors = []
        self._ready = []
        self._start_failures = []
        self._probes.clear()
