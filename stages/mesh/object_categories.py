"""The ``object_categories`` stage: each mesh's category (and material) from the catalog.

A mesh source may name a table ``categories: <file>.csv`` with columns ``object,category`` and an
optional ``material`` (see :mod:`graspforge.pipeline.catalog`). This stage turns the entry's
row of it into one dataset row, so models (the recognition forests of METHODS G) read object
classes from the store like any other label, and a query can join them. An object the table
does not list gets nulls: it still takes part in everything that needs no class.
"""
from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

from graspforge import schemas
from graspforge.stage import Entry, Stage

__all__ = ["CategoryParams", "run", "STAGE"]


@dataclass(frozen=True)
class CategoryParams:
    """No parameters: the catalog's table says everything."""


def run(entry, *, params: CategoryParams) -> pa.Table:
    """One row: the entry's object id, source, category and material (null when not listed)."""
    return pa.Table.from_pylist(
        [{"object_id": entry.entry_id, "source": entry.source,
          "category": getattr(entry, "category", None), "material": getattr(entry, "material", None)}],
        schema=schemas.OBJECT_CATEGORIES.schema)


STAGE = Stage("object_categories", run, per="object", inputs={"entry": Entry()},
              outputs=("object_categories",), params=CategoryParams, version=1,
              description="each mesh's category and material from the catalog's categories table")
