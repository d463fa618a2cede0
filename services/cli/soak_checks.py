"""What ``a2pr bench soak`` (``services.cli.bench_soak``) judges at the end: every run final, no
evaluation lost or duplicated, no step going down, growth per 100 runs within its bounds, ListRuns
latency; and the PNG of the sampled curves."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.soak_learner import Readers

#: Allowed growth per 100 runs (after the restart), and why:
GROWTH_BOUNDS: dict[str, tuple[float, str]] = {
    "rss_mb": (
        32.0,
        "nothing of a finished run stays in memory past its telemetry (20 runs kept); this leaves "
        "room for allocator and SQLite page-cache noise, not for a leak of ~0.3 MB per run",
    ),
    "fds": (
        8.0,
        "a finished run holds no file once its telemetry closes: open files are bounded by the active "
        "runs plus the 20 kept",
    ),
    "threads": (8.0, "as for files: an MCAP flush thread per open segment, bounded the same way"),
    "series": (60.0, "Prometheus series of ended runs are retired beyond the 20 newest: bounded, not per run"),
    "metrics_kb": (8.0, "follows the series"),
    "registry_kb": (
        1024.0,
        "the registry keeps every run's row and results by design (~1-3 KB a run): "
        "growth is expected, but linear and small",
    ),
}
#: Runs after the restart before growth is fitted: the learner keeps the telemetry of its 20
#: newest ended runs open, plus the active ones; until then the figures fill up by design.
WARM_UP_RUNS = 30
#: ListRuns (one page of 100) may get slower while the page fills; after that, its p50 at the
#: last sample is at most this factor of its p50 at the first sample with a full page, plus 10 ms.
LATENCY_FACTOR = 2.0


def fit_growth(samples: list[dict[str, Any]]) -> dict[str, float | None]:
    """Least-squares slope of each figure against runs ended, per 100 runs."""
    out: dict[str, float | None] = {}
    x = np.asarray([s["runs_ended"] for s in samples], dtype=float)
    for key in GROWTH_BOUNDS:
        if len(samples) < 2 or np.ptp(x) == 0:
            out[key] = None
            continue
        y = np.asarray([s[key] for s in samples], dtype=float)
        out[key] = round(float(np.polyfit(x, y, 1)[0] * 100), 2)
    return out


# ---------------------------------------------------------------------------------- invariants


def growth_invariants(after: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``bounded_growth`` and ``list_runs_latency``, from the samples after the learner's restart."""
    # Growth is fitted once the learner is past its warm-up after the restart: the telemetry of
    # the newest FINISHED_KEPT ended runs stays open by design, so the first runs add to it.
    warm = [s for s in after if s["runs_ended"] >= (after[0]["runs_ended"] if after else 0) + WARM_UP_RUNS]
    growth = fit_growth(warm)
    bounds_ok = {k: (v is None or v <= GROWTH_BOUNDS[k][0]) for k, v in growth.items()}
    full = [s for s in after if s["runs_ended"] >= 100 and s["list_runs_calls"] > 0]
    latency_ok = True
    if len(full) >= 2:
        latency_ok = full[-1]["list_runs_p50_ms"] <= LATENCY_FACTOR * full[0]["list_runs_p50_ms"] + 10
    bounded_growth = {
        "ok": all(bounds_ok.values()),
        "per_100_runs": growth,
        "within": bounds_ok,
        "fitted_over": [s["runs_ended"] for s in warm],
    }
    list_runs_latency = {
        "ok": latency_ok,
        "rule": f"p50 at the last sample <= {LATENCY_FACTOR} x p50 at the first sample with 100 runs + 10 ms",
    }
    return {"bounded_growth": bounded_growth, "list_runs_latency": list_runs_latency}


def check_invariants(
    client: Any,
    root: Path,
    run_ids: list[str],
    stopped: set[str],
    readers: Readers,
    checkpoint_every: int,
    errors: Counter[str],
) -> dict[str, dict[str, Any]]:
    """The invariants the learner's record and the readers' view must hold (the module's list)."""
    from a2pr_core.checkpoint import list_checkpoints
    from services.records import EvalKind, RunState

    final = {RunState.COMPLETED, RunState.STOPPED}
    runs = {r.run_id: r for r in client.list(page_size=1000)}
    not_final = {i: runs[i].state.value for i in run_ids if i in runs and runs[i].state not in final}
    missing = [i for i in run_ids if i not in runs]
    lost: dict[str, list[int]] = {}
    duplicated: dict[str, list[Any]] = {}
    results_total = 0
    kinds = {EvalKind.RETURNS.value, EvalKind.VALUE.value}
    for run_id in run_ids:
        run = runs.get(run_id)
        if run is None:
            continue
        results, skipped = client.evaluations(run_id)
        results_total += len(results)
        keys = Counter((r.step, r.kind.value, r.noise_sigma) for r in results)
        dups = [k for k, n in keys.items() if n > 1]
        if dups:
            duplicated[run_id] = dups
        have: dict[int, set[str]] = defaultdict(set)
        for r in results:
            have[r.step].add(r.kind.value)
        scheduled = [
            s
            for s, _ in list_checkpoints(root / "runs" / run_id / "checkpoints")
            if s % checkpoint_every == 0 or s == run.last_checkpoint_step
        ]
        gaps = [s for s in scheduled if not (have[s] >= kinds or s in set(skipped))]
        if gaps:
            lost[run_id] = gaps
    backwards: list[dict[str, Any]] = []
    with readers.lock:
        for run_id, steps in readers.list_steps.items():
            if any(b < a for a, b in zip(steps, steps[1:], strict=False)):
                backwards.append({"reader": "ListRuns", "run": run_id, "steps": steps[:50]})
        for run_id, steps in readers.watch_steps:
            if any(b < a for a, b in zip(steps, steps[1:], strict=False)):
                backwards.append({"reader": "WatchRun", "run": run_id, "steps": steps[:50]})
        watched = len(readers.watch_steps)
        other_errors = dict(readers.errors + errors)
    return {
        "every_run_final": {
            "ok": not not_final and not missing,
            "runs": len(run_ids),
            "states": dict(Counter(runs[i].state.value for i in run_ids if i in runs)),
            "not_final": not_final,
            "missing": missing,
        },
        "no_evaluation_lost_or_duplicated": {
            "ok": not lost and not duplicated,
            "results": results_total,
            "lost": lost,
            "duplicated": duplicated,
        },
        "step_never_decreases": {
            "ok": not backwards,
            "list_runs_runs_seen": len(readers.list_steps),
            "watch_streams": watched,
            "backwards": backwards[:10],
        },
        "no_errors_but_while_the_learner_was_down": {"ok": not other_errors, "errors": other_errors},
    }


# ------------------------------------------------------------------------------------- plot


def plot_soak(result: dict[str, Any], path: Path) -> None:
    """One PNG: each sampled figure against runs ended, the learner's restart marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = result["samples"]
    panels = [
        ("rss_mb", "learner RSS (MB)"),
        ("fds", "open file descriptors"),
        ("threads", "threads"),
        ("series", "/metrics series"),
        ("metrics_kb", "/metrics size (KB)"),
        ("registry_kb", "registry on disk (KB)"),
        (("list_runs_p50_ms", "list_runs_p99_ms"), "ListRuns page of 100 (ms): p50, p99"),
    ]
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    restart = result.get("samples_after_restart_from", 0)
    for ax, (key, title) in zip(axes.flat, panels, strict=False):
        for k in key if isinstance(key, tuple) else (key,):
            points = [(s["runs_ended"], s[k]) for s in samples if s[k] is not None]
            ax.plot([p[0] for p in points], [p[1] for p in points], marker="o", label=k)
        if 0 < restart < len(samples):
            ax.axvline(samples[restart]["runs_ended"], color="grey", linestyle=":", label="after the learner restart")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("runs ended")
        ax.set_ylim(bottom=0)
    axes.flat[0].legend(fontsize=7)
    axes.flat[6].legend(fontsize=7)
    axes.flat[7].axis("off")
    verdict = "all invariants hold" if result["ok"] else "INVARIANTS FAILED"
    axes.flat[7].text(
        0.0,
        0.5,
        f"a2pr bench soak\n{result['runs_started']} runs, {result['wall_s']:.0f} s\n{verdict}\n"
        + "\n".join(f"{k}: {v}/100 runs" for k, v in result["invariants"]["bounded_growth"]["per_100_runs"].items()),
        fontsize=9,
        va="center",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
