"""One training run in its own process, supervised by the learner.

The learner process serves; each run trains in a child started with multiprocessing's
*spawn* context (a fresh interpreter: no copy of the learner's gRPC threads or locks). The
child trains the run's ``TrainJob`` with ``train_job`` (``train_job.py``, the same function a
run thread calls) in the run's directory, where it writes what it always wrote (checkpoints,
``metrics.jsonl``, ``evals.jsonl``, ``config.json``). Everything else stays with the learner,
the one writer of the registry and the telemetry sinks, which it feeds from the child's
messages on a one-way pipe:

    ("running",)                  dataset loaded, trainer built
    ("metrics", step, {name: v})  every log_every steps
    ("checkpoint", step, path)    a checkpoint file is complete (atomic rename done)
    ("eval", step, EvalReport)    an in-process evaluation (``evaluate_in_learner``)
    ("done", final_step)          ``Trainer.run`` returned (finished or stopped)
    ("error", "Type: message")    an exception ended the run

Stop is a multiprocessing Event the child's training loop polls between steps (a stopped run
checkpoints at its step, as before); a second Event, set before it when StopTraining asked
(not a shutdown), has the child evaluate that checkpoint as the run's last (``evaluate``).
A child that dies without "done" or "error" (SIGKILL, a crash in native code, the OOM
killer) fails its run with the exit status as the reason; the learner and the other runs go
on.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from services.learner.train_job import TrainJob

log = logging.getLogger(__name__)

SPAWN = multiprocessing.get_context("spawn")


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when the learner dies (else an orphan would go on writing
    the run directory that a restarted learner resumes). Elsewhere the next message to a
    closed pipe ends it (BrokenPipeError)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if parent_pid and os.getppid() != parent_pid:  # it died before prctl took effect
        os._exit(1)


class RunFailed(RuntimeError):
    """The run ended with an error; ``str()`` is the reason to record ("Type: message")."""


def describe_exit(exitcode: int | None) -> str:
    if exitcode is None:
        return "did not exit"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"was killed by {name}"
    return f"exited with status {exitcode}"


def _child(job: TrainJob, parent_pid: int, conn: Connection, stop: Any, final: Any) -> None:
    """The run process: train, report; never raises (the parent reads the pipe)."""
    _die_with_parent(parent_pid)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the process group: the learner decides
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        import torch

        from a2pr_core.precision import configure_matmul_precision
        from a2pr_core.training import TrainingCallbacksBase
        from services.learner.train_job import train_job

        torch.set_num_threads(1)
        configure_matmul_precision(job.train_config.matmul_precision)  # this process's runs: only this one

        class PipeCallbacks(TrainingCallbacksBase):
            def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
                conn.send(("metrics", step, dict(metrics)))

            def on_checkpoint(self, step: int, path: Path) -> None:
                conn.send(("checkpoint", step, str(path)))

            def on_eval(self, step: int, report: Any) -> None:
                conn.send(("eval", step, report))

        stop_flag = threading.Event()  # the training loop polls a thread Event, set from the process one

        def watch_stop() -> None:
            stop.wait()
            stop_flag.set()

        threading.Thread(target=watch_stop, daemon=True, name="a2pr-run-stop").start()
        final_step = train_job(
            job,
            [PipeCallbacks()],
            stop_flag,
            on_running=lambda: conn.send(("running",)),
            evaluate_on_stop=final.is_set,
        )
        conn.send(("done", final_step))
    except BaseException as exc:
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except (OSError, ValueError):
            pass
    finally:
        conn.close()


class RunProcess:
    """The learner's side of one run process."""

    def __init__(self, job: TrainJob, parent_pid: int = 0) -> None:
        """Start the run's process; ``parent_pid`` (the learner's): the child ends when it does."""
        self.job = job
        self._stop = SPAWN.Event()
        self._final = SPAWN.Event()  # evaluate the stop's checkpoint (StopTraining, not a shutdown)
        self._recv, send = SPAWN.Pipe(duplex=False)
        self.process = SPAWN.Process(
            target=_child,
            args=(job, parent_pid, send, self._stop, self._final),
            daemon=True,
            name=f"a2pr-run-{job.run_dir.name}",
        )
        self.process.start()
        send.close()  # the child holds the only writer: EOF here means it is gone

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def stop(self) -> None:
        self._stop.set()

    def supervise(
        self,
        on_message: Callable[[tuple[Any, ...]], None],
        should_stop: Callable[[], bool],
        evaluate_on_stop: Callable[[], bool] = lambda: False,
    ) -> int:
        """Relay the child's messages to ``on_message`` until it ends; forward a stop when
        ``should_stop()`` (with the final evaluation when ``evaluate_on_stop()``). Returns the
        final step (-1: stopped before training); raises the child's error, or when it died
        without one, as RunFailed."""
        final: int | None = None
        error: str | None = None
        try:
            while True:
                if should_stop() and not self._stop.is_set():
                    if evaluate_on_stop():
                        self._final.set()
                    self._stop.set()
                if not self._recv.poll(0.2):
                    continue
                try:
                    message = self._recv.recv()
                except EOFError:
                    break
                kind = message[0]
                if kind == "done":
                    final = int(message[1])
                elif kind == "error":
                    error = str(message[1])
                else:
                    on_message(message)
        finally:
            self._recv.close()
            self.process.join(30)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(5)
        if error is not None:
            raise RunFailed(error)
        if final is None:
            raise RunFailed(
                f"the run's process (pid {self.pid}) {describe_exit(self.process.exitcode)} without a result"
            )
        return final
