"""The ``frames`` stage: one RGB-D frame per entry, rendered or loaded, with its support surface.

A rendered scene is rendered from its objects' prepared meshes in their stable poses
(:mod:`.render`); a real capture is decoded from its files (:mod:`.captures`). Either way the
support surface, the base frame (when the capture declares none) and the default workspace are
then found by :func:`.support.frame_with_support` (METHODS B6), and the frame is stored as one
index row plus its arrays (:func:`.rgbd.frame_record`).
"""
from __future__ import annotations

import pyarrow as pa

from graspforge import seeds as seeding
from graspforge import schemas
from graspforge.stage import Entry, EntryFiles, Rng, SceneObjects, Stage, UnitOutput
from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame, frame_from_record, frame_record
from graspforge.stages.scene.support import SupportParams, frame_with_support

__all__ = ["run", "STAGE"]


def run(entry, files, meshes, poses, *, params: SupportParams, rng) -> UnitOutput:
    """Render or load the entry's frame, then attach its support surface and workspace.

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
    row, arrays = frame_record(frame, source=entry.source, kind=entry.kind)
    return UnitOutput(table=pa.Table.from_pylist([row], schema=schemas.FRAMES.schema), arrays=arrays)


def _load(table, arrays) -> Frame:
    return frame_from_record(table.to_pylist()[0], arrays)


STAGE = Stage("frames", run, per="frame",
              inputs={"entry": Entry(), "files": EntryFiles(), "meshes": SceneObjects("objects"),
                      "poses": SceneObjects("poses"), "rng": Rng()},
              outputs=("frames",), params=SupportParams, version=2, load=_load, load_cache=8,
              description="an RGB-D frame, rendered from its objects or loaded from a capture, with its support surface (METHODS B1, B6)")
