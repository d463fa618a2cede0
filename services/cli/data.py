"""``a2pr data``: make, list, inspect and draw the D4RL-style datasets, and push a dataset file
to a learner's data directory (a compose stack's volume or a local directory)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from services.cli.options import (
    add_data_dir,
    add_dataset_seed,
    add_dataset_size,
    add_json_flag,
    add_no_progress,
    add_png_out,
)

#: Where the compose stack's learner reads datasets (docker-compose.yml: learner --data-dir).
COMPOSE_DATA_DIR = "/data/datasets"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("data", help="make, list, inspect and plot datasets")
    sub = parser.add_subparsers(dest="data_command", metavar="DATA_COMMAND")

    make = sub.add_parser("make", help="make dataset NAME (reused from the cache unless --force)")
    make.add_argument("name", help="e.g. hopper-medium-replay, walker2d-mixed, maze (see `a2pr data list`)")
    add_dataset_size(make)
    add_dataset_seed(make)
    make.add_argument("--force", action="store_true", help="regenerate even if cached")
    # --format: the file format written (a2pr runs export --format: what a run's telemetry becomes).
    make.add_argument(
        "--format",
        dest="fmt",
        choices=("hdf5", "minari"),
        default="hdf5",
        help="hdf5 (default): D4RL's layout; minari: a Minari dataset (needs a2pr[minari])",
    )
    add_data_dir(make)
    add_no_progress(make)
    make.set_defaults(func=_make)

    ls = sub.add_parser("list", help="the datasets the factory can make, and which are cached")
    add_data_dir(ls)
    ls.set_defaults(func=_list)

    info = sub.add_parser("info", help="keys, shapes and metadata of a dataset (name or path)")
    info.add_argument("name_or_path", help="a factory name (hopper-medium, maze, ...) or a dataset file")
    add_dataset_size(info)  # the size and seed it was made with: they name the cached file
    add_dataset_seed(info)
    add_data_dir(info)
    add_json_flag(info, "the metadata")
    info.set_defaults(func=_info)

    plot = sub.add_parser("plot", help="draw a dataset (only `maze` for now) to a PNG")
    plot.add_argument("name", choices=("maze",), help="the dataset to draw (made if missing)")
    add_png_out(plot, "maze.png")
    add_dataset_size(plot)
    add_dataset_seed(plot)
    add_data_dir(plot)
    plot.set_defaults(func=_plot)

    push = sub.add_parser(
        "push",
        help="check a dataset file and copy it into a learner's data directory (the compose stack's by default)",
        description="Validates FILE as a2pr train would (keys, lengths, dtypes, finite values), checks that "
        "its name is one a learner accepts, then copies it into the learner's data directory: with "
        "`docker compose cp` into the running compose stack's datasets volume (/data/datasets), or with "
        "--data-dir into a local learner's directory. Then: a2pr submit --dataset NAME.",
    )
    push.add_argument("file", type=Path, help="a D4RL-layout .hdf5/.h5 or .npz file")
    push.add_argument("--name", default=None, help="its name in the data directory (default: the file's name)")
    # Another meaning on purpose: the target of the copy; without it, the compose stack's volume.
    add_data_dir(
        push, help="copy into this local directory (a2pr learner serve --data-dir) instead of the compose stack"
    )
    push.add_argument(
        "--compose-file",
        type=Path,
        default=None,
        help="the stack's docker-compose.yml (default: docker compose's own lookup from the current directory)",
    )
    push.add_argument("--service", default="learner", help="the compose service of the learner (default: learner)")
    push.set_defaults(func=_push)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def _make(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from a2pr_core.data.factory.catalog import dataset_path, make_dataset, read_metadata

    try:
        existed = dataset_path(args.name, args.data_dir, args.fmt, size=args.size, seed=args.seed).exists()
        path = make_dataset(
            args.name,
            size=args.size,
            seed=args.seed,
            data_dir=args.data_dir,
            force=args.force,
            fmt=args.fmt,
            progress=not args.no_progress,
            command="a2pr " + shlex.join(sys.argv[1:]) if sys.argv[1:] else None,
        )
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if existed and not args.force:
        print(f"{path} (cached; --force regenerates it)")
        return 0
    meta = read_metadata(path) if args.fmt == "hdf5" else json.loads((path / "a2pr_metadata.json").read_text())
    _print_summary(path, meta)
    return 0


def _print_summary(path: Path, meta: dict) -> None:
    r = meta.get("episode_returns", {})
    score = meta.get("normalized_score")
    print(f"{path}")
    print(f"  task {meta.get('task')}  env {meta.get('env_id')}  size {meta.get('size')}  seed {meta.get('seed')}")
    print(f"  policy: {meta.get('policy')}")
    if r.get("count"):
        print(
            f"  episode return {r['mean']:.2f} +- {r['std']:.2f} over {r['count']} episodes"
            + (f"; normalized score {score:.1f}" if score is not None else "")
        )
    if "generation_seconds" in meta:
        print(f"  generated in {meta['generation_seconds']:.1f} s ({meta['transitions_per_second']:.0f} transitions/s)")
    if path.is_file():
        print(f"  {path.stat().st_size / 2**20:.1f} MiB on disk")
    if "maze" in meta:
        m = meta["maze"]

        def fmt(xs: list[float]) -> str:
            return " / ".join(f"{100 * x:.1f}%" for x in xs)

        print(
            f"  goals {m['goals']}: by transitions {fmt(m['shares_by_transitions'])}, "
            f"by trajectories {fmt(m['shares_by_trajectories'])} of {m['trajectories']} trajectories"
        )


def _list(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory import zoo
    from a2pr_core.data.factory.catalog import dataset_path, list_datasets

    trained = {row["env"] for row in zoo.list_zoo() if row["trained"]}
    for info in list_datasets():
        env = info.name.split("-", 1)[0]
        cached = dataset_path(info.name, args.data_dir).exists()
        needs = "" if info.kind in ("random", "maze") or env in trained else f"  [needs `a2pr zoo train {env}`]"
        print(
            f"{info.name:<28} {info.env_id:<24} {info.default_size:>9}  {'cached' if cached else '      '}  "
            f"{info.description}{needs}"
        )
    return 0


def _resolve(args: argparse.Namespace) -> Path | None:
    p = Path(args.name_or_path)
    if p.exists():
        return p
    from a2pr_core.data.factory.catalog import dataset_path

    for fmt in ("hdf5", "minari"):
        candidate = dataset_path(args.name_or_path, args.data_dir, fmt, size=args.size, seed=args.seed)
        if candidate.exists():
            return candidate
    return None


def _info(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory.catalog import dataset_info, read_metadata

    try:
        path = _resolve(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if path is None:
        info = dataset_info(args.name_or_path)
        print(
            f"{info.name}: {info.description} ({info.env_id}, default size {info.default_size}); "
            f"not made yet: run `a2pr data make {info.name}`"
        )
        return 1
    meta = read_metadata(path) if path.is_file() else json.loads((path / "a2pr_metadata.json").read_text())
    if args.json:
        print(json.dumps(meta, indent=2))
        return 0
    _print_summary(path, meta)
    if path.is_file():
        import h5py

        with h5py.File(path, "r") as fh:
            fh.visititems(
                lambda name, obj: (
                    print(f"  {name:<20} {obj.shape} {obj.dtype}") if isinstance(obj, h5py.Dataset) else None
                )
            )
    return 0


def _plot(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory.catalog import make_dataset
    from a2pr_core.data.factory.plot import plot_maze_dataset

    try:
        path = make_dataset(args.name, size=args.size, seed=args.seed, data_dir=args.data_dir, progress=False)
        out = plot_maze_dataset(path, args.out)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


def _push(args: argparse.Namespace) -> int:
    import re
    import shutil
    import subprocess

    from a2pr_core.config import API_DATASET_NAME_PATTERN, API_DATASET_NAMES
    from a2pr_core.data import DatasetError, DatasetNotFound, load_dataset_file

    name = args.name or args.file.name
    if not re.fullmatch(API_DATASET_NAME_PATTERN, name) or ".." in name:
        print(f"a2pr data push: --name: expected {API_DATASET_NAMES}, got {name!r}", file=sys.stderr)
        return 2
    if not name.lower().endswith((".hdf5", ".h5", ".npz")):
        name += args.file.suffix.lower()
    try:
        dataset = load_dataset_file(args.file)  # the learner would refuse the run later; refuse it now
    except (DatasetError, DatasetNotFound) as exc:
        print(f"a2pr data push: {exc}", file=sys.stderr)
        return 2
    if args.data_dir is not None:
        target = args.data_dir / name
        args.data_dir.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(f".{name}.partial")
        shutil.copyfile(args.file, partial)
        partial.replace(target)  # a learner never sees half a file
        where = str(target)
    else:
        compose = ["docker", "compose", *(["-f", str(args.compose_file)] if args.compose_file else [])]
        where = f"{args.service}:{COMPOSE_DATA_DIR}/{name}"
        try:
            r = subprocess.run([*compose, "cp", str(args.file), where], check=False)
        except FileNotFoundError:
            print("a2pr data push: docker is not installed (or use --data-dir DIR)", file=sys.stderr)
            return 2
        if r.returncode != 0:
            print(f"a2pr data push: docker compose cp failed (exit {r.returncode}); is the stack up?", file=sys.stderr)
            return 1
    print(f"pushed {args.file} ({len(dataset)} transitions) to {where}")
    print(f"train on it: a2pr submit --task TASK --dataset {name}")
    return 0
