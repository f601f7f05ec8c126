"""A fast path for the plainest Wavefront OBJ files (private).

Scans such as YCB's are plain triangle OBJs: ``v x y z`` and ``f a b c`` (optionally
``a/t/n``) lines plus texture, normal, group and material lines that geometry-only loading
ignores. Parsing those with a few vectorised numpy calls is about 3x faster than trimesh's
general OBJ reader, which matters because parsing is the largest part of the ``objects`` stage.
Anything else (polygons, negative or out-of-range indices, vertex colours, lines, curves,
odd encodings) returns ``None`` and the caller uses trimesh.
"""
from __future__ import annotations

import numpy as np

__all__ = ["parse_plain_obj"]

_IGNORED = {b"vt", b"vn", b"g", b"o", b"s", b"usemtl", b"mtllib", b""}


def parse_plain_obj(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and triangles of a plain triangle OBJ, or None if the file is not that simple.

    Parameters
    ----------
    data : bytes
        The file's content.

    Returns
    -------
    vertices : float64 (V, 3)
        In file order, file units.
    faces : int64 (F, 3)
        Zero-based vertex indices, in file order.
    """
    lines = data.replace(b"\r", b"").split(b"\n")
    v_lines, f_lines = [], []
    for line in lines:
        head, _, rest = line.strip().partition(b" ")
        if head == b"v":
            v_lines.append(rest)
        elif head == b"f":
            f_lines.append(rest)
        elif head not in _IGNORED and not head.startswith(b"#"):
            return None
    if not v_lines or not f_lines:
        return None
    try:
        v_tok = b" ".join(v_lines).split()
        if len(v_tok) != 3 * len(v_lines):
            return None  # vertex colours or missing coordinates
        vertices = np.array(v_tok, dtype=np.float64).reshape(-1, 3)
        f_text = b" ".join(f_lines)
        f_tok = f_text.split()
        if len(f_tok) != 3 * len(f_lines):
            return None  # polygons (trimesh triangulates them) or broken faces
        if b"/" in f_text:
            f_tok = [t.partition(b"/")[0] for t in f_tok]
        faces = np.array(f_tok, dtype=np.int64).reshape(-1, 3) - 1
    except ValueError:
        return None
    if faces.min() < 0 or faces.max() >= len(vertices):
        return None  # negative (relative) or out-of-range indices
    return vertices, faces
