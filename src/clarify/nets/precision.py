"""The project's one probe for native bf16 matmuls on the CPU, and the matmul dtype a setting resolves to."""

from __future__ import annotations

import functools

import torch

BF16_INSTRUCTIONS = ("amx_bf16", "avx512_bf16")
"""CPU features with which oneDNN runs bf16 matmuls natively (fp32 accumulation), fastest first."""


@functools.cache
def cpu_bf16_support() -> str | None:
    """The CPU's native bf16 dot-product instructions usable by PyTorch: "amx_bf16", "avx512_bf16", or None.

    With either, oneDNN runs bf16 matmuls well above fp32 speed (IQL's fast update about 1.4x on a
    2-core Xeon with AMX, benchmarks/iql_throughput.py; the encoder's step 1.6-2.4x on an AMD EPYC,
    benchmarks/encoder_throughput.py).
    Without them PyTorch emulates bf16, which is slower than fp32, so every "auto" setting stays fp32.
    """
    if not torch.backends.mkldnn.is_available():
        return None
    flags = _cpu_flags()
    return next((name for name in BF16_INSTRUCTIONS if name in flags), None)


def _cpu_flags() -> set[str]:
    """CPU feature names, from PyTorch's own detection (any OS), else from /proc/cpuinfo (Linux)."""
    try:
        features = torch._C._cpu._get_cpu_capability()  # {"avx512_bf16": True, ...}; no public equivalent
        return {name for name, present in features.items() if present is True}
    except (AttributeError, RuntimeError):  # an older or unusual build
        pass
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(line.split()) for line in f if line.startswith("flags")), set())
    except OSError:
        return set()


def resolve_matmul_dtype(precision: str, device: torch.device | str) -> torch.dtype:
    """The matmul dtype of a ``"float32"`` / ``"bfloat16"`` / ``"auto"`` setting on ``device``.

    ``auto`` is bf16 only on a CPU with native bf16 dot products, fp32 everywhere else (CUDA included).
    """
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    if precision != "auto":
        raise ValueError(f"unknown matmul precision {precision!r}")
    return torch.bfloat16 if torch.device(device).type == "cpu" and cpu_bf16_support() is not None else torch.float32
