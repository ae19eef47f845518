"""Which number formats the training machine computes fast.

``native_bf16_cpu()`` is true where the CPU has bfloat16 instructions (AVX512-BF16 or AMX
tiles). There, ``torch.autocast("cpu", torch.bfloat16)`` runs convolutions and matrix products
in bf16 through oneDNN; elsewhere PyTorch emulates bf16, which is slower than float32, so
the ``cpu`` presets only turn bf16 on where this says so (:func:`homer_policy.config.train_preset`).
"""

from __future__ import annotations


def native_bf16_cpu() -> bool:
    """True if this CPU executes bfloat16 natively (AVX512-BF16 or AMX), as PyTorch detects it."""
    import torch  # here, not at the top: homer_policy.config imports this module and must stay torch-free

    checks = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(bool(check()) for check in checks if check is not None)
