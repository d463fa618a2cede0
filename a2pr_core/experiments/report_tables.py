"""The suite report's markdown tables (lists of lines): each suite's score table, the paper's
Table 2 layout (``table2_markdown``) or the published numbers under the same names, the
aggregates, the maze suites' goal shares and start actions, and the per-cell compute ledger.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from a2pr_core.experiments.report_data import (
    MAZE_GOAL_LABELS,
    maze_goal_shares,
    maze_runs,
    maze_start_actions,
    score_table,
)
from a2pr_core.experiments.suites import Profile, Suite

if TYPE_CHECKING:
    from a2pr_core.data import Dataset


def score_markdown(results: list[dict[str, Any]]) -> list[str]:
    """Per task and arm: the final-10 mean ± standard error (seeds), and the best evaluation."""
    table = score_table(results)
    tasks = sorted({t for t, _ in table})
    arms = sorted({a for _, a in table})
    lines = [
        "| task | "
        + " | ".join(f"{a} (final 10)" for a in arms)
        + " | "
        + " | ".join(f"{a} best" for a in arms)
        + " |",
        "|---" * (1 + 2 * len(arms)) + "|",
    ]
    for t in tasks:
        cells = [
            f"{table[(t, a)]['mean']:.1f} ± {table[(t, a)]['se']:.1f} (n={table[(t, a)]['seeds']})"
            if (t, a) in table
            else "—"
            for a in arms
        ]
        bests = [f"{table[(t, a)]['best']:.1f}" if (t, a) in table else "—" for a in arms]
        lines.append(f"| {t} | " + " | ".join(cells) + " | " + " | ".join(bests) + " |")
    return lines + [""]


def published_markdown(suite: Suite, profile: Profile, results: list[dict[str, Any]]) -> list[str]:
    """Ours beside the paper's: the Table 2 layout (locomotion), else the published numbers
    under the same names, else a line saying there are none."""
    return (
        (table2_markdown(results, suite.tasks_for(profile), profile) if suite.name == "locomotion" else [])
        or paper_table(results)
        or [
            "No published numbers under these task and arm names: `a2pr_core/experiments/paper_numbers.py` holds "
            "the tables transcribed so far (the D4RL tables of TD3+BC, IQL and A2PR), and this "
            f"suite reproduces {suite.reproduces}. What compares with the paper here is the claim's outcome, "
            "not the values.",
            "",
        ]
    )


def aggregates_markdown(agg: dict[str, dict[str, Any]]) -> list[str]:
    """The aggregates (``report_data.aggregates``) with their intervals; none without any."""
    if not agg:
        return []
    lines = [
        "Aggregates over tasks x seeds (normalized score / 100, 95% stratified-bootstrap CI, rliable):",
        "",
        "| arm | mean | median | IQM | optimality gap |",
        "|---|---|---|---|---|",
    ]
    for arm, v in agg.items():
        lines.append(
            f"| {arm} | "
            + " | ".join(
                f"{v[k]['value']:.3f} [{v[k]['ci'][0]:.3f}, {v[k]['ci'][1]:.3f}]"
                for k in ("mean", "median", "iqm", "optimality_gap")
            )
            + " |"
        )
    return lines + [""]


def maze_goal_markdown(results: list[dict[str, Any]]) -> list[str]:
    """Per maze variant and arm: where the recorded episodes end."""
    sources = sorted({str(t.get("source", "final checkpoint")) for _, t in maze_runs(results)})
    lines = [
        f"Where the recorded episodes end (all seeds; {', '.join(sources)}; "
        f"each step's episodes from the start state):",
        "",
        "| dataset | arm | episodes | " + " | ".join(MAZE_GOAL_LABELS) + " |",
        "|---" * (3 + len(MAZE_GOAL_LABELS)) + "|",
    ]
    for t in sorted({r["task"] for r, _ in maze_runs(results)}):
        for arm, v in maze_goal_shares(results, t).items():
            lines.append(
                f"| {t} | {arm} | {int(v['episodes'])} | " + " | ".join(f"{v[g]:.0%}" for g in MAZE_GOAL_LABELS) + " |"
            )
    return lines + [""]


def start_action_markdown(datasets: dict[str, Dataset]) -> list[str]:
    """Per maze variant (task -> its dataset, in order): the dataset's mean action near the start
    and its cosine with the direction to each goal (``report_data.maze_start_actions``)."""
    lines = [
        "The dataset's mean action within 0.5 of the start, and its cosine with the direction to each "
        "goal (at the start, a policy fitted by mean squared error, as BC terms are, regresses to this "
        "mean; `report_data.maze_start_actions`):",
        "",
        "| dataset | transitions | mean action | length | "
        + " | ".join(f"cos to {g}" for g in MAZE_GOAL_LABELS[:3])
        + " |",
        "|---" * 7 + "|",
    ]
    for t, ds in datasets.items():
        sa = maze_start_actions(ds)
        lines.append(
            f"| {t} | {sa['transitions']} | ({sa['mean_action'][0]:+.3f}, {sa['mean_action'][1]:+.3f}) | "
            f"{sa['length']:.3f} | " + " | ".join(f"{c:+.2f}" for c in sa["cos"]) + " |"
        )
    return lines + [""]


def table2_markdown(results: list[dict[str, Any]], tasks: Sequence[str], profile: Profile) -> list[str]:
    """The paper's Table 2 layout for ``tasks``: ours (final 10, mean ± standard error over the
    last 10 evaluations and the seeds) beside the paper's A2PR, TD3+BC and IQL columns."""
    from a2pr_core.experiments.paper_numbers import A2PR_2024_SE, table2

    table = score_table(results)
    arms = (("a2pr", "A2PR"), ("td3bc", "TD3+BC"), ("iql", "IQL"))

    def ours(t: str, a: str) -> str:
        v = table.get((t, a))
        return f"{v['mean']:.1f} ± {v['se']:.1f} (n={v['seeds']})" if v else "—"

    def theirs(t: str, a: str) -> str:
        x = table2(t, a)
        if math.isnan(x):
            return "—"
        return f"{x:.2f} ± {A2PR_2024_SE[t]:.2f}" if a == "a2pr" else f"{x:.1f}"

    lines = [
        "The paper's Table 2 layout, ours beside the paper's (D4RL normalized score). Comparable: the "
        "scale, the task names and the averaging (final 10 evaluations). Not comparable: the data (a2pr's "
        "own D4RL-style datasets on Gymnasium's v5 MuJoCo, docs/datasets.md, against D4RL's -v2 files), the "
        f"length ({profile.steps:,} steps against 1,000,000) and the seeds ({len(profile.seeds)} against 5); "
        "the paper's baseline columns are "
        "the numbers it quotes from their own papers. What carries over is each row's order, not its values.",
        "",
        "| task | "
        + " | ".join(f"{n} (ours)" for _, n in arms)
        + " | "
        + " | ".join(f"{n} (paper)" for _, n in arms)
        + " |",
        "|---" * 7 + "|",
    ]
    for t in tasks:
        lines.append(
            f"| {t} | "
            + " | ".join(ours(t, a) for a, _ in arms)
            + " | "
            + " | ".join(theirs(t, a) for a, _ in arms)
            + " |"
        )
    return lines + [""]


def paper_table(results: list[dict[str, Any]]) -> list[str]:
    """Ours beside the published numbers under the same task and arm names (markdown lines;
    none when no published number matches)."""
    from a2pr_core.experiments.paper_numbers import paper_scores

    table = score_table(results)
    rows, cited = [], {}
    for (task, arm), v in sorted(table.items()):
        for score, src in paper_scores(task, arm):
            cited[src.citation] = src.protocol
            rows.append(
                f"| {task} | {arm} | {v['mean']:.1f} ± {v['se']:.1f} (n={v['seeds']}) | {score:.1f} | {src.citation} |"
            )
    if not rows:
        return []
    return (
        [
            "Ours beside the published numbers for the same names (different data and length: the scale "
            "and the task are comparable, the values are not; see `a2pr_core/experiments/paper_numbers.py`):",
            "",
            "| task | arm | ours (final 10) | published | source |",
            "|---|---|---|---|---|",
        ]
        + rows
        + [""]
        + [f"- {c}: {p}." for c, p in cited.items()]
        + [""]
    )


def ledger_markdown(results: list[dict[str, Any]]) -> list[str]:
    """Per cell: the commit that trained it, its steps, core-hours and CPU hours (collapsed)."""
    from a2pr_core.experiments.budget import recorded_hours

    if not results:
        return []
    hours = [recorded_hours(r) for r in results]
    total = sum(c for c, _ in hours)
    cpu = [u for _, u in hours if u is not None]
    cpu_text = f" ({sum(cpu):.2f} CPU hours over the {len(cpu)} cells that recorded them)" if cpu else ""
    lines = [
        f"Compute: {total:.2f} core-hours over {len(results)} cells{cpu_text}.",
        "",
        "<details><summary>every cell: commit, steps, core-hours, CPU hours</summary>",
        "",
        "| arm | task | seed | commit | steps | core-hours | CPU hours |",
        "|---|---|---|---|---|---|---|",
    ]
    for r, (ch, u) in sorted(zip(results, hours), key=lambda x: (x[0]["arm"], x[0]["task"], x[0]["seed"])):
        lines.append(
            f"| {r['arm']} | {r['task']} | {r['seed']} | {cell_commits(r)} | {r['steps']} | {ch:.2f} | "
            f"{'—' if u is None else f'{u:.2f}'} |"
        )
    return lines + [
        "",
        "commit: the code of each process that trained the cell, with the step it started from when "
        "a cell was stopped and resumed; one commit alone is the finishing process's (cells finished "
        "before runs were recorded: a resume is named in the commit that added the cell).",
        "",
        "</details>",
        "",
    ]


def run_commits(r: dict[str, Any]) -> list[str]:
    """Every commit that trained the cell ``r`` (its runs', else its one recorded commit)."""
    runs = r.get("runs") or [{"commit": r.get("commit", "unknown")}]
    return [str(x.get("commit") or "unknown") for x in runs]


def cell_commits(r: dict[str, Any]) -> str:
    """The ledger's commit cell: `abc1234`, or `abc1234` from 0, `def5678` from 80,000."""
    runs = r.get("runs") or []
    if len(runs) <= 1:
        return f"`{r.get('commit', 'unknown')}`"
    return ", ".join(f"`{c}` from {int(x['from_step']):,}" for c, x in zip(run_commits(r), runs))
