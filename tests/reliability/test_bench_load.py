"""``a2pr bench load`` runs end to end and reports its figures (never asserted: only their
presence and that no request failed)."""

from __future__ import annotations

import json
from pathlib import Path

from services.cli.main import main


def test_bench_load_reports_latency_errors_and_training_speed(tmp_path: Path) -> None:
    out = tmp_path / "load.json"
    rc = main(["bench", "load", "--clients", "2", "--evaluators", "1", "--duration", "2", "--batch-size", "32",
               "--checkpoint-every", "50", "--transitions", "500", "--out", str(out)])
    result = json.loads(out.read_text())
    assert rc == 0 and result["error_count"] == 0, result["errors"]
    for name in ("GetRun", "ListRuns", "WatchRun"):
        assert result["latency"][name]["count"] > 0 and {"p50_ms", "p95_ms", "p99_ms"} <= set(result["latency"][name])
    assert result["checkpoint_stream"]["checkpoints_received"] > 0
    for phase in ("without_load_before", "with_load", "without_load_after"):
        assert result["training"][phase]["steps_per_second"] > 0
