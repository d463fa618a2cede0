"""The committed generated protobuf code matches the .proto files (regenerated with grpcio-tools)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def test_generated_code_is_up_to_date() -> None:
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "scripts" / "gen_protos.py"), "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr


def test_generated_modules_import_by_package_path() -> None:
    from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2

    assert learner_pb2.DESCRIPTOR.services_by_name["Learner"].full_name == "a2pr.v1.Learner"
    assert telemetry_pb2.EvalResult.DESCRIPTOR.full_name == "a2pr.v1.EvalResult"
    assert hasattr(learner_pb2_grpc, "LearnerStub")


def test_the_connect_service_is_generated_for_the_same_messages() -> None:
    from a2pr.v1 import learner_connect, learner_pb2

    assert learner_connect.Run is learner_pb2.Run  # google.protobuf messages (protobuf=google)
    assert {"start_training", "watch_run", "list_evaluations"} <= set(dir(learner_connect.LearnerSync))
