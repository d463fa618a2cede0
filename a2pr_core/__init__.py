"""a2pr_core: the science of a2pr.

Networks, losses, algorithms (A2PR, TD3+BC, IQL), datasets, evaluation and checkpoints.
This package never imports grpc, ray, mcap or prometheus_client: the service layer in
``services/`` adapts it to the outside world.
"""

__version__ = "0.1.0"
