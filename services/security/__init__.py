"""Access control for the learner: bearer tokens (a gRPC server interceptor) and TLS."""
