"""The suite report's verdicts: each suite's claim checked on its cells (``check_claim``), the
locomotion suite's side claims (``LOCOMOTION_SIDE_CLAIMS``, ``side_verdicts``), and the rule for
a verdict on part of a grid. A verdict is "holds", "fails" or "not decided yet" (while a compared
cell is missing); a suite without a pass/fail claim is "reported" side by side.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from a2pr_core.experiments.report_data import final10_value, maze_goal_shares, score_table
from a2pr_core.experiments.suites import Profile, Suite


def _shown(x: float, spec: str) -> str:
    """``x`` formatted with ``spec``, or what a nan means here: no cells of that arm yet."""
    return "no cells yet" if math.isnan(x) else format(x, spec)


def _at_least(x: float, y: float) -> bool | None:
    """``x >= y``, or None (not decided) where either side has no cells yet (nan)."""
    return None if math.isnan(x) or math.isnan(y) else bool(x >= y)


def _all(parts: Sequence[bool | None]) -> bool | None:
    """Three-valued AND: False as soon as one part fails, None while any part is not decided."""
    if any(p is False for p in parts):
        return False
    return None if any(p is None for p in parts) else True


def _said(ok: bool | None) -> str:
    return {True: "holds", False: "fails", None: "not decided yet"}[ok]


def check_claim(suite: Suite, results: list[dict[str, Any]], planned_tasks: Sequence[str] = ()) -> tuple[str, str]:
    """('holds' | 'fails' | 'not decided yet' | ..., the numbers behind the verdict).


    A claim "on each task" fails as soon as one task fails, whatever the missing cells hold; it
    is not decided while a task lacks an arm it compares (``planned_tasks``: the profile's tasks,
    so that a task without any cell yet counts as not decided rather than being left out).
    """
    table = score_table(results)
    tasks = sorted({r["task"] for r in results} | set(planned_tasks))

    def score(task: str, arm: str) -> float:
        return table.get((task, arm), {}).get("mean", math.nan)

    if suite.record_trajectories:  # the maze suites
        # Per dataset variant; the claim holds where it holds on every variant.
        parts, oks = [], []
        for t in tasks:
            got = maze_goal_shares(results, t)
            shares = {arm: got.get(arm, {}).get("reward 4", math.nan) for arm in ("a2pr", "td3bc")}
            ok = _all([_at_least(shares["a2pr"], 0.8), _at_least(0.3, shares["td3bc"])])
            oks.append(ok)
            a2pr, td3bc = (_shown(shares[arm], ".0%") for arm in ("a2pr", "td3bc"))
            parts.append(f"{t}: A2PR {a2pr}, TD3+BC {td3bc} ({_said(ok)})")
        held = sum(ok is True for ok in oks)
        if None in oks:
            verdict = _said(None)
        else:
            verdict = (
                "holds" if held == len(oks) else "fails" if not held else f"holds on {held} of {len(oks)} variants"
            )
        return (verdict, "reward-4 goal reached in the recorded episodes: " + "; ".join(parts))
    if suite.name == "mixed":
        parts, oks = [], []
        for t in tasks:
            a, b, c = score(t, "a2pr"), score(t, "td3bc"), score(t, "iql")
            beats_iql = None if math.isnan(a) or math.isnan(c) else bool(a > c)
            oks.append(_all([_at_least(a, 1.5 * b), beats_iql]))
            parts.append(f"{t}: A2PR {_shown(a, '.1f')}, TD3+BC {_shown(b, '.1f')}, IQL {_shown(c, '.1f')}")
        return (_said(_all(oks)), "; ".join(parts))
    if suite.name == "locomotion":
        oks = [_all([_at_least(score(t, "a2pr"), score(t, b)) for b in ("td3bc", "iql")]) for t in tasks]
        return (
            _said(_all(oks)),
            "; ".join(
                f"{t}: A2PR {_shown(score(t, 'a2pr'), '.1f')}, TD3+BC {_shown(score(t, 'td3bc'), '.1f')}, "
                f"IQL {_shown(score(t, 'iql'), '.1f')} ({_said(ok)})"
                for t, ok in zip(tasks, oks)
            ),
        )
    if suite.name == "value":
        arms = sorted({r["arm"] for r in results})
        err = {
            arm: np.mean([r.get("value_abs_error_mean", math.nan) for r in results if r["arm"] == arm]) for arm in arms
        }
        # The signed error says which way a critic is off (over- or underestimation), over the
        # same final-10 value evaluations.
        signed = {
            arm: np.mean(
                [
                    np.mean([e["metrics"]["value_error_mean"] for e in r["_evals"] if e["kind"] == "value"][-10:])
                    for r in results
                    if r["arm"] == arm
                ]
            )
            for arm in arms
        }
        ok = err.get("a2pr", math.inf) <= err.get("td3bc", -math.inf)
        return (
            "holds" if ok else "fails",
            ", ".join(f"{a} mean |Q - MC| {err[a]:.2f} (mean Q - MC {signed[a]:+.2f})" for a in arms),
        )
    if suite.name == "noise":
        sigma = suite.noise_sigmas[0]
        t = score_table(results, "noisy", sigma)
        a = float(np.nanmean([v["mean"] for (task, arm), v in t.items() if arm == "a2pr"]))
        b = float(np.nanmean([v["mean"] for (task, arm), v in t.items() if arm == "td3bc"]))
        return ("holds" if a >= b else "fails", f"under sigma={sigma:g}: A2PR {a:.1f} vs TD3+BC {b:.1f}")
    if suite.name == "ablation":
        full = np.nanmean([score(t, "a2pr") for t in tasks])
        others = {
            arm: np.nanmean([score(t, arm) for t in tasks])
            for arm in sorted({r["arm"] for r in results})
            if arm != "a2pr"
        }
        ok = all(full >= v for v in others.values())
        se = max((v.get("se", 0.0) for v in table.values()), default=0.0)
        gap = max((abs(full - v) for v in others.values()), default=0.0)
        noise = (
            (
                f" (every difference, at most {gap:.2f}, is within the standard errors of up to {se:.2f}: "
                "the arms are indistinguishable here)"
            )
            if gap < se
            else ""
        )
        return (
            "holds" if ok else "fails",
            f"full A2PR {full:.1f}; " + ", ".join(f"{a} {v:.1f}" for a, v in others.items()) + noise,
        )
    if suite.name == "threshold":
        present = {r["arm"] for r in results}  # in the suite's order of eps_A, not alphabetical
        by = {arm.label: np.nanmean([score(t, arm.label) for t in tasks]) for arm in suite.arms if arm.label in present}
        best = max(by.values())
        zero = by.get("eps+0", math.nan)
        ok = bool(zero >= best - 2 * max(table.get((tasks[0], "eps+0"), {}).get("se", 0.0), 1e-9))
        return ("holds" if ok else "fails", ", ".join(f"{a} {v:.1f}" for a, v in by.items()))
    if suite.name in ("sac", "official-vs-paper"):
        # Not a pass/fail claim: the two arms side by side per task, and whether their
        # difference is outside two standard errors of the difference.
        base, other = (arm.label for arm in suite.arms[:2])
        parts = []
        for t in tasks:
            ra, rb = table.get((t, base), {}), table.get((t, other), {})
            if not ra or not rb:
                continue
            diff = rb["mean"] - ra["mean"]
            se = math.hypot(ra["se"], rb["se"])
            apart = "apart" if abs(diff) > 2 * se else "within two standard errors"
            parts.append(
                f"{t}: {base} {ra['mean']:.1f} ± {ra['se']:.1f}, {other} {rb['mean']:.1f} ± {rb['se']:.1f} "
                f"({other} - {base} = {diff:+.1f}, {apart})"
            )
        return ("reported", "; ".join(parts))
    return ("n/a", "; ".join(f"{t}/{a}: {v['mean']:.1f}" for (t, a), v in sorted(table.items())))


LOCOMOTION_SIDE_CLAIMS: tuple[tuple[str, str], ...] = (
    (
        "value estimation",
        "on halfcheetah-medium, A2PR's mean absolute error of Q against the Monte-Carlo return <= TD3+BC's and "
        "IQL's, and its Monte-Carlo true Q >= theirs",
    ),
    (
        "noisy states",
        "with N(0, 1) noise on every observation, A2PR's normalized score >= TD3+BC's on each medium, "
        "medium-replay and medium-expert task",
    ),
)


def locomotion_side_claims(results: list[dict[str, Any]], planned_tasks: Sequence[str]) -> list[tuple[str, str]]:
    """The verdict and its numbers for each of ``LOCOMOTION_SIDE_CLAIMS``, from the same cells.


    Value estimation (the paper's figure, on halfcheetah-medium): over each cell's last 10 value
    evaluations, the mean absolute error of the critic's estimate ``Q(s, pi(s))`` against the
    Monte-Carlo return of the rollout from ``s`` ("true Q"), and that return, averaged over seeds.
    Noisy states (the paper's appendix): the final-10 normalized score under sigma = 1, per task.
    A verdict is "not decided yet" while a compared cell is missing."""
    out = []
    vtask = "halfcheetah-medium"

    def per_arm(key: str) -> dict[str, float]:
        return {
            arm: float(np.mean([final10_value(r, key) for r in results if r["arm"] == arm and r["task"] == vtask]))
            if any(r["arm"] == arm and r["task"] == vtask for r in results)
            else math.nan
            for arm in ("a2pr", "td3bc", "iql")
        }

    if vtask in planned_tasks:
        err, true_q = per_arm("value_abs_error_mean"), per_arm("mc_true_mean")
        ok = _all(
            [_at_least(err[b], err["a2pr"]) for b in ("td3bc", "iql")]
            + [_at_least(true_q["a2pr"], true_q[b]) for b in ("td3bc", "iql")]
        )
        numbers = ", ".join(
            f"{a}: |Q - MC| {_shown(err[a], '.1f')}, true Q {_shown(true_q[a], '.1f')}"
            for a in ("a2pr", "td3bc", "iql")
        )
    else:
        ok, numbers = None, f"{vtask} is not among this profile's tasks"
    out.append((_said(ok), f"{vtask}: {numbers}"))
    noisy = score_table(results, "noisy", 1.0)
    sel = [t for t in planned_tasks if t.split("-", 1)[1] in ("medium", "medium-replay", "medium-expert")]

    def nscore(t: str, arm: str) -> float:
        return noisy.get((t, arm), {}).get("mean", math.nan)

    oks = [_at_least(nscore(t, "a2pr"), nscore(t, "td3bc")) for t in sel]
    out.append(
        (
            _said(_all(oks)) if sel else _said(None),
            "; ".join(
                f"{t}: A2PR {_shown(nscore(t, 'a2pr'), '.1f')} vs TD3+BC {_shown(nscore(t, 'td3bc'), '.1f')}"
                for t in sel
            )
            or "no medium, medium-replay or medium-expert task in this profile",
        )
    )
    return out


def side_verdicts(suite: Suite, profile: Profile, results: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The locomotion suite's side claims (``LOCOMOTION_SIDE_CLAIMS``; none for other suites),
    each read from the tasks whose every planned cell is in: "fails" as soon as one complete
    task fails it, "holds" only when every task is in; marked partial until then."""
    if suite.name != "locomotion":
        return []
    planned = Counter(c.task for c in suite.cells(profile))
    have = Counter(r["task"] for r in results)
    complete = [t for t in planned if have[t] >= planned[t]]
    tasks = list(planned)
    got = locomotion_side_claims([r for r in results if r["task"] in complete], tasks)
    if len(complete) == len(tasks):
        return got
    return [(f"{v} (partial: {len(complete)}/{len(tasks)} tasks)", n) for v, n in got]


def _partial_verdict(suite: Suite, profile: Profile, results: list[dict[str, Any]], verdict: str) -> str:
    """A claim fails on part of the grid only if it fails on the arms whose every planned cell
    of a task is in (a mean over one seed of three can still move; an arm with no cells yet is
    not decided, so it fails the claim only where the complete arms alone fail it, as TD3+BC's
    half of the maze claim can); else it is not decided yet."""
    if verdict not in ("fails", "holds"):
        return verdict
    compared = suite.claim_arms
    planned = Counter(
        (c.task, c.arm.label) for c in suite.cells(profile) if compared is None or c.arm.label in compared
    )
    have = Counter((r["task"], r["arm"]) for r in results if compared is None or r["arm"] in compared)
    complete = {key for key in planned if have[key] >= planned[key]}
    if not complete:
        return "not decided yet"
    tasks = sorted({task for task, _ in complete})
    decided, _ = check_claim(suite, [r for r in results if (r["task"], r["arm"]) in complete], tasks)
    return "fails" if decided == "fails" else "not decided yet"


def suite_verdict(suite: Suite, profile: Profile, results: list[dict[str, Any]]) -> tuple[str, str]:
    """The claim's verdict on the suite's cells and the numbers behind it; on part of the grid,
    the verdict of its complete tasks (``_partial_verdict``), marked partial."""
    verdict, numbers = check_claim(suite, results, suite.tasks_for(profile))
    planned = len(suite.cells(profile))
    if len(results) < planned:  # a verdict on part of the grid is not the claim's
        verdict = f"{_partial_verdict(suite, profile, results, verdict)} (partial: {len(results)}/{planned} cells)"
    return verdict, numbers


def claims_markdown(suite: Suite, profile: Profile, results: list[dict[str, Any]]) -> tuple[list[str], str]:
    """The section's claim lines (the claim and its verdict, the side claims', and the arms
    reported beside the claim), and the claim's verdict."""
    verdict, numbers = suite_verdict(suite, profile, results)
    lines = [f"**Claim**: {suite.claim}. **Verdict: {verdict}** — {numbers}.", ""]
    for (name, claim), (side, side_numbers) in zip(LOCOMOTION_SIDE_CLAIMS, side_verdicts(suite, profile, results)):
        lines += [f"**Claim ({name})**: {claim}. **Verdict: {side}** — {side_numbers}.", ""]
    if suite.claim_arms is not None:
        beside = [a for a in suite.arms if a.label not in suite.claim_arms]
        lines += [
            "Beside the claim (in the tables, not in the verdict): "
            + "; ".join(f"`{a.label}`: {a.note}" for a in beside)
            + ".",
            "",
        ]
    return lines, verdict
