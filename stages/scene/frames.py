"""The ``frames`` stage: one RGB-D frame per entry, rendered or loaded, with its support surface.

A rendered scene is rendered from its objects' prepared meshes in their stable poses
(:mod:`.render`); a real capture is decoded from its files (:mod:`.captures`). Either way the
support surface, the base frame (when the capture declares none) and the default workspace are
then found by :func:`.support.frame_with_support` (METHODS B6). Last, the depth is completed
with a per-pixel σ and confidence inside the workspace (:func:`.depth_completion.complete_depth`,
METHODS H2), and the frame is stored as one index row plus its arrays
(:func:`.rgbd.frame_record`): ``depth_completed``, ``depth_sigma`` and ``confidence`` lie in the
frame's Zarr group beside ``depth``.

Why the completion runs inside this unit and not as a stage of its own: its three maps belong to
the frame (every consumer of a frame wants them, ``Catalog.load("frames")`` returns them), and a
dataset has one writer. Its cost is measured on its own (``completion_seconds`` in the unit's
notes; ``bench/bench_depth_completion.py``) and it can be switched off
(``params: {frames: {completion: {enabled: false}}}``: the maps are then NaN, confidence 0).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge import schemas
from graspforge.stage import Entry, EntryFiles, Rng, SceneObjects, Stage, UnitOutput
from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame, frame_from_record, frame_record
from graspforge.stages.scene.depth_completion import CompletionParams, complete_depth
from graspforge.stages.scene.support import SupportParams, frame_with_support

__all__ = ["FrameParams", "with_completion", "run", "STAGE"]


@dataclass(frozen=True)
class FrameParams(SupportParams):
    """The ``frames`` stage's params: the support surface and workspace (:class:`SupportParams`,
    set at the top level as before) and the depth completion (``completion``, METHODS H2)."""

    completion: CompletionParams = field(default_factory=CompletionParams)


def with_completion(frame: Frame, params: CompletionParams) -> tuple[Frame, float]:
    """``frame`` with ``depth_completed``, ``depth_sigma`` and ``confidence`` set (inside its
    workspace, the whole image without one), and the seconds the completion took."""
    t0 = time.perf_counter()
    if not params.enabled:
        nan = np.full(frame.depth.shape, np.nan, dtype=np.float32)
        return replace(frame, depth_completed=nan, depth_sigma=nan.copy(),
                       confidence=np.zeros(frame.depth.shape, dtype=np.float32)), 0.0
    c = complete_depth(frame.depth, region=frame.workspace, params=params)
    return (replace(frame, depth_completed=c.depth_completed, depth_sigma=c.depth_sigma,
                    confidence=c.confidence), time.perf_counter() - t0)


def run(entry, files, meshes, poses, *, params: FrameParams, rng) -> UnitOutput:
    """Render or load the entry's frame, attach its support surface and workspace, then
    complete its depth (METHODS H2).

    ``meshes`` and ``poses`` (object id -> prepared mesh, stable poses) are those of the
    scene's usable objects (empty for a real capture)."""
    if entry.kind == "rendered":
        from graspforge.stages.scene.render import RenderParams, render_scene

        if not meshes:
            raise BadInput("none of the scene's objects is usable (all quarantined)")
        frame = render_scene(meshes, scene_id=entry.entry_id, params=RenderParams(**dict(entry.render)),
                             rng=rng, poses=poses)
    else:
        from graspforge.stages.scene.captures import CaptureSpec, load_frame

        content = files.read()
        data = {role: content[role] for role in entry.roles}
        frame = load_frame(data, frame_id=entry.entry_id, spec=CaptureSpec(**dict(entry.capture)),
                           rng=rng, estimate_pose=False)
    # a stream of its own: the render's and the loader's draws stay what they were
    own = seeding.child(rng)
    frame = frame_with_support(frame, params, own, kind=entry.kind)
    frame, seconds = with_completion(frame, params.completion)
    row, arrays = frame_record(frame, source=entry.source, kind=entry.kind)
    return UnitOutput(table=pa.Table.from_pylist([row], schema=schemas.FRAMES.schema), arrays=arrays,
                      info={"completion_seconds": seconds})


def _load(table, arrays) -> Frame:
    return frame_from_record(table.to_pylist()[0], arrays)


STAGE = Stage("frames", run, per="frame",
              inputs={"entry": Entry(), "files": EntryFiles(), "meshes": SceneObjects("objects"),
                      "poses": SceneObjects("poses"), "rng": Rng()},
              outputs=("frames",), params=FrameParams, version=4, load=_load, load_cache=8,
              description="an RGB-D frame, rendered from its objects or loaded from a capture, with its support surface and completed depth (METHODS B1, B6, H2)")
