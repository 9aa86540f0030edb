"""A CANOR rig converted into a standard Blender armature, and its export to glTF / FBX.

One bone per used blob (``canor_core.armature``), its head at the blob's rest centre and
its axes the blob's, under a root bone that carries the rig root's motion. The rigged mesh
gets one vertex group per bone (named as the bone, "CANOR blob NN") with weights fitted to
the rig's "keep my mesh" re-posing, and an Armature modifier; the rig's Child Of constraint
and its mesh-cache modifier are switched off while the armature drives the mesh and switched
back on by ``remove_armature``. The mesh's vertices are never written.

The blob empties' animation carries over as bone keyframes on every frame of the range (the
pose each frame is read from the empties with drivers and constraints applied, exactly as a
bake reads it).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import api, cache

ROOT_BONE = "CANOR root"
ARMATURE_MODIFIER = "CANOR Armature"
FIT_SCENE_POSES = 16  # at most this many of the scene's animated frames join the sampled poses
# Shares of a conversion's progress bar at the end of re-posing the sample poses and of
# skinning the mesh (the weights' fit between them); the keying of the frames takes the rest.
REPOSE_SHARE, SKIN_SHARE = 0.8, 0.9


def bone_name(k: int) -> str:
    return f"CANOR blob {k:02d}"


def armature_of(root: bpy.types.Object) -> bpy.types.Object | None:
    """The armature converted from a rig, or None."""
    for o in bpy.data.objects:
        if o.canor.role == "ARMATURE" and o.canor.rig_root == root:
            return o
    return None


def _animated(root: bpy.types.Object, blobs: list[bpy.types.Object]) -> bool:
    return any(o.animation_data is not None and (o.animation_data.action is not None or o.animation_data.drivers)
               for o in (root, *blobs))


def _spread_frames(frames: range, n: int) -> list[int]:
    if len(frames) <= n:
        return list(frames)
    return sorted({frames[round(i * (len(frames) - 1) / (n - 1))] for i in range(n)})


def _edit_bones(obj: bpy.types.Object, build: Callable[[bpy.types.Armature], None]) -> None:
    """Run ``build`` on the armature in edit mode (the only way to make bones), then back to
    object mode (the caller has left any other mode first)."""
    with api.kept_selection() as view_layer:
        view_layer.objects.active = obj
        obj.select_set(True)
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            build(obj.data)
        finally:
            bpy.ops.object.mode_set(mode="OBJECT")


def convert_to_armature(scene: bpy.types.Scene, root: bpy.types.Object, frame_start: int | None = None,
                        frame_end: int | None = None, n_poses: int = 32, n_held_out: int = 8, seed: int = 0,
                        progress: Callable[[str], None] | None = None,
                        fraction: Callable[[float], None] | None = None) -> bpy.types.Object:
    """Convert a rig into an armature driving its mesh (see the module doc). -> the armature

    ``progress`` takes messages, ``fraction`` the share of the work done (0 to 1, rising), for
    a progress bar: the sample poses' re-posing is most of it on a large mesh.

    ``n_poses`` sampled poses (plus up to 16 of the scene's animated frames) fit the weights,
    ``n_held_out`` more measure them; the result is stored on the armature as
    ``obj["canor_fit"]`` (JSON: mean / 95th percentile / max vertex error in object units,
    fitted weights and the plain blob kernels). Nothing is changed when this fails.
    """
    from canor_core import CanorError
    from canor_core.armature import bone_frames, fit_rig_skin

    say = progress or (lambda msg: print(f"CANOR: {msg}"))
    share = fraction or (lambda done: None)
    blobs = api.blobs_of(root)
    rigger, rig = api.load_rig(root)
    source = root.canor.source
    if armature_of(root) is not None:
        raise api.RigError(f"rig '{root.name}' already has an armature; remove it first")
    view_layer = bpy.context.view_layer
    view_layer.update()  # (which objects it holds is synced lazily, e.g. after excluding a collection)
    if view_layer.objects.get(source.name) != source:
        raise api.RigError(f"mesh '{source.name}' is not in the view layer (its collection is excluded or "
                           "hidden); include it to convert")
    active = view_layer.objects.active
    if active is not None and active.mode != "OBJECT":  # edit-mode changes reach the mesh data first
        bpy.ops.object.mode_set(mode="OBJECT")
    taken = [bone_name(k) for k in range(rig.n_blobs) if bone_name(k) in source.vertex_groups]
    if ROOT_BONE in source.vertex_groups or taken:
        raise api.RigError(f"mesh '{source.name}' already has a vertex group '{(taken or [ROOT_BONE])[0]}'; "
                           "rename it (the armature's groups are named after its bones)")
    frame_start = scene.frame_start if frame_start is None else frame_start
    frame_end = scene.frame_end if frame_end is None else frame_end
    if frame_end < frame_start:
        raise api.RigError(f"frame range {frame_start}..{frame_end} is empty")
    frames = range(frame_start, frame_end + 1)
    verts, tris = api.mesh_arrays(source)
    verts = api.to_rig_space(root, verts)  # the weights are per vertex, fitted where the rig reads them

    scene_poses = []
    if _animated(root, blobs):
        scene_poses = [p for _, p in api.frame_poses(scene, root, _spread_frames(frames, FIT_SCENE_POSES))]
    try:
        fit = fit_rig_skin(rigger, rig, verts, tris, n_poses=n_poses, n_held_out=n_held_out,
                           extra_poses=scene_poses, seed=seed, progress=say,
                           on_pose=lambda done, total: share(REPOSE_SHARE * done / total))
    except CanorError as exc:
        raise api.RigError(str(exc)) from None
    rest_frames = bone_frames(rig, rigger)[0]  # (K, 4, 4), the rig's space: the armature's
    used = [k for k in range(rig.n_blobs) if fit.bones[k]]
    radii = np.exp(np.log(rig.radii()).mean(1))

    # Everything below only creates; the mesh's constraint and cache are switched off last.
    follow = api.follow_constraint(source, root)
    cache_mod = source.modifiers.get(api.CACHE_MODIFIER)
    restore = {"follow": None if follow is None else follow.enabled,
               "cache": None if cache_mod is None else [cache_mod.show_viewport, cache_mod.show_render]}
    if follow is not None:
        follow.enabled = False
    view_layer.update()
    mesh_world = source.matrix_world.copy()  # the mesh where it stands without the rig
    # The armature stands where the root stood when rigged: its space is the rig's.
    arm_world = mesh_world @ api.turn_matrix(api.rig_turn(root))
    # The root bone carries the root's motion only if the mesh followed the root (the rig's
    # Child Of, enabled); then world(t) = root(t) · inverse · mesh_world, as the constraint does.
    follow_inverse = follow.inverse_matrix.copy() if follow is not None and restore["follow"] else None
    if follow is not None:
        follow.enabled = restore["follow"]
    restore["groups"] = [bone_name(k) for k in used]

    data = bpy.data.armatures.new(f"{source.name} CANOR armature")
    obj = bpy.data.objects.new(data.name, data)
    home = next((c for c in source.users_collection if source.name in c.all_objects), scene.collection)
    home.objects.link(obj)  # beside the mesh: in the view layer, so edit mode can reach it
    obj.matrix_world = arm_world
    obj.show_in_front = True
    obj.canor.role, obj.canor.rig_id, obj.canor.rig_root = "ARMATURE", root.canor.rig_id, root

    def build(arm: bpy.types.Armature) -> None:
        top = arm.edit_bones.new(ROOT_BONE)
        top.head, top.tail, top.roll = (0.0, 0.0, 0.0), (0.0, 0.5 * rig.normalization.extent, 0.0), 0.0
        top.use_deform = False
        for k in used:
            eb = arm.edit_bones.new(bone_name(k))
            eb.head, eb.tail = (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)
            eb.matrix = Matrix(rest_frames[k].tolist())  # head at the centre, axes the blob's
            eb.length = float(radii[k])
            eb.parent = top

    try:
        _edit_bones(obj, build)
        _skin_mesh(source, obj, fit.weights, used)
        share(SKIN_SHARE)
        _key_animation(scene, root, blobs, obj, frames, rigger, rig, arm_world, follow_inverse, used,
                       lambda done: share(SKIN_SHARE + (1.0 - SKIN_SHARE) * done / len(frames)))
    except Exception:
        _undo_skin(source, restore["groups"])
        _delete_armature(obj)
        raise
    if follow is not None:
        follow.enabled = False
    if cache_mod is not None:
        cache_mod.show_viewport = cache_mod.show_render = False
    obj.canor.restore_json = root.canor.restore_json = json.dumps(restore)
    obj["canor_fit"] = json.dumps({"bones": len(used), "poses": fit.n_poses, "held_out": fit.n_held_out,
                                   "chosen": fit.chosen, "errors": fit.errors, "extent": rig.normalization.extent})
    e = fit.errors.get(fit.chosen)
    if e:
        say(f"armature of {len(used)} bones, weights: {fit.chosen}; vertex error on {fit.n_held_out} held-out "
            f"poses, mean {e['mean']:.4g}, 95th percentile {e['p95']:.4g} (object units; the blob kernels: "
            f"{fit.errors['kernel']['mean']:.4g}, {fit.errors['kernel']['p95']:.4g})")
    return obj


def _skin_mesh(source: bpy.types.Object, obj: bpy.types.Object, weights: np.ndarray, used: list[int]) -> None:
    """One vertex group per bone (its non-zero weights) and an Armature modifier, first."""
    for k in used:
        group = source.vertex_groups.new(name=bone_name(k))
        column = weights[:, k]
        for v in np.flatnonzero(column).tolist():
            group.add([v], float(column[v]), "REPLACE")
    mod = source.modifiers.new(ARMATURE_MODIFIER, "ARMATURE")
    mod.object = obj
    mod.use_vertex_groups, mod.use_bone_envelopes = True, False
    source.modifiers.move(source.modifiers.find(ARMATURE_MODIFIER), 0)


def _key_animation(scene, root, blobs, obj, frames: range, rigger, rig, arm_world: Matrix,
                   follow_inverse: Matrix | None, used: list[int],
                   keyed: Callable[[int], None] = lambda done: None) -> None:
    """Bone keyframes on every frame: the root bone takes the rig root's motion (as the Child
    Of constraint moved the mesh), each blob bone its blob's motion from rest. ``arm_world``:
    the armature's world matrix (its space is the rig's)."""
    from canor_core.armature import bone_frames

    pose_bones = obj.pose.bones
    rest = {k: np.array(obj.data.bones[bone_name(k)].matrix_local) for k in used}  # as Blender made them
    to_arm = arm_world.inverted_safe()
    previous: dict[str, object] = {}

    def key(pb, basis: Matrix, frame: int) -> None:
        pb.rotation_mode = "QUATERNION"
        pb.matrix_basis = basis
        q = pb.rotation_quaternion
        last = previous.get(pb.name)
        if last is not None and q.dot(last) < 0:  # the same rotation, no spin between keys
            pb.rotation_quaternion = -q
        previous[pb.name] = pb.rotation_quaternion.copy()
        for path in ("location", "rotation_quaternion", "scale"):
            pb.keyframe_insert(path, frame=frame, group=pb.name)

    progress = cache.Progress(f"keying '{obj.name}'", len(frames))
    with contextlib.closing(api.frame_poses(scene, root, frames)) as poses:  # puts the frame back
        for i, (f, pose) in enumerate(poses):
            key(pose_bones[ROOT_BONE], Matrix.Identity(4) if follow_inverse is None
                else to_arm @ root.matrix_world @ follow_inverse @ arm_world, f)
            rest_m, posed_m = bone_frames(rig, rigger, pose)
            motion = posed_m @ np.linalg.inv(rest_m)  # (K, 4, 4) object space
            for k in used:
                basis = np.linalg.inv(rest[k]) @ motion[k] @ rest[k]
                key(pose_bones[bone_name(k)], Matrix(basis.tolist()), f)
            progress(i + 1)
            keyed(i + 1)


def _delete_armature(obj: bpy.types.Object) -> None:
    data, action = obj.data, obj.animation_data.action if obj.animation_data else None
    bpy.data.objects.remove(obj)
    if data.users == 0:
        bpy.data.armatures.remove(data)
    if action is not None and action.users == 0:
        bpy.data.actions.remove(action)


def _undo_skin(source: bpy.types.Object, groups: list[str]) -> None:
    """Remove the Armature modifier and the vertex groups a conversion made (by name)."""
    mod = source.modifiers.get(ARMATURE_MODIFIER)
    if mod is not None:
        source.modifiers.remove(mod)
    names = set(groups)
    for group in [g for g in source.vertex_groups if g.name in names]:
        source.vertex_groups.remove(group)


def remove_armature(root: bpy.types.Object) -> None:
    """Delete the rig's armature, its vertex groups and modifier on the mesh, and switch the
    rig's constraint and mesh cache back on as they were. What the conversion changed is
    recorded on the root too, so this also cleans up after an armature deleted by hand."""
    obj = armature_of(root)
    record = root.canor.restore_json or (obj.canor.restore_json if obj is not None else "")
    if obj is None and not record:
        return
    try:
        restore = json.loads(record or "{}")
    except ValueError:
        restore = {}
    source = root.canor.source
    if source is not None:
        groups = restore.get("groups") or ([b.name for b in obj.data.bones] if obj is not None else [])
        _undo_skin(source, groups)
        follow = api.follow_constraint(source, root)
        if follow is not None and restore.get("follow") is not None:
            follow.enabled = bool(restore["follow"])
        cache_mod = source.modifiers.get(api.CACHE_MODIFIER)
        if cache_mod is not None and restore.get("cache") is not None:
            cache_mod.show_viewport, cache_mod.show_render = (bool(v) for v in restore["cache"])
    root.canor.restore_json = ""
    if obj is not None:
        _delete_armature(obj)


def export_rigged(scene: bpy.types.Scene, root: bpy.types.Object, path: str | os.PathLike,
                  frame_start: int | None = None, frame_end: int | None = None) -> Path:
    """The mesh with its armature, weights and animation, by Blender's own exporter: glTF
    binary (.glb) or FBX (.fbx), written atomically. -> the file"""
    obj = armature_of(root)
    if obj is None:
        raise api.RigError(f"rig '{root.name}' has no armature: convert it first")
    source = root.canor.source
    path = Path(bpy.path.abspath(str(path)))  # "//name.glb" is relative to the .blend
    suffix = path.suffix.lower()
    if suffix not in {".glb", ".fbx"}:
        raise api.RigError(f"export to .glb or .fbx, not '{path.suffix or path.name}'")
    if not path.parent.is_dir():
        raise api.RigError(f"folder {path.parent} does not exist")
    frame_start = scene.frame_start if frame_start is None else frame_start
    frame_end = scene.frame_end if frame_end is None else frame_end
    saved_range = scene.frame_start, scene.frame_end
    # The exporters skin a mesh that is a child of its armature; it is parented for the export
    # only, with a parent inverse that keeps its world transform and its own channels.
    parent, parent_inverse, basis = source.parent, source.matrix_parent_inverse.copy(), source.matrix_basis.copy()
    parent_type, parent_bone = source.parent_type, source.parent_bone
    bpy.context.view_layer.update()
    above = source.matrix_world @ basis.inverted_safe()  # everything above the mesh's own channels
    with api.kept_selection() as view_layer:
        try:
            for o in view_layer.objects:
                o.select_set(False)
            source.parent = obj
            source.parent_type = "OBJECT"
            source.matrix_parent_inverse = obj.matrix_world.inverted_safe() @ above
            source.matrix_basis = basis
            source.select_set(True)
            obj.select_set(True)
            view_layer.objects.active = obj
            scene.frame_start, scene.frame_end = frame_start, frame_end
            with cache.atomic_path(path) as tmp:
                if suffix == ".fbx":
                    if not hasattr(bpy.ops.export_scene, "fbx"):
                        raise api.RigError("Blender's FBX exporter is not enabled; enable 'FBX format' or export .glb")
                    result = bpy.ops.export_scene.fbx(
                        filepath=tmp, use_selection=True, add_leaf_bones=False, object_types={"ARMATURE", "MESH"},
                        bake_anim=True, bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False)
                else:
                    result = bpy.ops.export_scene.gltf(
                        filepath=tmp, export_format="GLB",
                        use_selection=True, export_skins=True, export_animations=True,
                        export_animation_mode="ACTIVE_ACTIONS",  # the rig's keys, not every action in the file
                        export_frame_range=True, export_apply=False, export_yup=True)
                if "FINISHED" not in result or not os.path.getsize(tmp):
                    raise api.RigError(f"Blender's exporter failed for {path}")
        finally:
            source.parent = parent
            source.parent_type, source.parent_bone = parent_type, parent_bone
            source.matrix_parent_inverse = parent_inverse
            source.matrix_basis = basis
            scene.frame_start, scene.frame_end = saved_range
    return path
