"""Torch thread settings.

On small shared machines torch's default intra-op pool (one thread per core) collapses 15-100x
as soon as another process competes for the cores: idle OpenMP workers spin-wait. a2pr makes
the thread count an explicit setting (default 1) with ``OMP_WAIT_POLICY=PASSIVE`` unless a
policy was chosen before torch loaded. The command line chooses ``ACTIVE`` for ``--threads`` above 1
(``services.cli.main.preset_omp_wait_policy``): with sleeping workers every parallel op pays a
wake-up, and two PASSIVE threads measured 2x slower than one even on an idle machine.
"""

from __future__ import annotations

import os

import torch


def configure_threads(threads: int) -> None:
    """Use ``threads`` intra-op threads (and as many inter-op threads, set once per process)."""
    if threads < 1:
        raise ValueError(f"threads: expected an integer >= 1, got {threads}")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:
        pass  # only settable before the first inter-op parallel work; harmless afterwards
