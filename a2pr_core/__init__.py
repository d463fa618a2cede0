"""a2pr_core: the science of a2pr.

Networks, losses, algorithms (A2PR, TD3+BC, IQL), datasets, evaluation and checkpoints.
This package never imports grpc, ray, mcap or prometheus_client: the service layer in
``services/`` adapts it to the outside world.
"""

import os as _os

# Idle OpenMP threads sleep instead of spin-waiting: with spinning, torch on a small shared
# machine collapses 10x or more as soon as another process competes for the cores
# (docs/performance.md, "Threads"). It must be set before torch starts its OpenMP runtime, hence here; the command
# line sets ACTIVE first when asked for several threads (services.cli.main).
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
