"""``a2pr up --compare``: a second algorithm trained side by side on a real learner, then the
picture and the verdict line (services/cli/demo.py)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from services.cli.main import main


def test_up_compare_trains_both_and_ends_with_a_picture_and_a_verdict(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from a2pr_core.checkpoint import list_checkpoints, load_checkpoint
    from a2pr_core.data.factory.catalog import make_dataset
    from a2pr_core.evaluation import evaluate_returns

    data = tmp_path / "data"
    make_dataset("maze", size=3000, data_dir=data, progress=False)  # small: the learner finds it made
    png = tmp_path / "compare.png"
    root = tmp_path / "root"
    code = main([
        "up", "--port", "0", "--metrics-port", "0", "--root", str(root), "--data-dir", str(data),
        "--no-evaluator", "--exit-when-done", "--task", "maze", "--steps", "60", "--checkpoint-every", "30",
        "--eval-every", "30", "--log-every", "30", "--eval-episodes", "2", "--mc-states", "1",
        "--compare", "td3bc", "--compare-out", str(png),
    ])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert re.search(r"submitted \S+-td3bc-maze-\S+ \(td3bc on maze, 60 steps: the comparison\)", out), out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"picture   {png}" in out
    assert any(line.startswith("console   http://127.0.0.1:") and "#/run/" in line for line in out.splitlines())
    assert len([line for line in out.splitlines() if line.startswith("MCAP") and "TD3+BC" in line]) == 1
    verdict = next(line for line in out.splitlines() if line.startswith("verdict"))
    assert verdict == out.rstrip().splitlines()[-1]  # the last line
    parts = verdict.removeprefix("verdict   ").split("; ")
    assert [p.split(" (")[0] for p in parts] == ["A2PR", "TD3+BC"]
    for part, algo in zip(parts, ("a2pr", "td3bc")):
        counts = [int(n) for n in re.findall(r" in (\d+)/10", part)]
        assert sum(counts) == 10, part
        # The mean return it reports is what an evaluation of the final checkpoint on the same
        # episodes (env seeds seed+100...) gives.
        (run_dir,) = (root / "runs").glob(f"*-{algo}-maze-*")
        step, path = list_checkpoints(run_dir / "checkpoints")[-1]
        assert step == 60 and "(step 60)" in part
        ckpt = load_checkpoint(path)
        report = evaluate_returns(ckpt.policy, ckpt.env_id, 10, 0, ckpt.ref_min_score, ckpt.ref_max_score)
        assert f"(mean return {report.metrics['mean_return']:.2f})" in part


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--compare", "ppo"], "--compare: expected algorithms among a2pr, td3bc, iql, a2pr_sac, got 'ppo'"),
        (["--compare", "td3bc", "--task", "hopper-medium"], "--compare: draws maze trajectories, expected --task maze"),
    ],
)
def test_up_compare_refuses_unknown_algorithms_and_other_tasks(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["up", "--port", "0", "--root", str(tmp_path), *args]) == 2
    assert message in capsys.readouterr().err


def test_up_submits_only_once_the_evaluator_follows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The evaluator's actors take a minute or two to start on a busy machine; a short run
    submitted before they are up was done before they could see its checkpoints (its curve one
    point). `a2pr up` now submits after the evaluator follows the learner."""
    import threading

    from a2pr_core.data.factory.catalog import make_dataset
    from services.cli import up
    from services.learner.client import LearnerClient

    events: list[str] = []

    def slow_evaluator(args, address, stop, urls, following):  # type: ignore[no-untyped-def]
        def target() -> None:
            stop.wait(0.5)  # the actors starting
            events.append("following")
            following.set()
            stop.wait()

        thread = threading.Thread(target=target, daemon=True)
        thread.start()
        return thread

    real_start = LearnerClient.start_training

    def start_training(self, spec):  # type: ignore[no-untyped-def]
        events.append("submitted")
        return real_start(self, spec)

    monkeypatch.setattr(up, "_start_evaluator", slow_evaluator)
    monkeypatch.setattr(LearnerClient, "start_training", start_training)
    data = tmp_path / "data"
    make_dataset("maze", size=3000, data_dir=data, progress=False)
    code = main([
        "up", "--port", "0", "--metrics-port", "0", "--root", str(tmp_path / "root"), "--data-dir", str(data),
        "--exit-when-done", "--task", "maze", "--steps", "20", "--checkpoint-every", "20", "--eval-every", "20",
        "--log-every", "20", "--eval-episodes", "1", "--mc-states", "1", "--final-eval-timeout", "0",
    ])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert events == ["following", "submitted"], out
    assert "waiting for the evaluator's Ray actors to start before submitting" in out
    assert out.index("evaluator ready after") < out.index("submitted ")
