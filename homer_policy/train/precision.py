"""Which number formats the training machine computes fast: bf16 autocast runs natively through
oneDNN on CPUs with AVX512-BF16 or AMX and is emulated, slower than float32, elsewhere, so the
``cpu`` presets turn it on only where :func:`native_bf16_cpu` says so.
"""

from __future__ import annotations


def native_bf16_cpu() -> bool:
    """True if this CPU executes bfloat16 natively (AVX512-BF16 or AMX), as PyTorch detects it."""
    import torch  # here, not at the top: homer_policy.config imports this module and must stay torch-free

    checks = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(bool(check()) for check in checks if check is not None)
