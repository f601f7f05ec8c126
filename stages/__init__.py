"""The work of the pipeline: pure functions over in-memory data, grouped by what the DAG does.

- :mod:`.mesh` — per object: ``objects``, ``grasps``, ``robustness``, ``patches``,
  ``patch_pairs``, ``poses``;
- :mod:`.scene` — per frame: ``frames``, ``candidates``, ``frame_diagnostics``,
  ``descriptors``, ``replicas``, ``candidate_labels``;
- :mod:`.models` — per run, on whole datasets: ``pfc_forest``, ``screening``, ``forest``,
  ``evaluation``;
- :mod:`.common` — helpers shared by all of them.

A module named after a stage declares it (``STAGE``, see :mod:`graspforge.stage`); every other
module is a helper. A stage function imports no dask, reads no paths and writes no files: the
engine (:mod:`graspforge.pipeline`) hands it inputs, validated params and its seed, and stores
what it returns. Bad input is reported by raising :class:`BadInput`.
"""
from __future__ import annotations

import importlib

from graspforge.stages.common.errors import BadInput

__all__ = ["BadInput", "GROUPS", "declarations"]

#: the folders whose modules may declare stages (``common`` holds helpers only)
GROUPS = ("mesh", "scene", "models")


def declarations() -> list:
    """The :class:`graspforge.stage.Stage` of every module of :data:`GROUPS` that declares
    one (``STAGE``), in discovery order (group, then module name); the engine orders them by
    what they read. A new stage is a new module: nothing else lists it."""
    import pkgutil

    out = []
    for group in GROUPS:
        pkg = importlib.import_module(f"{__name__}.{group}")
        for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
            if info.ispkg or info.name.startswith("_"):
                continue
            module = importlib.import_module(f"{pkg.__name__}.{info.name}")
            if hasattr(module, "STAGE"):
                out.append(module.STAGE)
    return out
