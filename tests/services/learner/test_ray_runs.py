"""Runs placed on a Ray cluster (services/learner/ray_runs.py), checked through gRPC against a
real learner on 127.0.0.1 and a real multi-node Ray cluster on this machine
(``ray.cluster_utils.Cluster``: a head with no CPU, so runs land on a worker, and worker nodes
of one CPU each; every node listens on 127.0.0.1 only, tests/conftest.py sees to it):

- a run trains on a worker node, completes at its full step count and its checkpoints stream;
- a run whose node is removed mid-run is started again on the other node from its newest
  checkpoint and completes at its full step count; the step it shows never goes back and each
  checkpoint is streamed once.

The learner's root is under this machine's temp dir, which every node of the cluster shares.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest

from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
from tests.services.learner.test_stop_and_watch import _Background

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def cluster() -> Iterator[object]:
    """A head (no CPU) and one worker node (one CPU); a test may add nodes, and remove them."""
    from ray.cluster_utils import Cluster

    # A learner joins the cluster it is given only if this process is connected to no other.
    assert not ray.is_initialized(), "an earlier test left this process connected to a Ray cluster"
    temp = tempfile.mkdtemp(prefix="a2pr-ray-")  # short: AF_UNIX paths stay under 108 bytes
    c = Cluster(
        initialize_head=True,
        head_node_args={
            "num_cpus": 0,
            "include_dashboard": False,
            "temp_dir": temp,
            # A lost node is declared dead within a few seconds, not Ray's default ~30 s.
            "_system_config": {"health_check_period_ms": 1000, "health_check_failure_threshold": 3},
        },
        enable_token_auth=False,
    )
    try:
        c.add_node(num_cpus=1)
        yield c
    finally:
        c.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture
def server(cluster, tmp_path: Path, data_dir: Path) -> Iterator[object]:
    from services.learner.server import serve

    s = serve(
        port=0,
        root_dir=tmp_path / "root",
        metrics_port=0,
        data_dir=data_dir,
        run_processes=True,
        final_results_wait_s=1.0,
        ray_address=cluster.address,
    )
    s.handler.poll_s = 0.2
    try:
        yield s
    finally:
        s.stop()
    assert not ray.is_initialized(), "the learner left its Ray connection open"


def _spec(steps: int, checkpoint_every: int, **fields: object) -> telemetry_pb2.TrainingSpec:
    spec = telemetry_pb2.TrainingSpec(
        algorithm="td3bc",
        task="hopper-random",
        dataset="tiny-hopper.hdf5",
        steps=steps,
        checkpoint_every=checkpoint_every,
        log_every=10,
        eval_every=checkpoint_every,
        **fields,
    )
    spec.overrides.update({"batch_size": 32})
    return spec


def _wait(stub, run_id: str, predicate, timeout: float = 60.0) -> learner_pb2.Run:
    deadline = time.monotonic() + timeout
    while True:
        run = stub.GetRun(learner_pb2.GetRunRequest(run_id=run_id), timeout=10)
        if predicate(run):
            return run
        assert time.monotonic() < deadline, run
        time.sleep(0.1)


def _ended(run: learner_pb2.Run) -> bool:
    return run.state in (
        learner_pb2.RUN_STATE_COMPLETED,
        learner_pb2.RUN_STATE_STOPPED,
        learner_pb2.RUN_STATE_FAILED,
        learner_pb2.RUN_STATE_INTERRUPTED,
    )


def _start(stub, spec: telemetry_pb2.TrainingSpec) -> tuple[str, _Background, _Background]:
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=spec), timeout=30)
    watch = _Background(stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=120))
    checkpoints = _Background(
        stub.StreamCheckpoints(learner_pb2.StreamCheckpointsRequest(run_id=run.run_id), timeout=120)
    )
    return run.run_id, watch, checkpoints


def _streamed_steps(checkpoints: _Background) -> list[tuple[int, bool]]:
    return [(c.step, c.final) for c in checkpoints.items if c.offset == 0]


def _shown_steps(watch: _Background) -> list[int]:
    """The step of every progress event and Run snapshot, in the order WatchRun sent them."""
    steps = []
    for event in watch.items:
        which = event.WhichOneof("event")
        if which == "progress":
            steps.append(event.progress.step)
        elif which == "run":
            steps.append(event.run.step)
    return steps


def _scrape(url: str, run_id: str) -> dict[str, float]:
    """The run's Prometheus samples without extra labels, by name."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(url, timeout=5).read().decode()
    return {
        s.name: s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.labels.get("run") == run_id and set(s.labels) == {"run", "algorithm", "task"}
    }


def _worker_ids(cluster) -> dict[str, object]:
    return {node.node_id: node for node in cluster.worker_nodes}


def test_a_run_trains_on_a_worker_node_and_completes(server, cluster) -> None:
    started = time.monotonic()
    channel = grpc.insecure_channel(server.address)
    stub = learner_pb2_grpc.LearnerStub(channel)
    try:
        # Evaluated in the run's actor: its results travel as messages too.
        spec = _spec(200, 50, evaluate_in_learner=True, eval_episodes=1, mc_states=1)
        spec.eval_every = 100
        run_id, watch, checkpoints = _start(stub, spec)
        run = _wait(stub, run_id, _ended)
        assert run.state == learner_pb2.RUN_STATE_COMPLETED, run
        assert run.step == 200 and run.last_checkpoint_step == 200, run
        listed = stub.ListEvaluations(learner_pb2.ListEvaluationsRequest(run_id=run_id), timeout=10)
        assert sorted({r.step for r in listed.results}) == [100, 200], listed
        assert all(r.evaluator == "learner" for r in listed.results), listed
        assert checkpoints.join(30) and checkpoints.error is None, checkpoints.error
        assert _streamed_steps(checkpoints) == [(50, False), (100, False), (150, False), (200, True)]
        assert watch.join(30) and watch.error is None, watch.error
        progress = [e.progress.step for e in watch.items if e.WhichOneof("event") == "progress"]
        assert progress and progress[-1] == 200 and progress == sorted(set(progress)), progress

        placed = server.handler.table.active[run_id].process
        assert placed.nodes == [placed.node] and placed.node in _worker_ids(cluster), placed.nodes
        assert placed.restarts == 0
        assert not list((server.handler.run_dir(run_id)).glob(".a2pr-storage-*")), "storage markers left"

        scraped = _scrape(server.metrics_url, run_id)
        assert scraped["a2pr_train_steps_total"] == 200 and scraped["a2pr_checkpoints_written_total"] == 4, scraped
        from services.telemetry.export import read_run

        topics = [m.topic for m in read_run(server.handler.run_dir(run_id))]
        assert topics.count("/train/metrics") == 20 and topics.count("/checkpoints") == 4, set(topics)
    finally:
        channel.close()
    print(f"run on a worker node: {time.monotonic() - started:.1f} s")


def test_stop_on_the_cluster_ends_in_a_final_checkpoint(server) -> None:
    channel = grpc.insecure_channel(server.address)
    stub = learner_pb2_grpc.LearnerStub(channel)
    try:
        run_id, watch, checkpoints = _start(stub, _spec(10**6, 25))
        _wait(stub, run_id, lambda r: r.state == learner_pb2.RUN_STATE_RUNNING and r.last_checkpoint_step >= 25)
        stopping = stub.StopTraining(learner_pb2.StopTrainingRequest(run_id=run_id), timeout=10)
        assert stopping.state == learner_pb2.RUN_STATE_STOPPING, stopping
        run = _wait(stub, run_id, _ended)
        assert run.state == learner_pb2.RUN_STATE_STOPPED, run
        assert checkpoints.join(30) and checkpoints.error is None, checkpoints.error
        streamed = _streamed_steps(checkpoints)
        assert streamed[-1] == (run.last_checkpoint_step, True), streamed
        assert run.last_checkpoint_step == run.step, run  # the stop checkpointed where it stopped
        assert watch.join(30) and watch.error is None, watch.error
    finally:
        channel.close()


def test_a_shutdown_interrupts_a_run_on_the_cluster_and_a_new_learner_resumes_it(
    cluster, tmp_path: Path, data_dir: Path
) -> None:
    from services.learner.server import serve

    def learner() -> object:
        s = serve(port=0, root_dir=tmp_path / "root", metrics_port=None, data_dir=data_dir, ray_address=cluster.address)
        s.handler.poll_s = 0.2
        return s

    first = learner()
    try:
        stub = learner_pb2_grpc.LearnerStub(grpc.insecure_channel(first.address))
        run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=_spec(600, 50)), timeout=30)
        _wait(stub, run.run_id, lambda r: r.last_checkpoint_step >= 50 or _ended(r))
    finally:
        first.stop()  # the actor checkpoints at its step and ends: the run is INTERRUPTED
    second = learner()  # resumes it, on the cluster
    try:
        stub = learner_pb2_grpc.LearnerStub(grpc.insecure_channel(second.address))
        resumed = stub.GetRun(learner_pb2.GetRunRequest(run_id=run.run_id), timeout=10)
        assert resumed.last_checkpoint_step >= 50, resumed
        done = _wait(stub, run.run_id, _ended)
        assert done.state == learner_pb2.RUN_STATE_COMPLETED and done.step == 600, done
        assert second.handler.table.active[run.run_id].process.node in _worker_ids(cluster)
    finally:
        second.stop()


def test_a_run_whose_node_is_lost_completes_on_another(server, cluster) -> None:
    started = time.monotonic()
    cluster.add_node(num_cpus=1)
    channel = grpc.insecure_channel(server.address)
    stub = learner_pb2_grpc.LearnerStub(channel)
    steps, every = 1000, 100
    try:
        run_id, watch, checkpoints = _start(stub, _spec(steps, every))
        run = _wait(stub, run_id, lambda r: r.last_checkpoint_step >= every or _ended(r))
        assert run.state == learner_pb2.RUN_STATE_RUNNING and run.last_checkpoint_step < steps, run
        placed = server.handler.table.active[run_id].process
        lost = placed.node
        workers = _worker_ids(cluster)
        assert lost in workers, (lost, list(workers))
        cluster.remove_node(workers[lost])
        killed_at = run.last_checkpoint_step

        run = _wait(stub, run_id, _ended, timeout=90)
        assert run.state == learner_pb2.RUN_STATE_COMPLETED, run
        assert run.step == steps and run.last_checkpoint_step == steps, run
        assert placed.restarts == 1 and len(placed.nodes) == 2, placed.nodes
        assert placed.nodes[0] == lost and placed.nodes[1] != lost and placed.nodes[1] in _worker_ids(cluster)

        assert checkpoints.join(30) and checkpoints.error is None, checkpoints.error
        streamed = _streamed_steps(checkpoints)
        streamed_steps = [s for s, _ in streamed]
        assert streamed_steps == sorted(set(streamed_steps)), streamed  # each checkpoint once, in order
        assert streamed_steps == list(range(every, steps + 1, every)), streamed
        assert streamed[-1] == (steps, True) and not any(final for _, final in streamed[:-1]), streamed

        assert watch.join(30) and watch.error is None, watch.error
        shown = _shown_steps(watch)
        assert shown == sorted(shown), shown  # never back, across the lost node
        assert shown[-1] == steps, shown
    finally:
        channel.close()
    print(f"run across a lost node (killed after its checkpoint at {killed_at}): {time.monotonic() - started:.1f} s")


def test_a_run_no_node_can_place_stays_pending_says_why_and_stops(
    cluster, tmp_path: Path, data_dir: Path, monkeypatch, caplog
) -> None:
    """Its actor asks for more CPUs than any node has: the run waits PENDING, the learner says
    what it asks for and what is free, and a stop ends the run without an actor."""
    from services.learner import ray_runs
    from services.learner.server import serve

    monkeypatch.setattr(ray_runs, "PLACEMENT_NOTE_S", 0.5)
    monkeypatch.setattr(ray_runs, "STOP_GRACE_S", 1.0)
    # Every node of the cluster has 1 CPU at most: an actor that asks for 8 has nowhere to go.
    monkeypatch.setattr(
        ray_runs.RayPlacement,
        "for_device",
        classmethod(lambda cls, address, device, max_restarts=3: cls(address, num_cpus=8.0, max_restarts=max_restarts)),
    )
    s = serve(
        port=0,
        root_dir=tmp_path / "root",
        metrics_port=None,
        data_dir=data_dir,
        ray_address=cluster.address,
    )
    s.handler.poll_s = 0.2
    try:
        stub = learner_pb2_grpc.LearnerStub(grpc.insecure_channel(s.address))
        with caplog.at_level("WARNING", logger="services.learner.ray_runs"):
            run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=_spec(200, 50)), timeout=30)
            deadline = time.monotonic() + 30
            while "has not placed its actor" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.2)
        assert "asks for 8 CPU and 0 GPU" in caplog.text and "the run stays PENDING" in caplog.text, caplog.text
        shown = stub.GetRun(learner_pb2.GetRunRequest(run_id=run.run_id), timeout=10)
        assert shown.state == learner_pb2.RUN_STATE_PENDING, shown
        stub.StopTraining(learner_pb2.StopTrainingRequest(run_id=run.run_id), timeout=10)
        ended = _wait(stub, run.run_id, _ended)
        assert ended.state == learner_pb2.RUN_STATE_STOPPED and ended.step == 0, ended
    finally:
        s.stop()


# ------------------------------------------------------------ without a cluster: the parts


def _job(run_dir: Path) -> object:
    from a2pr_core.config import TrainConfig
    from services.learner.train_job import TrainJob

    cfg = TrainConfig(algo="td3bc", task="hopper-random", steps=200)
    run_dir.mkdir(parents=True, exist_ok=True)
    return TrainJob(cfg, cfg.algo_config(), "tiny-hopper.hdf5", run_dir, False, run_dir, False)


def test_an_actor_keeps_its_messages_until_a_drain_says_they_arrived(tmp_path: Path, monkeypatch) -> None:
    from services.learner import ray_runs

    actor = ray_runs.RunActor(_job(tmp_path))  # type: ignore[arg-type]
    for step in (10, 20, 30):
        actor._push(("metrics", step, {}))
    sent = actor.drain(0)
    assert [(seq, m[1]) for seq, m in sent] == [(1, 10), (2, 20), (3, 30)]
    assert actor.drain(1) == sent[1:]  # the reply to drain(0) was lost past message 1: sent again
    assert actor.drain(3) == []

    monkeypatch.setattr(ray_runs, "MAX_PENDING_MESSAGES", 4)
    for message in [("metrics", 40, {}), ("metrics", 50, {}), ("checkpoint", 50, "p"), ("metrics", 60, {})]:
        actor._push(message)
    actor._push(("metrics", 70, {}))  # full: the oldest metrics go
    actor._push(("checkpoint", 70, "q"))  # full again: another metrics message goes, and that is said
    kinds = [(m[0], m[1]) for _, m in actor.drain(3)]
    assert kinds == [("checkpoint", 50), ("metrics", 60), ("metrics", 70), ("dropped", 2), ("checkpoint", 70)]


def test_a_run_dir_the_learner_cannot_see_fails_the_run_naming_it(tmp_path: Path) -> None:
    from services.learner.ray_runs import STORAGE_MARKER, RayPlacement, RayRun
    from services.learner.run_process import RunFailed

    run = RayRun(_job(tmp_path / "run"), RayPlacement("127.0.0.1:1"), "r")  # type: ignore[arg-type]
    marker = tmp_path / "run" / STORAGE_MARKER.format(token="t1")
    marker.write_text("t1")
    run._check_storage("t1", "node-a", "")  # seen: fine, and cleaned up
    assert not marker.exists()
    with pytest.raises(RunFailed) as failed:
        run._check_storage("t2", "node-b", "")  # written on node-b's own disk: not here
    message = str(failed.value)
    assert str(tmp_path / "run") in message and "node-b" in message, message
    assert "storage every node shares, at the same path" in message, message
    with pytest.raises(RunFailed, match="FileNotFoundError: No such file"):
        run._check_storage("t3", "node-c", "FileNotFoundError: No such file or directory")


def test_a_dead_actor_is_replaced_a_bounded_number_of_times(tmp_path: Path, monkeypatch) -> None:
    from a2pr_core.checkpoint import checkpoint_path
    from services.learner import ray_runs
    from services.learner.run_process import RunFailed

    job = _job(tmp_path / "run")
    told: list[tuple] = []
    attempts: list[int] = []

    def dies_once(self, on_message, should_stop, evaluate_on_stop, poll_s) -> int:
        attempts.append(len(attempts))
        self.nodes.append(f"node-{len(attempts)}")
        if len(attempts) == 1:  # wrote its checkpoint at 100, and died before telling the learner
            path = checkpoint_path(job.run_dir / "checkpoints", 100)  # type: ignore[attr-defined]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"x")
            raise ray_runs._ActorDied("its node is gone")
        return 200

    monkeypatch.setattr(ray_runs.RayRun, "_attempt", dies_once)
    run = ray_runs.RayRun(job, ray_runs.RayPlacement("a", max_restarts=2), "r")  # type: ignore[arg-type]
    assert run.supervise(told.append, lambda: False) == 200
    assert run.restarts == 1 and run.nodes == ["node-1", "node-2"]
    assert [(m[0], m[1]) for m in told] == [("checkpoint", 100)]  # the lost message, told from the file

    def always_dies(self, on_message, should_stop, evaluate_on_stop, poll_s) -> int:
        self.nodes.append("node-x")
        raise ray_runs._ActorDied("its node is gone")

    monkeypatch.setattr(ray_runs.RayRun, "_attempt", always_dies)
    run = ray_runs.RayRun(job, ray_runs.RayPlacement("a", max_restarts=2), "r")  # type: ignore[arg-type]
    with pytest.raises(RunFailed, match="died 3 times, the last on node node-x: its node is gone"):
        run.supervise(told.append, lambda: False)
    run = ray_runs.RayRun(job, ray_runs.RayPlacement("a", max_restarts=2), "r")  # type: ignore[arg-type]
    assert run.supervise(told.append, lambda: True) == 100  # stopping: no new actor, its last checkpoint
    assert run.restarts == 0
