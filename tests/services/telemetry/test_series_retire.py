"""Prometheus series of finished runs are retired: /metrics stays bounded over many runs.

A real learner with its /metrics endpoint and a stub trainer that reports a loss, a training
scalar and a checkpoint; five runs end one after the other and the learner keeps the series of
the newest two ended runs (``finished_telemetry_keep=2``). Scraped over HTTP.
"""

from __future__ import annotations

import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from services.learner.client import LearnerClient
from services.learner.server import serve
from services.records import TrainingProgress
from services.telemetry.prometheus_sink import LearnerMetrics
from tests.security.hostile import InstantTrainer


class ReportingTrainer(InstantTrainer):
    """Reports metrics and a checkpoint at its last step, then ends."""

    def __init__(self, cfg: Any, dataset: Any, out_dir: Path, callbacks: Any = (), evaluate: bool = False) -> None:
        super().__init__(cfg, dataset, out_dir, callbacks, evaluate)
        self.out_dir, self.callbacks = out_dir, list(callbacks)

    def run(self, stop_event: threading.Event | None = None) -> Any:
        for cb in self.callbacks:
            cb.on_metrics(self.cfg.steps, {"critic_loss": 1.0, "lmbda": 0.5})
            cb.on_checkpoint(self.cfg.steps, self.out_dir / "checkpoints" / "step_missing.a2pr")
        return super().run(stop_event)


def _runs_in(url: str) -> dict[str, int]:
    """Run label -> number of series carrying it."""
    text = urllib.request.urlopen(url, timeout=10).read().decode()
    counts: dict[str, int] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if "run" in sample.labels:
                counts[sample.labels["run"]] = counts.get(sample.labels["run"], 0) + 1
    return counts


def test_series_of_ended_runs_beyond_the_newest_two_are_retired(tmp_path: Path, data_dir: Path) -> None:
    server = serve(
        port=0,
        root_dir=tmp_path / "root",
        metrics_port=0,
        data_dir=data_dir,
        trainer_factory=ReportingTrainer,
        finished_telemetry_keep=2,
    )
    try:
        assert server.metrics_url is not None
        ids = []
        with LearnerClient(server.address) as client:
            for _ in range(5):
                run = client.start("td3bc", "hopper-random", 10, dataset="tiny-hopper.hdf5")
                ids.append(run.run_id)
                while not client.get(run.run_id).state.ended:
                    time.sleep(0.05)
        deadline = time.monotonic() + 20  # the learner's janitor looks every 5 s
        while set(counts := _runs_in(server.metrics_url)) != set(ids[-2:]) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert set(counts) == set(ids[-2:]), counts
        assert all(n >= 5 for n in counts.values()), counts  # the kept ones whole: steps, loss, metric, ...
        text = urllib.request.urlopen(server.metrics_url, timeout=10).read().decode()
        assert "a2pr_learner_active_runs 0.0" in text  # learner-wide series stay
    finally:
        server.stop()


def test_a_retired_sink_removes_every_series_and_ignores_later_updates() -> None:
    metrics = LearnerMetrics()
    sink = metrics.sink("r1", "td3bc", "hopper-random")
    sink.on_metrics(TrainingProgress(step=10, total_steps=10, steps_per_second=1.0, metrics={"a_loss": 1.0, "b": 2.0}))
    assert any(s.labels.get("run") == "r1" for f in metrics.registry.collect() for s in f.samples)
    sink.retire()
    sink.on_metrics(TrainingProgress(step=20, total_steps=10, steps_per_second=1.0, metrics={"a_loss": 1.0}))
    assert not any(s.labels.get("run") == "r1" for f in metrics.registry.collect() for s in f.samples)
