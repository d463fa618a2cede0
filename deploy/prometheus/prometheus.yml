# Prometheus for the a2pr stack (docker-compose.yml): the learner's and the evaluator's /metrics,
# and Ray's own metrics endpoint on every node. Hosts are compose service names; on machines
# without compose, replace them with host:port (docs/deploy.md), or run `a2pr up --prometheus`,
# which rewrites them to the local ports.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s
  external_labels:
    stack: a2pr

# Relative to this file's directory.
rule_files:
  - rules/*.yml

scrape_configs:
  # a2pr learner serve --metrics-port 9101: training, checkpoints and recorded evaluations.
  - job_name: a2pr-learner
    static_configs:
      - targets: ["learner:9101"]

  # a2pr evaluator --metrics-port 9102: the Ray actor pool, episodes, latency, skips, errors.
  - job_name: a2pr-evaluator
    static_configs:
      - targets: ["ray-head:9102"]

  # ray start --metrics-export-port 8080 on the head and on each worker (compose's DNS returns
  # every replica of a scaled service).
  - job_name: ray
    static_configs:
      - targets: ["ray-head:8080"]
        labels:
          ray_node_role: head
    dns_sd_configs:
      - names: ["ray-worker"]
        type: A
        port: 8080
        refresh_interval: 30s

  - job_name: prometheus
    static_configs:
      - targets: ["127.0.0.1:9090"]
