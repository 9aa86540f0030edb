"""Live preview: a low-resolution decode of the current pose, shown as a child mesh of the rig.

When the scene's "Live preview" is on, a frame change or a moved blob empty schedules a
decode (debounced by ``DELAY`` seconds). The decode runs in a worker thread (torch releases
the GIL) and a timer puts the result into the preview mesh on the main thread, so the
interface stays responsive. Timers never run under ``blender -b``: there the preview is off
and ``update`` (the synchronous path, also the "Update preview" button) is what scripts call.
"""

from __future__ import annotations

import threading
import time

import bpy
import numpy as np

from . import api

DELAY = 0.15  # seconds of quiet before a decode starts
_state = {"due": None, "root": None, "job": None, "message": None}


# The preview decodes the field of the rig's first draw only: the bake and the neural remesh
# average FIELD_DRAWS draws (canor_core.inference), which costs as many decodes; a preview is a
# guide to the pose at a low resolution, and one decode keeps it interactive.
PREVIEW_DRAWS = 1
# Nor does it fit its lattice to the decoded shape (canor_core.inference.MESH_FIT): finding the
# shape's cube costs a lattice half as fine first, 1.4 to 1.9 x the preview's time at 48³
# (benchmarks/meshing.py --preview), for a guide.
PREVIEW_FIT = False


def _preview_object(root: bpy.types.Object) -> bpy.types.Object:
    obj = next((c for c in root.children if c.canor.role == "PREVIEW"), None)
    if obj is None:
        name = f"{root.canor.source.name} CANOR preview"
        obj = bpy.data.objects.new(name, bpy.data.meshes.new(name))
        (root.users_collection[0] if root.users_collection else bpy.context.scene.collection).objects.link(obj)
        obj.parent = root
        obj.canor.role, obj.canor.rig_id = "PREVIEW", root.canor.rig_id
        obj.display_type = "WIRE"
        obj.hide_render = True
    return obj


def _show(root: bpy.types.Object, vertices: np.ndarray, faces: np.ndarray) -> None:
    api.fill_mesh(_preview_object(root).data, vertices, faces)


def _decode(rigger, rig, pose, resolution: int):
    """The preview's mesh of a pose: what both the button and the worker thread show."""
    return rigger.repose(rig, pose, resolution=resolution, draws=PREVIEW_DRAWS, fit=PREVIEW_FIT)


def update(scene: bpy.types.Scene, root: bpy.types.Object) -> bpy.types.Object:
    """Decode the rig's current pose at the preview resolution, now. -> the preview object"""
    rigger, rig = api.load_rig(root)
    mesh = _decode(rigger, rig, api.read_pose(root), scene.canor.preview_resolution)
    _show(root, np.asarray(mesh.vertices), np.asarray(mesh.faces))
    return _preview_object(root)


def clear(root: bpy.types.Object) -> None:
    for obj in [c for c in root.children if c.canor.role == "PREVIEW"]:
        me = obj.data
        bpy.data.objects.remove(obj)
        if me.users == 0:
            bpy.data.meshes.remove(me)


def _tick() -> float | None:
    """Timer: start a due decode in a worker, or show a finished one. None stops the timer."""
    job = _state["job"]
    if job is not None:
        if job["thread"].is_alive():
            return 0.05
        _state["job"] = None
        root = bpy.data.objects.get(job["root"])
        if "error" in job:
            _message(job["error"])
        elif root is not None and "mesh" in job:
            _show(root, *job["mesh"])
            if _state["message"] is not None:
                _message(None)
    due = _state["due"]
    if due is None:
        return None
    if time.monotonic() < due:
        return 0.05
    _state["due"] = None
    root = bpy.data.objects.get(_state["root"] or "")
    if root is None:
        return None
    from canor_core import CanorError

    try:
        rigger, rig = api.load_rig(root)
        pose = api.read_pose(root)  # bpy data is read here, on the main thread
    except (api.RigError, CanorError) as exc:
        _message(str(exc))
        return None
    job = {"root": root.name}
    res = bpy.context.scene.canor.preview_resolution

    def work():
        try:
            mesh = _decode(rigger, rig, pose, res)
        except CanorError as exc:  # shown on the main thread; the preview keeps its last mesh
            job["error"] = str(exc)
            return
        job["mesh"] = (np.asarray(mesh.vertices), np.asarray(mesh.faces))

    job["thread"] = threading.Thread(target=work, daemon=True)
    job["thread"].start()
    _state["job"] = job
    return 0.05


def _message(text: str | None) -> None:
    """Show why the preview did not update in the status bar (None clears it); kept in
    ``_state["message"]`` for scripts and tests, where there is no status bar."""
    _state["message"] = text
    workspace = getattr(bpy.context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(f"CANOR preview: {text}" if text else None)
    elif text:
        print(f"[canor] preview: {text}")


def _schedule(root: bpy.types.Object) -> None:
    _state["due"], _state["root"] = time.monotonic() + DELAY, root.name
    if not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=DELAY)


def _rig_to_preview(scene: bpy.types.Scene, objects) -> bpy.types.Object | None:
    if bpy.app.background or not scene.canor.preview:
        return None
    for obj in objects:
        root = api.rig_of(obj)
        if root is not None and obj.canor.role in {"ROOT", "BLOB"}:
            return root
    return None


@bpy.app.handlers.persistent
def _on_depsgraph(scene, depsgraph) -> None:
    moved = [u.id.original for u in depsgraph.updates if isinstance(u.id, bpy.types.Object) and u.is_updated_transform]
    root = _rig_to_preview(scene, moved)
    if root is not None:
        _schedule(root)


@bpy.app.handlers.persistent
def _on_frame(scene, depsgraph=None) -> None:
    root = _rig_to_preview(scene, [bpy.context.active_object] if bpy.context.active_object else [])
    if root is not None:
        _schedule(root)


def attach() -> None:
    bpy.app.handlers.depsgraph_update_post.append(_on_depsgraph)
    bpy.app.handlers.frame_change_post.append(_on_frame)


def detach() -> None:
    for handlers, fn in ((bpy.app.handlers.depsgraph_update_post, _on_depsgraph),
                         (bpy.app.handlers.frame_change_post, _on_frame)):
        while fn in handlers:
            handlers.remove(fn)
    if bpy.app.timers.is_registered(_tick):
        bpy.app.timers.unregister(_tick)
    if _state["message"] is not None:
        _message(None)
    _state.update(due=None, root=None, job=None)
