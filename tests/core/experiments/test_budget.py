"""The budget profile: its compute ledger is computed from measured rates and fits the issue's
limits; finished cells live in a results tree that decides what is done and is all the report
needs (a clone holding only committed results rebuilds RESULTS.md)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from a2pr_core.experiments import budget
from a2pr_core.experiments.cell_records import trajectory_steps
from a2pr_core.experiments.results_tree import (
    cell_dir,
    cell_lock,
    git_commit_cell,
    publish_cell,
    result_dir,
    thin_lines,
)
from a2pr_core.experiments.runner import run_suite
from a2pr_core.experiments.suites import (
    BUDGET_STAGES,
    PROFILES,
    SUITES,
    get_suite,
    profile_suites,
)


def _rates(tmp_path: Path, a2pr: float, td3bc: float, iql: float, env: float, name: str = "r") -> list[Path]:
    train = tmp_path / f"{name}_train.json"
    train.write_text(
        json.dumps(
            {
                "algorithms": {
                    "a2pr-official": {"steps_per_s": a2pr},
                    "td3bc": {"steps_per_s": td3bc},
                    "iql": {"steps_per_s": iql},
                }
            }
        )
    )
    ev = tmp_path / f"{name}_eval.json"
    ev.write_text(json.dumps({"actor_in_process": {"env_steps_per_s": env}}))
    return [train, ev]


def test_budget_profile_is_what_each_stage_fits():
    """With the committed measurements, per stage: the longest prefix of its units that fits its
    allowance, the next unit would not fit; the profile's suites and budget tasks are exactly
    the chosen units' cells (no cell outside a chosen unit, none in two); every cell one run
    under 90 minutes with >= 100k steps and 3 seeds."""
    profile = PROFILES["budget"]
    rates = budget.load_rates()
    chosen = {s.name: [r["suite"] for r in budget.stage_plan(s, profile, rates)["suites"]] for s in BUDGET_STAGES}
    assert chosen == {
        "side studies": ["maze", "mixed"],
        "authors' IQL": ["mixed iql"],
        "main table": ["maze-behind", "locomotion medium-replay", "locomotion medium"],
    }
    for stage in BUDGET_STAGES:
        ledger = budget.stage_plan(stage, profile, rates)
        assert ledger["fits"] and ledger["core_hours"] <= stage.core_hours and ledger["longest_cell_minutes"] <= 90
        if ledger["dropped"]:
            assert ledger["core_hours"] + ledger["dropped"][0]["core_hours"] > stage.core_hours
    keys = [(c.suite, c.key) for u in budget.chosen_units(profile, rates) for c in budget.unit_cells(u, profile)]
    assert len(keys) == len(set(keys))
    profile_keys = {(c.suite, c.key) for name in profile_suites(profile) for c in SUITES[name].cells(profile)}
    assert set(keys) == profile_keys
    for name in profile_suites(profile):
        cells = SUITES[name].cells(profile)
        assert all(c.steps >= 100_000 for c in cells) and {c.seed for c in cells} == {0, 1, 2}
    assert {c.task for c in SUITES["maze"].cells(profile)} == {"maze-tight", "maze", "maze-wide"}
    assert {c.task for c in SUITES["maze-behind"].cells(profile)} == {"maze-behind"}
    assert {c.task for c in SUITES["locomotion"].cells(profile)} == {
        f"{e}-{k}" for e in ("hopper", "halfcheetah", "walker2d") for k in ("medium-replay", "medium")
    }


def test_ledger_by_hand(tmp_path):
    """One mixed cell: steps / rate, plus (20 evaluations x (10 episodes + 10 Monte-Carlo
    states)) x 1000 env steps / env rate; the slowest of two measurements counts."""
    files = _rates(tmp_path, a2pr=50.0, td3bc=500.0, iql=250.0, env=10_000.0) + _rates(
        tmp_path, a2pr=40.0, td3bc=800.0, iql=300.0, env=20_000.0, name="s"
    )
    rates = budget.load_rates(files)
    assert rates.train_steps_per_s == {"a2pr-official": 40.0, "td3bc": 500.0, "iql": 250.0}
    assert rates.env_steps_per_s == 10_000.0
    suite, profile = SUITES["mixed"], PROFILES["budget"]
    cell = next(c for c in suite.cells(profile) if c.arm.label == "a2pr")
    got = budget.cell_seconds(suite, cell, rates)
    assert got["train"] == pytest.approx(100_000 / 40.0)
    assert got["eval"] == pytest.approx(20 * (10 + 10) * 1000 / 10_000.0)
    row = budget.suite_ledger(suite, profile, rates)
    # a2pr, td3bc, iql and iql-deterministic, 3 environments, 3 seeds
    per_env = (100_000 / 40 + 100_000 / 500 + 2 * 100_000 / 250 + 4 * 20 * 20 * 1000 / 10_000) * 3
    assert row["core_hours"] == pytest.approx(3 * per_env / 3600)
    # A tighter allowance drops whole units from the end of the stage's order.
    stage = BUDGET_STAGES[0]
    first = budget.unit_ledger(stage.units[0], profile, rates)["core_hours"]
    tight = budget.stage_plan(stage, profile, rates, core_hours=first + 0.01)
    assert [r["suite"] for r in tight["suites"]] == ["maze"] and tight["dropped"][0]["suite"] == "mixed"
    assert budget.stage_plan(stage, profile, rates, core_hours=0.01)["suites"] == []


def test_rates_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="bad.json is neither"):
        budget.load_rates([bad])
    only_train = _rates(tmp_path, 1, 1, 1, 1)[:1]
    with pytest.raises(ValueError, match="no `a2pr bench eval` JSON"):
        budget.load_rates(only_train)
    ledger = budget.plan(PROFILES["quick"], budget.load_rates(_rates(tmp_path, 1, 1, 1, 1)), ["sac"])
    assert not ledger["fits"] and "a2pr_sac" in ledger["unpriced"][0]["reason"]


def test_plan_cli_prints_the_computed_ledger(tmp_path, capsys):
    from services.cli.main import main

    files = _rates(tmp_path, a2pr=25.0, td3bc=200.0, iql=150.0, env=8000.0)
    args = ["suite", "plan", "--profile", "budget"] + [x for f in files for x in ("--rates", str(f))]
    assert main(args + ["--json", "--all"]) == 0
    out = json.loads(capsys.readouterr().out)
    expected = [budget.stage_plan(s, PROFILES["budget"], budget.load_rates(files)) for s in BUDGET_STAGES]
    assert [x["stage"] for x in out["ledgers"]] == [s.name for s in BUDGET_STAGES]
    for got, want in zip(out["ledgers"], expected):
        assert got["core_hours"] == pytest.approx(want["core_hours"])
        assert [r["suite"] for r in got["suites"]] == [r["suite"] for r in want["suites"]]
    assert [r["suite"] for r in out["ledgers"][0]["dropped"]] == ["locomotion", "ablation", "threshold"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert (
        f"{expected[2]['core_hours']:7.2f}" in text and "maze-behind" in text and "a2pr-official 25.0 steps/s" in text
    )


def test_helpers():
    assert trajectory_steps(100_000, 1000) == list(range(91_000, 100_001, 1000))
    assert trajectory_steps(200, 200) == [200]
    lines = [str(i) for i in range(1000)]
    kept = thin_lines(lines, 200)
    assert len(kept) == 200 and kept[0] == "0" and kept[-1] == "999"
    assert thin_lines(lines[:5], 200) == lines[:5]


def test_publish_refuses_an_unfinished_run(tmp_path):
    (tmp_path / "work").mkdir()
    with pytest.raises(ValueError, match="has no result.json"):
        publish_cell(tmp_path / "work", tmp_path / "dest")


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-c", "user.email=t@example.com", "-c", "user.name=t", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        check=True,
    ).stdout


def test_budget_style_cell_end_to_end_and_a_report_from_a_clone(tmp_path, monkeypatch, capsys):
    """One tiny cell of the budget's maze suite runs into a temporary results tree, is
    committed (that folder alone), and a clone holding only the committed results rebuilds
    RESULTS.md and the figures, its dataset made again from the seeded factory."""
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    suite = get_suite("maze")
    profile = replace(
        PROFILES["budget"], steps=200, seeds=(0,), dataset_size=3000, eval_every=100, eval_episodes=2, mc_states=2
    )
    cell = next(
        replace(c, steps=200) for c in suite.cells(profile) if c.arm.label == "td3bc" and c.task == "maze-tight"
    )
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "other.txt").write_text("staged, not to be committed with the cell\n")
    _git(repo, "add", "other.txt")
    results_root = repo / "results"
    committed = []

    for who in ("AUTHOR", "COMMITTER"):
        monkeypatch.setenv(f"GIT_{who}_NAME", "t")
        monkeypatch.setenv(f"GIT_{who}_EMAIL", "t@example.com")

    def on_done(c, res):
        committed.append(git_commit_cell(result_dir(results_root, suite, profile, c), f"results: {c.key}"))

    (res,) = run_suite(suite, profile, tmp_path / "work", cells=[cell], results_root=results_root, on_done=on_done)
    assert committed == [True]
    assert res["task"] == "maze-tight" and res["steps"] == 200 and res["core_hours"] > 0 and res["cpu_hours"] > 0
    files = _git(repo, "show", "--name-only", "--format=", "HEAD").split()
    assert sorted(files) == sorted(
        f"results/budget/maze/td3bc/maze-tight/seed_0/{n}"
        for n in ("config.json", "evals.jsonl", "metrics.jsonl", "result.json", "trajectories.json")
    )
    assert "other.txt" in _git(repo, "diff", "--cached", "--name-only")  # still staged, not swept in
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
    shutil.rmtree(tmp_path / "work")
    shutil.rmtree(tmp_path / "data")
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data-elsewhere"))
    from services.cli.main import main

    out_md = clone / "RESULTS.md"
    assert (
        main(
            [
                "suite",
                "report",
                "--profile",
                "budget",
                "--results",
                str(clone / "results"),
                "--out",
                str(out_md),
                "--figures",
                str(clone / "docs" / "results"),
                "--reps",
                "50",
            ]
        )
        == 0
    )
    text = out_md.read_text()
    assert "| [`maze`]" in text and "1/18" in text and "| [`mixed`]" in text and "0/36" in text
    assert f"`{res['commit']}`" in text and "Compute: " in text
    assert "| maze-tight | td3bc | 2 |" in text
    fig = clone / "docs" / "results" / "maze_trajectories_maze-tight.png"
    assert fig.stat().st_size > 1000 and "docs/results/maze_trajectories_maze-tight.png" in text
    (row,) = [x for x in text.splitlines() if x.startswith("| td3bc | maze-tight | 0 |")]  # the ledger's
    assert row.endswith(f"| {res['core_hours']:.2f} | {res['cpu_hours']:.2f} |")
    # `a2pr suite plan` counts it: 1 of maze's 18 cells, its recorded hours, the estimate for the other 17.
    capsys.readouterr()
    plan = ["suite", "plan", "--profile", "budget", "--results", str(clone / "results"), "--json"]
    assert main([*plan, "--root", str(tmp_path / "no-work")]) == 0
    got = {r["suite"]: r for r in json.loads(capsys.readouterr().out)["progress"]}
    rates = budget.load_rates()
    others = [c for c in suite.cells(PROFILES["budget"]) if (c.arm.label, c.task, c.seed) != ("td3bc", "maze-tight", 0)]
    left = sum(sum(budget.cell_seconds(suite, c, rates).values()) for c in others) / 3600
    assert (got["maze"]["done"], got["maze"]["cells"], got["mixed"]["done"]) == (1, 18, 0)
    assert got["maze"]["spent_core_hours"] == pytest.approx(res["core_hours"])
    assert got["maze"]["spent_cpu_hours"] == pytest.approx(res["cpu_hours"])
    assert got["maze"]["left_core_hours"] == pytest.approx(left)
    assert got["maze"]["in_progress"] == []
    # A cell with a checkpoint in the work tree is in progress: listed, and only its last 40% estimated.
    running = others[0]
    ckpts = cell_dir(tmp_path / "work", suite, PROFILES["budget"], running) / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "step_00060000.a2pr").write_bytes(b"")
    assert main([*plan, "--root", str(tmp_path / "work")]) == 0
    now = {r["suite"]: r for r in json.loads(capsys.readouterr().out)["progress"]}
    assert now["maze"]["in_progress"] == [{"cell": running.key, "step": 60_000, "steps": 100_000, "pid": None}]
    gone = 0.6 * sum(budget.cell_seconds(suite, running, rates).values()) / 3600
    assert now["maze"]["left_core_hours"] == pytest.approx(left - gone)
    assert main(["suite", "plan", "--results", str(clone / "results"), "--root", str(tmp_path / "work")]) == 0
    assert f"in progress: maze {running.key}, checkpoint at step 60000 of 100000, stopped" in capsys.readouterr().out
    # While a process holds the cell, the plan reads its speed from the last whole metrics line.
    work = ckpts.parent
    (work / "metrics.jsonl").write_text(
        json.dumps({"step": 61_000, "steps_per_second": 12.5})
        + "\n"
        + json.dumps({"step": 62_000, "steps_per_second": 10.0})
        + "\n"
        + '{"step": 63'
    )
    with cell_lock(work):
        assert main([*plan, "--root", str(tmp_path / "work")]) == 0
        (busy,) = {r["suite"]: r for r in json.loads(capsys.readouterr().out)["progress"]}["maze"]["in_progress"]
        assert (busy["pid"], busy["logged_step"], busy["steps_per_second"]) == (str(os.getpid()), 62_000, 10.0)
        assert main(["suite", "plan", "--results", str(clone / "results"), "--root", str(tmp_path / "work")]) == 0
        assert "logged step 62000 at 10.0 steps/s: ~63 min of training left" in capsys.readouterr().out
    assert main(["suite", "plan", "--results", str(clone / "results")]) == 0
    assert "maze           1/18" in capsys.readouterr().out
    # The cell counts as finished from the clone's results tree: nothing reruns.
    again = run_suite(suite, profile, tmp_path / "work2", cells=[cell], results_root=clone / "results")
    assert again == [res] and not (tmp_path / "work2").exists()


def test_every_suite_command_in_the_docs_parses():
    """docs/results.md's, docs/training.md's and README's `a2pr suite ...` commands are real."""
    import re
    import shlex

    from services.cli.main import build_parser

    repo = Path(__file__).resolve().parents[3]
    commands = []
    for doc in (repo / "docs" / "results.md", repo / "docs" / "training.md", repo / "README.md"):
        for block in re.findall(r"```bash\n(.*?)```", doc.read_text(), re.DOTALL):
            for line in block.splitlines():
                for part in line.split("  #", 1)[0].split("&&"):
                    part = part.strip()
                    if part.startswith(("a2pr suite ", "a2pr bench train ")):
                        commands.append(shlex.split(part.replace("<date>", "2026-12-15")))
    assert len(commands) >= 8
    parser = build_parser()
    for argv in commands:
        ns = parser.parse_args(argv[1:])
        assert ns.command in ("suite", "bench"), argv


def test_recorded_trajectories_keep_the_last_record_of_each_step(tmp_path):
    from a2pr_core.experiments.cell_records import collect_trajectories

    def rec(step: int, goal: str) -> str:
        return json.dumps({"step": step, "goals": [goal], "returns": [4.0], "trajectories": [[[4, 4], [1, 1]]]})

    (tmp_path / "trajectories_train.jsonl").write_text(
        "\n".join([rec(90, 1), rec(100, 1), rec(100, 0), rec(110, 0)]) + '\n{"step": 1'
    )  # resumed twice, torn line
    got = collect_trajectories(tmp_path, final_step=100)
    assert got["steps"] == [90, 100] and got["goals"] == [1, 0]


def test_commit_is_marked_dirty_when_code_differs_from_it(tmp_path):
    from a2pr_core.experiments.results_tree import git_commit

    (tmp_path / "a2pr_core").mkdir()
    (tmp_path / "a2pr_core" / "x.py").write_text("a = 1\n")
    (tmp_path / "notes.txt").write_text("n\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-qm", "c")
    head = _git(tmp_path, "rev-parse", "--short", "HEAD").strip()
    (tmp_path / "notes.txt").write_text("changed, not code\n")
    assert git_commit(tmp_path, mark_dirty=True) == head
    (tmp_path / "a2pr_core" / "x.py").write_text("a = 2\n")
    assert git_commit(tmp_path, mark_dirty=True) == head + "+dirty"
    assert git_commit(tmp_path) == head


def test_the_docs_show_the_ledger_the_committed_measurements_give():
    repo = Path(__file__).resolve().parents[3]
    profile = PROFILES["budget"]
    rates = budget.load_rates()
    text = (repo / "docs" / "results.md").read_text()
    for stage in BUDGET_STAGES:
        ledger = budget.stage_plan(stage, profile, rates)
        assert budget.format_plan(ledger, ledger["dropped"]) in text, stage.name


def test_git_commit_cli_commits_the_profile_folder(tmp_path, monkeypatch):
    """`a2pr suite run --git-commit`: a cell published earlier but not committed goes in with the next."""
    from services.cli.main import main

    for who in ("AUTHOR", "COMMITTER"):
        monkeypatch.setenv(f"GIT_{who}_NAME", "t")
        monkeypatch.setenv(f"GIT_{who}_EMAIL", "t@example.com")
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    missed = repo / "results" / "quick" / "maze" / "a2pr" / "maze" / "seed_7"
    missed.mkdir(parents=True)
    (missed / "result.json").write_text("{}")
    argv = [
        "suite",
        "run",
        "noise",
        "--profile",
        "quick",
        "--steps",
        "30",
        "--seeds",
        "0",
        "--root",
        str(tmp_path / "work"),
        "--results",
        str(repo / "results"),
        "--git-commit",
    ]
    monkeypatch.setattr("a2pr_core.experiments.suites.Suite.tasks_for", lambda self, profile: ("hopper-random",))
    monkeypatch.setattr(
        "a2pr_core.experiments.suites.PROFILES",
        {
            **PROFILES,
            "quick": replace(PROFILES["quick"], dataset_size=2000, eval_every=30, eval_episodes=1, mc_states=1),
        },
    )
    assert main(argv) == 0
    log = _git(repo, "log", "--format=%s")
    assert log.count("results: quick/noise/") == 2  # one commit per cell (a2pr, td3bc)
    files = _git(repo, "ls-files").split()
    assert "results/quick/maze/a2pr/maze/seed_7/result.json" in files
    assert "results/quick/noise/td3bc/hopper-random/seed_0/result.json" in files


def test_a_short_run_never_passes_for_the_real_cell(tmp_path):
    suite, profile = SUITES["maze"], PROFILES["budget"]
    cell = suite.cells(profile)[0]
    dest = result_dir(tmp_path / "results", suite, profile, cell)
    dest.mkdir(parents=True)
    (dest / "result.json").write_text(json.dumps({"steps": 200}))
    with pytest.raises(
        ValueError, match="holds a finished 200-step run, but cell a2pr/maze-tight/s0 of maze/budget is 100000 steps"
    ):
        run_suite(suite, profile, tmp_path / "work", cells=[cell], results_root=tmp_path / "results")


def test_arms_and_tasks_cli_run_only_the_named_cells_and_refuse_unknown_ones(tmp_path, monkeypatch, capsys):
    """`a2pr suite run --arms td3bc`: the cheap arm's cells alone (a session that ends mid-suite
    has committed more of them); an arm the suite does not have is named in the error."""
    from services.cli.main import main

    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setattr("a2pr_core.experiments.suites.Suite.tasks_for", lambda self, profile: ("hopper-random",))
    monkeypatch.setattr(
        "a2pr_core.experiments.suites.PROFILES",
        {
            **PROFILES,
            "quick": replace(PROFILES["quick"], dataset_size=2000, eval_every=30, eval_episodes=1, mc_states=1),
        },
    )
    results = tmp_path / "results"
    common = ["suite", "run", "noise", "--profile", "quick", "--steps", "30", "--seeds", "0"]
    common += ["--root", str(tmp_path / "work"), "--results", str(results)]
    assert main([*common, "--arms", "td3bc,ppo"]) == 2
    assert "--arms: noise (quick) has arms a2pr, td3bc, got 'ppo'" in capsys.readouterr().err
    assert main([*common, "--tasks", "walker2d-random"]) == 2
    assert "--tasks: noise (quick) has tasks hopper-random, got 'walker2d-random'" in capsys.readouterr().err
    assert not results.exists()
    assert main([*common, "--arms", "td3bc", "--tasks", "hopper-random"]) == 0
    done = sorted(p.relative_to(results).parts[2] for p in results.rglob("result.json"))
    assert done == ["td3bc"]


def test_cell_clock_adds_wall_and_cpu_time_over_resumes(tmp_path):
    """elapsed.json carries both across a resume; a resume from a file without CPU seconds
    (written before they were kept) has no CPU time rather than a short one."""
    import time

    from a2pr_core.experiments.cell_records import CellClock

    clock = CellClock(tmp_path)
    t = time.process_time()
    while time.process_time() - t < 0.05:
        pass
    clock.on_metrics(100, {})
    first = json.loads((tmp_path / "elapsed.json").read_text())
    assert first["step"] == 100 and first["cpu_seconds"] >= 0.05 and first["seconds"] >= first["cpu_seconds"] * 0.5
    resumed = CellClock(tmp_path)
    assert resumed.cpu_seconds() >= first["cpu_seconds"] and resumed.seconds() >= first["seconds"]
    (tmp_path / "elapsed.json").write_text(json.dumps({"seconds": 12.0, "step": 100}))
    old = CellClock(tmp_path)
    assert old.cpu_seconds() is None and old.seconds() >= 12.0
    old.on_metrics(200, {})
    assert json.loads((tmp_path / "elapsed.json").read_text())["cpu_seconds"] is None


def test_cell_clock_keeps_the_runs_whose_steps_were_kept(tmp_path):
    """A run that started at or after the next one's resume point trained nothing that was
    kept; time recorded before runs were kept reads as one run from step 0, commit unknown."""
    from a2pr_core.experiments.cell_records import CellClock

    first = CellClock(tmp_path)
    first.begin(0, "aaa")
    first.on_metrics(7000, {})
    second = CellClock(tmp_path)  # crashed at 7000, its last checkpoint at 5000
    second.begin(5000, "bbb")
    assert second.runs == [{"from_step": 0, "commit": "aaa"}, {"from_step": 5000, "commit": "bbb"}]
    third = CellClock(tmp_path)  # that checkpoint was lost too: back to 0
    third.begin(0, "ccc")
    assert third.runs == [{"from_step": 0, "commit": "ccc"}]
    assert json.loads((tmp_path / "elapsed.json").read_text())["runs"] == third.runs

    old = tmp_path / "old"
    old.mkdir()
    (old / "elapsed.json").write_text(json.dumps({"seconds": 10.0, "cpu_seconds": 9.0, "step": 81000}))
    clock = CellClock(old)
    clock.begin(80000, "ddd")
    assert clock.runs == [{"from_step": 0, "commit": None}, {"from_step": 80000, "commit": "ddd"}]

    # a process stopped before its first log step left a checkpoint and no elapsed.json
    early = tmp_path / "early"
    clock = CellClock(early)
    clock.begin(605, "eee")
    assert clock.runs == [{"from_step": 0, "commit": None}, {"from_step": 605, "commit": "eee"}]
    assert clock.cpu_seconds() is None  # the first run's CPU time was never written: none, not a part
    clock.on_checkpoint(900, early / "step_900.a2pr")  # a stop between log steps: its time is counted
    assert json.loads((early / "elapsed.json").read_text())["step"] == 900


def test_commit_message_names_the_runs():
    from a2pr_core.experiments.results_tree import commit_message

    base = {"profile": "budget", "suite": "maze", "arm": "a2pr", "task": "maze", "seed": 1, "core_hours": 1.234}
    assert commit_message({**base, "commit": "abc", "cpu_hours": 1.0}) == (
        "results: budget/maze/a2pr/maze/seed_1 (trained at abc, 1.23 core-hours, 1.00 CPU hours)"
    )
    one = {**base, "commit": "abc", "runs": [{"from_step": 0, "commit": "abc"}], "cpu_hours": None}
    assert commit_message(one) == "results: budget/maze/a2pr/maze/seed_1 (trained at abc in one go, 1.23 core-hours)"
    two = {**base, "runs": [{"from_step": 0, "commit": None}, {"from_step": 80000, "commit": "def"}], "cpu_hours": 1.0}
    assert commit_message(two) == (
        "results: budget/maze/a2pr/maze/seed_1 (trained at an unrecorded commit from step 0, def from step 80000, "
        "1.23 core-hours, 1.00 CPU hours)"
    )


def test_suite_commit_cli_commits_each_uncommitted_finished_cell_alone(tmp_path, monkeypatch, capsys):
    from services.cli.main import main

    for who in ("AUTHOR", "COMMITTER"):
        monkeypatch.setenv(f"GIT_{who}_NAME", "t")
        monkeypatch.setenv(f"GIT_{who}_EMAIL", "t@example.com")
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")

    def cell(arm: str, seed: int, done: bool = True) -> Path:
        d = repo / "results" / "budget" / "maze" / arm / "maze" / f"seed_{seed}"
        d.mkdir(parents=True)
        (d / "evals.jsonl").write_text("{}\n")
        if done:
            res = {"profile": "budget", "suite": "maze", "arm": arm, "task": "maze", "seed": seed}
            (d / "result.json").write_text(json.dumps({**res, "commit": "abc", "core_hours": 0.5}))
        return d

    cell("td3bc", 0)
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "earlier")
    cell("td3bc", 1)
    cell("a2pr", 0)
    cell("a2pr", 1, done=False)  # still being published: left alone
    (repo / "notes.txt").write_text("staged, not mine to commit")
    _git(repo, "add", "notes.txt")
    results = str(repo / "results")
    assert main(["suite", "commit", "--results", results, "--dry-run"]) == 0
    assert _git(repo, "log", "--format=%s").split("\n")[0] == "earlier"
    assert main(["suite", "commit", "--results", results]) == 0
    log = _git(repo, "log", "--format=%s").strip().splitlines()
    assert log == [
        "results: budget/maze/td3bc/maze/seed_1 (trained at abc, 0.50 core-hours)",
        "results: budget/maze/a2pr/maze/seed_0 (trained at abc, 0.50 core-hours)",
        "earlier",
    ]
    assert _git(repo, "diff", "--cached", "--name-only").strip() == "notes.txt"
    assert "results/budget/maze/a2pr/maze/seed_1/evals.jsonl" not in _git(repo, "ls-files")
    capsys.readouterr()
    assert main(["suite", "commit", "--results", results]) == 0
    assert "nothing to commit" in capsys.readouterr().out
