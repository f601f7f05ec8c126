"""The ``cornell_export`` dataset stage: the run's grasp rectangles as Cornell text files.

The Cornell grasping dataset stores each image's rectangles in two text files,
``pcdNNNNcpos.txt`` (positives) and ``pcdNNNNcneg.txt`` (negatives): four lines ``x y`` per
rectangle, one per corner, corner 0 → 1 along the gripper's closing direction. Public
rectangle datasets and their loaders (e.g. GG-CNN's) read that layout; this stage writes the
``rectangles`` dataset in it, one file pair per frame (frames numbered in ``frame_id`` order,
``frames.json`` mapping numbers to frame ids), so the same evaluator and models run on
graspforge's scenes and on public data. :func:`read_cornell` reads such files back; a
rectangle with a NaN coordinate (the Cornell files have a few) is skipped and counted.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge.stage import Artifact, Dataset, DatasetOutput, Stage
from graspforge.stages.common.errors import BadInput

__all__ = ["CornellParams", "cornell_text", "read_cornell", "run", "load", "STAGE"]


@dataclass(frozen=True)
class CornellParams:
    """Parameters of the ``cornell_export`` stage.

    Attributes
    ----------
    decimals : int
        Digits after the point of each coordinate (pixels).
    first_index : int
        Number of the first frame's files (``pcd0100cpos.txt`` for 100, Cornell's first).
    """

    decimals: int = 3
    first_index: int = 0

    def __post_init__(self):
        if not 0 <= self.decimals <= 9:
            raise ValueError("decimals must lie in [0, 9]")
        if self.first_index < 0:
            raise ValueError("first_index must be >= 0")


def cornell_text(corners: np.ndarray, decimals: int = 3) -> str:
    """Rectangles (N, 4, 2) as Cornell text: four ``x y`` lines per rectangle."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    return "".join(f"{x:.{decimals}f} {y:.{decimals}f}\n" for x, y in c)


def read_cornell(text: str) -> tuple[np.ndarray, int]:
    """Rectangles of a Cornell text file.

    Returns
    -------
    corners : float64 (N, 4, 2)
        The rectangles whose eight coordinates are all finite.
    skipped : int
        Rectangles dropped for a NaN (or otherwise non-finite) coordinate.

    Raises
    ------
    ValueError
        When a line is not two numbers or the lines do not come in fours.
    """
    pts = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"line {i}: expected 'x y', got {line!r}")
        pts.append((float(parts[0]), float(parts[1])))
    if len(pts) % 4:
        raise ValueError(f"{len(pts)} corner lines: a rectangle takes exactly 4")
    rects = np.asarray(pts, dtype=np.float64).reshape(-1, 4, 2)
    keep = np.isfinite(rects).all(axis=(1, 2))
    return rects[keep], int((~keep).sum())


def run(rectangles: pa.Table, *, params: CornellParams) -> DatasetOutput:
    """Two Cornell files per frame of ``rectangles`` and the frame-number index."""
    if rectangles.num_rows == 0:
        raise BadInput("no rectangles to export")
    frame = np.asarray(rectangles.column("frame_id").to_pylist())
    corners = np.asarray(rectangles.column("corners").to_pylist(), dtype=np.float64).reshape(-1, 4, 2)
    positive = np.asarray(rectangles.column("positive").to_pylist(), dtype=bool)
    ids = np.asarray(rectangles.column("candidate_id").to_pylist(), dtype=np.int64)
    files: dict[str, bytes] = {}
    index: dict[str, str] = {}
    digits = max(4, int(math.log10(params.first_index + len(set(frame)))) + 1)
    for i, f in enumerate(sorted(set(frame.tolist()))):
        rows = np.flatnonzero(frame == f)
        rows = rows[np.argsort(ids[rows], kind="stable")]  # candidate id order, whatever the input order
        name = f"pcd{params.first_index + i:0{digits}d}"
        for suffix, want in (("cpos", True), ("cneg", False)):
            sel = rows[positive[rows] == want]
            files[f"{name}{suffix}.txt"] = cornell_text(corners[sel], params.decimals).encode()
        index[name] = str(f)
    files["frames.json"] = (json.dumps(index, indent=1, sort_keys=True) + "\n").encode()
    return DatasetOutput(artifacts={"cornell": Artifact("cornell_text", files)},
                         info={"frames": len(index), "positives": int(positive.sum()),
                               "negatives": int((~positive).sum())})


def load(name: str, files: dict[str, bytes], where: str = "") -> dict[str, dict[str, np.ndarray]]:
    """The exported artifact back in memory: frame id -> ``{"pos": (P, 4, 2), "neg": (Q, 4, 2)}``."""
    index = json.loads(files["frames.json"])
    out = {}
    for num, frame_id in index.items():
        pos, _ = read_cornell(files[f"{num}cpos.txt"].decode())
        neg, _ = read_cornell(files[f"{num}cneg.txt"].decode())
        out[frame_id] = {"pos": pos, "neg": neg}
    return out


STAGE = Stage("cornell_export", run, per="dataset", inputs={"rectangles": Dataset("rectangles")},
              outputs=("cornell",), params=CornellParams, version=1, load=load,
              description="the run's grasp rectangles as Cornell text files, one pair per frame (METHODS G1)")
