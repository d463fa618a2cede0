"""Regenerate the committed Python code of ``proto/a2pr/v1/*.proto``.

Usage (from anywhere; paths are relative to the repository root)::

    python scripts/gen_protos.py            # rewrite proto/a2pr/v1/*_pb2*.py, *.pyi and *_connect.py
    python scripts/gen_protos.py --check    # regenerate into a temporary dir, exit 1 on a diff

protoc runs with ``-I proto``, so the generated modules form the Python package ``a2pr.v1``
(installed from ``proto/a2pr`` through ``package-dir`` in pyproject.toml; the name ``proto`` is
taken by proto-plus, a dependency of Ray's), import each other as
``from a2pr.v1 import telemetry_pb2`` and the descriptors carry the file names
``a2pr/v1/*.proto``. The code depends on the grpcio-tools version (pinned in
pyproject.toml); upgrading it means regenerating.

``*_connect.py`` is the Connect protocol's service (``LearnerSync``, ``LearnerWSGIApplication``)
from connectrpc's plugin, ``protoc-gen-connectrpc`` (installed beside this Python by the dev
extra), for google.protobuf messages (``protobuf=google``): the browser-callable port of the
learner (``services/learner/connect.py``).
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = Path("proto")  # the include root: files are a2pr/v1/*.proto below it
PROTO_DIR = PROTO_ROOT / "a2pr" / "v1"
GENERATED_SUFFIXES = ("_pb2.py", "_pb2_grpc.py", "_pb2.pyi", "_connect.py")


def proto_files() -> list[Path]:
    """The .proto files, relative to the repository root, in a stable order."""
    return sorted(p.relative_to(REPO_ROOT) for p in (REPO_ROOT / PROTO_DIR).glob("*.proto"))


def generated_files(root: Path) -> list[Path]:
    """Generated files under ``root / a2pr/v1``, relative to ``root`` (``root`` is the include root)."""
    directory = root / "a2pr" / "v1"
    return sorted(
        p.relative_to(root) for p in directory.iterdir() if p.is_file() and p.name.endswith(GENERATED_SUFFIXES)
    )


def generate(out_root: Path) -> None:
    """Run protoc on every .proto file, writing the generated code under ``out_root``."""
    from grpc_tools import protoc  # imported here: only this script needs grpcio-tools

    out_root.mkdir(parents=True, exist_ok=True)
    include = Path(protoc.__file__).parent / "_proto"  # google/protobuf/*.proto
    connect_plugin = shutil.which("protoc-gen-connectrpc", path=str(Path(sys.executable).parent)) or shutil.which(
        "protoc-gen-connectrpc"
    )
    if connect_plugin is None:
        raise RuntimeError("protoc-gen-connectrpc not found: pip install -c constraints.txt -e '.[dev]'")
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_root}",
        f"--grpc_python_out={out_root}",
        f"--pyi_out={out_root}",
        f"--plugin=protoc-gen-connectrpc={connect_plugin}",
        f"--connectrpc_out={out_root}",
        "--connectrpc_opt=protobuf=google",
        *[str(p.relative_to(PROTO_ROOT)) for p in proto_files()],
    ]

    cwd = os.getcwd()
    os.chdir(REPO_ROOT)
    try:
        code = protoc.main(args)
    finally:
        os.chdir(cwd)
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code}: {' '.join(args)}")


def check() -> list[str]:
    """Regenerate into a temporary directory; return the files that differ from the committed ones."""
    with tempfile.TemporaryDirectory(prefix="a2pr-protos-") as tmp:
        tmp_root = Path(tmp)
        generate(tmp_root)
        fresh = set(generated_files(tmp_root))
        committed = set(generated_files(REPO_ROOT / PROTO_ROOT))
        problems = [f"missing from the tree: {p}" for p in sorted(fresh - committed)]
        problems += [f"not generated from any .proto: {p}" for p in sorted(committed - fresh)]
        for rel in sorted(fresh & committed):
            if not filecmp.cmp(tmp_root / rel, REPO_ROOT / PROTO_ROOT / rel, shallow=False):
                problems.append(f"stale: {rel}")
        return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="fail if the committed code is stale")
    args = parser.parse_args(argv)
    if args.check:
        problems = check()
        for line in problems:
            print(line, file=sys.stderr)
        if problems:
            print("run: python scripts/gen_protos.py", file=sys.stderr)
            return 1
        print("generated protobuf code is up to date")
        return 0
    with tempfile.TemporaryDirectory(prefix="a2pr-protos-") as tmp:
        tmp_root = Path(tmp)
        generate(tmp_root)
        for old in generated_files(REPO_ROOT / PROTO_ROOT):
            (REPO_ROOT / PROTO_ROOT / old).unlink()
        for rel in generated_files(tmp_root):
            shutil.copyfile(tmp_root / rel, REPO_ROOT / PROTO_ROOT / rel)
            print(f"wrote {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
