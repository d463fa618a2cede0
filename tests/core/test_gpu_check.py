"""The GPU check's CPU half: the script runs end to end with ``--device cpu`` and tiny budgets,
its comparison passes on identical devices and would catch a changed step, and a cell cut by
the deadline is reported with the step it reached, never with a score."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu_check.py"


@pytest.fixture(scope="module")
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_cpu_half_end_to_end(tmp_path, gpu_check, hopper_hdf5):
    torch.set_num_threads(1)
    out = tmp_path / "gpu.json"
    argv = ["--device", "cpu", "--out", str(out), "--work", str(tmp_path / "cells"), "--budget-s", "45"]
    argv += ["--equivalence-steps", "4", "--stacked", "2", "--rate-seconds", "0.3"]
    argv += ["--cell-dataset", str(hopper_hdf5), "--max-cells", "1"]
    assert gpu_check.main(argv) == 0
    report = json.loads(out.read_text())
    assert report["device"].startswith("cpu") and report["torch"] == torch.__version__
    eq = report["equivalence"]
    assert eq["passed"] and eq["max_relative_loss_difference"] == 0.0 and eq["max_relative_parameter_difference"] == 0.0
    assert report["rates"]["one_seed_steps_per_s"] > 0 and report["rates"]["stacked_2"]["seeds"] == 2
    (cell,) = report["cells"]
    assert cell["cell"] == "a2pr/hopper-medium-replay/s0" and cell["steps"] == 1_000_000
    assert not cell["finished"] and 0 < cell["reached_step"] < 1_000_000 and "final_score" not in cell
    assert (tmp_path / "cells" / "a2pr_hopper-medium-replay_s0" / "checkpoints").is_dir()


def test_the_comparison_sees_a_changed_step(gpu_check, monkeypatch):
    """On identical devices the two algorithms agree exactly; perturb one side's draws and the
    comparison fails, so a device whose step differs cannot pass."""
    from a2pr_core.algos import a2pr

    real = a2pr.A2PR.update
    calls = {"n": 0}

    def update(self, batch):
        calls["n"] += 1
        if calls["n"] % 2 == 0:  # the second algorithm of each pair
            with torch.no_grad():
                next(self.networks["critic"].parameters()).mul_(1.001)
        return real(self, batch)

    monkeypatch.setattr(a2pr.A2PR, "update", update)
    assert not gpu_check.equivalence("cpu", 3, 1e-4)["passed"]
