"""Float32 matmul precision: exact by default, reduced-precision matmuls only when asked.

``torch.set_float32_matmul_precision`` is process-wide, so a2pr treats it like the thread count:
one explicit setting per process (``--matmul-precision``; the learner service applies its own to
every run it trains). What each value does:

- ``highest`` (default): float32 matmuls computed in float32. The only setting under which the
  learner matches the authors' step to float tolerance (``tests/core/test_equivalence.py``).
- ``high``: on CUDA (Ampere and newer), TensorFloat-32 matmuls (10-bit mantissa inputs,
  float32 accumulation); on a CPU, float32 as ``highest``.
- ``medium``: on CUDA as ``high``; on a CPU with AVX512-BF16 / AMX (Sapphire Rapids and newer),
  oneDNN bfloat16 matmuls (8-bit mantissa inputs, float32 accumulation): a 256x750 @ 750x750
  matmul ran 2.2-3.4x faster on the development machine. Elsewhere it falls back to float32.

Reduced precision changes every value at the third significant digit, so runs are no longer the
exact runs of the float32 code (each seed still reproduces itself on the same machine).
docs/performance.md ("Reduced-precision matmuls") has the speed and the learning-curve check.
"""

from __future__ import annotations

MATMUL_PRECISIONS = ("highest", "high", "medium")


def check_matmul_precision(precision: str) -> str:
    if precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision: expected one of {list(MATMUL_PRECISIONS)}, got {precision!r}")
    return precision


def configure_matmul_precision(precision: str) -> None:
    """Set torch's float32 matmul precision for this process (see the module docstring)."""
    import torch  # here, so that configs can name the choices without loading torch

    check_matmul_precision(precision)
    if torch.get_float32_matmul_precision() != precision:
        torch.set_float32_matmul_precision(precision)
