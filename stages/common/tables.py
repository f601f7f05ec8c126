"""Arrow helpers (private): build columns and tables that match the schemas exactly."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

__all__ = ["vec3", "fixed_list", "table", "column_vec3"]


def fixed_list(values: np.ndarray, size: int, value_type: pa.DataType) -> pa.FixedSizeListArray:
    """A ``FixedSizeListArray`` from a ``(rows, size)`` array (NaN stays NaN, no nulls)."""
    flat = np.ascontiguousarray(values).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=value_type), size)


def vec3(values: np.ndarray) -> pa.FixedSizeListArray:
    """A ``VEC3`` column from a float64 ``(rows, 3)`` array."""
    return fixed_list(np.asarray(values, dtype=np.float64).reshape(-1, 3), 3, pa.float64())


def table(columns: dict, schema: pa.Schema) -> pa.Table:
    """A table with exactly ``schema``'s columns, in its order, cast to its types."""
    arrays = []
    for f in schema:
        col = columns[f.name]
        if not isinstance(col, (pa.Array, pa.ChunkedArray)):
            col = pa.array(col, type=f.type)
        elif col.type != f.type:
            col = col.cast(f.type)
        arrays.append(col)
    return pa.Table.from_arrays(arrays, schema=schema)


def column_vec3(tbl: pa.Table, name: str) -> np.ndarray:
    """A list column of 3-vectors of ``tbl`` as float64 ``(rows, 3)``; null rows become NaN.

    Raises ``ValueError`` when a non-null row does not hold exactly 3 values.
    """
    col = tbl.column(name).combine_chunks()
    n = len(col)
    out = np.full((n, 3), np.nan)
    if n == 0:
        return out
    valid = ~np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    if pa.types.is_fixed_size_list(col.type):
        if col.type.list_size != 3:
            raise ValueError(f"column {name!r} holds {col.type.list_size}-vectors, not 3-vectors")
        vals = np.asarray(col.values.to_numpy(zero_copy_only=False), dtype=np.float64)
        vals = vals[col.offset * 3:(col.offset + n) * 3].reshape(n, 3)
        out[valid] = vals[valid]
        return out
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type)):
        raise ValueError(f"column {name!r} must be a list of 3 numbers, not {col.type}")
    lengths = np.asarray(pc.list_value_length(col).fill_null(3).to_numpy(zero_copy_only=False))
    if np.any(lengths != 3):
        raise ValueError(f"column {name!r}: every row must hold 3 numbers")
    flat = np.asarray(pc.list_flatten(col.filter(pa.array(valid))).to_numpy(zero_copy_only=False),
                      dtype=np.float64)
    out[valid] = flat.reshape(-1, 3)
    return out
