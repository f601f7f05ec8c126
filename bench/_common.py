"""Helpers shared by the benchmarks (``python bench/<script>.py`` puts bench/ on the path)."""
from __future__ import annotations

import os
from pathlib import Path

#: the 52 shared YCB scans (``../shared/data/meshes/ycb``, beside the repository)
YCB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes" / "ycb"


def pin_one_core() -> str:
    """Pin this process to the first CPU it may use; returns what was done, for the header."""
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return "not pinned (no sched_setaffinity)"


def ycb_object(name: str):
    """The shared YCB scan ``name`` prepared as the ``objects`` stage does (a PreparedObject);
    raises ``FileNotFoundError`` if the scan is not there."""
    from graspforge.stages.mesh.objects import prepare_object

    p = YCB / name / "textured.obj"
    return prepare_object(p.read_bytes(), "obj", object_id=name, source="ycb", path=str(p), units="m")
