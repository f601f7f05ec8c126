"""CPU pinning shared by the per-core benchmarks (``python bench/<script>.py`` puts bench/ on the path)."""
from __future__ import annotations

import os


def pin_one_core() -> str:
    """Pin this process to the first CPU it may use; returns what was done, for the header."""
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return "not pinned (no sched_setaffinity)"
