"""The add-on's Python API: everything an operator does, callable from scripts (``import bpy``).

Operators read their settings and call these; the CLI command calls them too, so the UI, a
script and ``blender -c canor_repose`` give the same result. Errors meant for the user are
``RigError`` with a one-line message.

A rig is a root empty placed like the mesh object, with one child empty per blob. An
empty's transform relative to the root is the blob's pose in the rig's space: the mesh's object
space turned by the rig's turn (``rig_turn``; ``upright_turn``: a quarter turn standing up a mesh
whose object transform holds an axis conversion, as an OBJ import's does; the identity for most
meshes). An empty's scale is the blob's radii relative to their
geometric mean (the ellipsoid shown), so scaling an empty resizes that part.
"""

from __future__ import annotations

import colorsys
import contextlib
import json
import math
import os
import uuid
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import NamedTuple

import bpy
import numpy as np
from mathutils import Matrix, Quaternion, Vector

from . import cache, models

POSES_FORMAT = "canor-poses"
POSES_VERSION = 1
CACHE_MODIFIER = "CANOR Mesh Cache"
FOLLOW_CONSTRAINT = "CANOR follow rig"


class RigError(Exception):
    """A problem the user can fix, with a one-line message."""


# ---------------------------------------------------------------- reading Blender data


def mesh_arrays(obj: bpy.types.Object) -> tuple[np.ndarray, np.ndarray]:
    """The object's own mesh (no modifiers, no shape keys: its basis), object space; in Edit
    Mode, as edited so far. -> vertices (V, 3), triangles (F, 3)"""
    if obj is None or obj.type != "MESH":
        raise RigError("select a mesh object to rig")
    if obj.mode == "EDIT":  # the edit mesh is written to the mesh data only on leaving Edit Mode
        obj.update_from_editmode()
    if len(obj.data.vertices) == 0 or len(obj.data.polygons) == 0:
        raise RigError(f"mesh '{obj.name}' has no faces to rig")
    return mesh_data(obj.data)


def upright_turn(world: Matrix) -> np.ndarray:
    """The upright turn for a mesh placed by ``world`` (its world matrix): the quarter turn U (3, 3)
    that takes the object's axis pointing most nearly up in the world to Z (the identity when
    that is the object's own Z, as for most meshes). ``rig_object`` reads the mesh as
    U · (object-space vertices), upright as the models were trained, unless the model fits it
    better as modelled (the identity: a mesh laid down by its transform for a shot). Blender's
    OBJ importer (and FBX files from Y-up tools) leave the vertices as written and stand the
    object up by its transform: read in object space, such a character lies on its back and
    every model fits it worse. Only the up axis is read, so a mesh turned about Z for a shot is
    rigged as before; a signed axis permutation, so that the root (the mesh's world matrix
    times Uᵀ) stays a plain location, rotation and scale."""
    m = np.array(world.to_3x3(), np.float64)  # column j: the object's axis j in the world
    norms = np.linalg.norm(m, axis=0)
    if not (np.all(np.isfinite(m)) and norms.min() > 1e-12):
        return np.eye(3)
    up = m[2] / norms  # how far up each object axis points
    j = int(np.argmax(np.abs(up)))
    a = np.zeros(3)
    a[j] = 1.0 if up[j] >= 0 else -1.0  # the object axis that is up
    if j == 2:
        return np.eye(3) if a[2] > 0 else np.diag([1.0, -1.0, -1.0])  # upside down: half a turn about X
    k = np.cross(a, [0.0, 0.0, 1.0])  # a quarter turn about k takes a to Z: I + K + K²
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + K + K @ K


def check_turn(turn) -> np.ndarray:
    """A rig's turn as given (a poses file's "turn"): a 3 × 3 signed axis permutation, a
    rotation; RigError otherwise. -> (3, 3) float64"""
    try:
        m = np.asarray(turn, np.float64)
    except (TypeError, ValueError):
        m = None
    if (m is None or m.shape != (3, 3) or not np.all(np.isin(m, (-1.0, 0.0, 1.0)))
            or not np.array_equal(np.abs(m).sum(0), np.ones(3)) or round(float(np.linalg.det(m))) != 1):
        raise RigError(f"a rig's turn must be a 3 x 3 signed axis permutation (a rotation); got {turn!r}")
    return m


def rig_turn(root: bpy.types.Object) -> np.ndarray:
    """The rig's turn U (3, 3): rig space = U · the mesh's object space (``upright_turn``)."""
    return np.array(root.canor.rig_turn, np.float64).reshape(3, 3)


def turn_matrix(turn: np.ndarray) -> Matrix:
    """Uᵀ as a 4 × 4 matrix: rig space -> the mesh's object space."""
    m = Matrix.Identity(4)
    for i in range(3):
        for j in range(3):
            m[i][j] = float(turn[j, i])
    return m


def to_rig_space(root: bpy.types.Object, vertices: np.ndarray) -> np.ndarray:
    """The mesh's object-space vertices (V, 3) in the rig's space."""
    return np.asarray(vertices, np.float64) @ rig_turn(root).T


def to_object_space(root: bpy.types.Object, vertices: np.ndarray) -> np.ndarray:
    """Rig-space vertices (V, 3) in the mesh's object space (what its Mesh Cache plays)."""
    return np.asarray(vertices, np.float64) @ rig_turn(root)


def deforming_armatures(obj: bpy.types.Object) -> list[str]:
    """What deforms the object by an armature: its enabled Armature modifiers (a skinned glTF
    or FBX import has one) and an Armature-type parent. CANOR rigs the mesh's own rest shape,
    and its bake would be deformed by them again. -> descriptions, empty if none"""
    found = [f"Armature modifier '{m.name}'" for m in obj.modifiers
             if m.type == "ARMATURE" and m.object is not None and (m.show_viewport or m.show_render)]
    if obj.parent is not None and obj.parent.type == "ARMATURE" and obj.parent_type == "ARMATURE":
        found.append(f"armature parent '{obj.parent.name}'")
    return found


def mesh_data(me: bpy.types.Mesh) -> tuple[np.ndarray, np.ndarray]:
    """A mesh datablock's vertices and triangles. -> (V, 3) float64, (F, 3) int32"""
    verts = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", verts)
    me.calc_loop_triangles()
    tris = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", tris)
    return verts.reshape(-1, 3).astype(np.float64), tris.reshape(-1, 3)


def fill_mesh(me: bpy.types.Mesh, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Replace a mesh datablock's geometry. Shapes: vertices (V, 3), faces (F, 3)"""
    me.clear_geometry()
    me.from_pydata(np.asarray(vertices).tolist(), [], np.asarray(faces).tolist())
    me.update()


def new_mesh_object(collection: bpy.types.Collection, name: str, vertices: np.ndarray,
                    faces: np.ndarray) -> bpy.types.Object:
    """A new mesh object from arrays, linked into ``collection``."""
    me = bpy.data.meshes.new(name)
    fill_mesh(me, vertices, faces)
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    return obj


def rig_of(obj: bpy.types.Object | None) -> bpy.types.Object | None:
    """The root of the rig an object belongs to (the root, a blob, the mesh, its remesh or armature)."""
    if obj is None:
        return None
    props = obj.canor
    if props.role == "ROOT":
        return obj
    if props.role in {"BLOB", "REMESH", "PREVIEW"}:
        return obj.parent if obj.parent is not None and obj.parent.canor.role == "ROOT" else None
    if props.role == "ARMATURE":
        return props.rig_root if props.rig_root is not None and props.rig_root.canor.role == "ROOT" else None
    for o in bpy.data.objects:
        if o.canor.role == "ROOT" and o.canor.source == obj:
            return o
    return None


def blobs_of(root: bpy.types.Object) -> list[bpy.types.Object]:
    """The rig's blob empties in blob order; RigError if the rig is incomplete."""
    found = {o.canor.blob_index: o for o in root.children if o.canor.role == "BLOB"}
    n = len(_rig_dict(root)["blobs"]["x"][0])
    missing = [k for k in range(n) if k not in found]
    if missing:
        raise RigError(f"rig '{root.name}' is incomplete: blob empty {missing[0]} of {n} was deleted; "
                       "undo, or remove the rig and rig the mesh again")
    if root.canor.source is None:
        raise RigError(f"rig '{root.name}' has lost its mesh object; remove the rig")
    return [found[k] for k in range(n)]


def _rig_dict(root: bpy.types.Object) -> dict:
    """The rig document stored on the root; RigError if it was lost or damaged."""
    try:
        doc = json.loads(root.canor.rig_json)
        doc["blobs"]["x"][0]
        return doc
    except (ValueError, KeyError, TypeError, IndexError):
        raise RigError(f"rig '{root.name}' has lost its data; remove it and rig the mesh again") from None


def load_rig(root: bpy.types.Object):
    """-> (rigger, canor_core.Rig) of a rig root."""
    from canor_core import CanorError, Rig

    doc = _rig_dict(root)
    try:
        rigger = models.get_rigger(_model_path(root.canor.model))
        rig = Rig.from_dict(doc)
    except CanorError as exc:
        raise RigError(str(exc)) from None
    if rig.model_id != rigger.model_id:
        raise RigError(f"rig '{root.name}' was made by another model than '{root.canor.model}' "
                       "(the checkpoint changed); remove the rig and rig the mesh again")
    return rigger, rig


def _finite_matrix(m) -> bool:
    return all(math.isfinite(v) for row in m for v in row)


def _world_matrix(b: bpy.types.Object) -> Matrix:
    """The object's world matrix; when its own scale is zero on an axis (the matrix has lost
    its rotation there), rebuilt from its transform channels with that axis at 1e-6, so the
    rotation stays the empty's (constraints are not re-applied in that case)."""
    if not all(math.isfinite(v) for v in b.scale) or min(abs(v) for v in b.scale) >= 1e-6:
        return b.matrix_world  # (a NaN scale must reach the finiteness check as it is)
    if b.rotation_mode == "QUATERNION":
        q = b.rotation_quaternion.normalized()
    elif b.rotation_mode == "AXIS_ANGLE":
        q = Quaternion(b.rotation_axis_angle[1:], b.rotation_axis_angle[0])
    else:
        q = b.rotation_euler.to_quaternion()
    safe = Vector([v if abs(v) >= 1e-6 else 1e-6 for v in b.scale])
    basis = Matrix.LocRotScale(b.location, q, safe)
    parent = b.parent.matrix_world @ b.matrix_parent_inverse if b.parent else Matrix.Identity(4)
    return parent @ basis


def read_pose(root: bpy.types.Object, blobs: list[bpy.types.Object] | None = None, update: bool = True):
    """The blobs' current transforms relative to the root, as a ``canor_core.Pose``
    (object space of the mesh), with drivers and constraints applied. Call
    ``scene.frame_set`` first for another frame."""
    from canor_core import Pose

    blobs = blobs_of(root) if blobs is None else blobs
    if update:
        bpy.context.view_layer.update()  # matrix_world of edited objects is stale until then
    if not _finite_matrix(root.matrix_world):
        raise RigError(f"rig root '{root.name}' has a non-finite transform; fix it before baking")
    to_root = root.matrix_world.inverted_safe()
    loc, rot, scale = [], [], []
    for b in blobs:
        m = to_root @ _world_matrix(b)
        if not _finite_matrix(m):
            raise RigError(f"empty '{b.name}' has a non-finite transform (a driver or constraint gave NaN "
                           "or infinity); fix it before baking")
        # The empty's own mirror is undone before decomposing, so the rotation is the empty's
        # (decompose would fold a mirror into a 180° turn and flip the part over); the rig
        # reads a mirror as the unmirrored size (canor_core.Pose.effective_scale).
        m = m @ Matrix.Diagonal((*(-1.0 if v < 0 else 1.0 for v in b.scale), 1.0))
        t, q, s = m.decompose()  # a parent's shear is dropped: the nearest location/rotation/scale
        loc.append(tuple(t))
        rot.append(tuple(q))  # (w, x, y, z)
        scale.append(tuple(si / max(r, 1e-12) for si, r in zip(s, b.canor.rest_scale, strict=True)))
    return Pose(np.array(loc), np.array(rot), np.array(scale))


# ---------------------------------------------------------------- rigging


def _model_path(ref: str) -> str:
    return bpy.path.abspath(ref) if ref.startswith("//") else ref


def _blob_color(k: int) -> tuple[float, float, float, float]:
    r, g, b = colorsys.hsv_to_rgb((k * 0.618034) % 1.0, 0.75, 0.95)  # golden-angle hues
    return (r, g, b, 1.0)


def rig_object(obj: bpy.types.Object, model: str, seed: int = 0,
               collection: bpy.types.Collection | None = None, turn: np.ndarray | None = None) -> bpy.types.Object:
    """Rig a mesh object: encode it and build the root and blob empties. The mesh's data is
    not touched; the object gets a Child Of constraint so it follows the root, and the root
    takes its place under its parent if it has one (``_take_parent``, which says where it cannot;
    ``remove_rig`` gives it back). ``model``
    ``"AUTO"``: the bundled model whose decoded rest pose reproduces the mesh best
    (``models.rank_models``; every score is kept on the root, ``root["canor_model_scores"]``).
    The rig's fit to the mesh is kept as ``root["canor_fit"]`` (``models.fit_score``; below
    ``models.POOR_FIT`` no model reads the mesh, e.g. a flat plane). ``turn``: the rig's turn
    (``rig_turn``) to rig with, instead of choosing between the mesh upright and as modelled (the
    batch command takes the turn of the rig its poses were exported from). -> the root"""
    from canor_core import CanorError

    if not isinstance(model, str) or not model:
        raise RigError(f"model must be a bundled model's name, a checkpoint file or {models.AUTO!r}; "
                       f"got {model!r}")
    verts, tris = mesh_arrays(obj)
    if rig_of(obj) is not None:
        raise RigError(f"'{obj.name}' already has a CANOR rig; remove it first")
    armatures = deforming_armatures(obj)
    if armatures:
        fix = ("remove the Armature modifier (or apply it, to rig the shape as posed)"
               if any(a.startswith("Armature modifier") for a in armatures) else "")
        if any(a.startswith("armature parent") for a in armatures):
            fix += (" and " if fix else "") + "clear the armature parent (Alt P, keep transform)"
        raise RigError(f"'{obj.name}' is deformed by its {' and '.join(armatures)}: CANOR rigs the mesh's "
                       f"rest shape, and the armature would deform the bake again; {fix} first")
    bpy.context.view_layer.update()  # the world matrices of objects a script just moved
    world = obj.matrix_world.copy()
    # Upright in the world, and (where that turns it) as modelled, in its object space: the
    # reading the model fits better is rigged (a mesh laid down by its transform for a shot).
    turns = [upright_turn(world)] if turn is None else [check_turn(turn)]
    if not np.array_equal(turns[0], np.eye(3)) and turn is None:
        turns.append(np.eye(3))
    if model == models.AUTO and not models.bundled_names():
        raise RigError("no bundled model is installed to choose from; pick a checkpoint file")

    def reading(turn: np.ndarray, name: str) -> tuple:  # -> (turn, model, scores, rigger, rig, fit)
        v = np.asarray(verts, np.float64) @ turn.T  # the rig's space
        scores = models.rank_models(v, tris, seed=seed) if name == models.AUTO else None
        name = scores[0][0] if scores is not None else name
        rigger = models.get_rigger(_model_path(name))
        rig = rigger.rig((v, tris), seed=seed)
        fit = scores[0][1] if scores is not None else models.rest_fit(v, tris, rigger, rig, seed=seed)
        return turn, name, scores, rigger, rig, fit

    try:
        best = reading(turns[0], model)
        if len(turns) > 1:  # (Auto ranks every model both ways: a mesh read lying may pick a wrong one)
            other = reading(turns[1], model)
            if other[-1] > best[-1]:
                best = other
    except CanorError as exc:
        raise RigError(str(exc)) from None
    turn, model, scores, rigger, rig, fit = best
    collection = collection or (obj.users_collection[0] if obj.users_collection else bpy.context.scene.collection)

    root = bpy.data.objects.new(f"{obj.name} CANOR rig", None)
    root.empty_display_type = "PLAIN_AXES"
    root.empty_display_size = 0.25 * rig.normalization.extent
    collection.objects.link(root)
    to_object = turn_matrix(turn)
    root.matrix_world = world @ to_object
    p = root.canor
    p.role, p.rig_id, p.source, p.model = "ROOT", uuid.uuid4().hex[:10], obj, model
    p.rig_turn = turn.reshape(-1).tolist()
    p.rig_json = json.dumps(rig.to_dict())
    if scores is not None:
        root["canor_model_scores"] = json.dumps([[name, round(score, 4)] for name, score in scores])
    root["canor_fit"] = round(float(fit), 4)
    if len(turns) > 1:  # where the two readings differ, which one was kept (the panel says it)
        root["canor_reading"] = "upright" if turn is turns[0] else "as modelled"
        print(f"[canor] '{obj.name}': rigged {root['canor_reading']} (its transform turns it; the model fits it "
              "better so)")

    rest = rig.rest_pose()
    radii = rig.radii()
    for k in range(rig.n_blobs):
        blob = bpy.data.objects.new(f"{obj.name} blob {k:02d}", None)
        blob.empty_display_type = "SPHERE"
        size = float(np.exp(np.log(radii[k]).mean()))  # geometric mean radius
        blob.empty_display_size = size
        blob.color = _blob_color(k)
        blob.rotation_mode = "QUATERNION"
        collection.objects.link(blob)
        blob.parent = root  # parent inverse stays identity: local = relative to the root
        b = blob.canor
        b.role, b.rig_id, b.blob_index = "BLOB", p.rig_id, k
        b.rest_location = rest.location[k]
        b.rest_rotation = rest.rotation[k]
        b.rest_scale = radii[k] / size
    reset_pose(root)

    # A copy of a rigged mesh (Shift D) carries its original's constraint and cache: it would
    # follow both rigs, and play the original's bake until its own.
    for con in _follow_constraints(obj):
        obj.constraints.remove(con)
    _remove_cache_modifier(obj)
    _take_parent(obj, root, world, to_object)
    follow = obj.constraints.new("CHILD_OF")
    follow.name = FOLLOW_CONSTRAINT
    follow.target = root
    # the root's own world matrix: the mesh's (turned) under the same parent, else without what
    # an object's location, rotation and scale cannot hold (shear)
    placed = world @ to_object if root.parent is not None else Matrix.LocRotScale(*(world @ to_object).decompose())
    follow.inverse_matrix = placed.inverted_safe()
    return root


_PARENT_LINK = ("parent_type", "parent_bone")


def _take_parent(obj: bpy.types.Object, root: bpy.types.Object, world: Matrix, to_object: Matrix) -> None:
    """The root takes the mesh's place under its parent, if it has one, and the mesh follows the
    parent through the root: the rig moves with whatever moved the mesh, and the mesh, which the
    rig's Child Of constraint carries with the root, is not carried by its parent a second time.
    The link is kept (``parent_json``, ``parent``) and given back by ``remove_rig``. ``world``:
    the mesh's world matrix (the depsgraph's, current).

    Where the mesh's own transform could not stand for its world matrix once unparented, the mesh
    keeps its parent and the root stays unparented, as it is placed (the rig then does not follow
    the parent; said on the console): a parent of another kind than an object or a bone (a
    lattice, a path, vertices), a transform that is keyframed or driven (its keys are relative to
    the parent), and a world matrix with shear (a non-uniform scale above a turn)."""
    parent = obj.parent
    if parent is None:
        return
    why = _kept_parent(obj)
    if why:
        print(f"[canor] '{obj.name}' keeps its parent '{parent.name}' ({why}): move it by the rig's root, "
              "or the empties stay behind")
        return
    link = {name: getattr(obj, name) for name in _PARENT_LINK}
    link["inverse"] = [list(row) for row in obj.matrix_parent_inverse]
    link["basis"] = [list(row) for row in obj.matrix_basis]
    obj.parent = None
    obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.matrix_world = world
    root.parent = parent
    for name in _PARENT_LINK:
        setattr(root, name, link[name])
    root.matrix_parent_inverse, root.matrix_basis = Matrix(link["inverse"]), Matrix(link["basis"]) @ to_object
    root.canor.parent_json = json.dumps(link)
    root.canor.parent = parent


def _kept_parent(obj: bpy.types.Object) -> str:
    """Why a parented mesh keeps its parent under the rig (``_take_parent``), or ""."""
    if obj.parent_type not in {"OBJECT", "BONE"}:
        return f"a {obj.parent_type.lower()} parent"
    anim = obj.animation_data
    if anim is not None:
        from bpy_extras.anim_utils import action_get_channelbag_for_slot

        bag = action_get_channelbag_for_slot(anim.action, anim.action_slot) if anim.action is not None else None
        paths = [c.data_path for c in (bag.fcurves if bag is not None else [])] + [d.data_path for d in anim.drivers]
        if any(p.startswith(("location", "rotation_", "scale", "delta_")) for p in paths):
            return "its transform is animated"
    world = np.asarray(obj.matrix_world)
    kept = np.asarray(Matrix.LocRotScale(*obj.matrix_world.decompose()))
    if not np.allclose(kept, world, rtol=0.0, atol=1e-5 * max(1.0, float(np.abs(world).max()))):
        return "it is sheared by a non-uniform scale above a turn"
    return ""


def _give_parent_back(root: bpy.types.Object, obj: bpy.types.Object) -> None:
    """Undo ``_take_parent``: the mesh back under its parent, with its own link as it was. If the
    user has since taken the root off that parent, the mesh stays where it stands, unparented."""
    parent = root.canor.parent
    if not root.canor.parent_json or parent is None or root.parent != parent:
        return
    link = json.loads(root.canor.parent_json)
    obj.parent = parent
    for name in _PARENT_LINK:
        setattr(obj, name, link[name])
    obj.matrix_parent_inverse, obj.matrix_basis = Matrix(link["inverse"]), Matrix(link["basis"])


def _remove_cache_modifier(obj: bpy.types.Object) -> None:
    """Remove the rig's Mesh Cache modifier (found by its name, which is unique on an object)."""
    mod = obj.modifiers.get(CACHE_MODIFIER)
    if mod is not None:
        obj.modifiers.remove(mod)


def _follow_constraints(obj: bpy.types.Object, root: bpy.types.Object | None = None) -> list:
    """The object's Child Of constraints that a rig made (its name, or Blender's copy of it:
    "CANOR follow rig.001"); with ``root``, only those following that rig or no rig at all."""
    ours = [c for c in obj.constraints if c.type == "CHILD_OF"
            and (c.name == FOLLOW_CONSTRAINT or c.name.startswith(FOLLOW_CONSTRAINT + "."))]
    return ours if root is None else [c for c in ours if c.target in (root, None)]


def follow_constraint(obj: bpy.types.Object, root: bpy.types.Object):
    """The Child Of constraint by which ``obj`` follows the rig ``root`` (None if it has none)."""
    return next(iter(_follow_constraints(obj, root)), None)


def reset_pose(root: bpy.types.Object) -> None:
    """Every blob empty back to its encoded rest transform (keyframes are left alone)."""
    for b in blobs_of(root):
        c = b.canor
        b.matrix_basis = Matrix.LocRotScale(Vector(c.rest_location), Quaternion(c.rest_rotation),
                                            Vector(c.rest_scale))


def set_pose(root: bpy.types.Object, pose, frame: int | None = None) -> None:
    """Put a ``canor_core.Pose`` on the empties; with a frame, also keyframe them there."""
    blobs = blobs_of(root)
    if pose.n_blobs != len(blobs):
        raise RigError(f"the pose has {pose.n_blobs} blobs, rig '{root.name}' has {len(blobs)}")
    for k, b in enumerate(blobs):
        scale = Vector(s * r for s, r in zip(pose.scale[k], b.canor.rest_scale, strict=True))
        b.matrix_basis = Matrix.LocRotScale(Vector(pose.location[k]), Quaternion(pose.rotation[k]), scale)
        if frame is not None:
            for path in ("location", "rotation_quaternion", "scale"):
                b.keyframe_insert(path, frame=frame)


def remove_rig(root: bpy.types.Object) -> None:
    """Delete the rig, its armature, cache modifier, constraint and remesh object; the mesh object is
    left exactly as before rigging. Cache files on disk are kept (they may be in use)."""
    from .skeleton import remove_armature

    remove_armature(root)
    source = root.canor.source
    if source is not None:
        _remove_cache_modifier(source)
        for con in _follow_constraints(source, root):
            source.constraints.remove(con)
        _give_parent_back(root, source)
    for child in list(root.children):
        data = child.data
        bpy.data.objects.remove(child)
        if isinstance(data, bpy.types.Mesh) and data.users == 0:
            bpy.data.meshes.remove(data)
    bpy.data.objects.remove(root)


# ---------------------------------------------------------------- poses files


def frame_poses(scene: bpy.types.Scene, root: bpy.types.Object, frames: range) -> Iterator[tuple[int, object]]:
    """(frame, Pose) for each frame, the scene set to that frame; restores the current frame."""
    blobs = blobs_of(root)
    current = scene.frame_current
    try:
        for f in frames:
            scene.frame_set(f)
            yield f, read_pose(root, blobs, update=False)
    finally:
        scene.frame_set(current)


def export_poses(scene: bpy.types.Scene, root: bpy.types.Object, path: str | os.PathLike,
                 frames: range | None = None) -> Path:
    """Write the rig's poses per frame as JSON (the CLI's --poses format)."""
    frames = frames or range(scene.frame_start, scene.frame_end + 1)
    rig, blobs = _rig_dict(root), blobs_of(root)
    doc = {"format": POSES_FORMAT, "version": POSES_VERSION, "model": root.canor.model,
           "model_id": rig["model_id"], "n_blobs": len(blobs), "seed": rig.get("seed", 0),
           "rest": [list(b.canor.rest_location) for b in blobs],
           "turn": rig_turn(root).astype(int).tolist(),  # rig space = turn · the mesh's object space
           "frames": [{"frame": f, "pose": pose.to_dict()} for f, pose in frame_poses(scene, root, frames)]}
    with cache.atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(doc, indent=1))
    return Path(path)


def read_poses(path: str | os.PathLike, root: bpy.types.Object | None = None) -> list[tuple[int, object]]:
    """Parse a poses file -> [(frame, Pose)]; RigError naming the problem. With ``root``, the
    file must also be one exported from a rig of that model and mesh (``check_poses_fit``)."""
    from canor_core import InputError, Pose

    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RigError(f"poses file not found: {path}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RigError(f"poses file {path} is not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != POSES_FORMAT:
        raise RigError(f"{path} is not a CANOR poses file (no \"format\": \"{POSES_FORMAT}\")")
    if doc.get("version", 0) > POSES_VERSION:
        raise RigError(f"{path} has poses format {doc['version']}, newer than this add-on")
    try:
        out = [(int(item["frame"]), Pose.from_dict(item["pose"])) for item in doc["frames"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise RigError(f"{path}: malformed frame entry ({exc})") from None
    except InputError as exc:
        raise RigError(f"{path}: {exc}") from None
    if not out:
        raise RigError(f"{path} has no frames")
    if root is not None:
        check_poses_fit(path, doc, root)
    return out


# A poses file applies to the rig it came from: blob k of one model (or of one mesh's rig) is
# not blob k of another, and a pose holds object-space places. Rest blob centres that moved by
# more than this share of the mesh's extent mean another mesh (re-rigging one mesh with its
# model and seed moves them by rounding only).
POSES_REST_TOLERANCE = 0.02


def poses_turn(path: str | os.PathLike) -> np.ndarray:
    """The turn of the rig a poses file was exported from (its "turn"; a file written before
    rigs had one: the identity, as those rigs were). Read after ``read_poses`` has checked it."""
    doc = json.loads(Path(path).read_text())
    try:
        return check_turn(doc.get("turn", np.eye(3).tolist()))
    except RigError as exc:
        raise RigError(f"{path}: {exc}") from None


def check_poses_fit(path: str | os.PathLike, doc: dict, root: bpy.types.Object) -> None:
    """RigError unless the poses document ``doc`` (read from ``path``) was exported from a rig
    of the same model (its ``model_id``) and, where the file records them, the same rest blobs."""
    rig = _rig_dict(root)
    made_with = doc.get("model_id")
    if made_with is not None and made_with != rig["model_id"]:
        raise RigError(f"{path} was exported from a rig of another model ('{doc.get('model', '?')}', "
                       f"{made_with}) than rig '{root.name}' ('{root.canor.model}', {rig['model_id']}); "
                       "rig the mesh with the model the poses were made with")
    if "seed" in doc and doc["seed"] != rig.get("seed", 0):
        raise RigError(f"{path} was exported from a rig made with seed {doc['seed']}, rig '{root.name}' with "
                       f"seed {rig.get('seed', 0)}: its blobs differ; rig the mesh with seed {doc['seed']}")
    rest = doc.get("rest")
    if rest is not None:
        blobs = blobs_of(root)
        try:
            rest = np.asarray(rest, np.float64)
        except (TypeError, ValueError):
            rest = None
        if rest is not None and rest.ndim == 2 and rest.shape[1] == 3 and len(rest) != len(blobs):
            raise RigError(f"{path} has the rest centres of {len(rest)} blobs, rig '{root.name}' has {len(blobs)}: "
                           "the poses were made for another rig")
        if rest is None or rest.shape != (len(blobs), 3):
            raise RigError(f"{path}: \"rest\" is not the rest centres of {len(blobs)} blobs, one [x, y, z] "
                           f"each, as rig '{root.name}' has")
        here = np.array([b.canor.rest_location for b in blobs], np.float64)
        extent = float(rig.get("normalization", {}).get("extent", 1.0))
        moved = float(np.abs(here - rest).max()) / max(extent, 1e-12)
        if not moved <= POSES_REST_TOLERANCE:
            raise RigError(f"{path} was exported from a rig of another mesh (or of this one read with other "
                           f"axes: the batch command reads an .obj Y-up and a .ply or .stl Z-up, as Blender's "
                           f"importers do; give a file's up axis with --up): its rest blob centres "
                           f"differ from those of rig '{root.name}' by up to {moved:.0%} of the mesh's size")


# ---------------------------------------------------------------- baking


def cache_folder(root: bpy.types.Object) -> Path:
    if root.canor.cache_dir:
        return Path(bpy.path.abspath(root.canor.cache_dir))
    if not bpy.data.filepath:
        raise RigError("save the .blend file first (caches go next to it), or choose a cache folder")
    return Path(bpy.path.abspath("//"))


def cache_file(root: bpy.types.Object, mode: str) -> Path:
    """The rig's cache for a bake mode: PC2 (KEEP) or Alembic (REMESH)."""
    stem = Path(bpy.data.filepath).stem if bpy.data.filepath else "untitled"
    kind = "pc2" if mode == "KEEP" else "abc"
    return cache.cache_path(cache_folder(root), stem, root.canor.source.name, root.canor.rig_id, kind)


def _blend_path(path: Path) -> str:
    """Relative to the .blend when it is saved (a moved project keeps working)."""
    if bpy.data.filepath:
        try:
            return bpy.path.relpath(str(path))
        except ValueError:  # another drive on Windows
            pass
    return str(path)


class BakeStep(NamedTuple):
    """Where a bake stands (``bake_steps`` yields one after each frame): ``done`` of ``total``
    frames of its ``phase``, ``FRAMES`` (tracked, or decoded and meshed) or, first in a neural
    remesh, ``FITTING`` (each frame's decoded shape measured for the one lattice they share).
    ``share``: how much of the whole bake is done, every phase counted (0 to 1, never going back:
    what a progress bar shows; each phase's frames weigh alike)."""
    phase: str
    done: int
    total: int
    share: float


FRAMES, FITTING = "frames", "fitting the lattice"


@contextlib.contextmanager
def _at_frame(scene: bpy.types.Scene, frame: int) -> Iterator[None]:
    """Set the scene to ``frame``; an error in the block becomes one line naming it."""
    from canor_core import InputError

    scene.frame_set(frame)
    try:
        yield
    except (RigError, InputError) as exc:
        raise RigError(f"frame {frame}: {exc}") from None


def bake_steps(scene: bpy.types.Scene, root: bpy.types.Object, frame_start: int, frame_end: int,
               mode: str = "KEEP", resolution: int = 128) -> Generator[BakeStep, None, list[str]]:
    """The bake as a generator: yields a ``BakeStep`` after each frame, then writes the cache
    atomically and wires it up, and returns its warnings (``StopIteration.value``: lines for the
    user, e.g. the frames of a neural remesh that decoded no surface and are baked empty).
    Closing it early writes nothing (cancel); an error (one line naming the frame) leaves the
    previous cache as it was.

    A neural remesh meshes every frame on one lattice (``Rigger.mesh_bound``: the largest of the
    frames' fitted cubes, ``MESH_FIT``), found in a first pass over the frames: a lattice fitted
    to each frame alone would re-cut the parts that do not move whenever others do, and they
    would shimmer in playback."""
    from canor_core.inference import MESH_FIT

    if frame_end < frame_start:
        raise RigError(f"frame range {frame_start}..{frame_end} is empty")
    if mode not in {"KEEP", "REMESH"}:
        raise RigError(f"unknown bake mode {mode!r} (KEEP or REMESH)")
    blobs = blobs_of(root)
    rigger, rig = load_rig(root)
    path = cache_file(root, mode)
    source = root.canor.source
    frames = range(frame_start, frame_end + 1)
    results = []
    if mode == "KEEP":
        verts, tris = mesh_arrays(source)
        move = rigger.tracker(rig, to_rig_space(root, verts), tris)
    current = scene.frame_current
    try:
        if mode == "KEEP":
            for i, f in enumerate(frames):
                with _at_frame(scene, f):
                    results.append(move(read_pose(root, blobs, update=False)))
                yield BakeStep(FRAMES, i + 1, len(frames), (i + 1) / len(frames))
        else:
            poses, bound = [], None
            if MESH_FIT:
                for i, f in enumerate(frames):
                    with _at_frame(scene, f):
                        poses.append(read_pose(root, blobs, update=False))
                        fitted = rigger.mesh_bound(rig, poses[-1], resolution)
                    bound = fitted if bound is None else max(bound, fitted)  # 0.0: nothing decoded
                    yield BakeStep(FITTING, i + 1, len(frames), (i + 1) / (2 * len(frames)))
            for i, f in enumerate(frames):
                with _at_frame(scene, f):
                    pose = poses[i] if poses else read_pose(root, blobs, update=False)
                    results.append(rigger.repose(rig, pose, resolution=resolution, bound=bound, fit=False))
                yield BakeStep(FRAMES, i + 1, len(frames), (len(poses) + i + 1) / (len(poses) + len(frames)))
    finally:
        scene.frame_set(current)
    if mode == "KEEP":
        cache.write_pc2(path, to_object_space(root, np.stack(results)).astype(np.float32), start=frame_start)
        _attach_mesh_cache(source, path, frame_start)
        return []
    empty = [f for f, m in zip(frames, results, strict=True) if len(m.faces) == 0]
    if len(empty) == len(results):
        raise RigError(f"the model decoded no surface in frames {frame_start}-{frame_end}; nothing to bake")
    _write_alembic(scene, path, frames, results)
    _attach_remesh(root, path)
    if not empty:
        return []
    return [f"the model decoded no surface in {_frame_list(empty)}, baked empty "
            "(were the blobs moved away from the shape?)"]


def _frame_list(frames: list[int], shown: int = 8) -> str:
    """[2, 5, 6] -> "frames 2, 5, 6"; long lists end with "and N more"."""
    head = ", ".join(str(f) for f in frames[:shown])
    more = f" and {len(frames) - shown} more" if len(frames) > shown else ""
    return f"frame{'s' if len(frames) > 1 else ''} {head}{more}"


def bake(scene: bpy.types.Scene, root: bpy.types.Object, frame_start: int | None = None,
         frame_end: int | None = None, mode: str = "KEEP", resolution: int = 128,
         progress: Callable[[BakeStep], None] | None = None,
         warn: Callable[[str], None] | None = None) -> Path:
    """Bake synchronously (headless and scripts); prints progress, each phase with its ETA
    (or calls ``progress`` with each ``BakeStep``), and the bake's warnings (or calls ``warn``
    with each). -> the cache file."""
    from canor_core.inference import MESH_FIT

    frame_start = scene.frame_start if frame_start is None else frame_start
    frame_end = scene.frame_end if frame_end is None else frame_end
    n = frame_end - frame_start + 1

    def printer(phase: str) -> cache.Progress:  # its clock starts when its phase does
        return cache.Progress(f"baking '{root.name}' ({mode.lower()})" + ("" if phase == FRAMES else f", {phase}"), n)

    warn = warn or (lambda text: print(f"[canor] '{root.name}': {text}"))
    shown = printer(FITTING if mode == "REMESH" and MESH_FIT else FRAMES)
    steps = bake_steps(scene, root, frame_start, frame_end, mode, resolution)
    while True:  # not a for loop: the generator's return value is its warnings
        try:
            step = next(steps)
        except StopIteration as done:
            for line in done.value:
                warn(line)
            return cache_file(root, mode)
        if progress is not None:
            progress(step)
            continue
        shown(step.done)
        if step.phase == FITTING and step.done == step.total:
            shown = printer(FRAMES)


def cache_deform_mode(obj: bpy.types.Object) -> str:
    """How the Mesh Cache plays the bake: "INTEGRATE" where the mesh has shape keys, so that
    facial and corrective shapes keep playing on the baked motion (Blender carries what the
    modifier receives along in each face corner's frame), else "OVERWRITE" (the cache exactly,
    and faster to play). Integrate turns a vertex into NaN at a corner whose two
    neighbours lie in line with it (a vertex in the middle of an edge, a zero-area face): there
    a mesh with shape keys is played with Overwrite too, and the keys do not play."""
    keys = obj.data.shape_keys
    if keys is None or len(keys.key_blocks) < 2:
        return "OVERWRITE"
    degenerate = degenerate_corners(obj.data)
    if degenerate:
        print(f"[canor] '{obj.name}': its shape keys will not play on the bake: "
              f"{degenerate} face corners lie in line with their neighbours "
              "(mid-edge vertices or zero-area faces), where Blender's Integrate mode fails")
        return "OVERWRITE"
    return "INTEGRATE"


def degenerate_corners(me: bpy.types.Mesh, tolerance: float = 1e-10) -> int:
    """Face corners whose previous and next corners lie in line with it (the sine of the corner's
    angle squared at most ``tolerance``, or an edge of zero length), where a Mesh Cache in
    Integrate mode gives NaN."""
    n_loops = len(me.loops)
    if n_loops == 0:
        return 0
    co = np.empty(len(me.vertices) * 3, np.float64)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    verts = np.empty(n_loops, np.int64)
    me.loops.foreach_get("vertex_index", verts)
    start = np.empty(len(me.polygons), np.int64)
    total = np.empty(len(me.polygons), np.int64)
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    face = np.repeat(np.arange(len(start)), total)  # loop -> its face
    offset = np.arange(n_loops) - start[face]
    prev = start[face] + (offset - 1) % total[face]
    nxt = start[face] + (offset + 1) % total[face]
    p, a, b = co[verts], co[verts[prev]], co[verts[nxt]]
    area2 = (np.cross(a - p, b - p) ** 2).sum(1)
    scale = np.maximum(((a - p) ** 2).sum(1) * ((b - p) ** 2).sum(1), 1e-300)
    return int((area2 <= tolerance * scale).sum())


def _attach_mesh_cache(obj: bpy.types.Object, path: Path, frame_start: int) -> None:
    mod = obj.modifiers.get(CACHE_MODIFIER) or obj.modifiers.new(CACHE_MODIFIER, "MESH_CACHE")
    mod.cache_format = "PC2"
    mod.filepath = _blend_path(path)
    mod.play_mode = "SCENE"
    mod.time_mode = "FRAME"
    mod.frame_start = frame_start  # the PC2's first frame plays at this scene frame
    mod.deform_mode = cache_deform_mode(obj)
    index = obj.modifiers.find(CACHE_MODIFIER)
    if index > 0:
        obj.modifiers.move(index, 0)  # first: the user's modifiers apply to the re-posed mesh


@contextlib.contextmanager
def kept_selection() -> Iterator[bpy.types.ViewLayer]:
    """For code that has to select objects (exporters, edit mode): the view layer's selection
    and active object are put back as they were on the way out, whatever happens."""
    view_layer = bpy.context.view_layer
    active = view_layer.objects.active
    selected = {o.name for o in view_layer.objects if o.select_get()}
    try:
        yield view_layer
    finally:
        for o in view_layer.objects:
            o.select_set(o.name in selected)
        view_layer.objects.active = active


def _write_alembic(scene: bpy.types.Scene, path: Path, frames: range, meshes: list) -> None:
    """Per-frame meshes of changing topology -> one Alembic file, through Blender's exporter:
    a temporary object whose mesh is rebuilt in a frame_change_pre handler."""
    me = bpy.data.meshes.new("canor_remesh")
    tmp_obj = bpy.data.objects.new("canor_remesh", me)
    scene.collection.objects.link(tmp_obj)
    tmp_obj.modifiers.new("animated", "SMOOTH").factor = 0.0  # else exported as static
    by_frame = dict(zip(frames, meshes, strict=True))

    def rebuild(scene, depsgraph=None):
        m = by_frame.get(scene.frame_current)
        if m is not None:
            fill_mesh(me, m.vertices, m.faces)

    current = scene.frame_current
    bpy.app.handlers.frame_change_pre.append(rebuild)
    with kept_selection() as view_layer:
        try:
            for o in view_layer.objects:
                o.select_set(o == tmp_obj)
            with cache.atomic_path(path) as tmp:
                result = bpy.ops.wm.alembic_export(filepath=tmp, start=frames.start, end=frames.stop - 1,
                                                   selected=True, as_background_job=False,
                                                   evaluation_mode="RENDER")
                if "FINISHED" not in result or os.path.getsize(tmp) == 0:
                    raise RigError(f"Blender's Alembic exporter failed for {path}")
        finally:
            bpy.app.handlers.frame_change_pre.remove(rebuild)
            bpy.data.objects.remove(tmp_obj)
            bpy.data.meshes.remove(me)
            scene.frame_set(current)


def remesh_name(source_name: str) -> str:
    """The name a rig's remesh object is given (Blender adds ".001" if it is taken)."""
    return f"{source_name} CANOR remesh"


def _attach_remesh(root: bpy.types.Object, path: Path) -> bpy.types.Object:
    """The rig's remesh object playing the Alembic file (created on the first bake)."""
    existing = next((c for c in root.children if c.canor.role == "REMESH"), None)
    if existing is not None:
        mod = next(m for m in existing.modifiers if m.type == "MESH_SEQUENCE_CACHE")
        mod.cache_file.filepath = _blend_path(path)
        return existing
    before, caches_before = set(bpy.data.objects), set(bpy.data.cache_files)

    def undo_import(reason: str) -> RigError:  # the bake's import leaves nothing behind when it fails
        for o in [o for o in bpy.data.objects if o not in before]:
            data = o.data
            bpy.data.objects.remove(o)
            if isinstance(data, bpy.types.Mesh) and data.users == 0:
                bpy.data.meshes.remove(data)
        for c in [c for c in bpy.data.cache_files if c not in caches_before]:
            bpy.data.cache_files.remove(c)
        return RigError(reason)

    try:
        bpy.ops.wm.alembic_import(filepath=str(path), as_background_job=False)
    except RuntimeError as exc:
        raise undo_import(f"Blender's Alembic importer failed for {path} ({str(exc).strip()[:200]})") from None
    new = [o for o in bpy.data.objects if o not in before]
    caches = [c for c in bpy.data.cache_files if c not in caches_before]
    if len(new) != 1 or len(caches) != 1:
        raise undo_import(f"importing {path} made {len(new)} objects and {len(caches)} cache files, expected 1 each")
    obj = new[0]
    mod = next((m for m in obj.modifiers if m.type == "MESH_SEQUENCE_CACHE"), None)
    if mod is None:
        # Nothing moved over the range: the file holds one sample and imports as a static mesh.
        # It plays through the modifier all the same, so a later bake of a moving range updates it.
        if len(caches[0].object_paths) != 1:
            raise undo_import(f"{path} holds {len(caches[0].object_paths)} objects, expected 1")
        mod = obj.modifiers.new("MeshSequenceCache", "MESH_SEQUENCE_CACHE")
        mod.cache_file = caches[0]
        mod.object_path = caches[0].object_paths[0].path
    obj.name = remesh_name(root.canor.source.name)
    obj.data.name = obj.name
    mod.cache_file.filepath = _blend_path(path)
    for coll in list(obj.users_collection):
        coll.objects.unlink(obj)
    (root.users_collection[0] if root.users_collection else bpy.context.scene.collection).objects.link(obj)
    obj.parent = root
    obj.matrix_basis = Matrix.Identity(4)
    obj.canor.role, obj.canor.rig_id = "REMESH", root.canor.rig_id
    return obj

