# syntax=docker/dockerfile:1
# One image for the learner, the Ray head (with the evaluator driver) and Ray workers.
#
#   docker build -f deploy/Dockerfile -t a2pr:cpu .                             # CPU (default)
#   docker build -f deploy/Dockerfile --build-arg TORCH_VARIANT=cuda -t a2pr:cuda .
#
# TORCH_VARIANT=cpu installs torch's CPU-only wheel (small image); cuda installs the default
# Linux wheel, which bundles the CUDA runtime (run with the NVIDIA container toolkit; see
# deploy/docker-compose.gpu.yml). Every other dependency is pyproject.toml's (core + service + report),
# at constraints.txt's exact versions, the set CI tests.
# The container's role is its command (docker-compose.yml): the commands docs/deploy.md documents.

ARG PYTHON_VERSION=3.12
# Both stages' base: the official Python image as published, or, on a host that reaches no image
# registry, a local Debian image with python3 and venv (deploy/ci/make-base-image.sh; see
# docs/deploy.md, "Offline build").
ARG BASE_IMAGE=python:${PYTHON_VERSION}-slim

FROM ${BASE_IMAGE} AS build
ARG TORCH_VARIANT=cpu
ARG TORCH_CPU_INDEX=https://download.pytorch.org/whl/cpu
# Offline-friendly builds, empty by default: WHEELS, a directory URL pip also looks in (the CPU
# torch wheel where the PyTorch index is unreachable); CA_BUNDLE, a CA file in the base image
# that pip trusts (networks that intercept TLS).
ARG WHEELS=
ARG CA_BUNDLE=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN set -eu; \
    if [ -n "$WHEELS" ]; then export PIP_FIND_LINKS="$WHEELS"; fi; \
    if [ -n "$CA_BUNDLE" ]; then export PIP_CERT="$CA_BUNDLE"; fi; \
    python3 -m venv /opt/a2pr && /opt/a2pr/bin/pip install --upgrade pip
WORKDIR /src
# Dependencies first (a layer that survives code changes): torch of the chosen variant at
# constraints.txt's version, then the rest of pyproject.toml's core list and its `service` and
# `report` extras (the image runs the learner, the evaluators and the suites; `zoo`, `minari` and
# `tensorboard` stay out: the learner takes dataset files and factory names, not Minari ids).
COPY pyproject.toml constraints.txt ./
RUN set -eu; \
    if [ -n "$WHEELS" ]; then export PIP_FIND_LINKS="$WHEELS"; fi; \
    if [ -n "$CA_BUNDLE" ]; then export PIP_CERT="$CA_BUNDLE"; fi; \
    torch_pin="$(grep -E '^torch==' constraints.txt)"; \
    case "$TORCH_VARIANT" in \
      cpu)  /opt/a2pr/bin/pip install --index-url "$TORCH_CPU_INDEX" "$torch_pin" ;; \
      cuda) /opt/a2pr/bin/pip install "$torch_pin" ;; \
      *)    echo "TORCH_VARIANT: expected cpu or cuda, got '$TORCH_VARIANT'" >&2; exit 2 ;; \
    esac; \
    python3 -c 'import tomllib; p = tomllib.load(open("pyproject.toml","rb"))["project"]; print("\n".join(p["dependencies"] + [d for e in ("service", "report") for d in p["optional-dependencies"][e]]))' > /tmp/requirements.txt; \
    /opt/a2pr/bin/pip install -c constraints.txt -r /tmp/requirements.txt
COPY a2pr_core ./a2pr_core
COPY services ./services
COPY proto ./proto
COPY README.md ./
RUN set -eu; \
    if [ -n "$WHEELS" ]; then export PIP_FIND_LINKS="$WHEELS"; fi; \
    if [ -n "$CA_BUNDLE" ]; then export PIP_CERT="$CA_BUNDLE"; fi; \
    /opt/a2pr/bin/pip install --no-deps . && /opt/a2pr/bin/a2pr --help > /dev/null

FROM ${BASE_IMAGE} AS runtime
ARG TORCH_VARIANT=cpu
LABEL org.opencontainers.image.title="a2pr" \
      org.opencontainers.image.description="A2PR offline RL: gRPC learner, Ray evaluators, MCAP and Prometheus telemetry" \
      ai.a2pr.torch-variant="${TORCH_VARIANT}"
# One thread per torch process (evaluator actors are one CPU each); passive OpenMP waits.
# RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=1: multi-node Ray (0 would pin every node and driver to
# 127.0.0.1 and make workers refuse to join).
ENV PATH=/opt/a2pr/bin:$PATH \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE \
    A2PR_LEARNER_ROOT=/data/runs A2PR_DATA_DIR=/data/datasets \
    RAY_USAGE_STATS_ENABLED=0 RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=1
COPY deploy/entrypoint.sh deploy/healthcheck.py /opt/a2pr/deploy/
RUN useradd --create-home --uid 1000 a2pr \
    && mkdir -p /data/runs /data/datasets \
    && chown -R a2pr:a2pr /data \
    && chmod 0755 /opt/a2pr/deploy/entrypoint.sh
USER a2pr
WORKDIR /home/a2pr
VOLUME ["/data/runs", "/data/datasets"]
# gRPC, learner /metrics, learner console, evaluator /metrics, Ray GCS, Ray dashboard, Ray metrics export.
EXPOSE 50051 9101 8051 9102 6379 8265 8080
ENTRYPOINT ["/opt/a2pr/deploy/entrypoint.sh"]
CMD ["a2pr", "--help"]
# The environment last: one big layer, and no step after it (a storage driver without
# copy-on-write, such as vfs, copies every layer below each later step in full).
COPY --from=build /opt/a2pr /opt/a2pr
