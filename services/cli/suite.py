"""``a2pr suite list | plan | run [NAME] | commit | report``: the experiment suites that test the paper's claims.

Runs go to a work tree (``--root``, checkpoints and full logs, not committed); each finished
cell's small outputs are published to the results tree (``--results``, default ``results/``,
committed), which decides what is finished and is all ``report`` reads (docs/results.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.cli.options import (
    add_data_dir,
    add_json_flag,
    add_suite_profile,
    add_suite_results,
    add_suite_root,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "suite",
        help="experiment suites reproducing the paper's claims; RESULTS.md",
        description="Grids of algorithm x task x seed; resumable (a finished run is not run again).",
    )
    s = p.add_subparsers(dest="suite_cmd", metavar="SUBCOMMAND")
    ls = s.add_parser("list", help="list suites and what they reproduce")
    ls.set_defaults(func=cmd_list)
    plan = s.add_parser(
        "plan",
        help="estimated core-hours per suite and in all, from measured rates",
        description="The compute ledger of a profile, computed from `a2pr bench train` and "
        "`a2pr bench eval` JSON files (the slowest of each rate counts).",
    )
    add_suite_profile(plan, "budget")
    plan.add_argument(
        "--rates",
        type=Path,
        action="append",
        default=None,
        help="a bench train/eval JSON (repeatable; default: the measurements under docs/bench/ "
        "named in a2pr_core/experiments/budget.py)",
    )
    plan.add_argument(
        "--all",
        action="store_true",
        help="also price what the profile leaves out (budget: each stage's units that did not fit)",
    )
    add_suite_results(plan, note="the progress lines count its finished cells")
    add_suite_root(
        plan,
        note="an unfinished cell with a checkpoint there is listed as in progress and only its remaining "
        "steps are estimated",
    )
    add_json_flag(plan, "the ledger")
    plan.set_defaults(func=cmd_plan)
    run = s.add_parser(
        "run",
        help="run a suite's unfinished cells (every suite of the profile without NAME)",
        description="Run the unfinished cells; each finished cell is published to --results at once. "
        "SIGINT (Ctrl-C) or SIGTERM checkpoints every cell in progress at the step it reached and "
        "exits 130; the same command resumes from there. A cell killed outright resumes from its "
        "last checkpoint (one per evaluation).",
    )
    run.add_argument(
        "name", nargs="?", default=None, help="suite name (a2pr suite list); default: the profile's suites in order"
    )
    add_suite_profile(run, "quick")
    add_suite_root(run)
    add_suite_results(run, note="a cell there is skipped")
    run.add_argument(
        "--git-commit",
        action="store_true",
        help="git-commit each cell's results folder as soon as it is published (that path only)",
    )
    add_data_dir(run)
    run.add_argument("--jobs", type=int, default=1, help="parallel processes, one torch thread each (default 1)")
    # --seeds and --steps narrow the profile's grid (a2pr train --seeds trains several seeds at once).
    run.add_argument("--seeds", default=None, help="only these seeds, e.g. 0,1")
    run.add_argument(
        "--arms",
        default=None,
        help="only these arms, e.g. td3bc (a2pr suite list names them); the cheap arms first, so "
        "a session that ends mid-suite has committed more cells",
    )
    run.add_argument(
        "--tasks",
        default=None,
        help="only these tasks, e.g. hopper-mixed (a task whose datasets are final can run before the others)",
    )
    run.add_argument("--steps", type=int, default=None, help="override the profile's steps (for smoke tests)")
    run.add_argument(
        "--stack-seeds",
        action="store_true",
        help="train each arm x task's seeds together in one process (stacked parameters; "
        "pays off with several threads or on a GPU, see docs/performance.md)",
    )
    run.set_defaults(func=cmd_run)
    com = s.add_parser(
        "commit",
        help="git-commit each finished cell not committed yet, one commit per cell",
        description="Commit every finished cell (result.json present) under --results/PROFILE that git "
        "does not have yet, that folder alone, with a message naming the cell, the commit(s) that "
        "trained it and its compute. Other staged or changed files are left as they are.",
    )
    add_suite_profile(com, "budget")
    add_suite_results(com)
    com.add_argument("--dry-run", action="store_true", help="print the commit messages, commit nothing")
    com.set_defaults(func=cmd_commit)
    rep = s.add_parser("report", help="write RESULTS.md and figures under docs/results/")
    add_suite_profile(rep, "quick")
    add_suite_results(rep, note="what the report reads")
    add_data_dir(rep, note="the maze figures draw the datasets; missing ones are made")
    # --out: the report's Markdown file here (the bench commands' --out is their JSON).
    rep.add_argument("--out", type=Path, default=Path("RESULTS.md"), help="the report (default: RESULTS.md)")
    rep.add_argument(
        "--figures", type=Path, default=Path("docs/results"), help="figure folder (default: docs/results/)"
    )
    rep.add_argument("--suites", default=None, help="comma-separated subset (default: the profile's suites)")
    rep.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    rep.set_defaults(func=cmd_report)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def cmd_list(args: argparse.Namespace) -> int:
    from a2pr_core.experiments.suites import PROFILES, SUITES

    for s in SUITES.values():
        print(
            f"{s.name:18s} {s.reproduces}\n{'':18s} claim: {s.claim}\n"
            f"{'':18s} arms: {', '.join(a.label for a in s.arms)}; "
            f"tasks: {', '.join(s.tasks)}"
        )
    for p in PROFILES.values():
        print(
            f"profile {p.name}: {p.steps} steps, seeds {list(p.seeds)}, dataset size {p.dataset_size or 'default'}, "
            f"suites: {', '.join(p.suites) if p.suites is not None else 'all'}"
        )
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    import json

    from a2pr_core.experiments import budget
    from a2pr_core.experiments.suites import BUDGET_STAGES, SUITES, get_profile, profile_suites

    try:
        profile = get_profile(args.profile)
        rates = budget.load_rates(args.rates or budget.DEFAULT_RATE_FILES)
        names = profile_suites(profile)
        if profile.name == "budget":  # one ledger per stage, each against its own allowance
            ledgers = [budget.stage_plan(stage, profile, rates) for stage in BUDGET_STAGES]
        else:
            ledger = budget.plan(profile, rates, names)
            left_out = [s for n, s in SUITES.items() if n not in names] if args.all else []
            ledger["dropped"] = [budget.suite_ledger(s, profile, rates) for s in left_out]
            ledgers = [ledger]
        done = budget.progress(profile, rates, args.results, names, args.root)
    except ValueError as exc:
        print(f"a2pr suite plan: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"ledgers": ledgers, "progress": done}, indent=2))
    else:
        for ledger in ledgers:
            print(budget.format_plan(ledger, ledger["dropped"] if args.all else ()))
        print(budget.format_progress(done, args.results))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from a2pr_core.experiments.suites import get_profile, get_suite, profile_suites

    try:
        profile = get_profile(args.profile)
        suites = [get_suite(args.name)] if args.name else [get_suite(n) for n in profile_suites(profile)]
    except ValueError as exc:
        print(f"a2pr suite run: {exc}", file=sys.stderr)
        return 2
    for suite in suites:
        rc = _run_one(args, suite, profile)
        if rc:
            return rc
    return 0


def _run_one(args: argparse.Namespace, suite, profile) -> int:
    import threading
    from dataclasses import replace

    from a2pr_core.experiments.results_tree import commit_message, git_commit_cell, is_done, result_dir
    from a2pr_core.experiments.runner import SuiteStopped, run_suite
    from services.cli.learner import install_stop_signals

    if args.seeds:
        profile = replace(profile, seeds=tuple(int(x) for x in args.seeds.split(",")))
    if args.steps:
        profile = replace(profile, steps=args.steps)
    cells = suite.cells(profile)
    for flag, key in (("arms", lambda c: c.arm.label), ("tasks", lambda c: c.task)):
        if not getattr(args, flag):
            continue
        have = list(dict.fromkeys(key(c) for c in cells))
        wanted = [x.strip() for x in getattr(args, flag).split(",") if x.strip()]
        unknown = [x for x in wanted if x not in have]
        if unknown:
            print(
                f"a2pr suite run: --{flag}: {suite.name} ({profile.name}) has {flag} {', '.join(have)}, "
                f"got {unknown[0]!r}",
                file=sys.stderr,
            )
            return 2
        cells = [c for c in cells if key(c) in wanted]
    if args.steps:
        cells = [replace(c, steps=args.steps) for c in cells]
    from tqdm import tqdm

    finished = sum(is_done(result_dir(args.results, suite, profile, c)) for c in cells)  # counted as done
    bar = tqdm(total=len(cells), initial=finished, unit="run", desc=f"suite {suite.name}")

    def done(cell, res):
        bar.update(1)
        bar.set_postfix_str(f"{cell.key}: score {res.get('final_score', float('nan')):.1f}")
        if args.git_commit:  # the profile's folder: a cell an earlier commit missed goes in with this one
            git_commit_cell(args.results / profile.name, commit_message(res))

    stop = threading.Event()
    restore = install_stop_signals(stop)  # SIGINT/SIGTERM: checkpoint the cells in progress, then stop
    try:
        results = run_suite(
            suite,
            profile,
            args.root,
            args.data_dir,
            jobs=args.jobs,
            on_done=done,
            cells=cells,
            stack_seeds=args.stack_seeds,
            results_root=args.results,
            stop_event=stop,
        )
    except SuiteStopped as exc:
        bar.close()
        print(f"a2pr suite run: {suite.name}: {exc}", file=sys.stderr)
        return 130
    except ValueError as exc:
        bar.close()
        print(f"a2pr suite run: {exc}", file=sys.stderr)
        return 2
    finally:
        restore()
    bar.n = len(results)
    bar.close()
    print(
        f"{len(results)}/{len(cells)} runs finished under {args.results / profile.name / suite.name}; "
        f"`a2pr suite report --profile {profile.name}` writes RESULTS.md"
    )
    return 0


def cmd_commit(args: argparse.Namespace) -> int:
    import json

    from a2pr_core.experiments.results_tree import commit_message, git_commit_cell, uncommitted_cells
    from a2pr_core.experiments.suites import get_profile

    try:
        cells = uncommitted_cells(args.results, get_profile(args.profile))
    except ValueError as exc:
        print(f"a2pr suite commit: {exc}", file=sys.stderr)
        return 2
    failed = 0
    for cell in cells:
        message = commit_message(json.loads((cell / "result.json").read_text()))
        if args.dry_run:
            print(message)
        elif git_commit_cell(cell, message):
            print(message)
        else:
            failed += 1
            print(f"a2pr suite commit: {cell}: git refused (see the log line above)", file=sys.stderr)
    if not cells:
        print(f"nothing to commit under {args.results / args.profile}")
    return 1 if failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from a2pr_core.experiments.report import write_report
    from a2pr_core.experiments.results_tree import git_commit
    from a2pr_core.experiments.suites import get_profile

    profile = get_profile(args.profile)
    names = args.suites.split(",") if args.suites else None
    try:
        path = write_report(
            args.results,
            profile,
            args.out,
            args.figures,
            git_commit(Path.cwd(), mark_dirty=True),
            names,
            reps=args.reps,
            data_dir=args.data_dir,
        )
    except KeyError as exc:
        print(f"a2pr suite report: --suites: unknown suite {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} and figures under {args.figures}")
    return 0
