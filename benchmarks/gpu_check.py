"""The GPU check, one call of under ten minutes on a lent accelerator; JSON naming the device.

1. Equivalence: A2PR (official) built with the same seed on the CPU and on the device (so the
   same initial weights), fed the same batches and the same Gaussian draws (both algorithms'
   ``randn`` read one CPU generator each, seeded alike), stepped ``--equivalence-steps`` times
   with float32 matmuls at full precision; every loss and every parameter must agree within
   ``--rtol`` (fp32 rounding of different kernels, far below what a wrong formula moves).
2. Rates: steps/s of one seed and of ``--stacked`` seeds stacked in one process on the device
   (``a2pr_core.bench.learner.train_rate``/``stacked_rate``, a synthetic Hopper-shaped dataset).
3. Cells: the paper profile's locomotion A2PR cells (1M steps, the paper's protocol) in the
   budget's priority order, trained on the device until the time left runs out. A cell that
   reaches its last step is reported finished; one cut by the deadline is reported with the step
   it reached and its steps/s, never with a score, and its work directory (checkpoints every
   5k steps) stays under ``--work`` so that a later call resumes it (carry that folder back).

    python benchmarks/gpu_check.py --out $OUT/gpu_check.json --work $OUT/cells --budget-s 540

``tests/core/test_gpu_check.py`` runs the CPU half (``--device cpu``, tiny budgets) here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")


def device_name(device: str) -> str:
    import torch

    if device.startswith("cuda"):
        return f"{torch.cuda.get_device_name(torch.device(device))} (CUDA {torch.version.cuda})"
    return f"cpu: {platform.processor() or platform.machine()}"


def equivalence(device: str, steps: int, rtol: float, seed: int = 0) -> dict[str, Any]:
    """A2PR's step on the CPU and on ``device`` from the same weights, batches and draws."""
    import numpy as np
    import torch

    from a2pr_core.algos import build_algorithm
    from a2pr_core.bench.learner import OBS_DIM, synthetic_dataset
    from a2pr_core.config import resolve_algo_config
    from a2pr_core.data.dataset import Batch, ObservationNormalizer, TransitionBuffer
    from a2pr_core.precision import configure_matmul_precision

    configure_matmul_precision("highest")
    cfg = resolve_algo_config("a2pr", "hopper-medium-replay")
    algs = [build_algorithm("a2pr", cfg, OBS_DIM, 3, 1.0, torch.device(d), seed) for d in ("cpu", device)]
    for alg in algs:  # the same draws on both: one CPU generator each, seeded alike
        gen = torch.Generator().manual_seed(seed + 1)
        alg.randn = lambda shape, g=gen, d=alg.device: torch.randn(tuple(shape), generator=g).to(d)  # type: ignore[method-assign]
    ds = synthetic_dataset(4096, OBS_DIM, 3, seed=seed)
    buf = TransitionBuffer(ds, ObservationNormalizer.from_observations(ds.observations), torch.device("cpu"))
    rng = torch.Generator().manual_seed(seed + 2)
    worst_loss, worst_param = 0.0, 0.0
    for _ in range(steps):
        batch = buf.sample(cfg.batch_size, rng)
        outs = [alg.update(Batch(*(x.to(alg.device) for x in batch))) for alg in algs]
        for key in outs[0]:
            a, b = float(outs[0][key]), float(outs[1][key])
            worst_loss = max(worst_loss, abs(a - b) / max(abs(a), 1e-6))
    for name, net in algs[0].networks.items():
        for p, q in zip(net.parameters(), algs[1].networks[name].parameters()):
            p_, q_ = p.detach().numpy(), q.detach().cpu().numpy()
            worst_param = max(worst_param, float(np.abs(p_ - q_).max() / max(np.abs(p_).max(), 1e-6)))
    return {
        "steps": steps,
        "max_relative_loss_difference": worst_loss,
        "max_relative_parameter_difference": worst_param,
        "rtol": rtol,
        "passed": bool(worst_loss <= rtol and worst_param <= rtol),
    }


def rates(device: str, stacked: int, seconds: float) -> dict[str, Any]:
    import torch

    from a2pr_core.bench.learner import make_buffer, stacked_rate, synthetic_dataset, train_rate

    dev = torch.device(device)
    buf = make_buffer(synthetic_dataset(100_000), dev)
    one = train_rate("a2pr-official", buf, dev, seconds=seconds)
    many = stacked_rate("a2pr-official", buf, dev, list(range(stacked)), seconds=seconds)
    return {"one_seed_steps_per_s": one["steps_per_s"], f"stacked_{stacked}": many}


def cells(device: str, work: Path, deadline: float, dataset: str | None, max_cells: int) -> list[dict[str, Any]]:
    """Paper-profile locomotion A2PR cells in priority order until ``deadline`` (time.time())."""
    from a2pr_core.data import load_dataset
    from a2pr_core.experiments.suites import BUDGET_STAGES, PROFILES, get_suite
    from a2pr_core.training import Trainer

    suite, profile = get_suite("locomotion"), PROFILES["paper"]
    order = [t for u in BUDGET_STAGES[-1].units if u.suite == "locomotion" for t in (u.tasks or ())]
    todo = [c for t in order for c in suite.cells(profile, (t,)) if c.arm.label == "a2pr"][:max_cells]
    out = []
    for cell in todo:
        left = deadline - time.time()
        if left < 30:
            break
        cfg = replace(cell.train_config(), device=device, threads=1)
        data = load_dataset(dataset or cfg.dataset_name, size=profile.dataset_size)
        trainer = Trainer(cfg, data, work / cell.key.replace("/", "_"))
        started_at, t0 = trainer.step, time.time()
        stop = threading.Event()
        timer = threading.Timer(max(0.0, deadline - time.time()), stop.set)
        timer.start()
        try:
            result = trainer.run(stop)
        finally:
            timer.cancel()
        wall = time.time() - t0
        row: dict[str, Any] = {
            "cell": cell.key,
            "steps": cfg.steps,
            "started_at_step": started_at,
            "reached_step": result.final_step,
            "finished": not result.stopped,
            "wall_s": wall,
            "steps_per_s_with_evaluations": (result.final_step - started_at) / wall if wall > 0 else None,
        }
        if not result.stopped:
            row["final_score"] = result.final_score
        out.append(row)
        if result.stopped:
            break
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    p.add_argument("--device", default="cuda", help="the accelerator (default cuda); cpu runs the CPU half")
    p.add_argument("--out", type=Path, required=True, help="the JSON written")
    p.add_argument("--work", type=Path, default=Path("gpu_cells"), help="the cells' work directories")
    p.add_argument("--budget-s", type=float, default=540.0, help="wall seconds for the whole call (default 540)")
    p.add_argument("--equivalence-steps", type=int, default=20, help="steps of the CPU/device comparison")
    p.add_argument("--rtol", type=float, default=1e-4, help="relative tolerance of the comparison (fp32)")
    p.add_argument("--stacked", type=int, default=5, help="seeds of the stacked rate (default 5)")
    p.add_argument("--rate-seconds", type=float, default=10.0, help="seconds each rate is timed")
    p.add_argument("--cell-dataset", default=None, help="train the cells on this dataset instead (tests)")
    p.add_argument("--max-cells", type=int, default=12, help="at most this many cells")
    args = p.parse_args(argv)
    start = time.time()
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device here (run with --device cpu for the CPU half)")
    report: dict[str, Any] = {
        "device": device_name(args.device),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "budget_s": args.budget_s,
    }
    report["equivalence"] = equivalence(args.device, args.equivalence_steps, args.rtol)
    report["rates"] = rates(args.device, args.stacked, args.rate_seconds)
    report["cells"] = cells(args.device, args.work, start + args.budget_s, args.cell_dataset, args.max_cells)
    report["wall_s"] = time.time() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0 if report["equivalence"]["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
