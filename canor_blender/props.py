"""What the add-on stores in the .blend: one property group on objects, one on scenes.

(No ``from __future__ import annotations`` here: Blender reads the property annotations
as objects when registering.)"""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatVectorProperty, IntProperty, PointerProperty, StringProperty

from . import models

PREVIEW_RESOLUTION = 48  # the live preview's default marching-cubes resolution

ROLES = [("NONE", "None", ""), ("ROOT", "Rig root", "the root empty of a CANOR rig"),
         ("BLOB", "Blob", "one blob of a CANOR rig"), ("REMESH", "Neural remesh", "a rig's decoded mesh"),
         ("PREVIEW", "Preview", "a rig's live preview mesh"),
         ("ARMATURE", "Armature", "a standard armature converted from a CANOR rig")]


class CanorObject(bpy.types.PropertyGroup):
    """Per object. A rig root holds the rig (JSON: blobs, samples, normalization) and the
    model it came from, so a saved .blend bakes again with nothing else."""

    role: EnumProperty(items=ROLES, default="NONE")
    rig_id: StringProperty(description="unique id of the rig this object belongs to")
    # Root only.
    source: PointerProperty(type=bpy.types.Object, description="the rigged mesh object")
    model: StringProperty(description="bundled model name or checkpoint path")
    rig_json: StringProperty(description="the encoded rig (canor_core.Rig.to_dict)")
    cache_dir: StringProperty(subtype="DIR_PATH", description="folder for cache files (default: next to the .blend)")
    # The mesh's parent and its link, which the root takes while the mesh is rigged (JSON; empty if none).
    parent: PointerProperty(type=bpy.types.Object, description="the rigged mesh's parent")
    parent_json: StringProperty()
    # Rig space = this turn (3 × 3, row-major; a signed axis permutation) · the mesh's object
    # space: the mesh's world orientation when it was rigged (api.upright_turn). Rigs saved
    # before it existed read the identity, as they were made.
    rig_turn: FloatVectorProperty(size=9, default=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    # Blob only.
    blob_index: IntProperty(default=-1)
    rest_location: FloatVectorProperty(size=3)
    rest_rotation: FloatVectorProperty(size=4, default=(1.0, 0.0, 0.0, 0.0))
    rest_scale: FloatVectorProperty(size=3, default=(1.0, 1.0, 1.0))
    # Armature: the rig it was converted from. Armature and rig root: what the conversion made
    # and switched off on the mesh (JSON), so that removing the armature puts it back.
    rig_root: PointerProperty(type=bpy.types.Object, description="the CANOR rig this armature was converted from")
    restore_json: StringProperty()


def _model_items(self, context):
    names = models.bundled_names()
    auto = [(models.AUTO, "Auto", "the bundled model whose decoded rest pose reproduces the mesh best "
             "(each model is tried: about a second or two each)")] if len(names) > 1 else []
    items = auto + [(name, name, f"the bundled {name} model") for name in names]
    return items + [("FILE", "Checkpoint file...", "a CANOR checkpoint (.safetensors) of your own")]


class CanorScene(bpy.types.PropertyGroup):
    """Per scene: the panel's settings."""

    model: EnumProperty(name="Model", items=_model_items, description="category model used to rig")
    checkpoint: StringProperty(name="Checkpoint", subtype="FILE_PATH", description="a .safetensors CANOR checkpoint")
    bake_mode: EnumProperty(
        name="Mode", default="KEEP",
        items=[("KEEP", "Keep my mesh", "re-pose your mesh vertex by vertex (PC2 + Mesh Cache modifier)"),
               ("REMESH", "Neural remesh", "the decoded marching-cubes mesh (Alembic + Mesh Sequence Cache)")])
    resolution: IntProperty(name="Resolution", default=128, min=16, max=512,
                            description="marching-cubes resolution of a neural remesh")
    preview: BoolProperty(name="Live preview", default=False,
                          description="re-decode a low-resolution preview when the frame or an empty changes")
    preview_resolution: IntProperty(name="Preview resolution", default=PREVIEW_RESOLUTION, min=16, max=128)
    progress: IntProperty(name="Progress", subtype="PERCENTAGE", min=0, max=100)
    busy: BoolProperty(default=False)


CLASSES = (CanorObject, CanorScene)


def attach() -> None:
    bpy.types.Object.canor = PointerProperty(type=CanorObject)
    bpy.types.Scene.canor = PointerProperty(type=CanorScene)


def detach() -> None:
    del bpy.types.Scene.canor
    del bpy.types.Object.canor
