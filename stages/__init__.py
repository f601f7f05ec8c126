"""The work of the pipeline: one module per stage family, pure functions over in-memory data.

A stage function imports no dask, reads no paths and no config files: the runner
(:mod:`graspforge.pipeline.runner`) hands it inputs, validated frozen-dataclass params and an
``rng``, and stores what it returns. Bad input is reported by raising :class:`BadInput`.
"""
from graspforge.stages.common.errors import BadInput

__all__ = ["BadInput"]
