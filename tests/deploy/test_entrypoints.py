"""The containers' commands, run without Docker the way compose runs them: the learner, the Ray
head with the evaluator driver (through deploy/entrypoint.sh), and one Ray worker joining the
head by address; a run submitted with ``a2pr submit`` is evaluated by actors that can only live
on the worker (the head offers no CPU), and each service's healthcheck passes.

Each command is docker-compose.yml's, interpolated, with what separate containers give for free
replaced: service names by 127.0.0.1, each container port by a free port (two Ray nodes share
this machine), volumes by temporary directories, /opt/a2pr by the repository; and the Ray nodes
get ``--node-ip-address=127.0.0.1`` and their own ``--temp-dir``. Every process is started in its
own session and killed by process group afterwards (never ``ray stop``, which would stop every
Ray on the machine)."""

from __future__ import annotations

import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.deploy.stack import (
    DOCKERFILE,
    REPO,
    command_of,
    container_ports,
    free_port,
    load_compose,
    tiny_d4rl_hopper,
    volume_mounts,
)

A2PR_SERVICES = ("learner", "ray-head", "ray-worker")
ENV = {"RAY_WORKER_CPUS": "1", "A2PR_EVALUATOR_ACTORS": "1"}


class Stack:
    """docker-compose.yml's a2pr services as local commands."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        # A fresh Ray cluster token, as the user's .env would hold (docs/deploy.md).
        self.compose = load_compose(env={**ENV, "RAY_AUTH_TOKEN": secrets.token_hex(32)})
        self.services = self.compose["services"]
        self.ports = {(s, p): free_port() for s in A2PR_SERVICES for p in container_ports(self.services[s])}
        self.volumes = {v: tmp / "volumes" / v for v in self.compose["volumes"]}
        for d in self.volumes.values():
            d.mkdir(parents=True)
        self.ray_tmp = Path(tempfile.mkdtemp(prefix="a2pr-rt-", dir="/tmp"))  # short: Ray's socket paths
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self.restarts: dict[str, int] = {}

    def mounts(self, service: str) -> dict[str, Path]:
        return {tgt: self.volumes[src] for src, tgt, _ in volume_mounts(self.services[service]) if src in self.volumes}

    def rewrite(self, service: str, token: str) -> str:
        mounts = self.mounts(service)
        own = container_ports(self.services[service])
        token = token.replace("/opt/a2pr/deploy/", f"{REPO}/deploy/")
        flag, eq, value = token.partition("=")
        if not eq:
            flag, value = "", token
        if value == "0.0.0.0":
            value = "127.0.0.1"
        elif value.isdigit() and int(value) in own and flag.endswith("port"):
            value = str(self.ports[(service, int(value))])
        elif m := re.fullmatch(r"([a-z0-9.-]+):(\d+)", value):
            host, port = m.group(1), int(m.group(2))
            target = service if host == "127.0.0.1" else host
            if target in A2PR_SERVICES:
                value = f"127.0.0.1:{self.ports[(target, port)]}"
        elif value in mounts:
            value = str(mounts[value])
        return f"{flag}={value}" if eq else value

    def command(self, service: str) -> list[str]:
        cmd = [self.rewrite(service, t) for t in command_of(self.services[service])]
        # What a container has of its own: an address and a /tmp.
        extra = ["--node-ip-address=127.0.0.1", f"--temp-dir={self.ray_tmp / service}"]
        if cmd[0] == "ray-head":
            i = cmd.index("--")
            cmd[i:i] = extra
        elif cmd[:2] == ["ray", "start"]:
            cmd += extra
        return [str(REPO / "deploy" / "entrypoint.sh"), *cmd]

    def healthcheck(self, service: str) -> list[str]:
        test = self.services[service]["healthcheck"]["test"]
        assert test[0] == "CMD"
        return [self.rewrite(service, t) for t in test[1:]]

    def env(self, service: str) -> dict[str, str]:
        """The image's ENV (runtime stage), with its paths mapped to this machine, then the
        service's compose environment; HOME is a fresh directory per service, as a container's
        is (so no Ray token is read from this machine's ~/.ray)."""
        runtime = DOCKERFILE.read_text().split("AS runtime", 1)[1]
        env = dict(os.environ)
        for block in re.findall(r"^ENV (.*?)(?<!\\)$", runtime.replace("\\\n", " "), re.M | re.S):
            for k, v in re.findall(r"(\w+)=(\S+)", block):
                env[k] = v
        env["PATH"] = f"{Path(sys.executable).parent}:{os.environ['PATH']}"
        mounts = self.mounts("learner")
        for k in ("A2PR_LEARNER_ROOT", "A2PR_DATA_DIR"):
            env[k] = str(mounts[env[k]])
        assert env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "1", "the image must enable multi-node Ray"
        env.pop("RAY_ADDRESS", None)
        for k in [k for k in env if k.startswith("RAY_AUTH")]:
            del env[k]
        env.update({k: str(v) for k, v in self.services[service].get("environment", {}).items()})
        env["RAY_gcs_server_port_wait_time_s"] = "120"  # a loaded 2-core machine is slower than Ray's 20 s
        home = self.tmp / "home" / service
        home.mkdir(parents=True, exist_ok=True)
        env["HOME"] = str(home)
        return env

    def start(self, service: str) -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"{service}.log", "ab")  # a restart appends, as `docker compose logs` keeps both
        p = subprocess.Popen(
            self.command(service),
            env=self.env(service),
            cwd=self.tmp,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.processes[service] = p
        return p

    def keep_up(self, service: str) -> None:
        """compose's ``restart: unless-stopped`` for ``service``: an exited process is started
        again, its process group killed first. A Ray worker whose raylet does not register within
        Ray's fixed 30 s (seen on a loaded 2-core machine) exits, and compose restarts it."""
        assert self.services[service].get("restart") == "unless-stopped", service
        p = self.processes[service]
        if p.poll() is not None:
            _signal_group(p.pid, signal.SIGKILL)
            self.restarts[service] = self.restarts.get(service, 0) + 1
            self.start(service)

    def log(self, service: str) -> str:
        return (self.tmp / f"{service}.log").read_text(errors="replace")[-3000:]

    def wait_healthy(self, service: str, timeout: float = 120.0) -> None:
        """Run the service's compose healthcheck until it passes (as ``service_healthy`` waits)."""
        deadline = time.monotonic() + timeout
        while True:
            p = self.processes[service]
            if service != "ray-head" and p.poll() is not None:  # ray-head's `ray start` returns; its driver stays
                pytest.fail(f"{service} exited with {p.returncode}:\n{self.log(service)}")
            r = subprocess.run(self.healthcheck(service), env=self.env(service), capture_output=True, timeout=60)
            if r.returncode == 0:
                return
            if time.monotonic() > deadline:
                pytest.fail(
                    f"{service} not healthy after {timeout:.0f} s: {r.stderr.decode()[-500:]}\n{self.log(service)}"
                )
            time.sleep(1.0)

    def stop(self) -> None:
        """SIGTERM every process group (the learner checkpoints its runs), then SIGKILL what is left."""
        for service in reversed(list(self.processes)):
            _signal_group(self.processes[service].pid, signal.SIGTERM)
        deadline = time.monotonic() + 15
        for p in self.processes.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.processes.values():
            _signal_group(p.pid, signal.SIGKILL)  # gcs_server and raylet outlive SIGTERM for a while
            if p.poll() is None:
                p.wait(10)


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    s = Stack(tmp_path)
    try:
        yield s
    finally:
        s.stop()
        deadline = time.monotonic() + 15
        while any(_group_alive(p.pid) for p in s.processes.values()) and time.monotonic() < deadline:
            time.sleep(0.5)
        alive = [name for name, p in s.processes.items() if _group_alive(p.pid)]
        if not alive:
            shutil.rmtree(s.ray_tmp, ignore_errors=True)
        assert not alive, f"processes left in the groups of {alive}"


def metrics_text(url: str) -> str:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read().decode()


def sample(text: str, name: str) -> float | None:
    m = re.search(rf"^{name}(?:\{{[^}}]*\}})? (\S+)$", text, re.M)
    return float(m.group(1)) if m else None


def test_compose_commands_run_a_learner_a_ray_cluster_and_the_evaluator(stack: Stack) -> None:
    from services.learner.client import LearnerClient

    tiny_d4rl_hopper(stack.volumes["datasets"] / "tiny-hopper.hdf5")
    # depends_on: learner healthy -> ray-head healthy -> ray-worker.
    stack.start("learner")
    stack.wait_healthy("learner")
    head = stack.start("ray-head")
    stack.wait_healthy("ray-head")
    assert head.poll() is None, f"the evaluator driver exited:\n{stack.log('ray-head')}"
    stack.start("ray-worker")

    learner_addr = f"127.0.0.1:{stack.ports[('learner', 50051)]}"
    submit = subprocess.run(
        [
            "a2pr",
            "submit",
            f"--learner={learner_addr}",
            "--algo=a2pr",
            "--task=hopper-random",
            "--dataset=tiny-hopper.hdf5",
            "--steps=200",
            "--checkpoint-every=100",
            "--eval-every=100",
            "--log-every=50",
            "--eval-episodes=2",
            "--mc-states=2",
            "--noise-sigmas=0.1",
            "--set",
            "batch_size=32",
        ],
        env=stack.env("learner"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert submit.returncode == 0, submit.stderr
    run_id = submit.stdout.strip().splitlines()[-1]

    kinds: set[str] = set()
    with LearnerClient(learner_addr) as client:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            info = client.get(run_id)
            kinds = {e.kind.value for e in info.latest_evaluations if e.step == 200}
            if info.state.value == "completed" and kinds >= {"returns", "value", "noisy"}:
                break
            assert head.poll() is None, f"the evaluator driver exited:\n{stack.log('ray-head')}"
            stack.keep_up("ray-worker")
            time.sleep(1.0)
    assert kinds >= {"returns", "value", "noisy"}, (
        f"final checkpoint evaluations {kinds} (worker restarts: {stack.restarts.get('ray-worker', 0)})\n"
        f"ray-head:\n{stack.log('ray-head')}\nworker:\n{stack.log('ray-worker')}"
    )

    # The evaluator ran its actor on the worker: the head has no CPU, the cluster has the worker's one.
    # A worker the stack restarted (keep_up) takes a few seconds to register again: wait for it.
    deadline = time.monotonic() + 90
    while True:
        status = subprocess.run(
            stack.healthcheck("ray-head"), env=stack.env("ray-head"), capture_output=True, text=True, timeout=60
        )
        both = len(re.findall(r"^\s*1 node_", status.stdout, re.M)) == 2
        if (status.returncode == 0 and both and re.search(r"/1\.0 CPU", status.stdout)) or time.monotonic() > deadline:
            break
        stack.keep_up("ray-worker")
        time.sleep(2.0)
    assert status.returncode == 0 and re.search(r"/1\.0 CPU", status.stdout), status.stdout
    assert len(re.findall(r"^\s*1 node_", status.stdout, re.M)) == 2, status.stdout

    # What Prometheus scrapes in the stack: learner, evaluator, and Ray's metrics on both nodes.
    ev = metrics_text(f"http://127.0.0.1:{stack.ports[('ray-head', 9102)]}/metrics")
    assert sample(ev, "a2pr_evaluator_actor_pool_size") == 1.0
    learner_metrics = metrics_text(f"http://127.0.0.1:{stack.ports[('learner', 9101)]}/metrics")
    assert f'a2pr_eval_q_estimate{{algorithm="a2pr",run="{run_id}",task="hopper-random"}}' in learner_metrics
    for node in ("ray-head", "ray-worker"):
        deadline = time.monotonic() + 60
        while True:
            try:
                text = metrics_text(f"http://127.0.0.1:{stack.ports[(node, 8080)]}/metrics")
                if "ray_" in text:
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, f"no Ray metrics from {node}"
            time.sleep(2)

    # The run's files are where the compose volumes would hold them.
    runs = stack.volumes["runs"]
    assert (runs / "registry.sqlite").exists()
    assert list((runs / "runs" / run_id / "checkpoints").glob("*")), "no checkpoint in the runs volume"
    assert list((runs / "runs" / run_id).glob("*.mcap")), "no MCAP file in the runs volume"


def test_entrypoint_refuses_a_ray_head_without_a_command(tmp_path: Path) -> None:
    r = subprocess.run(
        [str(REPO / "deploy" / "entrypoint.sh"), "ray-head", "--port=1"], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2 and "no command after '--'" in r.stderr


def test_healthcheck_script_against_a_real_learner(tmp_path: Path) -> None:
    from services.learner.server import serve

    check = [sys.executable, str(REPO / "deploy" / "healthcheck.py")]
    port = free_port()
    assert subprocess.run([*check, f"127.0.0.1:{port}"], capture_output=True, timeout=30).returncode == 1
    server = serve(port=port, root_dir=tmp_path / "root", metrics_port=None)
    try:
        assert subprocess.run([*check, f"127.0.0.1:{port}"], capture_output=True, timeout=30).returncode == 0
        assert (
            subprocess.run([*check, f"127.0.0.1:{port}", "a2pr.v1.Learner"], capture_output=True, timeout=30).returncode
            == 0
        )
    finally:
        server.stop()
