"""Every process of ``a2pr up`` and ``a2pr evaluator`` (their local Ray included) listens on
loopback only, and SIGTERM stops the evaluator with status 0.

The commands run in a subprocess with a clean environment: the test suite's conftest sets
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` before Ray is imported, which once hid that the
command itself set it too late (gcs_server, the raylet, the dashboard agent and every worker
listened on ``*`` or the machine's address). The listeners are read from ``/proc/net/tcp{,6}``
and the sockets each process of the tree holds (``tests/reliability/sockets.py``).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from tests.reliability.procs import REPO
from tests.reliability.sockets import Listener, listeners, tree_pids

pytestmark = pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads /proc/net/tcp (Linux)")

# The Ray processes that must be among the listeners, or the test saw too little.
RAY_DAEMONS = ("gcs_server", "raylet")


def clean_env(tmp: Path) -> dict[str, str]:
    """What an operator's shell would have: no RAY_* or A2PR_* variable of the test suite."""
    return {
        "PATH": os.environ["PATH"],
        "HOME": str(tmp),
        "PYTHONPATH": f"{REPO}:{REPO / 'proto'}",
        "OMP_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
        "TMPDIR": os.environ.get("TMPDIR", "/tmp"),
        "LANG": "C.UTF-8",
    }


def start(args: list[str], tmp: Path) -> tuple[subprocess.Popen[bytes], Path]:
    log = tmp / "command.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli.main", *args],
            cwd=tmp,
            env=clean_env(tmp),
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    return proc, log


def wait_for(proc: subprocess.Popen[bytes], log: Path, pattern: str, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if re.search(pattern, log.read_text(errors="replace")):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    raise AssertionError(f"no {pattern!r} (exit {proc.poll()}):\n{log.read_text(errors='replace')[-3000:]}")


def settled_listeners(root: int, seconds: float = 3.0) -> list[Listener]:
    """Every listener the tree held over ``seconds`` (workers and agents open theirs late)."""
    seen: dict[tuple[int, str, int], Listener] = {}
    deadline = time.monotonic() + seconds
    while True:
        for li in listeners(tree_pids(root)):
            seen[(li.pid, li.address, li.port)] = li
        if time.monotonic() >= deadline:
            return list(seen.values())
        time.sleep(0.5)


def assert_loopback_only(found: list[Listener]) -> None:
    names = {li.name for li in found}
    assert all(d in names for d in RAY_DAEMONS), f"expected Ray's daemons among the listeners, saw {sorted(names)}"
    assert any(li.name.startswith("ray::") for li in found), f"no Ray worker among the listeners: {sorted(names)}"
    beyond = [str(li) for li in found if not li.loopback]
    assert not beyond, "listening beyond loopback: " + ", ".join(beyond)


def stop_tree(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # whatever Ray left in the session
    except ProcessLookupError:
        pass


def test_a2pr_evaluator_listens_on_loopback_only_and_exits_0_on_sigterm(tmp_path: Path) -> None:
    # A learner that is not there: the evaluator retries, which is all this test needs.
    proc, log = start(["evaluator", "--learner", "127.0.0.1:9", "--actors", "1", "--metrics-port", "0"], tmp_path)
    try:
        wait_for(proc, log, r"evaluator: 1 Ray actor\(s\)")
        assert_loopback_only(settled_listeners(proc.pid))
        proc.send_signal(signal.SIGTERM)  # the operator's `kill PID`, to the command alone
        assert proc.wait(60) == 0, log.read_text(errors="replace")[-3000:]
        text = log.read_text(errors="replace")
        assert "SIGTERM received" not in text, text[-3000:]  # Ray's crash-style dump
    finally:
        stop_tree(proc)


def test_a2pr_up_listens_on_loopback_only(tmp_path: Path) -> None:
    proc, log = start(
        [
            "up",
            "--no-submit",
            "--port",
            "0",
            "--metrics-port",
            "0",
            "--evaluator-metrics-port",
            "0",
            "--evaluators",
            "1",
            "--root",
            str(tmp_path / "root"),
            "--data-dir",
            str(tmp_path / "data"),
        ],
        tmp_path,
    )
    try:
        wait_for(proc, log, r"evaluator 1 Ray actor\(s\)")
        assert_loopback_only(settled_listeners(proc.pid))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(90) == 0, log.read_text(errors="replace")[-3000:]
    finally:
        stop_tree(proc)


def test_the_entry_point_keeps_ray_local_unless_the_command_joins_a_cluster(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.cli.main import RAY_LOOPBACK_ENV, preset_local_ray

    monkeypatch.delenv(RAY_LOOPBACK_ENV, raising=False)
    preset_local_ray(["evaluator", "--ray-address", "10.0.0.2:6379"])
    assert RAY_LOOPBACK_ENV not in os.environ  # nodes of a multi-host cluster could not join with it
    preset_local_ray(["up", "--ray-address=auto"])
    assert RAY_LOOPBACK_ENV not in os.environ
    preset_local_ray(["up", "--no-submit"])
    assert os.environ[RAY_LOOPBACK_ENV] == "0"


def test_init_ray_refuses_a_local_ray_that_would_listen_everywhere(tmp_path: Path) -> None:
    """Ray imported before the variable is set (a library user, not the ``a2pr`` command):
    no local Ray on every interface, an error that says what to set."""
    code = "import ray\nfrom services.evaluator.pool import init_ray\ninit_ray(num_cpus=1)\n"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=clean_env(tmp_path), capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 1
    assert (
        "RuntimeError: a local Ray would listen on every interface: set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0"
        in out.stderr
    )
    assert "Started a local Ray" not in out.stderr


def test_init_ray_gives_a_new_head_two_minutes_to_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ray's 30 s wait for a new head's GCS port ran out with both cores busy (`make run` then
    went on without evaluators); init_ray makes it 120 s unless the caller chose a value."""
    import ray

    from services.evaluator import pool

    seen: list[str | None] = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kw: seen.append(os.environ.get("RAY_gcs_server_port_wait_time_s")))
    monkeypatch.delenv("RAY_gcs_server_port_wait_time_s", raising=False)
    pool.init_ray("127.0.0.1:1")
    monkeypatch.setenv("RAY_gcs_server_port_wait_time_s", "300")
    pool.init_ray("127.0.0.1:1")
    assert seen == ["120", "300"]


# A real local start whose first raylet "does not register": the patched lookup raises Ray's
# own timeout once, after gcs_server and the raylet are up, as Ray's 30 s wait does on a loaded
# machine. What the child prints: the Ray daemons alive below it, and a task's answer.
RETRY_CHILD = """
import os, ray, ray._private.services as services
from services.evaluator import pool
real, calls = services.get_node, []
def flaky(*a, **kw):
    calls.append(1)
    if len(calls) == 1:
        raise Exception("The current node timed out during startup. (simulated)")
    return real(*a, **kw)
services.get_node = flaky
pool.init_ray(num_cpus=1, temp_dir=os.environ["RAY_TMP"])
names = []
for pid in pool._descendants(os.getpid()):
    try:
        names.append(open(f"/proc/{pid}/comm").read().strip())
    except OSError:
        pass
print("daemons", sorted(n for n in names if n in ("gcs_server", "raylet")))
print("answer", ray.get(ray.remote(lambda: 6 * 7).remote()))
ray.shutdown()
"""


def test_a_local_ray_that_timed_out_starting_is_cleaned_up_and_started_again(tmp_path: Path) -> None:
    ray_tmp = tempfile.mkdtemp(prefix="a2pr-ray-")  # Ray's socket paths must stay under 108 bytes
    env = {**clean_env(tmp_path), "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_TMP": ray_tmp}
    try:
        out = subprocess.run(
            [sys.executable, "-c", RETRY_CHILD], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
        )
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "try 1 of 3" in out.stderr and "trying again" in out.stderr, out.stderr[-3000:]
    # One gcs_server and one raylet: the first try's were killed, not left beside the second's.
    assert "daemons ['gcs_server', 'raylet']" in out.stdout, out.stdout
    assert "answer 42" in out.stdout, out.stdout


def test_a2pr_up_reports_a_refused_setting_without_a_traceback(tmp_path: Path) -> None:
    # A non-loopback bind without TLS and tokens is refused (services/security/cli.py).
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli.main",
            "up",
            "--host",
            "0.0.0.0",
            "--port",
            "0",
            "--metrics-port",
            "-1",
            "--root",
            str(tmp_path / "root"),
            "--no-evaluator",
            "--no-submit",
        ],
        cwd=tmp_path,
        env=clean_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("a2pr up: "), out.stderr
    assert "0.0.0.0" in out.stderr
