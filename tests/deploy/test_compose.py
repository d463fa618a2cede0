"""docker-compose.yml without a Docker engine: valid against the Compose Specification's JSON
schema and read the same way by Docker Compose itself (Debian's docker-compose, which needs no
engine for ``config``), every service builds from files in the repository, and every port and
volume it names is one the code listens on or writes to (commands parsed by the real a2pr and
ray parsers)."""

from __future__ import annotations

import copy
import fnmatch
import json
import os
import re
import subprocess
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from tests.deploy.stack import (
    COMPOSE_FILE,
    DOCKERFILE,
    GPU_OVERRIDE,
    PROMETHEUS_CONFIG,
    PROVISIONING,
    REPO,
    REQUIRED_ENV,
    command_of,
    container_ports,
    dockerfile_copies,
    dockerignore_patterns,
    interpolate,
    load_compose,
    require_binary,
    volume_mounts,
)

SCHEMA = json.loads((Path(__file__).parent / "compose_spec.json").read_text())
A2PR_SERVICES = ("learner", "ray-head", "ray-worker")


def validate(doc: dict[str, Any]) -> None:
    jsonschema.Draft201909Validator(SCHEMA).validate(doc)


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in override.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose()


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, Any]:
    return compose["services"]


def parse_a2pr(argv: list[str]):
    from services.cli.main import build_parser

    assert argv[0] == "a2pr", argv
    return build_parser().parse_args(argv[1:])


def parse_ray_start(argv: list[str]) -> dict[str, Any]:
    from ray.scripts.scripts import start

    return start.make_context("start", list(argv)).params


def ray_head_parts(service: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The ray-head command's ``ray start --head`` arguments and its driver command."""
    cmd = command_of(service)
    assert cmd[0] == "ray-head" and "--" in cmd, cmd
    i = cmd.index("--")
    return ["--head", *cmd[1:i]], cmd[i + 1 :]


# -- the schema ---------------------------------------------------------------------------


def test_schema_is_the_compose_spec() -> None:
    assert SCHEMA["title"] == "Compose Specification"
    jsonschema.Draft201909Validator.check_schema(SCHEMA)


def test_compose_file_is_valid_as_written_and_interpolated() -> None:
    raw = yaml.safe_load(COMPOSE_FILE.read_text())
    validate(raw)
    validate(interpolate(raw, REQUIRED_ENV))
    validate(
        interpolate(
            raw, {**REQUIRED_ENV, "A2PR_BIND_ADDRESS": "0.0.0.0", "A2PR_TORCH_VARIANT": "cuda", "RAY_WORKER_CPUS": "8"}
        )
    )


def test_ray_token_is_required_and_shared_by_every_ray_node() -> None:
    with pytest.raises(ValueError, match="RAY_AUTH_TOKEN"):
        load_compose(env={})
    services = load_compose(env={"RAY_AUTH_TOKEN": "t0k3n"})["services"]
    for name in ("ray-head", "ray-worker"):
        assert services[name]["environment"]["RAY_AUTH_TOKEN"] == "t0k3n"
        assert services[name]["environment"]["RAY_AUTH_SKIP_METRICS"] == "1"
    assert "environment" not in services["learner"]


def test_gpu_override_is_valid_alone_and_merged() -> None:
    override = yaml.safe_load(GPU_OVERRIDE.read_text())
    validate(override)
    merged = deep_merge(load_compose(), override)
    validate(merged)
    assert set(override["services"]) <= set(merged["services"])
    gpu = merged["services"]["learner"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["capabilities"] == ["gpu"]
    gpu_env = {**REQUIRED_ENV, "A2PR_TORCH_VARIANT": "cuda", "A2PR_LEARNER_DEVICE": "cuda"}
    learner = load_compose(env=gpu_env)["services"]["learner"]
    assert learner["build"]["args"]["TORCH_VARIANT"] == "cuda" and learner["image"] == "a2pr:cuda"
    assert parse_a2pr(command_of(learner)).device == "cuda"
    assert parse_a2pr(command_of(load_compose()["services"]["learner"])).device == "cpu"


def test_the_validator_rejects_a_broken_file(compose: dict[str, Any]) -> None:
    broken = copy.deepcopy(compose)
    broken["services"]["learner"]["depends_on"] = {"ray-head": {"condition": "service_ready"}}
    with pytest.raises(jsonschema.ValidationError):
        validate(broken)


def test_compose_interpolation_defaults_and_escapes() -> None:
    env = {"SET": "x", "EMPTY": ""}
    assert interpolate("${SET:-d}/${EMPTY:-d}/${EMPTY-d}/${UNSET-d}/$SET/$$HOME", env) == "x/d//d/x/$HOME"
    with pytest.raises(ValueError, match="UNSET"):
        interpolate("${UNSET:?needed}", env)


# -- what the services are made of ----------------------------------------------------------


def test_the_stack_has_the_services_the_issue_names(services: dict[str, Any]) -> None:
    assert set(services) == {"learner", "ray-head", "ray-worker", "prometheus", "grafana"}
    for name in ("learner", "ray-head", "prometheus", "grafana"):
        assert "healthcheck" in services[name], f"{name} has no healthcheck"
    for name, svc in services.items():
        assert svc.get("restart") in ("unless-stopped", "always", "on-failure"), f"{name}: restart policy"
        for dep, cond in svc.get("depends_on", {}).items():
            assert dep in services
            if cond["condition"] == "service_healthy":
                assert "healthcheck" in services[dep], f"{name} waits for {dep} to be healthy; it has no healthcheck"
        image = svc["image"]
        assert ":" in image and not image.endswith(":latest"), f"{name}: pin the image tag ({image})"


def test_a2pr_services_build_one_image_from_files_in_the_repository(services: dict[str, Any]) -> None:
    builds = {json.dumps(services[n]["build"], sort_keys=True) for n in A2PR_SERVICES}
    assert len(builds) == 1, "learner and Ray nodes must run the same image"
    build = services["learner"]["build"]
    context = (REPO / build["context"]).resolve()
    assert context == REPO
    assert (context / build["dockerfile"]).resolve() == DOCKERFILE
    assert set(build["args"]) <= set(re.findall(r"^ARG (\w+)", DOCKERFILE.read_text(), re.M))
    ignored = dockerignore_patterns()
    copies = dockerfile_copies()
    assert copies, "no COPY in the Dockerfile"
    for sources, _ in copies:
        for src in sources:
            assert (context / src).exists(), f"Dockerfile COPY {src}: no such file in the build context"
            for pat in ignored:
                assert not fnmatch.fnmatch(src, pat.rstrip("/")), f"COPY {src} is excluded by .dockerignore ({pat})"


def test_the_image_holds_the_entrypoint_and_healthcheck_that_compose_uses(services: dict[str, Any]) -> None:
    text = DOCKERFILE.read_text()
    entrypoint = re.search(r'^ENTRYPOINT \["([^"]+)"\]', text, re.M).group(1)  # type: ignore[union-attr]  # a miss fails the test either way
    copied = {Path(dst) / Path(s).name: s for srcs, dst in dockerfile_copies() for s in srcs if dst.endswith("/")}
    assert Path(entrypoint) in copied and (REPO / copied[Path(entrypoint)]).stat().st_mode & 0o111
    health = services["learner"]["healthcheck"]["test"]
    script = next(a for a in health if a.endswith(".py"))
    assert Path(script) in copied, f"the learner's healthcheck runs {script}, which the image does not hold"


def test_bind_mounts_exist(services: dict[str, Any]) -> None:
    for name, svc in services.items():
        for src, _, _ in volume_mounts(svc):
            if src.startswith((".", "/")):
                assert (REPO / src).exists(), f"{name}: bind mount {src} does not exist"


def test_no_secret_in_the_file() -> None:
    """A secret-looking setting is only ever a required variable from the user's environment."""
    raw = yaml.safe_load(COMPOSE_FILE.read_text())
    for name, svc in raw["services"].items():
        env = svc.get("environment", {})
        items = env.items() if isinstance(env, dict) else (e.partition("=")[::2] for e in env)
        for key, value in items:
            if re.search(r"PASSWORD|SECRET|TOKEN|API_KEY", key) and not key.endswith("__FILE"):
                assert re.fullmatch(r"\$\{" + key + r":\?[^}]*\}", str(value)), (
                    f"{name}: {key}={value!r}: secrets come from the environment (${{{key}:?...}})"
                )


# -- ports and volumes against the code ------------------------------------------------------


def test_learner_command_ports_and_volumes(services: dict[str, Any]) -> None:
    from services.cli.learner import DEFAULT_METRICS_PORT, DEFAULT_PORT, DEFAULT_WEB_PORT

    svc = services["learner"]
    args = parse_a2pr(command_of(svc))
    assert args.command == "learner" and args.learner_command == "serve"
    assert args.host == "0.0.0.0", "in a container the learner must bind every interface"
    assert (args.port, args.metrics_port) == (DEFAULT_PORT, DEFAULT_METRICS_PORT)
    assert args.web_port == DEFAULT_WEB_PORT
    assert container_ports(svc) == {args.port, args.metrics_port, args.web_port}
    published = [str(p) for p in svc["ports"]]
    assert published == [
        f"127.0.0.1:{args.port}:{args.port}",
        f"127.0.0.1:{args.web_port}:{args.web_port}",
    ], "gRPC and the console published (loopback by default)"
    health = svc["healthcheck"]["test"]
    assert f"127.0.0.1:{args.port}" in health
    mounts = {tgt: src for src, tgt, _ in volume_mounts(svc)}
    assert mounts == {str(args.root): "runs", str(args.data_dir): "datasets"}
    # The image's defaults agree with the flags (a2pr submit/runs in the container use them).
    assert f"A2PR_LEARNER_ROOT={args.root}" in DOCKERFILE.read_text()
    assert f"A2PR_DATA_DIR={args.data_dir}" in DOCKERFILE.read_text()


def test_ray_head_command_ports(services: dict[str, Any]) -> None:
    svc = services["ray-head"]
    ray_args, driver = ray_head_parts(svc)
    params = parse_ray_start(ray_args)
    assert params["head"] and params["dashboard_host"] == "0.0.0.0"
    ray_ports = {
        params["port"],
        params["dashboard_port"],
        params["metrics_export_port"],
        params["dashboard_agent_listen_port"],
        params["ray_client_server_port"],
    }
    args = parse_a2pr(driver)
    assert args.command == "evaluator"
    assert args.ray_address == f"ray-head:{params['port']}"
    host, _, port = args.learner.rpartition(":")
    assert host == "learner" and int(port) in container_ports(services["learner"])
    assert container_ports(svc) == ray_ports | {args.metrics_port}
    assert [str(p) for p in svc["ports"]] == [f"127.0.0.1:{params['dashboard_port']}:{params['dashboard_port']}"]
    health = svc["healthcheck"]["test"]
    assert health[1:3] == ["ray", "status"] and f"--address=127.0.0.1:{params['port']}" in health


def test_ray_worker_joins_the_head(services: dict[str, Any]) -> None:
    svc = services["ray-worker"]
    cmd = command_of(svc)
    assert cmd[:2] == ["ray", "start"]
    params = parse_ray_start(cmd[2:])
    head = parse_ray_start(ray_head_parts(services["ray-head"])[0])
    assert params["address"] == f"ray-head:{head['port']}"
    assert params["block"], "the worker's container lives as long as `ray start --block`"
    assert container_ports(svc) == {params["metrics_export_port"], params["dashboard_agent_listen_port"]}
    assert "ports" not in svc, "workers scale (--scale ray-worker=N): they must not publish host ports"


def listen_ports(services: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Per a2pr service: which metrics port its command serves."""
    learner = parse_a2pr(command_of(services["learner"]))
    ray_args, driver = ray_head_parts(services["ray-head"])
    head = parse_ray_start(ray_args)
    evaluator = parse_a2pr(driver)
    worker = parse_ray_start(command_of(services["ray-worker"])[2:])
    return {
        "learner": {"metrics": learner.metrics_port},
        "ray-head": {"metrics": evaluator.metrics_port, "ray": head["metrics_export_port"]},
        "ray-worker": {"ray": worker["metrics_export_port"]},
    }


def test_prometheus_scrapes_the_ports_the_services_serve_metrics_on(services: dict[str, Any]) -> None:
    config = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    ports = listen_ports(services)
    expected = {  # job -> {(service, port)}
        "a2pr-learner": {("learner", ports["learner"]["metrics"])},
        "a2pr-evaluator": {("ray-head", ports["ray-head"]["metrics"])},
        "ray": {("ray-head", ports["ray-head"]["ray"]), ("ray-worker", ports["ray-worker"]["ray"])},
        "prometheus": {("127.0.0.1", 9090)},
    }
    seen: dict[str, set[tuple[str, int]]] = {}
    for job in config["scrape_configs"]:
        got = seen.setdefault(job["job_name"], set())
        for sc in job.get("static_configs", []):
            for t in sc["targets"]:
                host, _, port = t.rpartition(":")
                got.add((host, int(port)))
        for sd in job.get("dns_sd_configs", []):
            got |= {(n, int(sd["port"])) for n in sd["names"]}
    assert seen == expected
    for targets in seen.values():
        for host, port in targets:
            if host in services:
                assert port in container_ports(services[host]), f"{host} does not expose {port}"
    prom = services["prometheus"]
    assert "--web.listen-address=0.0.0.0:9090" in command_of(prom)
    assert container_ports(prom) == {9090}


def test_grafana_reads_the_provisioned_files_and_prometheus(services: dict[str, Any]) -> None:
    svc = services["grafana"]
    mounts = {tgt: src for src, tgt, _ in volume_mounts(svc)}
    assert (REPO / mounts["/etc/grafana/provisioning"]).resolve() == PROVISIONING
    ds = yaml.safe_load((PROVISIONING / "datasources" / "prometheus.yml").read_text())["datasources"][0]
    assert ds["url"] == "http://prometheus:9090"
    provider = yaml.safe_load((PROVISIONING / "dashboards" / "a2pr.yml").read_text())["providers"][0]
    dash_dir = provider["options"]["path"]
    assert REPO / mounts[dash_dir] / "a2pr.json" == REPO / "deploy/grafana/dashboards/a2pr.json"
    home = svc["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert (REPO / mounts[str(Path(home).parent)] / Path(home).name).exists()
    # /var/lib/grafana is Grafana's data path (GF_PATHS_DATA's default in its image); 3000 its HTTP port.
    assert mounts["/var/lib/grafana"] == "grafana-data"
    assert container_ports(svc) == {3000}
    assert "http://127.0.0.1:3000/api/health" in svc["healthcheck"]["test"]


def test_every_named_volume_is_declared_mounted_and_used(compose: dict[str, Any], services: dict[str, Any]) -> None:
    declared = set(compose["volumes"])
    used: dict[str, set[str]] = {}
    for name, svc in services.items():
        for src, tgt, _ in volume_mounts(svc):
            if not src.startswith((".", "/")):
                used.setdefault(src, set()).add(f"{name}:{tgt}")
    assert set(used) == declared
    learner = parse_a2pr(command_of(services["learner"]))
    prom_cmd = command_of(services["prometheus"])
    assert used["runs"] == {f"learner:{learner.root}"}
    assert f"--storage.tsdb.path={next(iter(used['prometheus-data'])).split(':')[1]}" in prom_cmd
    # The evaluator driver (on the Ray head) reads Monte-Carlo dataset states from the same
    # files, read-only; workers get the states inside work items and mount nothing.
    evaluator = parse_a2pr(ray_head_parts(services["ray-head"])[1])
    assert used["datasets"] == {f"learner:{learner.data_dir}", f"ray-head:{evaluator.data_dir}"}
    assert ("datasets", str(evaluator.data_dir), True) in volume_mounts(services["ray-head"])
    assert used["grafana-data"] == {"grafana:/var/lib/grafana"}


# -- Docker Compose itself (v1, Debian's docker-compose: reads files without an engine) --------


def docker_compose(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    exe = require_binary("docker-compose")
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("A2PR_", "RAY_", "COMPOSE_"))}
    return subprocess.run(
        [exe, "--project-directory", str(REPO), "-f", str(COMPOSE_FILE), *args],
        env={**clean, **(env or {})},
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def test_docker_compose_reads_the_file_as_the_tests_do() -> None:
    r = docker_compose("config", env=REQUIRED_ENV)
    assert r.returncode == 0, r.stderr
    theirs = yaml.safe_load(r.stdout)
    ours = load_compose()
    assert set(theirs["services"]) == set(ours["services"])
    assert set(theirs["volumes"]) == set(ours["volumes"])
    for name, svc in ours["services"].items():
        assert theirs["services"][name].get("command") == svc.get("command"), name
        if "environment" in svc:
            assert theirs["services"][name]["environment"] == svc["environment"], name


def test_docker_compose_stops_without_the_ray_token_and_merges_the_gpu_override() -> None:
    r = docker_compose("config", "-q")
    assert r.returncode != 0 and "set RAY_AUTH_TOKEN in .env" in r.stderr
    r = subprocess.run(
        [
            require_binary("docker-compose"),
            "--project-directory",
            str(REPO),
            "-f",
            str(COMPOSE_FILE),
            "-f",
            str(GPU_OVERRIDE),
            "config",
        ],
        env={**os.environ, **REQUIRED_ENV, "A2PR_TORCH_VARIANT": "cuda"},
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    learner = yaml.safe_load(r.stdout)["services"]["learner"]
    assert learner["image"] == "a2pr:cuda" and learner["build"]["args"]["TORCH_VARIANT"] == "cuda"
    assert learner["deploy"]["resources"]["reservations"]["devices"][0]["driver"] == "nvidia"


def test_the_published_build_is_the_default_and_the_offline_one_is_only_variables() -> None:
    """Without the offline variables the build is the published one (official base image, the
    PyTorch CPU index, the default build network, Prometheus' official image); with them, only
    build args, the build network and the Prometheus image change (docs/deploy.md)."""
    published = load_compose()["services"]
    build = published["learner"]["build"]
    assert build["network"] == "default"
    assert build["args"] == {
        "TORCH_VARIANT": "cpu",
        "BASE_IMAGE": "python:3.12-slim",
        "TORCH_CPU_INDEX": "https://download.pytorch.org/whl/cpu",
        "WHEELS": "",
        "CA_BUNDLE": "",
    }
    assert published["prometheus"]["image"] == "prom/prometheus:v2.53.0"
    text = DOCKERFILE.read_text()
    version = re.search(r"^ARG PYTHON_VERSION=(\S+)$", text, re.M).group(1)
    assert re.search(r"^ARG BASE_IMAGE=python:\$\{PYTHON_VERSION\}-slim$", text, re.M)
    assert build["args"]["BASE_IMAGE"] == f"python:{version}-slim", "compose's default base must be the Dockerfile's"
    assert re.search(r"^ARG TORCH_CPU_INDEX=https://download.pytorch.org/whl/cpu$", text, re.M)
    offline_env = {
        **REQUIRED_ENV,
        "A2PR_BUILD_NETWORK": "host",
        "A2PR_BASE_IMAGE": "a2pr-base:bookworm",
        "A2PR_TORCH_CPU_INDEX": "https://pypi.org/simple",
        "A2PR_WHEELS": "http://127.0.0.1:8000/",
        "A2PR_CA_BUNDLE": "/etc/ssl/certs/ca-certificates.crt",
        "A2PR_PROMETHEUS_IMAGE": "a2pr-prometheus:debian",
    }
    offline = load_compose(env=offline_env)["services"]
    assert offline["learner"]["build"]["network"] == "host"
    assert offline["learner"]["build"]["args"]["WHEELS"] == "http://127.0.0.1:8000/"
    assert offline["prometheus"]["image"] == "a2pr-prometheus:debian"
    for name in ("learner", "ray-head", "ray-worker", "prometheus"):
        assert offline[name].get("command") == published[name].get("command"), name
    # The Debian Prometheus image runs the same flags: its entrypoint is the binary, like the official one.
    assert re.search(
        r'^ENTRYPOINT \["/usr/bin/prometheus"\]$', (REPO / "deploy" / "Dockerfile.prometheus").read_text(), re.M
    )
