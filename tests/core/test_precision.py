"""``--matmul-precision``: exact float32 by default; reduced-precision matmuls only when asked,
recorded in the run's config, and close to the float32 values (README, "Reduced-precision matmuls")."""

from __future__ import annotations

import json

import pytest
import torch

from a2pr_core.algos import build_algorithm
from a2pr_core.bench import learner as bench
from a2pr_core.config import resolve_algo_config
from a2pr_core.precision import configure_matmul_precision
from services.cli.main import main


def _losses(precision: str, steps: int = 6) -> list[dict[str, float]]:
    configure_matmul_precision(precision)
    buffer = bench.make_buffer(bench.synthetic_dataset(2_000), torch.device("cpu"))
    cfg = resolve_algo_config("a2pr", "hopper-medium", {})
    alg = build_algorithm("a2pr", cfg, bench.OBS_DIM, bench.ACT_DIM, bench.MAX_ACTION, torch.device("cpu"), 0)
    out = []
    for _ in range(steps):
        metrics = alg.update(buffer.sample(cfg.batch_size, alg.generator))
        out.append({k: float(v) for k, v in metrics.items()})
    return out


def test_highest_is_the_default_and_reproduces_itself():
    assert torch.get_float32_matmul_precision() == "highest"
    assert _losses("highest") == _losses("highest")


def test_medium_stays_close_to_float32_and_changes_values_where_the_cpu_has_bf16():
    exact, reduced = _losses("highest"), _losses("medium")
    assert torch.get_float32_matmul_precision() == "medium"
    # The first step sees the same weights: what differs is the matmuls' rounding alone.
    for key, value in exact[0].items():
        assert reduced[0][key] == pytest.approx(value, rel=1e-2, abs=1e-4), key
    # Later steps drift (advantage signs near eps_A flip), the TD and value losses stay close.
    for e, r in zip(exact, reduced):
        for key in ("critic_loss", "value_loss"):
            assert r[key] == pytest.approx(e[key], rel=1e-2), key
    if torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported():
        assert reduced != exact  # the setting reached the matmuls


def test_unknown_precision_is_refused_naming_the_setting():
    with pytest.raises(ValueError, match="matmul_precision.*'fp8'"):
        configure_matmul_precision("fp8")


def test_cli_train_records_the_precision_it_trained_with(tmp_path, hopper_hdf5):
    out = tmp_path / "run"
    code = main(
        [
            "train",
            "--algo",
            "td3bc",
            "--task",
            "hopper-random",
            "--dataset",
            str(hopper_hdf5),
            "--steps",
            "20",
            "--eval-every",
            "0",
            "--eval-episodes",
            "1",
            "--mc-states",
            "0",
            "--set",
            "batch_size=32",
            "--matmul-precision",
            "medium",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    assert json.loads((out / "config.json").read_text())["train"]["matmul_precision"] == "medium"
    assert torch.get_float32_matmul_precision() == "medium"


# -- denormals (TrainConfig.flush_denormal; docs/performance.md, "Denormals") ------------------

DENORMAL = 1e-39  # below float32's smallest normal (1.18e-38), above its smallest denormal


def _denormal_survives() -> bool:
    return bool((torch.tensor([DENORMAL]) * 1.0).item() != 0.0)


def test_flushing_denormals_acts_inside_the_block_only():
    from a2pr_core.precision import flushing_denormals

    assert _denormal_survives()
    with flushing_denormals(True) as active:
        if active:  # x86 and ARM CPUs have the mode
            assert not _denormal_survives()
    assert _denormal_survives()
    with flushing_denormals(False) as active:
        assert not active and _denormal_survives()


def test_training_flushes_denormals_only_around_its_steps(tmp_path, hopper_hdf5, monkeypatch):
    """The steps run flushed (or not, with --no-flush-denormal), the evaluations and the caller's
    thread afterwards are in the default mode, and the flag is recorded in config.json."""
    from a2pr_core.algos.td3 import TD3BC
    from a2pr_core.training import Trainer

    seen: dict[str, list[bool]] = {"update": [], "evaluate": []}
    update = TD3BC.update

    def spying_update(self, batch):
        seen["update"].append(not _denormal_survives())
        return update(self, batch)

    monkeypatch.setattr(TD3BC, "update", spying_update)
    evaluate = Trainer.run_evaluations

    def spying_evaluations(self):
        seen["evaluate"].append(not _denormal_survives())
        return evaluate(self)

    monkeypatch.setattr(Trainer, "run_evaluations", spying_evaluations)
    for flag in ("--flush-denormal", "--no-flush-denormal"):
        seen = {"update": [], "evaluate": []}
        out = tmp_path / flag
        args = ["train", "--algo", "td3bc", "--task", "hopper-random", "--dataset", str(hopper_hdf5)]
        args += ["--steps", "20", "--eval-every", "10", "--eval-episodes", "1", "--mc-states", "0"]
        args += ["--set", "batch_size=32", "--out", str(out), "--no-progress", flag]
        assert main(args) == 0
        flushed = flag == "--flush-denormal"
        assert seen["update"] == [flushed] * 20 and seen["evaluate"] == [False, False]
        assert json.loads((out / "config.json").read_text())["train"]["flush_denormal"] is flushed
        assert _denormal_survives()


def test_bench_denormals_compares_the_two_modes_from_one_checkpoint(tmp_path, hopper_hdf5):
    from a2pr_core.checkpoint import list_checkpoints

    out = tmp_path / "run"
    args = ["train", "--algo", "a2pr", "--task", "hopper-random", "--dataset", str(hopper_hdf5), "--steps", "10"]
    args += ["--eval-every", "0", "--eval-episodes", "0", "--mc-states", "0", "--set", "batch_size=16"]
    assert main([*args, "--out", str(out), "--no-progress"]) == 0
    ckpt = list_checkpoints(out / "checkpoints")[-1][1]
    result = bench.bench_denormals(ckpt, steps=5, rounds=2)
    assert result["step"] == 10 and result["updates_per_run"] == 5
    assert [len(v) for v in result["steps_per_cpu_s"].values()] == [2, 2] and result["speedup"] > 0
    assert result["parameters_bit_identical"] is True  # a 10-step run has no denormals to flush
    vae = result["denormals_at_start"]["vae"]
    assert vae["parameters"] > 0 and {"denormal_exp_avg", "denormal_exp_avg_sq"} <= vae.keys()
