# The a2pr stack: learner, Ray head (+ the evaluator driver), Ray workers, Prometheus, Grafana.
#
#   docker compose up --build                         # then Grafana on http://127.0.0.1:3000
#   docker compose up --build --scale ray-worker=4    # more evaluator capacity
#   docker compose run --rm learner a2pr submit --learner learner:50051 --task hopper-medium-replay
#
# Every container's command is a command docs/deploy.md documents for a machine without Docker.
# Published ports bind ${A2PR_BIND_ADDRESS:-127.0.0.1}: only this machine reaches them unless you
# set A2PR_BIND_ADDRESS (read docs/deploy.md's security note first). No secret lives here.
# GPU training: A2PR_TORCH_VARIANT=cuda A2PR_LEARNER_DEVICE=cuda \
#   docker compose -f docker-compose.yml -f deploy/docker-compose.gpu.yml up --build

x-a2pr-image: &a2pr-image
  image: a2pr:${A2PR_TORCH_VARIANT:-cpu}
  build:
    context: .
    dockerfile: deploy/Dockerfile
    # host: where the build reaches the package index only through the host's network.
    network: ${A2PR_BUILD_NETWORK:-default}
    args:
      TORCH_VARIANT: ${A2PR_TORCH_VARIANT:-cpu}
      # The offline variant (docs/deploy.md, "Offline build"); the defaults are the published build.
      BASE_IMAGE: ${A2PR_BASE_IMAGE:-python:3.12-slim}
      TORCH_CPU_INDEX: ${A2PR_TORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}
      WHEELS: ${A2PR_WHEELS:-}
      CA_BUNDLE: ${A2PR_CA_BUNDLE:-}
  restart: unless-stopped
  init: true

# Ray's token authentication (on by default in Ray): the head refuses to start without a token,
# and every node and driver must hold the same one. Put RAY_AUTH_TOKEN=<random secret> in .env
# (docs/deploy.md); compose stops with this message when it is unset.
x-ray-environment: &ray-environment
  RAY_AUTH_TOKEN: "${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env to a random secret, e.g. the output of: python3 -c 'import secrets; print(secrets.token_hex(32))'}"
  # Ray's /metrics (port 8080) answer without the token: Prometheus scrapes them on the compose
  # network, and the port is not published.
  RAY_AUTH_SKIP_METRICS: "1"

services:
  learner:
    <<: *a2pr-image
    command:
      - a2pr
      - learner
      - serve
      - --host=0.0.0.0
      - --insecure  # the container network only: the published port binds ${A2PR_BIND_ADDRESS:-127.0.0.1}; see docs/reliability.md for TLS + tokens
      - --port=50051
      - --metrics-port=9101
      - --web-port=8051  # the console and the Connect API, for browsers: http://127.0.0.1:8051
      - --root=/data/runs
      - --data-dir=/data/datasets
      - --device=${A2PR_LEARNER_DEVICE:-cpu}
    ports:
      - "${A2PR_BIND_ADDRESS:-127.0.0.1}:${A2PR_LEARNER_PORT:-50051}:50051"
      - "${A2PR_BIND_ADDRESS:-127.0.0.1}:${A2PR_WEB_PORT:-8051}:8051"
    expose:
      - "9101"
    volumes:
      - runs:/data/runs
      - datasets:/data/datasets
    healthcheck:
      test: ["CMD", "python", "/opt/a2pr/deploy/healthcheck.py", "127.0.0.1:50051"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s
    # Runs checkpoint and become INTERRUPTED on SIGTERM; they resume on the next start.
    stop_grace_period: 60s

  ray-head:
    <<: *a2pr-image
    command:
      - ray-head
      - --port=6379
      - --ray-client-server-port=10001
      - --num-cpus=${RAY_HEAD_CPUS:-0}
      - --dashboard-host=0.0.0.0
      - --dashboard-port=8265
      - --dashboard-agent-listen-port=52365
      - --metrics-export-port=8080
      - --disable-usage-stats
      - --
      - a2pr
      - evaluator
      - --learner=learner:50051
      - --ray-address=ray-head:6379
      - --actors=${A2PR_EVALUATOR_ACTORS:-2}
      - --metrics-port=9102
      - --metrics-host=0.0.0.0
      - --data-dir=/data/datasets
    environment: *ray-environment
    ports:
      - "${A2PR_BIND_ADDRESS:-127.0.0.1}:${RAY_DASHBOARD_PORT:-8265}:8265"
    expose:
      - "6379"
      - "10001"
      - "8080"
      - "9102"
      - "52365"
    volumes:
      # The evaluator reads Monte-Carlo dataset states (qpos/qvel) from the learner's datasets.
      - datasets:/data/datasets:ro
    # Ray's object store lives in /dev/shm.
    shm_size: 2gb
    depends_on:
      learner:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 15s
      timeout: 10s
      retries: 5
      start_period: 30s

  ray-worker:
    <<: *a2pr-image
    command:
      - ray
      - start
      - --address=ray-head:6379
      - --num-cpus=${RAY_WORKER_CPUS:-2}
      - --dashboard-agent-listen-port=52365
      - --metrics-export-port=8080
      - --disable-usage-stats
      - --block
    environment: *ray-environment
    expose:
      - "8080"
      - "52365"
    shm_size: 2gb
    depends_on:
      ray-head:
        condition: service_healthy

  prometheus:
    # Debian's Prometheus where this image cannot be pulled: deploy/Dockerfile.prometheus.
    image: ${A2PR_PROMETHEUS_IMAGE:-prom/prometheus:v2.53.0}
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
      - --web.listen-address=0.0.0.0:9090
    ports:
      - "${A2PR_BIND_ADDRESS:-127.0.0.1}:${PROMETHEUS_PORT:-9090}:9090"
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    restart: unless-stopped
    depends_on:
      learner:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "--spider", "http://127.0.0.1:9090/-/healthy"]
      interval: 10s
      timeout: 5s
      retries: 5

  grafana:
    image: grafana/grafana-oss:11.1.0
    environment:
      # Anonymous visitors may view (the port is published on loopback only by default); sign
      # in as admin to edit: the first login asks for a new password (Grafana's own default).
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/a2pr.json
      GF_ANALYTICS_REPORTING_ENABLED: "false"
    ports:
      - "${A2PR_BIND_ADDRESS:-127.0.0.1}:${GRAFANA_PORT:-3000}:3000"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    restart: unless-stopped
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "--spider", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 5

volumes:
  # The learner's root: registry.sqlite and runs/<run_id>/ (checkpoints/ and the MCAP files).
  runs:
  # Datasets the learner trains on: D4RL-layout .hdf5/.npz files put here with `a2pr data push FILE`,
  # and factory datasets the learner makes here on demand.
  datasets:
  prometheus-data:
  grafana-data:
