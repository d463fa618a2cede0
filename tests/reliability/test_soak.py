"""A small ``a2pr bench soak``: one learner (runs in their own processes), an evaluator on a local
Ray, readers, a stopped run, a learner SIGKILL and restart, an evaluator actor killed, 20 idle
connections; every invariant of the soak holds.

Slow (a few minutes on 2 cores): ``make test-slow`` or ``pytest -m slow tests/reliability/test_soak.py``.
Nine runs are too few for the growth bounds (fitted after 30 runs past the restart); the
committed soak (docs/reliability.md, "Soak") checks those.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli.bench_soak import SoakConfig, run_soak


@pytest.mark.slow
def test_a_small_soak_holds_its_invariants(tmp_path: Path) -> None:
    cfg = SoakConfig(
        runs=9,
        concurrency=3,
        sample_every=3,
        idle_connections=20,
        kill_learner_at=0.2,
        kill_actor_at=0.5,
        stop_fraction=0.3,
        time_limit_s=900,
        root=tmp_path / "root",
    )
    result = run_soak(cfg, log=print)
    (tmp_path / "soak.json").write_text(json.dumps(result, indent=2))
    invariants = result["invariants"]
    for name, check in invariants.items():
        assert check["ok"], (name, check)
    assert result["runs_started"] == 9 and not result["timed_out"]
    faults = [f["fault"] for f in result["faults"]]
    assert faults == ["learner SIGKILL and restart", "evaluator actor killed (ray.kill)"]
    assert invariants["every_run_final"]["states"].get("completed", 0) >= 1
    assert invariants["no_evaluation_lost_or_duplicated"]["results"] > 0
    idle = result["idle_connections"]
    assert idle["closed_by_learner"] == 20 and idle["learner_fds_after"] <= idle["learner_fds_before"] + 1
    assert len(result["samples"]) >= 4
