"""The gRPC learner service: run registry, training threads, checkpoint streaming."""
