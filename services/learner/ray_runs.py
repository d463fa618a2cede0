"""Runs trained in Ray actors, on any node of a cluster, and started again when their node is lost.

With a Ray address (``serve(ray_address=...)``, ``a2pr learner serve --ray-address``) each run
trains in a ``RunActor`` instead of a process of the learner's host. The actor calls the same
``train_job`` a run process calls, in the run's directory under the learner's root, and keeps
what its callbacks report as numbered messages, the ones a run process sends down its pipe:

    ("running",)                  dataset loaded, trainer built
    ("metrics", step, {name: v})  every log_every steps
    ("checkpoint", step, path)    a checkpoint file is complete (atomic rename done)
    ("eval", step, EvalReport)    an in-process evaluation (``evaluate_in_learner``)
    ("done", final_step)          ``Trainer.run`` returned (finished or stopped)
    ("error", "Type: message")    an exception ended the run

The learner (``RayRun.supervise``, on the run's thread) calls ``drain(after)`` every poll and
relays what comes back to the same ``RunCallbacks`` a run process's messages reach, so the
registry, WatchRun, StreamCheckpoints, ListEvaluations, MCAP and Prometheus see a run on Ray as
they see one in a local process. A message leaves the actor only once a later drain says it
arrived, so a reply lost on the way is sent again. The actor keeps at most
``MAX_PENDING_MESSAGES``: past that it drops its oldest metrics (never a checkpoint, a result or
the end) and says how many.

Storage: checkpoints are files in the run's directory, which the learner streams and the actor
writes, so the learner's root must be storage every node shares, at the same path. Each actor
first writes a marker file there (``check_storage``); a learner that cannot read it fails the
run naming the directory.

Node loss: when the actor dies (its node is gone, the OOM killer, ``ray.kill``), the learner
starts another, anywhere, which resumes from the run's newest checkpoint as a run resumed after
a learner restart does (the core ``Trainer`` resumes from ``checkpoints/``), at most
``max_restarts`` times; the step the run shows never goes back (``RunCallbacks`` and the
registry keep the furthest). Actors are owned by the learner: they die with it.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import signal
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from a2pr_core.checkpoint import list_checkpoints
from services.learner.run_process import RunFailed
from services.learner.train_job import TrainJob

log = logging.getLogger(__name__)

#: Each run's actor asks for one CPU, and one GPU when the learner's device is cuda.
DEFAULT_RUN_CPUS = 1.0
DEFAULT_RUN_GPUS = 1.0
#: How many times a run's actor is started again after it died, in one learner session.
DEFAULT_MAX_RESTARTS = 3
#: Messages an actor keeps for the learner; past that its oldest metrics are dropped.
MAX_PENDING_MESSAGES = 1000
#: How long a stop waits for an actor Ray has not placed yet before giving it up.
STOP_GRACE_S = 10.0
#: While Ray has not placed a run's actor (no node has its CPUs or GPUs free), the learner says
#: so this often, with what the actor asks for and what the cluster has free; the run stays
#: PENDING and waits, as runs queue for a cluster's GPUs.
PLACEMENT_NOTE_S = 60.0
STORAGE_MARKER = ".a2pr-storage-{token}"

Message = tuple[Any, ...]


@dataclass(frozen=True)
class RayPlacement:
    """Where and with what runs train: the cluster's address and each run actor's resources."""

    address: str
    num_cpus: float = DEFAULT_RUN_CPUS
    num_gpus: float = 0.0
    max_restarts: int = DEFAULT_MAX_RESTARTS

    @classmethod
    def for_device(cls, address: str, device: str, max_restarts: int = DEFAULT_MAX_RESTARTS) -> RayPlacement:
        """The default resources for runs on ``device`` (the learner's): a GPU for cuda."""
        gpus = DEFAULT_RUN_GPUS if device.startswith("cuda") else 0.0
        return cls(address, num_gpus=gpus, max_restarts=max_restarts)


def connect_ray(address: str) -> bool:
    """Join the Ray cluster at ``address``; False when this process is already connected. The
    caller's SIGINT/SIGTERM handlers survive (``ray.init`` installs its own). Raises
    ConnectionError when the cluster cannot be joined."""
    import ray

    if ray.is_initialized():
        return False
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) is not None}
    try:
        ray.init(address=address, log_to_driver=False)
    except Exception as exc:
        raise ConnectionError(f"ray_address: cannot join the Ray cluster at {address!r}: {exc}") from exc
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return True


def disconnect_ray() -> None:
    import ray

    ray.shutdown()


class RunActor:
    """One run's training in a Ray actor (``ray.remote(RunActor)``): ``check_storage``, then
    ``start``; the learner calls ``drain`` every poll and ``stop`` to end it. Training runs on a
    thread of the actor, so its calls answer at once."""

    def __init__(self, job: TrainJob) -> None:
        self.job = job
        self._lock = threading.Lock()
        self._messages: list[tuple[int, Message]] = []
        self._seq = 0
        self._dropped = 0
        self._stop = threading.Event()
        self._final = threading.Event()  # evaluate the stop's checkpoint (StopTraining, not a shutdown)
        self._thread: threading.Thread | None = None

    @staticmethod
    def node_id() -> str:
        import ray

        return str(ray.get_runtime_context().get_node_id())

    def check_storage(self, token: str) -> tuple[str, str]:
        """Write the storage marker in the run's directory (never creating it: it is the
        learner's); returns this node's id and what went wrong ("" when written)."""
        path = self.job.run_dir / STORAGE_MARKER.format(token=token)
        try:
            path.write_text(token)
        except OSError as exc:
            return self.node_id(), f"{type(exc).__name__}: {exc.strerror or exc}"
        return self.node_id(), ""

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._train, name="a2pr-run", daemon=True)
            self._thread.start()

    def stop(self, evaluate: bool) -> None:
        if evaluate:
            self._final.set()
        self._stop.set()

    def drain(self, after: int) -> list[tuple[int, Message]]:
        """The messages numbered past ``after`` (those up to it arrived: forgotten now)."""
        with self._lock:
            self._messages = [m for m in self._messages if m[0] > after]
            return list(self._messages)

    def _push(self, message: Message) -> None:
        with self._lock:
            if len(self._messages) >= MAX_PENDING_MESSAGES:
                for i, (_, old) in enumerate(self._messages):
                    if old[0] == "metrics":
                        del self._messages[i]
                        self._dropped += 1
                        break
            if self._dropped and message[0] != "metrics":
                self._seq += 1
                self._messages.append((self._seq, ("dropped", self._dropped)))
                self._dropped = 0
            self._seq += 1
            self._messages.append((self._seq, message))

    def _train(self) -> None:
        push = self._push
        try:
            import torch

            from a2pr_core.precision import configure_matmul_precision
            from a2pr_core.training import TrainingCallbacksBase
            from services.learner.train_job import train_job

            torch.set_num_threads(1)
            configure_matmul_precision(self.job.train_config.matmul_precision)  # this actor's process: one run

            class MessageCallbacks(TrainingCallbacksBase):
                def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
                    push(("metrics", step, dict(metrics)))

                def on_checkpoint(self, step: int, path: Path) -> None:
                    push(("checkpoint", step, str(path)))

                def on_eval(self, step: int, report: Any) -> None:
                    push(("eval", step, report))

            final_step = train_job(
                self.job,
                [MessageCallbacks()],
                self._stop,
                on_running=lambda: push(("running",)),
                evaluate_on_stop=self._final.is_set,
            )
            push(("done", final_step))
        except BaseException as exc:
            push(("error", f"{type(exc).__name__}: {exc}"))


@functools.cache
def _remote_run_actor() -> Any:
    """``RunActor`` as a Ray actor class (made once: Ray exports a class each time it is made)."""
    import ray

    return ray.remote(RunActor)


class _ActorDied(Exception):
    pass


class _GaveUp(Exception):
    """A stop came while Ray had not placed the actor yet, and it stayed unplaced."""


def _first_line(exc: BaseException, limit: int = 300) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else type(exc).__name__
    return line if len(line) <= limit else line[:limit] + "..."


class RayRun:
    """The learner's side of one run on Ray: its actor, started again when it dies."""

    def __init__(self, job: TrainJob, placement: RayPlacement, run_id: str) -> None:
        cfg = job.train_config
        if cfg.device.startswith("cuda") and cfg.device != "cuda":  # the actor's GPU is its cuda:0
            job = dataclasses.replace(job, train_config=dataclasses.replace(cfg, device="cuda"))
        self.job = job
        self.placement = placement
        self.run_id = run_id
        self.nodes: list[str] = []  # the node each of the run's actors reported, in order
        self.restarts = 0
        self._actor: Any = None
        self._seen = 0  # the last message number relayed from the current actor
        self._checkpoint_step = -1  # the newest checkpoint the learner was told of
        self._stop_sent = False
        self._stop_seen_at: float | None = None

    @property
    def node(self) -> str | None:
        """The node of the run's current (or last) actor."""
        return self.nodes[-1] if self.nodes else None

    def supervise(
        self,
        on_message: Callable[[Message], None],
        should_stop: Callable[[], bool],
        evaluate_on_stop: Callable[[], bool] = lambda: False,
        poll_s: float = 0.5,
    ) -> int:
        """Train the run on an actor and relay its messages until it ends; start another actor
        when it dies (at most ``placement.max_restarts`` times). Returns the final step (-1:
        stopped before training); raises the run's error, a storage that is not shared, or
        too many deaths as RunFailed."""
        while True:
            try:
                return self._attempt(on_message, should_stop, evaluate_on_stop, poll_s)
            except _GaveUp:
                log.warning("run %s: stopped while Ray had not placed its actor", self.run_id)
                return self._checkpoint_step
            except _ActorDied as exc:
                self._catch_up_checkpoints(on_message)
                where = f" on node {self.node}" if self.node else ""
                if should_stop():  # no new actor for a run that is stopping
                    log.warning("run %s: its Ray actor%s died while stopping (%s)", self.run_id, where, exc)
                    return self._checkpoint_step
                if self.restarts >= self.placement.max_restarts:
                    raise RunFailed(
                        f"the run's Ray actor died {self.restarts + 1} times, the last{where}: {exc}"
                    ) from None
                self.restarts += 1
                log.warning(
                    "run %s: its Ray actor%s died (%s); starting another (restart %d of %d), from its checkpoint "
                    "at step %d",
                    self.run_id,
                    where,
                    exc,
                    self.restarts,
                    self.placement.max_restarts,
                    max(self._checkpoint_step, 0),
                )
            finally:
                self._kill()

    # ------------------------------------------------------------------------ one actor

    def _attempt(
        self,
        on_message: Callable[[Message], None],
        should_stop: Callable[[], bool],
        evaluate_on_stop: Callable[[], bool],
        poll_s: float,
    ) -> int:
        p = self.placement
        self._actor = (
            _remote_run_actor()
            .options(num_cpus=p.num_cpus, num_gpus=p.num_gpus, max_restarts=0, max_task_retries=0)
            .remote(self.job)
        )
        self._seen, self._stop_sent, self._stop_seen_at = 0, False, None
        token = uuid.uuid4().hex
        node, error = self._get(self._actor.check_storage.remote(token), should_stop, evaluate_on_stop, poll_s)
        self.nodes.append(str(node))
        self._check_storage(token, str(node), str(error))
        self._actor.start.remote()
        log.info("run %s trains in a Ray actor on node %s", self.run_id, node)
        while True:
            for seq, message in self._get(
                self._actor.drain.remote(self._seen), should_stop, evaluate_on_stop, poll_s, placed=True
            ):
                if seq <= self._seen:
                    continue
                self._seen = seq
                kind = message[0]
                if kind == "done":
                    return int(message[1])
                if kind == "error":
                    raise RunFailed(str(message[1]))
                if kind == "dropped":
                    log.warning("run %s: its actor dropped %d metrics messages", self.run_id, message[1])
                    continue
                if kind == "checkpoint":
                    self._checkpoint_step = max(self._checkpoint_step, int(message[1]))
                on_message(message)
            time.sleep(poll_s)

    def _get(
        self,
        ref: Any,
        should_stop: Callable[[], bool],
        evaluate_on_stop: Callable[[], bool],
        poll_s: float,
        placed: bool = False,
    ) -> Any:
        """``ray.get(ref)``, forwarding a stop while it waits; a dead actor is _ActorDied, one
        that is unreachable for now is waited for."""
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError

        waiting_since = noted = time.monotonic()
        while True:
            if not placed and time.monotonic() - noted >= PLACEMENT_NOTE_S:
                noted = time.monotonic()
                self._note_unplaced(noted - waiting_since)
            if should_stop():
                if not self._stop_sent:
                    self._actor.stop.remote(bool(evaluate_on_stop()))  # runs after start: calls keep their order
                    self._stop_sent = True
                    self._stop_seen_at = time.monotonic()
                elif not placed and self._stop_seen_at is not None:
                    if time.monotonic() - self._stop_seen_at > STOP_GRACE_S:
                        raise _GaveUp()
            ready, _ = ray.wait([ref], timeout=poll_s)
            if not ready:
                continue
            try:
                return ray.get(ready[0])
            except ActorUnavailableError:
                if not placed:
                    raise _ActorDied("unreachable before it started") from None
                time.sleep(poll_s)  # the reply may be lost: the next drain asks for it again
                return []
            except RayActorError as exc:
                raise _ActorDied(_first_line(exc)) from None

    def _note_unplaced(self, waited_s: float) -> None:
        import ray

        p = self.placement
        free: dict[str, Any]
        try:
            free = {k: v for k, v in ray.available_resources().items() if k in ("CPU", "GPU")}
        except Exception as exc:  # the GCS is busy or gone: the note goes out without it
            free = {"unknown": str(exc)}
        log.warning(
            "run %s: Ray has not placed its actor after %.0f s; it asks for %g CPU and %g GPU, the cluster has "
            "%s free; the run stays PENDING until a node has them",
            self.run_id,
            waited_s,
            p.num_cpus,
            p.num_gpus,
            free or "none",
        )

    def _check_storage(self, token: str, node: str, error: str) -> None:
        """The learner must read the marker the actor wrote in the run's directory."""
        run_dir = self.job.run_dir
        path = run_dir / STORAGE_MARKER.format(token=token)
        try:
            seen = path.read_text() == token
        except OSError:
            seen = False
        path.unlink(missing_ok=True)
        if seen and not error:
            return
        what = (
            f"cannot write its storage check there ({error})"
            if error
            else "wrote a storage check the learner cannot read"
        )
        raise RunFailed(
            f"run directory {run_dir} is not shared with Ray node {node}: the run's actor {what}; the learner's "
            "root must be storage every node shares, at the same path on every node (a shared volume, NFS)"
        )

    def _catch_up_checkpoints(self, on_message: Callable[[Message], None]) -> None:
        """Checkpoints the dead actor wrote whose messages were lost with it, told now."""
        for step, path in list_checkpoints(self.job.run_dir / "checkpoints"):
            if step > self._checkpoint_step:
                self._checkpoint_step = step
                on_message(("checkpoint", step, str(path)))

    def _kill(self) -> None:
        if self._actor is None:
            return
        import ray

        try:
            ray.kill(self._actor, no_restart=True)
        except Exception:  # already gone, or Ray is shutting down
            pass
        self._actor = None
