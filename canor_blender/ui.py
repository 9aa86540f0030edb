"""The sidebar panel (3D viewport, N panel, "CANOR" tab)."""

import json

import bpy

from . import api, models, skeleton


class CANOR_PT_main(bpy.types.Panel):
    bl_label = "CANOR rigging"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "CANOR"

    def draw(self, context):
        layout, settings = self.layout, context.scene.canor
        root = api.rig_of(context.active_object)
        if root is None:
            layout.prop(settings, "model")
            if settings.model == "FILE":
                layout.prop(settings, "checkpoint")
            layout.operator("canor.rig", icon="OUTLINER_OB_EMPTY")
            return
        layout.label(text=f"Rig of {root.canor.source.name if root.canor.source else '(missing mesh)'}")
        fit = root.get("canor_fit")
        layout.label(text=f"Model: {root.canor.model}" + (f" (fit {fit:.2f})" if fit is not None else ""),
                     icon="ERROR" if fit is not None and fit < models.POOR_FIT else "NONE")
        if "canor_reading" in root:  # its transform turns it: which reading the rig kept
            layout.label(text=f"Read {root['canor_reading']}")
        scores = root.get("canor_model_scores")
        if scores:
            col = layout.column(align=True)
            col.label(text="Auto pick, rest fit × blob cover:")
            for name, score in json.loads(scores):
                col.label(text=f"  {name}: {score:.3f}", icon="CHECKMARK" if name == root.canor.model else "BLANK1")
        row = layout.row(align=True)
        row.operator("canor.reset_pose", icon="LOOP_BACK")
        row.operator("canor.remove_rig", icon="X")
        box = layout.box()
        box.prop(settings, "preview")
        box.prop(settings, "preview_resolution")
        box.operator("canor.update_preview", icon="FILE_REFRESH")
        box = layout.box()
        box.prop(settings, "bake_mode")
        if settings.bake_mode == "REMESH":
            box.prop(settings, "resolution")
        box.prop(root.canor, "cache_dir", text="Cache folder")
        if settings.busy:
            box.prop(settings, "progress", slider=True)
        box.operator("canor.bake", icon="RENDER_ANIMATION")
        row = layout.row(align=True)
        row.operator("canor.export_poses", icon="EXPORT")
        row.operator("canor.import_poses", icon="IMPORT")
        box = layout.box()
        if skeleton.armature_of(root) is None:
            box.operator("canor.convert_armature", icon="ARMATURE_DATA")
        else:
            row = box.row(align=True)
            row.operator("canor.export_rigged", icon="EXPORT")
            row.operator("canor.remove_armature", icon="X")


CLASSES = (CANOR_PT_main,)
