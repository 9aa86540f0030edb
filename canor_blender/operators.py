"""Operators: read settings, call ``api``, report. Every one works headless (``execute``);
Bake also runs modal with progress and Esc to cancel when invoked from the UI.

(No ``from __future__ import annotations``: Blender reads operator property annotations.)"""

import json
import traceback

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import api, models, preview, skeleton


def _fail(op, exc: Exception) -> set[str]:
    """Report a failure in one line; unexpected errors also print their traceback to the
    console for bug reports. Nothing is left half-done by the callers."""
    if isinstance(exc, api.RigError):
        op.report({"ERROR"}, str(exc))
    else:
        from canor_core import CanorError

        if not isinstance(exc, CanorError):
            traceback.print_exc()
        op.report({"ERROR"}, f"CANOR: {exc}")
    return {"CANCELLED"}


def _report_done(op, done: str, warnings: list[str]) -> None:
    """Report a finished operation in one line, with what the user should know about it."""
    if warnings:
        op.report({"WARNING"}, f"{done}, but {'; '.join(warnings)}")
    else:
        op.report({"INFO"}, done)


def _active_rig(context) -> bpy.types.Object:
    root = api.rig_of(context.active_object)
    if root is None:
        raise api.RigError("select a CANOR rig (its root, a blob or the rigged mesh)")
    return root


def _left_out(others: list[str]) -> str:
    """What Rig says about the other selected meshes: it rigs the active one alone (a character
    imported in pieces, a body and its horns or hair, moves as one only when joined first)."""
    if not others:
        return ""
    names = ", ".join(f"'{n}'" for n in others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
    return (f"the other selected mesh{'es' if len(others) > 1 else ''} ({names}) {'are' if len(others) > 1 else 'is'} "
            "not rigged: CANOR rigs the active mesh; to move pieces with it, join them into it first "
            "(Object > Join) and rig again")


class CANOR_OT_rig(bpy.types.Operator):
    """Encode the selected mesh into blobs and build a rig of empties"""

    bl_idname = "canor.rig"
    bl_label = "Rig"
    bl_options = {"REGISTER", "UNDO"}

    model: StringProperty(name="Model", description="bundled model name or checkpoint path (default: the panel's)")
    seed: IntProperty(name="Seed", default=0, min=0, description="surface sampling seed (same seed, same rig)")

    def execute(self, context):
        try:
            settings = context.scene.canor
            model = self.model or (settings.checkpoint if settings.model == "FILE" else settings.model)
            if not model:
                raise api.RigError("choose a checkpoint file (Model: Checkpoint file...), or pick a bundled model"
                                   if settings.model == "FILE" and not self.model else
                                   "choose a model: no bundled model is installed, pick a checkpoint file")
            others = [o.name for o in context.selected_objects if o.type == "MESH" and o != context.active_object]
            root = api.rig_object(context.active_object, model, seed=self.seed)
        except Exception as exc:  # noqa: BLE001 - reported to the user, nothing was created
            return _fail(self, exc)
        picked = f" (Auto picked '{root.canor.model}': best rest fit)" if "canor_model_scores" in root else ""
        read = f", read {root['canor_reading']}" if "canor_reading" in root else ""  # its transform turns it
        done = f"CANOR: rigged '{root.canor.source.name}' with {len(root.children)} blobs{picked}{read}"
        _report_done(self, done, [w for w in (models.poor_fit_warning(root.get("canor_fit", 1.0)),
                                              _left_out(others)) if w])
        return {"FINISHED"}


class _RigAction:
    """An operator that does one thing to the active rig (``act``) and reports failures."""

    def act(self, context, root: bpy.types.Object) -> None:
        raise NotImplementedError

    def execute(self, context):
        try:
            self.act(context, _active_rig(context))
        except Exception as exc:  # noqa: BLE001 - reported to the user
            return _fail(self, exc)
        return {"FINISHED"}


class CANOR_OT_reset_pose(_RigAction, bpy.types.Operator):
    """Return every blob empty to its encoded rest transform"""

    bl_idname = "canor.reset_pose"
    bl_label = "Reset pose"
    bl_options = {"REGISTER", "UNDO"}

    def act(self, context, root):
        api.reset_pose(root)


class CANOR_OT_remove_rig(_RigAction, bpy.types.Operator):
    """Delete the rig, its modifiers and remesh; the mesh is left as it was before rigging"""

    bl_idname = "canor.remove_rig"
    bl_label = "Remove rig"
    bl_options = {"REGISTER", "UNDO"}

    def act(self, context, root):
        animated = sum(b.animation_data is not None and b.animation_data.action is not None
                       for b in root.children if b.canor.role == "BLOB")
        name = root.name
        preview.clear(root)
        api.remove_rig(root)
        if animated:  # the keyframes were on the empties: say so, and how to keep them next time
            self.report({"WARNING"}, f"CANOR: removed rig '{name}' with the keyframes of its {animated} animated "
                                     "empties (Export poses keeps them for Import poses on a new rig)")


class CANOR_OT_bake(bpy.types.Operator):
    """Decode every frame of a range into a mesh-cache animation"""

    bl_idname = "canor.bake"
    bl_label = "Bake"
    bl_options = {"REGISTER"}

    frame_start: IntProperty(name="Start", default=-1, description="first frame (-1: the scene's)")
    frame_end: IntProperty(name="End", default=-1, description="last frame (-1: the scene's)")
    mode: EnumProperty(name="Mode", items=[("SCENE", "Panel setting", ""), ("KEEP", "Keep my mesh", ""),
                                           ("REMESH", "Neural remesh", "")], default="SCENE")

    def _settings(self, context):
        scene = context.scene
        start = scene.frame_start if self.frame_start < 0 else self.frame_start
        end = scene.frame_end if self.frame_end < 0 else self.frame_end
        mode = scene.canor.bake_mode if self.mode == "SCENE" else self.mode
        return _active_rig(context), start, end, mode, scene.canor.resolution

    def execute(self, context):
        try:
            root, start, end, mode, res = self._settings(context)
            warnings = []
            path = api.bake(context.scene, root, start, end, mode, res, warn=warnings.append)
        except Exception as exc:  # noqa: BLE001 - the cache is written only when all frames succeeded
            return _fail(self, exc)
        _report_done(self, f"CANOR: baked frames {start}-{end} to {path}", warnings)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        try:
            root, start, end, mode, res = self._settings(context)
            self._steps = api.bake_steps(context.scene, root, start, end, mode, res)
        except Exception as exc:  # noqa: BLE001
            return _fail(self, exc)
        self._total, self._range = end - start + 1, (start, end)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.01, window=context.window)
        wm.progress_begin(0, self._total)
        context.scene.canor.busy = True
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context) -> None:
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.scene.canor.busy = False
        context.scene.canor.progress = 0
        context.workspace.status_text_set(None)

    def modal(self, context, event):
        if event.type == "ESC":
            self._steps.close()  # the generator stops before writing: no cache is touched
            self._finish(context)
            self.report({"WARNING"}, "CANOR: bake cancelled, no cache written")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}
        try:
            step = next(self._steps)
        except StopIteration as baked:
            self._finish(context)
            _report_done(self, f"CANOR: baked frames {self._range[0]}-{self._range[1]}", baked.value)
            return {"FINISHED"}
        except Exception as exc:  # noqa: BLE001
            self._finish(context)
            return _fail(self, exc)
        context.window_manager.progress_update(step.share * self._total)
        context.scene.canor.progress = int(100 * step.share)
        what = "frame" if step.phase == api.FRAMES else f"{step.phase}, frame"
        context.workspace.status_text_set(f"CANOR bake: {what} {step.done}/{step.total} (Esc to cancel)")
        return {"RUNNING_MODAL"}


class CANOR_OT_export_poses(bpy.types.Operator, ExportHelper):
    """Write the rig's blob transforms per frame as JSON (the canor_repose --poses format)"""

    bl_idname = "canor.export_poses"
    bl_label = "Export poses"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context):
        try:
            path = api.export_poses(context.scene, _active_rig(context), self.filepath)
        except Exception as exc:  # noqa: BLE001
            return _fail(self, exc)
        self.report({"INFO"}, f"CANOR: poses written to {path}")
        return {"FINISHED"}


class CANOR_OT_import_poses(bpy.types.Operator, ImportHelper):
    """Keyframe the rig's blob empties from a poses JSON file"""

    bl_idname = "canor.import_poses"
    bl_label = "Import poses"
    bl_options = {"REGISTER", "UNDO"}
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def execute(self, context):
        try:
            root = _active_rig(context)
            poses = api.read_poses(self.filepath, root)
            for frame, pose in poses:
                api.set_pose(root, pose, frame)
        except Exception as exc:  # noqa: BLE001
            return _fail(self, exc)
        self.report({"INFO"}, f"CANOR: keyframed {len(poses)} frames")
        return {"FINISHED"}


class CANOR_OT_update_preview(_RigAction, bpy.types.Operator):
    """Decode the current pose into the low-resolution preview mesh now"""

    bl_idname = "canor.update_preview"
    bl_label = "Update preview"

    def act(self, context, root):
        preview.update(context.scene, root)


class CANOR_OT_convert_armature(bpy.types.Operator):
    """Make a standard armature from the rig: one bone per blob, weights fitted to the rig's
    re-posing, the blobs' animation as bone keyframes (the mesh's data is not changed)"""

    bl_idname = "canor.convert_armature"
    bl_label = "Convert to armature"
    bl_options = {"REGISTER", "UNDO"}

    poses: IntProperty(name="Sample poses", default=32, min=4, max=512,
                       description="random poses of the rig the weights are fitted to")

    def execute(self, context):
        workspace = context.workspace  # the status bar; None headless
        # The cursor's progress number redraws while this blocks (the status bar does not).
        wm = context.window_manager if context.window is not None else None

        def say(msg: str) -> None:
            if workspace is not None:
                workspace.status_text_set(f"CANOR: {msg}")
            else:
                print(f"CANOR: {msg}")

        if wm is not None:
            wm.progress_begin(0, 100)
        try:
            obj = skeleton.convert_to_armature(
                context.scene, _active_rig(context), n_poses=self.poses, progress=say,
                fraction=None if wm is None else lambda done: wm.progress_update(round(100 * done)))
        except Exception as exc:  # noqa: BLE001 - nothing was changed
            return _fail(self, exc)
        finally:
            if workspace is not None:
                workspace.status_text_set(None)
            if wm is not None:
                wm.progress_end()
        fit = json.loads(obj["canor_fit"])
        e = fit["errors"].get(fit["chosen"], {}) if fit.get("chosen") else {}
        detail = f"; held-out vertex error mean {e['mean']:.3g}, 95th percentile {e['p95']:.3g}" if e else ""
        self.report({"INFO"}, f"CANOR: armature '{obj.name}' with {fit['bones']} bones{detail}")
        return {"FINISHED"}


class CANOR_OT_remove_armature(_RigAction, bpy.types.Operator):
    """Delete the armature made from the rig, its vertex groups and modifier; the rig's bake plays again"""

    bl_idname = "canor.remove_armature"
    bl_label = "Remove armature"
    bl_options = {"REGISTER", "UNDO"}

    def act(self, context, root):
        skeleton.remove_armature(root)


class CANOR_OT_export_rigged(bpy.types.Operator, ExportHelper):
    """Export the mesh with its armature, weights and animation (glTF binary or FBX)"""

    bl_idname = "canor.export_rigged"
    bl_label = "Export rigged mesh"
    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb;*.fbx", options={"HIDDEN"})
    check_extension = False  # .fbx is accepted too

    def execute(self, context):
        try:
            path = skeleton.export_rigged(context.scene, _active_rig(context), self.filepath)
        except Exception as exc:  # noqa: BLE001
            return _fail(self, exc)
        self.report({"INFO"}, f"CANOR: exported {path}")
        return {"FINISHED"}


CLASSES = (CANOR_OT_rig, CANOR_OT_reset_pose, CANOR_OT_remove_rig, CANOR_OT_bake, CANOR_OT_export_poses,
           CANOR_OT_import_poses, CANOR_OT_update_preview, CANOR_OT_convert_armature, CANOR_OT_remove_armature,
           CANOR_OT_export_rigged)
