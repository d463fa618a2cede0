"""services: adapters from a2pr_core to the outside world (gRPC learner, Ray evaluators,
telemetry sinks, the command line)."""
