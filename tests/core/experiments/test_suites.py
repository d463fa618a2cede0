"""Suites: every cell is a valid run config, runs resume, the report computes the paper's
statistics and checks the claims on whatever the runs produced."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from a2pr_core.experiments import report, report_claims, report_data, report_figures, report_tables
from a2pr_core.experiments.runner import run_suite
from a2pr_core.experiments.suites import PROFILES, SUITES, get_suite


@pytest.mark.parametrize("name", sorted(SUITES))
@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_every_cell_is_a_valid_training_config(name, profile):
    cells = SUITES[name].cells(PROFILES[profile])
    assert len({c.key for c in cells}) == len(cells)
    assert len({c.seed for c in cells}) >= 3
    for c in cells:
        cfg = c.train_config()
        assert cfg.steps == c.steps and cfg.algo_config() is not None


def test_paper_profile_is_the_papers_protocol():
    p = PROFILES["paper"]
    assert (p.steps, p.seeds, p.eval_every, p.eval_episodes) == (1_000_000, (0, 1, 2, 3, 4), 5000, 10)


def test_mean_se_and_table_by_hand():
    m, se = report_data.mean_se([1.0, 2.0, 3.0])
    assert m == 2.0 and se == pytest.approx(1.0 / np.sqrt(3))
    recs = [
        {
            "task": "t",
            "arm": "a",
            "seed": s,
            "_evals": [
                {"kind": "returns", "step": i, "noise_sigma": 0.0, "metrics": {"normalized_score": float(v)}}
                for i, v in enumerate(vals)
            ],
        }
        for s, vals in enumerate([[0, 50] + [10] * 10, [0] + [20] * 10])
    ]
    table = report_data.score_table(recs)
    # final 10 of each seed: ten 10s and ten 20s -> mean 15; best: mean of (50, 20)
    assert table[("t", "a")]["mean"] == pytest.approx(15.0)
    assert table[("t", "a")]["best"] == pytest.approx(35.0)


def test_tiny_maze_suite_runs_resumes_and_reports(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    suite = get_suite("maze")
    profile = replace(
        PROFILES["quick"], steps=200, seeds=(0,), dataset_size=3000, eval_every=100, eval_episodes=2, mc_states=2
    )
    cells = [replace(c, steps=200) for c in suite.cells(profile)]
    results_root = tmp_path / "results"
    results = run_suite(suite, profile, tmp_path / "suites", cells=cells, results_root=results_root)
    assert {r["algo"] for r in results} == {"a2pr", "td3bc"}
    for r in results:
        assert r["steps"] == 200 and np.isfinite(r["final_score"]) and "goal_shares" in r
        assert sum(r["goal_shares"].values()) == pytest.approx(1.0)
        assert r["core_hours"] > 0 and r["commit"]

    def published(arm: str) -> Path:
        return results_root / "quick" / "maze" / arm / "maze" / "seed_0"

    marker = {r["arm"]: (published(r["arm"]) / "result.json").stat().st_mtime_ns for r in results}
    # The results tree alone decides what is finished: a fresh work tree reruns nothing.
    again = run_suite(suite, profile, tmp_path / "other-work", cells=cells, results_root=results_root)
    assert len(again) == 2 and not (tmp_path / "other-work").exists()
    for r in again:
        assert (published(r["arm"]) / "result.json").stat().st_mtime_ns == marker[r["arm"]]
        assert not list(published(r["arm"]).rglob("*.a2pr"))  # no checkpoints in the results tree
    import a2pr_core.data

    loads: list[str] = []
    real_load = a2pr_core.data.load_dataset
    monkeypatch.setattr(a2pr_core.data, "load_dataset", lambda name, **kw: loads.append(name) or real_load(name, **kw))
    out = report.write_report(
        results_root, profile, tmp_path / "RESULTS.md", tmp_path / "docs" / "results", "abc1234", ["maze"], reps=50
    )
    assert loads == ["maze"]  # one read of the dataset serves the start-action table and the figure
    text = out.read_text()
    assert "Verdict:" in text and "abc1234" in text and "a2pr suite run maze --profile quick" in text
    assert "| maze |" in text and "IQM" in text
    assert "| [`maze`](#maze--the-papers-multiple-target-maze-trajectory-figure) |" in text  # the summary table
    assert "| dataset | arm | episodes | reward 4 | reward 2 | reward 1 | no goal |" in text
    shares = report_data.maze_goal_shares(report_data.load_results(results_root, suite, profile))
    # 200 steps, logged at 200 only: the last 10% is one recording of eval_episodes episodes
    assert set(shares) == {"a2pr", "td3bc"} and all(v["episodes"] == 2 for v in shares.values())
    assert all(sum(v[g] for g in report_data.MAZE_GOAL_LABELS) == pytest.approx(1.0) for v in shares.values())
    for fig in ("maze_curves.png", "maze_trajectories_maze.png", "maze_value.png", "maze_profiles.png"):
        assert (tmp_path / "docs" / "results" / fig).stat().st_size > 1000
        assert f"docs/results/{fig}" in text
    traj = json.loads((published("a2pr") / "trajectories.json").read_text())
    assert len(traj["trajectories"]) == len(traj["goals"]) == 2 and traj["steps"] == [200, 200]
    # The CLI on the same results tree: both cells count as finished from the start, nothing reruns.
    from services.cli.main import main

    capsys.readouterr()
    assert (
        main(
            [
                "suite",
                "run",
                "maze",
                "--steps",
                "200",
                "--seeds",
                "0",
                "--root",
                str(tmp_path / "suites"),
                "--results",
                str(results_root),
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "2/2 runs finished" in captured.out and "2/2" in captured.err  # the bar starts at the finished count
    for r in again:
        assert (published(r["arm"]) / "result.json").stat().st_mtime_ns == marker[r["arm"]]


def test_stacked_seeds_write_the_cells_of_one_seed_at_a_time(tmp_path, monkeypatch):
    """--stack-seeds: each seed's cell gets its own result and files, and its losses are those
    of the same cell trained alone (float tolerance: the stacked matmuls round differently)."""
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    suite = get_suite("noise")
    profile = replace(
        PROFILES["quick"], steps=60, seeds=(0, 1), dataset_size=2000, eval_every=60, eval_episodes=1, mc_states=1
    )
    cells = [replace(c, task="hopper-random", steps=60) for c in suite.cells(profile) if c.arm.label == "td3bc"]
    stacked = run_suite(
        suite,
        profile,
        tmp_path / "stacked",
        cells=cells,
        stack_seeds=True,
        jobs=2,
        results_root=tmp_path / "stacked-results",
    )
    single = run_suite(suite, profile, tmp_path / "single", cells=cells[:1], results_root=tmp_path / "single-results")
    assert sorted(r["seed"] for r in stacked) == [0, 1] and all(r["steps"] == 60 for r in stacked)
    assert all("noisy_final10_mean_sigma1" in r for r in stacked)

    def losses(root: Path, seed: int) -> list[float]:
        lines = (
            (root / "noise" / "quick" / "td3bc" / "hopper-random" / f"s{seed}" / "metrics.jsonl")
            .read_text()
            .splitlines()
        )
        return [json.loads(x)["critic_loss"] for x in lines]

    assert losses(tmp_path / "stacked", 0) == pytest.approx(losses(tmp_path / "single", 0), rel=1e-4)
    assert losses(tmp_path / "stacked", 0) != pytest.approx(losses(tmp_path / "stacked", 1), rel=1e-4)
    assert single[0]["seed"] == 0
    # A stacked unit one of whose seeds another run finished meanwhile trains the others only.
    from a2pr_core.experiments.results_tree import cell_dir, result_dir
    from a2pr_core.experiments.runner import train_unit

    late, published = tmp_path / "late", tmp_path / "single-results"
    outs = [cell_dir(late, suite, profile, c) for c in cells]
    assert train_unit(cells, outs, [result_dir(published, suite, profile, c) for c in cells], None, False)
    assert not (outs[0] / "metrics.jsonl").exists() and (outs[1] / "result.json").is_file()
    assert (result_dir(published, suite, profile, cells[1]) / "result.json").is_file()


def test_value_claim_reports_absolute_and_signed_errors():
    def rec(arm: str, errors: list[float]) -> dict:
        evals = [
            {
                "kind": "value",
                "step": i,
                "noise_sigma": 0.0,
                "metrics": {"value_error_mean": e, "value_abs_error_mean": abs(e)},
            }
            for i, e in enumerate(errors)
        ]
        evals += [{"kind": "returns", "step": 0, "noise_sigma": 0.0, "metrics": {"normalized_score": 1.0}}]
        return {
            "task": "t",
            "arm": arm,
            "seed": 0,
            "_evals": evals,
            "value_abs_error_mean": float(np.mean(np.abs(errors[-10:]))),
        }

    verdict, text = report_claims.check_claim(get_suite("value"), [rec("a2pr", [-4.0, 2.0]), rec("td3bc", [5.0, 5.0])])
    assert verdict == "holds"
    assert (
        "a2pr mean |Q - MC| 3.00 (mean Q - MC -1.00)" in text and "td3bc mean |Q - MC| 5.00 (mean Q - MC +5.00)" in text
    )
    verdict, _ = report_claims.check_claim(get_suite("value"), [rec("a2pr", [-9.0]), rec("td3bc", [5.0])])
    assert verdict == "fails"


def _returns_record(arm: str, task: str, scores: list[float], seed: int = 0) -> dict:
    """A loaded result with only its return evaluations (normalized scores in step order)."""
    return {
        "task": task,
        "arm": arm,
        "seed": seed,
        "_evals": [
            {"kind": "returns", "step": i, "noise_sigma": 0.0, "metrics": {"normalized_score": v}}
            for i, v in enumerate(scores)
        ],
    }


def test_ablation_verdict_says_when_the_arms_are_within_noise():
    def rec(arm: str, seed: int, scores: list[float]) -> dict:
        return _returns_record(arm, "t", scores, seed)

    close = [rec("a2pr", 0, [1.0, 5.0]), rec("without-epbl", 0, [1.0, 4.8])]
    verdict, text = report_claims.check_claim(get_suite("ablation"), close)
    assert verdict == "holds" and "indistinguishable" in text
    apart = [rec("a2pr", 0, [9.0, 9.1]), rec("without-epbl", 0, [1.0, 1.1])]
    verdict, text = report_claims.check_claim(get_suite("ablation"), apart)
    assert verdict == "holds" and "indistinguishable" not in text


@pytest.mark.parametrize("name, other", [("sac", "a2pr-sac"), ("official-vs-paper", "a2pr-paper-variant")])
def test_paired_suites_report_both_arms_and_whether_they_differ(name, other):
    rec = _returns_record

    results = [
        rec("a2pr", "near", [4.0, 6.0]),
        rec(other, "near", [5.0, 6.0]),
        rec("a2pr", "far", [10.0, 10.2]),
        rec(other, "far", [1.0, 1.2]),
    ]
    verdict, text = report_claims.check_claim(get_suite(name), results)
    assert verdict == "reported"
    far, near = text.split("; ")  # tasks in sorted order
    assert near == f"near: a2pr 5.0 ± 1.0, {other} 5.5 ± 0.5 ({other} - a2pr = +0.5, within two standard errors)"
    assert far.startswith(f"far: a2pr 10.1 ± 0.1, {other} 1.1 ± 0.1 ({other} - a2pr = -9.0, apart)")


def test_a_verdict_names_the_arms_without_cells_instead_of_printing_nan():
    """A partial suite (the budget's cheap arms finish first): the missing arm is said to have
    no cells, its number is not a 'nan'."""

    rec = _returns_record

    verdict, text = report_claims.check_claim(get_suite("mixed"), [rec("td3bc", "hopper-mixed", [7.0, 8.0])])
    assert verdict == "not decided yet" and "nan" not in text
    assert text == "hopper-mixed: A2PR no cells yet, TD3+BC 7.5, IQL no cells yet"


MIXED_TASKS = ("hopper-mixed", "halfcheetah-mixed", "walker2d-mixed")


@pytest.mark.parametrize(
    "a2pr, verdict",
    [
        ([3.0], "fails"),  # below 1.5x TD3+BC on hopper: fails whatever the other tasks hold
        ([30.0], "not decided yet"),  # holds on hopper, the other two tasks have no cells
    ],
)
def test_a_claim_on_each_task_is_decided_by_one_failing_task_and_not_by_one_holding(a2pr, verdict):
    rec = _returns_record
    results = [
        rec("a2pr", "hopper-mixed", a2pr),
        rec("td3bc", "hopper-mixed", [8.0]),
        rec("iql", "hopper-mixed", [9.0]),
    ]
    got, text = report_claims.check_claim(get_suite("mixed"), results, MIXED_TASKS)
    assert got == verdict
    assert "walker2d-mixed: A2PR no cells yet, TD3+BC no cells yet, IQL no cells yet" in text
    full = [rec(arm, t, [30.0 if arm == "a2pr" else 8.0]) for t in MIXED_TASKS for arm in ("a2pr", "td3bc", "iql")]
    assert report_claims.check_claim(get_suite("mixed"), full, MIXED_TASKS)[0] == "holds"


@pytest.mark.parametrize(
    "shares, verdict, part",
    [
        ({"td3bc": 0.92}, "fails", "maze: A2PR no cells yet, TD3+BC 92% (fails)"),  # TD3+BC alone decides it
        ({"td3bc": 0.2}, "not decided yet", "maze: A2PR no cells yet, TD3+BC 20% (not decided yet)"),
        ({"td3bc": 0.2, "a2pr": 0.9}, "holds", "maze: A2PR 90%, TD3+BC 20% (holds)"),
    ],
)
def test_the_maze_verdict_waits_for_a2pr_only_where_td3bc_holds_its_half(monkeypatch, shares, verdict, part):
    monkeypatch.setattr(
        report_claims, "maze_goal_shares", lambda results, task: {arm: {"reward 4": v} for arm, v in shares.items()}
    )
    got, text = report_claims.check_claim(get_suite("maze"), [_returns_record("td3bc", "maze", [1.0])])
    assert (got, text) == (verdict, f"reward-4 goal reached in the recorded episodes: {part}")


def test_published_numbers_stand_beside_ours_under_the_same_names_only():
    """TD3+BC's own Table 1 gives hopper-medium 59.3 and A2PR's Table 2 gives it 100.79 (typed
    here from the papers, not read from paper_numbers.py); a task the tables lack gets no row."""
    lines = report_tables.paper_table(
        [
            _returns_record("td3bc", "hopper-medium", [40.0, 42.0]),
            _returns_record("a2pr", "hopper-medium", [50.0]),
            _returns_record("td3bc", "maze", [90.0]),
        ]
    )
    rows = [line for line in lines if line.startswith("| hopper") or line.startswith("| maze")]
    assert len(rows) == 2 and rows[0].startswith("| hopper-medium | a2pr | 50.0 ± 0.0 (n=1) | 100.8 | Liu")
    assert rows[1].startswith("| hopper-medium | td3bc | 41.0 ± 1.0 (n=1) | 59.3 | Fujimoto")
    assert report_tables.paper_table([_returns_record("a2pr", "maze", [1.0])]) == []


def test_a_suite_without_published_numbers_says_so_and_what_compares(tmp_path):
    suite = get_suite("mixed")
    text, _ = report.suite_markdown(
        suite,
        PROFILES["budget"],
        [{**_returns_record("td3bc", "hopper-mixed", [7.0, 8.0]), "steps": 100000, "_dir": str(tmp_path)}],
        tmp_path / "figures",
        "abc1234",
        "a2pr suite run mixed --profile budget",
        reps=50,
    )
    assert "No published numbers under these task and arm names" in text
    assert f"this suite reproduces {suite.reproduces}. What compares with the paper here is the claim's outcome" in text


def test_the_ledger_names_every_commit_that_trained_a_resumed_cell():
    resumed = {
        **_returns_record("a2pr", "maze", [1.0]),
        "steps": 100000,
        "core_hours": 1.0,
        "commit": "bbb",
        "runs": [{"from_step": 0, "commit": "aaa"}, {"from_step": 80000, "commit": "bbb"}],
    }
    plain = {**_returns_record("td3bc", "maze", [1.0]), "steps": 100000, "core_hours": 0.2, "commit": "ccc"}
    text = "\n".join(report_tables.ledger_markdown([resumed, plain]))
    assert "| a2pr | maze | 0 | `aaa` from 0, `bbb` from 80,000 | 100000 | 1.00 |" in text
    assert "| td3bc | maze | 0 | `ccc` | 100000 | 0.20 |" in text
    assert report_tables.run_commits(resumed) == ["aaa", "bbb"] and report_tables.run_commits(plain) == ["ccc"]


def test_an_arm_keeps_its_colour_in_every_panel_and_the_legend_names_all_arms(tmp_path):
    """maze has only TD3+BC cells, maze-tight both arms: A2PR must not take TD3+BC's colour in
    one panel, and the legend (on the first panel) must name A2PR too."""
    import matplotlib.colors as mcolors
    import matplotlib.pyplot as plt

    recs = [
        _returns_record("td3bc", "maze", [1.0, 2.0]),
        _returns_record("a2pr", "maze-tight", [3.0, 4.0]),
        _returns_record("td3bc", "maze-tight", [5.0, 6.0]),
    ]
    captured = {}
    real_close = plt.close
    plt.close = lambda fig: captured.setdefault("fig", fig)  # keep the figure to look at
    try:
        report_figures.learning_curves(recs, tmp_path / "c.png", "t")
    finally:
        plt.close = real_close
    first, second = captured["fig"].axes[:2]
    colour = {
        ax: {line.get_label(): mcolors.to_hex(line.get_color()) for line in ax.get_lines()} for ax in (first, second)
    }
    assert colour[first]["td3bc"] == colour[second]["td3bc"] != colour[second]["a2pr"]
    assert [t.get_text() for t in first.get_legend().get_texts()] == ["td3bc", "a2pr"]
    named = {mcolors.to_hex(report_figures.arm_color(a, [])) for a in report_figures.ARM_COLORS}
    others = [mcolors.to_hex(report_figures.arm_color(a, ["a2pr", "x", "y"])) for a in ("x", "y")]
    assert len(set(others)) == 2 and not named & set(others)


def test_maze_start_actions_by_hand():
    """Two transitions at the start (actions (1, 0) and (0, -1)) and one far from it: the mean
    is (0.5, -0.5), at right angles to the way to (1, 1) and within 11 degrees of (6, 1)."""
    from types import SimpleNamespace

    obs = np.array([[4.0, 4.0, 0, 0], [4.1, 3.9, 0, 0], [1.0, 1.0, 0, 0]], dtype=np.float32)
    act = np.array([[1.0, 0.0], [0.0, -1.0], [-1.0, -1.0]], dtype=np.float32)
    sa = report_data.maze_start_actions(SimpleNamespace(observations=obs, actions=act))  # type: ignore[arg-type]
    assert sa["transitions"] == 2 and sa["mean_action"] == pytest.approx([0.5, -0.5])
    assert sa["length"] == pytest.approx(np.sqrt(0.5))
    assert sa["cos"] == pytest.approx([0.0, 2.5 / (np.sqrt(0.5) * np.sqrt(13)), -2.5 / (np.sqrt(0.5) * np.sqrt(13))])


def test_a_report_appends_its_own_profiles_notes_only(tmp_path):
    figures = tmp_path / "figures"
    figures.mkdir()
    (figures / "notes_budget.md").write_text("## budget findings\n")
    (figures / "notes_quick.md").write_text("## quick findings\n")
    out = report.write_report(tmp_path / "results", PROFILES["budget"], tmp_path / "R.md", figures, "abc1234", reps=10)
    text = out.read_text()
    assert text.rstrip().endswith("## budget findings") and "quick findings" not in text
    assert "the last section (`notes_budget.md`)" in text
    (figures / "notes_budget.md").unlink()
    text = report.write_report(
        tmp_path / "results", PROFILES["budget"], tmp_path / "R.md", figures, "abc", reps=10
    ).read_text()
    assert "last section" not in text


def test_a_partial_verdict_fails_only_on_tasks_whose_cells_are_all_in(tmp_path):
    """One A2PR seed of three on hopper-mixed, below 1.5x TD3+BC: the mean can still move, so
    the mixed claim is not decided; with all three seeds in, it fails."""
    suite, profile = get_suite("mixed"), PROFILES["budget"]

    def recs(a2pr_seeds: int) -> list[dict]:
        base = [
            _returns_record(arm, "hopper-mixed", [v], seed=s)
            for arm, v in (("td3bc", 10.0), ("iql", 11.0))
            for s in range(3)
        ]
        return base + [_returns_record("a2pr", "hopper-mixed", [7.0], seed=s) for s in range(a2pr_seeds)]

    def verdict(rs: list[dict]) -> str:
        rs = [{**r, "steps": profile.steps, "_dir": str(tmp_path)} for r in rs]
        text, v = report.suite_markdown(suite, profile, rs, tmp_path / "f", "abc", "cmd", reps=20)
        return v

    assert verdict(recs(1)).startswith("not decided yet (partial")
    assert verdict(recs(3)).startswith("fails (partial")


def test_a_maze_verdict_fails_once_td3bcs_seeds_are_in_and_fail_its_half(tmp_path, monkeypatch):
    """The maze claim needs TD3+BC in <= 30% of the episodes: with its three seeds in at 93%, no
    A2PR cell can save it (fails, partial); with one TD3+BC seed in, its share can still move."""
    suite, profile = get_suite("maze-behind"), PROFILES["budget"]
    monkeypatch.setattr(report_claims, "maze_goal_shares", lambda results, task: {"td3bc": {"reward 4": 0.93}})

    def verdict(td3bc_seeds: int) -> str:
        rs = [
            {**_returns_record("td3bc", "maze-behind", [97.0], seed=s), "steps": profile.steps}
            for s in range(td3bc_seeds)
        ]
        return report_claims.suite_verdict(suite, profile, rs)[0]

    assert verdict(3) == "fails (partial: 3/6 cells)"
    assert verdict(1) == "not decided yet (partial: 1/6 cells)"


def _locomotion_record(arm: str, task: str, seed: int, clean: float, noisy: float, abs_err: float, true_q: float):
    """A loaded locomotion result: 12 evaluations of each kind, constant values."""
    rec = _returns_record(arm, task, [clean] * 12, seed)
    rec["_evals"] += [
        {"kind": "noisy", "step": i, "noise_sigma": 1.0, "metrics": {"normalized_score": noisy}} for i in range(12)
    ]
    rec["_evals"] += [
        {
            "kind": "value",
            "step": i,
            "noise_sigma": 0.0,
            "metrics": {
                "value_abs_error_mean": abs_err,
                "value_error_mean": abs_err,
                "mc_true_mean": true_q,
                "q_estimate_mean": true_q + abs_err,
            },
        }
        for i in range(12)
    ]
    return rec


def test_locomotion_claims_main_table_value_estimation_and_noisy_states(tmp_path):
    """The budget's locomotion cells, all in: the main table holds where A2PR >= TD3+BC and IQL
    on every task; value estimation reads halfcheetah-medium's |Q - MC| and true Q; noisy states
    every medium* task under sigma 1; the Table 2 layout puts the paper's numbers beside ours.
    With a task missing, the side claims are partial and fail only on a complete task."""
    suite, profile = get_suite("locomotion"), PROFILES["budget"]
    tasks = suite.tasks_for(profile)

    def records(a2pr_clean=50.0, a2pr_noisy=20.0, a2pr_err=5.0, skip=()):
        out = []
        for t in tasks:
            if t in skip:
                continue
            for s in range(3):
                out.append(_locomotion_record("a2pr", t, s, a2pr_clean, a2pr_noisy, a2pr_err, 300.0))
                out.append(_locomotion_record("td3bc", t, s, 40.0, 10.0, 9.0, 250.0))
                out.append(_locomotion_record("iql", t, s, 45.0, 12.0, 7.0, 260.0))
        return [{**r, "steps": profile.steps, "_dir": str(tmp_path)} for r in out]

    text, verdict = report.suite_markdown(suite, profile, records(), tmp_path / "f", "abc", "cmd", reps=20)
    assert verdict == "holds"
    assert (
        "**Claim (value estimation)**" in text
        and "**Verdict: holds** — halfcheetah-medium: a2pr: |Q - MC| 5.0, true Q 300.0" in text
    )
    assert "**Claim (noisy states)**" in text and "hopper-medium-replay: A2PR 20.0 vs TD3+BC 10.0" in text
    ours = "| hopper-medium-replay | 50.0 ± 0.0 (n=3) | 40.0 ± 0.0 (n=3) | 45.0 ± 0.0 (n=3) |"
    assert f"{ours} 101.54 ± 0.90 | 60.9 | 94.7 |" in text
    side = dict(
        zip(
            [n for n, _ in report_claims.LOCOMOTION_SIDE_CLAIMS], report_claims.side_verdicts(suite, profile, records())
        )
    )
    assert side["value estimation"][0] == side["noisy states"][0] == "holds"
    # A2PR under IQL on one task: the main table fails; a worse critic fails value estimation.
    _, verdict = report.suite_markdown(suite, profile, records(a2pr_clean=44.0), tmp_path / "f", "abc", "cmd", reps=20)
    assert verdict == "fails"
    side = report_claims.side_verdicts(suite, profile, records(a2pr_err=8.0, a2pr_noisy=5.0))
    assert [v for v, _ in side] == ["fails", "fails"]
    # halfcheetah-medium missing: value estimation is not decided; noisy states fails on what is in.
    partial = report_claims.side_verdicts(suite, profile, records(a2pr_noisy=5.0, skip=("halfcheetah-medium",)))
    assert partial[0][0] == "not decided yet (partial: 5/6 tasks)" and partial[1][0] == "fails (partial: 5/6 tasks)"
