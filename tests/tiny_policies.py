"""Tiny, deterministic policy checkpoints for service and end-to-end tests.

The one implementation lives in :mod:`homer_policy.tiny` (the benchmarks use it too); this
module re-exports it under the names the tests import.
"""

from __future__ import annotations

from homer_policy.tiny import (
    CAMERAS,
    DENSE,
    IMAGE_HW,
    KEYPOSE,
    SWITCH_STEP,
    save_dense,
    save_keypose,
    save_tiny_policies,
)

__all__ = ["CAMERAS", "DENSE", "IMAGE_HW", "KEYPOSE", "SWITCH_STEP", "save_dense", "save_keypose", "save_tiny_policies"]
