"""RESULTS.md: per suite, a section of its claims, tables and figures, under a summary of
every suite's verdict and compute, from the results tree alone (``write_report``).

The parts live beside this module: what is read and aggregated (report_data), the markdown
tables (report_tables), the figures (report_figures) and the verdicts (report_claims).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from a2pr_core.experiments.report_claims import LOCOMOTION_SIDE_CLAIMS, claims_markdown, side_verdicts
from a2pr_core.experiments.report_data import aggregates, load_results, maze_datasets, maze_runs
from a2pr_core.experiments.report_figures import maze_figures, suite_figures
from a2pr_core.experiments.report_tables import (
    aggregates_markdown,
    ledger_markdown,
    maze_goal_markdown,
    published_markdown,
    run_commits,
    score_markdown,
    start_action_markdown,
)
from a2pr_core.experiments.suites import SUITES, Profile, Suite


def suite_markdown(
    suite: Suite,
    profile: Profile,
    results: list[dict[str, Any]],
    figures_dir: Path,
    commit: str,
    command: str,
    reps: int = 2000,
    rel: str | None = None,
    data_dir: Path | None = None,
) -> tuple[str, str]:
    """The suite's RESULTS.md section, and its verdict ("not run yet" without results)."""
    rel = rel if rel is not None else figures_dir.name
    commits = sorted({c for r in results for c in run_commits(r)})
    lines = [
        f"## `{suite.name}` — {suite.reproduces}",
        "",
        f"Profile `{profile.name}`, command `{command}`. {len(results)} of {len(suite.cells(profile))} cells"
        + (f", trained at commit(s) {', '.join(f'`{c}`' for c in commits)}" if commits else "")
        + f"; report written at commit `{commit}`.",
        "",
    ]
    if not results:
        return "\n".join(lines + ["No finished runs yet.", ""]), "not run yet"
    claim_lines, verdict = claims_markdown(suite, profile, results)
    lines += claim_lines + score_markdown(results) + published_markdown(suite, profile, results)
    agg = aggregates(results, reps=reps)
    lines += aggregates_markdown(agg)
    figs = suite_figures(suite, profile, results, agg, figures_dir, commit)
    if suite.record_trajectories:
        lines += maze_goal_markdown(results)
        # Each variant read once, for the start-action table and the trajectory figure.
        datasets = maze_datasets(results, sorted({r["task"] for r, _ in maze_runs(results)}), data_dir)
        lines += start_action_markdown(datasets)
        figs += maze_figures(suite, profile, results, datasets, figures_dir, commit)
    lines += ledger_markdown(results)
    lines += [" ".join(f"![{p.stem}]({rel}/{p.name})" for p in figs), ""]
    return "\n".join(lines), verdict


def _anchor(suite: Suite) -> str:
    """GitHub's anchor for the suite's section heading."""
    heading = f"{suite.name} — {suite.reproduces}".lower()
    return "".join(c for c in heading.replace(" ", "-") if c.isalnum() or c in "-_")


def write_report(
    root: Path,
    profile: Profile,
    out_md: Path,
    figures_dir: Path,
    commit: str,
    suites: Sequence[str] | None = None,
    reps: int = 2000,
    data_dir: Path | None = None,
) -> Path:
    """RESULTS.md and its figures from the results tree ``root`` alone (results_tree.result_dir)."""
    from a2pr_core.experiments.suites import profile_suites

    names = list(suites or profile_suites(profile))
    from a2pr_core.data.paths import atomic_path

    parts = [
        "# a2pr results",
        "",
        "Numbers measured by `a2pr suite run` on a2pr's own D4RL-style datasets (see docs/datasets.md) "
        "and written by `a2pr suite report` from the results tree "
        f"(`{Path(root).name}/{profile.name}/<suite>/<arm>/<task>/seed_<n>/`, docs/results.md). "
        "Normalized scores use each dataset's reference scores. "
        "Table cells: mean ± standard error over the final 10 evaluations and all seeds; best evaluation separately.",
        "",
    ]
    summary = [
        f"| suite (profile `{profile.name}`) | claim | verdict | cells | core-hours spent | core-hours planned |",
        "|---|---|---|---|---|---|",
    ]
    sections = []
    spent, planned_total = 0.0, 0.0
    from a2pr_core.experiments import budget

    try:
        rates = budget.load_rates()
    except ValueError:  # no committed measurements here (an installed package): no plan column values
        rates = None
    for name in names:
        suite = SUITES[name]
        results = load_results(root, suite, profile)
        cmd = f"a2pr suite run {name} --profile {profile.name}"
        rel = os.path.relpath(figures_dir, out_md.parent)
        section, verdict = suite_markdown(
            suite, profile, results, figures_dir, commit, cmd, reps=reps, rel=rel, data_dir=data_dir
        )
        sections.append(section)
        hours = sum(budget.recorded_hours(r)[0] for r in results)
        spent += hours
        try:
            if rates is None:
                raise ValueError("no rates")
            planned = budget.suite_ledger(suite, profile, rates)["core_hours"]
            planned_total += planned
            planned_text = f"{planned:.2f}"
        except ValueError:  # an arm without a measured rate
            planned_text = "—"
        summary.append(
            f"| [`{name}`](#{_anchor(suite)}) | {suite.claim} | {verdict} | "
            f"{len(results)}/{len(suite.cells(profile))} | {hours:.2f} | {planned_text} |"
        )
        for (claim_name, claim), (side, _) in zip(LOCOMOTION_SIDE_CLAIMS, side_verdicts(suite, profile, results)):
            summary.append(f"| [`{name}`](#{_anchor(suite)}) {claim_name} | {claim} | {side} | (the same cells) | | |")
    summary.append(f"| total | | | | {spent:.2f} | {planned_total:.2f} |")
    if rates is not None:
        summary += [
            "",
            "Planned: `a2pr suite plan` over the committed rate measurements "
            f"({', '.join(f'`{s}`' for s in rates.sources)}); spent: the cells' own wall time x threads.",
        ]
    notes = Path(figures_dir) / f"notes_{profile.name}.md"  # hand-written findings (why a claim failed, ...)
    why = (
        ["", f"Why each verdict came out as it did: the last section (`{notes.name}`).", ""]
        if notes.is_file()
        else [""]
    )
    parts += summary + why + sections
    if notes.is_file():
        parts.append(notes.read_text())
    text = "\n".join(parts)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_md) as tmp:
        tmp.write_text(text)
    return out_md
