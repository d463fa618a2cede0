"""EvaluatorPool on a real local Ray (2 CPUs): merged reports, a killed actor, a failing item."""

from __future__ import annotations

import math
import threading

import ray

from services.evaluator.actors import EvaluatorWorker, WorkItem
from services.evaluator.pool import CheckpointEvaluation, EvalPlan, EvaluatorPool, plan_items

from .conftest import HOPPER_REF


def test_plan_items_split_every_kind_over_the_actors() -> None:
    items = plan_items("r", 100, EvalPlan(episodes=5, mc_states=3, noise_sigmas=(0.1, 1.0), seed=2), parts=2)
    by_kind = {}
    for it in items:
        by_kind.setdefault((it.kind, it.noise_sigma), []).extend(it.indices)
    assert by_kind == {
        ("value", 0.0): [0, 1, 2],
        ("returns", 0.0): [0, 1, 2, 3, 4],
        ("noisy", 0.1): [0, 1, 2, 3, 4],
        ("noisy", 1.0): [0, 1, 2, 3, 4],
    }
    assert len(items) == 8 and all(it.seed == 2 and it.step == 100 for it in items)
    assert [it.item_id for it in items] == list(range(8))


def test_all_three_kinds_per_checkpoint_identical_to_one_worker(pool: EvaluatorPool, checkpoint: bytes) -> None:
    plan = EvalPlan(episodes=6, mc_states=4, noise_sigmas=(0.5,), seed=3)
    out = pool.evaluate("run-a", checkpoint, plan)
    assert out.step == 5000 and not out.failed and out.errors == 0
    kinds = [(r.kind, r.noise_sigma) for r in out.reports]
    assert kinds == [("returns", 0.0), ("value", 0.0), ("noisy", 0.5)]
    for r in out.reports:
        assert all(math.isfinite(v) for v in r.metrics.values()), r.metrics
    assert out.reports[0].metrics["episodes"] == 6 and out.reports[1].metrics["states"] == 4
    assert out.episodes == 16 and out.env_steps > 0
    # Bit-identical to one plain worker doing everything.
    worker = EvaluatorWorker(0)
    eps = worker.run(WorkItem("x", 5000, "returns", tuple(range(6)), seed=3), checkpoint).episodes
    assert out.reports[0].details["returns"] == [e.episode_return for e in eps]
    vals = worker.run(WorkItem("x", 5000, "value", tuple(range(4)), seed=3), checkpoint).samples
    assert out.reports[1].details["true_values"] == [s.true_value for s in vals]
    assert out.reports[0].metrics["normalized_score"] == 100 * (
        (sum(e.episode_return for e in eps) / 6 - HOPPER_REF[0]) / (HOPPER_REF[1] - HOPPER_REF[0])
    ) or math.isclose(
        out.reports[0].metrics["normalized_score"],
        100 * ((sum(e.episode_return for e in eps) / 6 - HOPPER_REF[0]) / (HOPPER_REF[1] - HOPPER_REF[0])),
    )


def kill_with_its_first_item(pool: EvaluatorPool, index: int, killed: threading.Event) -> None:
    """Kill the actor of slot ``index`` right after the pool hands it its first item, so the kill
    lands with work in flight however fast the machine runs the evaluation (a timer once fired
    after a fast evaluation had ended, and killed the actor in the next test)."""
    victim = pool._actors[index]

    class Handle:
        def __getattr__(self, name: str) -> object:
            return getattr(victim, name)

        @property
        def run_ref(self) -> object:
            class Remote:
                def remote(self, *args: object, **kwargs: object) -> object:
                    obj = victim.run_ref.remote(*args, **kwargs)
                    if not killed.is_set():
                        ray.kill(victim)
                        killed.set()
                    return obj

            return Remote()

    pool._actors[index] = Handle()


def test_killed_actor_is_replaced_and_the_result_is_complete(pool: EvaluatorPool, checkpoint: bytes) -> None:
    victim = pool.actors[0]
    ray.get(victim.describe.remote())
    killed = threading.Event()

    kill_with_its_first_item(pool, 0, killed)
    plan = EvalPlan(episodes=60, mc_states=30, noise_sigmas=(0.5,), seed=1)
    out = pool.evaluate("run-kill", checkpoint, plan, step=200, items_per_kind=6)
    assert killed.is_set()
    assert out.actors_replaced >= 1 and out.errors >= 1 and out.retries >= 1 and not out.failed
    counts = {(r.kind, r.noise_sigma): r.metrics.get("episodes", r.metrics.get("states")) for r in out.reports}
    assert counts == {("returns", 0.0): 60, ("value", 0.0): 30, ("noisy", 0.5): 60}
    assert pool.size == 2 and pool.actors[0] is not victim
    assert [d["worker_index"] for d in pool.wait_ready()] == [0, 1]


def test_a_failing_item_fails_its_kind_only_and_the_pool_goes_on(pool: EvaluatorPool, checkpoint: bytes) -> None:
    tampered = bytearray(checkpoint)
    tampered[-10] ^= 0xFF  # header intact (the driver can read the step), tensors fail the checksum
    bad = EvaluatorPool.__new__(EvaluatorPool)  # same actors, fewer retries
    bad.__dict__.update(pool.__dict__)
    bad.max_retries = 1
    out = bad.evaluate("run-bad", bytes(tampered), EvalPlan(episodes=2, mc_states=2), step=300)
    assert out.reports == [] and set(out.failed) == {("returns", 0.0), ("value", 0.0)}
    assert "checksum" in out.failed[("returns", 0.0)]
    assert out.errors >= 2 and out.actors_replaced == 0
    good = pool.evaluate("run-bad", checkpoint, EvalPlan(episodes=2, mc_states=0), step=400)
    assert [r.kind for r in good.reports] == ["returns"] and not good.failed


class _StarvedReplacements(EvaluatorPool):
    """A pool whose replacements, once ``starve`` is set, ask for more of Ray's ``memory``
    resource than is free: Ray keeps them PENDING, as when the node of the dead actor is gone and
    no CPU is free elsewhere (a killed actor's own resources are freed, so the test cannot rely on
    them staying taken)."""

    starve = False
    replacement_memory = 0

    def _start(self, index: int) -> object:
        if self.starve:
            return self._cls.options(memory=self.replacement_memory).remote(index, self.base_seed, self.batch)
        return super()._start(index)


def test_work_goes_to_the_live_actor_while_the_replacement_cannot_be_scheduled(
    ray_cluster: None, checkpoint: bytes
) -> None:
    """A pool of 2 on a cluster with no room for a replacement: one actor killed mid-evaluation,
    the evaluation completes on the survivor with every result once; the replacement joins when
    room is made and then gets work."""
    free = int(ray.available_resources()["memory"])
    unit = free // 8
    # The actors take no CPU (the session's pool fixture may hold both): Ray's memory resource
    # is what is made scarce.
    pool = _StarvedReplacements(2, actor_options={"num_cpus": 0, "memory": unit})
    hog_cls = ray.remote(num_cpus=0, memory=free - 2 * unit - unit // 2)(_Hog)
    hog = hog_cls.remote()
    try:
        ray.get(hog.ping.remote(), timeout=120)
        pool.wait_ready(timeout=180)
        pool.starve, pool.replacement_memory = True, 2 * unit  # 1.5 units free once one actor dies
        victim = pool.actors[0]
        killed = threading.Event()
        kill_with_its_first_item(pool, 0, killed)
        plan = EvalPlan(episodes=200, mc_states=60, seed=1)  # 1-2 s on two idle cores
        result: list[object] = []
        # In a thread: before the fix the retried item waited on the pending actor forever.
        runner = threading.Thread(
            target=lambda: result.append(pool.evaluate("run-starved", checkpoint, plan, step=600, items_per_kind=8)),
            daemon=True,
        )
        runner.start()
        runner.join(timeout=240)
        assert result, "the evaluation stalled on the replacement that Ray could not schedule"
        assert killed.is_set()
        out = result[0]
        assert isinstance(out, CheckpointEvaluation)
        assert out.errors >= 1 and out.actors_replaced == 1 and out.retries >= 1 and not out.failed
        assert pool.ready_count == 1 and pool.actors[0] is not victim
        pending, _ = ray.wait([pool.actors[0].describe.remote()], timeout=0.5)
        assert pending == []  # still not scheduled
        # Every result once, and the very values of one plain worker doing it all.
        worker = EvaluatorWorker(0)
        eps = worker.run(WorkItem("x", 600, "returns", tuple(range(200)), seed=1), checkpoint).episodes
        vals = worker.run(WorkItem("x", 600, "value", tuple(range(60)), seed=1), checkpoint).samples
        returns, value = out.reports
        assert returns.details["returns"] == [e.episode_return for e in eps]
        assert value.details["true_values"] == [s.true_value for s in vals]
        assert returns.metrics["episodes"] == 200 and value.metrics["states"] == 60 and out.episodes == 260

        # Room is made: the replacement starts, joins through its probe and gets work.
        ray.kill(hog)
        assert ray.get(pool.actors[0].describe.remote(), timeout=180)["worker_index"] == 0
        assert pool.ready_count == 1  # the pool has not seen it answer yet
        again = pool.evaluate("run-starved", checkpoint, EvalPlan(episodes=8, mc_states=0, seed=1), step=700)
        assert not again.failed and again.errors == 0 and again.reports[0].metrics["episodes"] == 8
        assert pool.ready_count == 2
        assert ray.get(pool.actors[0].describe.remote(), timeout=60)["items_done"] >= 1
    finally:
        pool.close()
        ray.kill(hog)


class _Hog:
    """Holds Ray resources (its options say which) while it lives."""

    def ping(self) -> int:
        return 1


class _Unstartable(EvaluatorWorker):
    """The worker, but its constructor raises: the actor dies before it answers."""

    def __init__(self, *args: object) -> None:
        raise RuntimeError("cannot start")


class _UnstartablePool(EvaluatorPool):
    def _start(self, index: int) -> object:
        return ray.remote(num_cpus=0, max_restarts=0)(_Unstartable).remote(index)


def test_actors_that_cannot_start_fail_the_evaluation_instead_of_hanging(ray_cluster: None, checkpoint: bytes) -> None:
    pool = _UnstartablePool(1, max_retries=1)
    try:
        out = pool.evaluate("run-unstartable", checkpoint, EvalPlan(episodes=2, mc_states=2), step=800)
        assert out.reports == [] and set(out.failed) == {("returns", 0.0), ("value", 0.0)}
        assert out.failed[("returns", 0.0)] == "no evaluator actor could be started"
        assert out.errors == 2 and out.actors_replaced == 1 and pool.ready_count == 0
    finally:
        pool.close()
