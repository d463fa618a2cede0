"""Telemetry sinks for training runs: MCAP files, Prometheus metrics, and a no-op sink."""
