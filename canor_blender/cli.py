"""Batch re-posing: ``blender -b -c canor_repose ...``, or ``main([...])`` of this module
(``bl_ext.<repo>.canor.cli`` once the extension is installed, ``canor_blender.cli`` in a checkout).

Takes a mesh file (glTF, FBX, OBJ, PLY and STL through Blender's own importers, so the mesh
comes in as *File > Import* brings it: an OBJ read Y-up, a PLY or STL Z-up, unless ``--up`` says
otherwise; anything else trimesh reads, its vertices as written) or a .blend, a model, and a
poses file (the JSON the add-on's "Export poses" writes); rigs the mesh, keyframes the blob
empties from the poses, bakes, and writes a .blend with the animation and its cache, and
optionally one mesh file per frame, written by Blender's exporters as *File > Export* writes the
object (world space; UVs and materials kept; an OBJ frame Y-up and a PLY frame Z-up unless ``--up``
says otherwise, a .glb Y-up). An input already rigged (e.g. this command's own output) has
its rig replaced in the command's copy. Exit code 0 on success; 1 with a one-line reason on bad
input, and then nothing is written: no .blend, cache or frame file is left behind, and one
that was there (``--overwrite``) is put back.

Note: it replaces the open Blender file (it opens the input or starts from an empty scene).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import bpy
import numpy as np

from . import api, models
from .cache import safe_name


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # a one-line reason instead of exiting the Blender process
        raise api.RigError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="blender -b -c canor_repose", description=__doc__.split("\n\n")[0])
    p.add_argument("--mesh", required=True, help="mesh file (.obj .ply .stl .glb .off ...) or .blend")
    p.add_argument("--object", help="in a .blend: the mesh object to rig (default: its only mesh)")
    p.add_argument("--model", required=True, help="bundled model name (e.g. quadruped) or checkpoint path")
    p.add_argument("--poses", required=True, help="poses JSON (the add-on's Export poses format)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--mode", choices=("keep", "remesh"), default="keep", help="keep my mesh (PC2) or neural remesh")
    p.add_argument("--resolution", type=int, default=128, help="marching-cubes resolution (remesh)")
    p.add_argument("--meshes", choices=("none", "obj", "ply", "glb"), default="none",
                   help="also write one mesh file per frame in this format")
    p.add_argument("--up", choices=("y", "z"), help="the up axis of an .obj, .ply or .stl input and of .obj and "
                   ".ply frames (default: as Blender's importers read them, an .obj Y-up, a .ply or .stl Z-up)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing output .blend (its caches go with it) and frame files of the same names")
    return p


BLENDER_IMPORTERS = {".glb": "gltf", ".gltf": "gltf", ".fbx": "fbx"}  # read by Blender (Draco, skins)
# Read by Blender's own importers, with the axes given: the vertices as written, the object
# turned upright by its transform (the rig reads it upright, api.upright_turn).
AXIS_IMPORTERS = {".obj": "obj_import", ".ply": "ply_import", ".stl": "stl_import"}
DEFAULT_UP = {".obj": "y", ".ply": "z", ".stl": "z", "obj": "y", "ply": "z"}  # Blender's importers' and exporters'
AXES = {"y": {"forward_axis": "NEGATIVE_Z", "up_axis": "Y"}, "z": {"forward_axis": "Y", "up_axis": "Z"}}
AXES_FRAMES = ("obj", "ply")  # frame formats written with those axes (.glb is Y-up by its spec)


def _pick_mesh(path: Path, name: str | None) -> bpy.types.Object:
    """The mesh object named ``name``, or the scene's only mesh (bone display shapes aside)."""
    scene = bpy.context.scene
    if name is not None:
        obj = scene.objects.get(name)
        if obj is None or obj.type != "MESH":
            raise api.RigError(f"{path} has no mesh object named {name!r}")
        return obj
    bone_shapes = {pb.custom_shape.name for o in scene.objects if o.type == "ARMATURE"
                   for pb in o.pose.bones if pb.custom_shape}
    meshes = [o for o in scene.objects if o.type == "MESH" and o.canor.role == "NONE" and o.name not in bone_shapes]
    if len(meshes) != 1:
        names = ", ".join(sorted(o.name for o in meshes)[:8])
        raise api.RigError(f"{path} has {len(meshes)} mesh objects{f' ({names})' if names else ''}; "
                           "name one with --object")
    return meshes[0]


def _imported_mesh(path: Path, name: str | None, up: str | None) -> bpy.types.Object:
    """An OBJ, PLY or STL file through Blender's importer, as File > Import reads it; the meshes
    of an OBJ's several objects joined into one (or the one ``name`` picks), named after the file."""
    importer = getattr(bpy.ops.wm, AXIS_IMPORTERS[path.suffix.lower()])
    try:
        importer(filepath=str(path), **AXES[up or DEFAULT_UP[path.suffix.lower()]])
    except RuntimeError as exc:
        raise api.RigError(f"cannot read {path} as a mesh ({str(exc).strip()[:200]})") from None
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH" and len(o.data.polygons)]
    if not meshes:
        raise api.RigError(f"{path} holds no triangle mesh")
    if name is not None:
        return _pick_mesh(path, name)
    obj = meshes[0]
    if len(meshes) > 1:
        # As Ctrl J right after File > Import joins them: into the object the importer left
        # active (the vertex order, and so the rig and its poses, follow the join's target).
        view_layer = bpy.context.view_layer
        if view_layer.objects.active in meshes:
            obj = view_layer.objects.active
        for o in bpy.context.scene.objects:
            o.select_set(o in meshes)
        view_layer.objects.active = obj
        bpy.ops.object.join()
    obj.name = obj.data.name = path.stem
    return obj


def load_mesh_object(path: Path, name: str | None = None, up: str | None = None) -> bpy.types.Object:
    """The mesh of a file as the batch command reads it, the session's data replaced: a .blend
    opened, and its mesh object (``name``, or its only one); a .glb/.gltf/.fbx or an .obj/.ply/.stl
    through Blender's importer into an empty scene (``up``: the file's up axis, Blender's default
    for its format if None); other formats trimesh reads as a new object (one mesh: ``name``
    refused). RigError for what is not a readable mesh."""
    if not path.is_file():
        raise api.RigError(f"mesh file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".blend":
        try:
            bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
        except RuntimeError as exc:
            raise api.RigError(f"cannot open {path} ({str(exc).strip()[:200]})") from None
        return _pick_mesh(path, name)
    # An empty file that keeps the preferences: factory settings would disable this add-on.
    bpy.ops.wm.read_homefile(use_empty=True)
    if suffix in BLENDER_IMPORTERS:
        importer = getattr(bpy.ops.import_scene, BLENDER_IMPORTERS[suffix])
        try:
            importer(filepath=str(path))
        except RuntimeError as exc:
            raise api.RigError(f"cannot read {path} ({str(exc).strip()[:200]})") from None
        return _pick_mesh(path, name)
    if suffix in AXIS_IMPORTERS:
        return _imported_mesh(path, name, up)
    if name is not None:
        raise api.RigError(f"{path.suffix} files hold one mesh: --object is for .blend, .glb, .gltf, .fbx and .obj")
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds for unreadable files
        raise api.RigError(f"cannot read {path} as a mesh ({exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise api.RigError(f"{path} holds no triangle mesh")
    return api.new_mesh_object(bpy.context.scene.collection, path.stem, mesh.vertices, mesh.faces)


def _drop_rig(obj: bpy.types.Object) -> None:
    """Free a mesh of the CANOR rig it already has (a .blend this command or the add-on wrote,
    re-posed with new poses), in the command's copy: the input file is left as it was, and the
    mesh is rigged afresh with the command's model and seed, which the poses must come from."""
    root = api.rig_of(obj)
    if root is None:
        return
    source = root.canor.source
    if source != obj:  # a rig's remesh or preview mesh, named with --object
        raise api.RigError(f"'{obj.name}' is made by the rig '{root.name}'"
                           + (f"; name its mesh with --object '{source.name}'" if source is not None else ""))
    name = root.name
    api.remove_rig(root)
    print(f"[canor] {obj.name}: removed its rig '{name}' in this copy (the input is unchanged); rigging afresh")


def _drop_armature(obj: bpy.types.Object) -> None:
    """Free an imported skinned mesh of its armature (the CLI works on its own copy of the input):
    CANOR re-poses the mesh's rest shape, and the armature's clip would deform the bake again."""
    found = api.deforming_armatures(obj)
    if not found:
        return
    for mod in [m for m in obj.modifiers if m.type == "ARMATURE"]:
        obj.modifiers.remove(mod)
    if obj.parent is not None and obj.parent.type == "ARMATURE" and obj.parent_type == "ARMATURE":
        world = obj.matrix_world.copy()
        obj.parent = None
        obj.matrix_world = world
    print(f"[canor] {obj.name}: dropped its {' and '.join(found)}; re-posing its rest shape")


def frame_mesh_paths(name: str, frames: list[int], folder: Path, fmt: str) -> list[Path]:
    """Where ``write_frame_meshes`` writes each frame of an object: ``<object>_<frame>.<fmt>``."""
    return [folder / f"{name.replace(' ', '_')}_{f:04d}.{fmt}" for f in frames]


def write_frame_meshes(scene, obj: bpy.types.Object, frames: list[int], folder: Path, fmt: str,
                       made: list[Path] | None = None, up: str | None = None) -> list[Path]:
    """The object at each frame (modifiers and caches applied), one file each
    (``frame_mesh_paths``), written by Blender's exporter as File > Export writes the object:
    world space, its faces, UVs and materials kept (an .obj's in an .mtl beside it, named as the
    frame); an .obj or .ply without normals (readers that split a vertex per normal, as trimesh
    does, would read a different vertex count each frame; a .ply's vertices are still split at UV
    seams, where a PLY holds one UV each, and its faces triangulated); with the ``up`` axis ("y" or
    "z"; default Blender's: an .obj Y-up, a .ply Z-up), a .glb Y-up as glTF is. So an OBJ input
    comes back with its own axes, and a frame of a mesh that stands upright imports upright. A
    frame that decoded no surface (a neural remesh) is an empty file of its format. ``made``: each file is added to
    it before it is written (so a job that fails on a frame knows what it had started).
    The selection, the active object and the frame are put back afterwards. -> the files written"""
    folder.mkdir(parents=True, exist_ok=True)
    axes = AXES[up or DEFAULT_UP.get(fmt, "y")]
    written = []
    current = scene.frame_current
    with api.kept_selection() as view_layer, _selectable(obj):
        for o in view_layer.objects:
            o.select_set(o == obj)
        view_layer.objects.active = obj
        if not obj.select_get():
            raise api.RigError(f"cannot select '{obj.name}' to export its frames (is its collection excluded "
                               "from the view layer?)")
        try:
            for f, path in zip(frames, frame_mesh_paths(obj.name, frames, folder, fmt), strict=True):
                scene.frame_set(f)
                if made is not None:
                    made.append(path)
                    if fmt == "obj" and obj.material_slots:  # its materials beside it, named as the exporter does
                        made.append(path.with_suffix(".mtl"))
                _export_frame(obj, path, fmt, axes, f)
                written.append(path)
        finally:
            scene.frame_set(current)
    return written


@contextlib.contextmanager
def _selectable(obj: bpy.types.Object) -> Iterator[None]:
    """The object visible and selectable for an exporter while in the block (an animator may have
    locked or hidden the mesh to click the empties over it), as it was afterwards."""
    kept = obj.hide_select, obj.hide_get(), obj.hide_viewport
    obj.hide_select = obj.hide_viewport = False
    obj.hide_set(False)
    try:
        yield
    finally:
        obj.hide_select, obj.hide_viewport = kept[0], kept[2]
        obj.hide_set(kept[1])


def _export_frame(obj: bpy.types.Object, path: Path, fmt: str, axes: dict, frame: int) -> None:
    """The selected ``obj`` at the current frame to ``path`` with Blender's exporter of ``fmt``."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    try:
        if not len(ev.data.vertices):
            _write_empty_frame(path, fmt, f"{obj.name}, frame {frame}: no surface")
        elif fmt == "obj":
            bpy.ops.wm.obj_export(filepath=str(path), export_selected_objects=True, apply_modifiers=True,
                                  export_animation=False, export_materials=bool(obj.material_slots),
                                  export_normals=False, path_mode="RELATIVE", **axes)
        elif fmt == "ply":  # (triangles: trimesh reads no binary PLY of mixed faces)
            bpy.ops.wm.ply_export(filepath=str(path), export_selected_objects=True, apply_modifiers=True,
                                  export_uv=True, export_normals=False, export_triangulated_mesh=True,
                                  ascii_format=False, **axes)
        else:
            bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB", use_selection=True,
                                      export_apply=True, export_animations=False, export_skins=False,
                                      export_current_frame=True)  # (else its frame 0)
    except RuntimeError as exc:
        raise api.RigError(f"cannot write {path} ({str(exc).strip()[:200]})") from None
    if not path.is_file() or (len(ev.data.vertices) and path.stat().st_size == 0):
        raise api.RigError(f"cannot write {path} (Blender's {fmt} exporter wrote nothing)")


def _write_empty_frame(path: Path, fmt: str, note: str) -> None:
    """A frame with no surface, as an empty file of its format that readers accept."""
    if fmt == "obj":
        path.write_text(f"# {note}\n")
        return
    import trimesh

    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    if fmt == "glb":
        scene = trimesh.Scene()
        scene.add_geometry(empty, geom_name=path.stem, node_name=path.stem)
        scene.export(str(path))
    else:
        empty.export(str(path))


def _refuse_taken_frames(name: str, frames: list[int], folder: Path, fmt: str) -> None:
    paths = frame_mesh_paths(name, frames, folder, fmt)
    if fmt == "obj":  # an OBJ frame's materials go beside it
        paths += [p.with_suffix(".mtl") for p in paths]
    taken = [p for p in paths if p.exists()]
    if taken:
        raise api.RigError(f"{taken[0]} exists ({len(taken)} of the frame files); pass --overwrite to replace them")


def _save(blend: Path | None = None) -> None:
    """Save the open file (as ``blend``); a failed save is one line, not Blender's traceback."""
    try:
        if blend is None:
            bpy.ops.wm.save_mainfile()
        else:
            bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    except RuntimeError as exc:
        raise api.RigError(f"cannot save {blend or bpy.data.filepath} ({str(exc).strip()[:200]})") from None


def mesh_to_rig(path: Path, name: str | None = None, up: str | None = None) -> bpy.types.Object:
    """The mesh of a file read as ``load_mesh_object`` reads it, ready to rig in this session's
    copy: a CANOR rig it has is removed, and so is an armature deforming it (its rest shape is
    rigged)."""
    obj = load_mesh_object(path, name, up)
    _drop_rig(obj)  # first: a rig converted to an armature takes its armature along
    _drop_armature(obj)
    return obj


def repose(argv: list[str]) -> Path:
    """Run a batch job (raises ``api.RigError`` on bad input). -> the written .blend"""
    args = _parser().parse_args(argv)
    mesh_path, out = Path(args.mesh), Path(args.out)
    api.read_poses(args.poses)  # a bad file fails before the mesh is read
    blend = out / f"{mesh_path.stem}_canor.blend"
    if out.exists() and not out.is_dir():
        raise api.RigError(f"--out {out} is a file; give a folder (it is created if missing)")
    if blend.exists() and not args.overwrite:
        raise api.RigError(f"{blend} exists; pass --overwrite to replace it")
    replaced = _caches_of(blend) if blend.is_file() else []
    if args.up is not None and mesh_path.suffix.lower() not in AXIS_IMPORTERS and args.meshes not in AXES_FRAMES:
        raise api.RigError("--up is for .obj, .ply and .stl files (the input, or the frames of --meshes obj or ply)")
    obj = mesh_to_rig(mesh_path, args.object, args.up)
    scene = bpy.context.scene
    root, poses = _rig_for_poses(obj, args)
    warning = models.poor_fit_warning(root.get("canor_fit", 1.0))
    if warning:
        print(f"[canor] {obj.name}: warning: {warning}")
    frames = sorted(f for f, _ in poses)
    mode = "KEEP" if args.mode == "keep" else "REMESH"
    # The remesh object is named after the mesh (``api.remesh_name``), so the frame files can be
    # named before the bake: a user's file is never replaced without --overwrite.
    shown_name = obj.name if mode == "KEEP" else api.remesh_name(obj.name)
    if args.meshes != "none" and not args.overwrite:
        _refuse_taken_frames(shown_name, frames, out / "frames", args.meshes)
    for frame, pose in poses:
        api.set_pose(root, pose, frame)
    scene.frame_start, scene.frame_end = frames[0], frames[-1]
    with _nothing_left_on_failure(blend, folders=(out, out / "frames")) as made:
        out.mkdir(parents=True, exist_ok=True)
        bpy.context.preferences.filepaths.save_version = 0  # this process only: no .blend1 next to the output
        _save(blend)  # caches go next to it, referenced relatively
        made.append(api.cache_file(root, mode))  # named by the new rig's id: never a file of the user's
        cache = api.bake(scene, root, frames[0], frames[-1], mode, args.resolution)
        _save()
        if args.meshes != "none":
            shown = obj if mode == "KEEP" else next(c for c in root.children if c.canor.role == "REMESH")
            if shown.name != shown_name and not args.overwrite:  # Blender renamed it (a name taken)
                _refuse_taken_frames(shown.name, frames, out / "frames", args.meshes)
            write_frame_meshes(scene, shown, frames, out / "frames", args.meshes, made=made, up=args.up)
    for path in replaced:  # the replaced .blend's caches: the new .blend plays its own
        if path.resolve() != Path(cache).resolve():
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
    print(f"[canor] wrote {blend} and {cache}")
    return blend


def _rig_for_poses(obj: bpy.types.Object, args) -> tuple[bpy.types.Object, list]:
    """Rig the mesh in the space its poses were made in: with the turn of the rig they were
    exported from, else (the file read with other axes than that rig's mesh, e.g. a Blender
    mesh exported as a Y-up OBJ) upright or as read, whichever rig the poses fit; a poses file
    made for another model or mesh is refused with the first reason. -> (root, poses)"""
    turns = []
    for turn in (api.poses_turn(args.poses), api.upright_turn(obj.matrix_world), np.eye(3)):
        if not any(np.array_equal(turn, t) for t in turns):
            turns.append(turn)
    first = None
    for turn in turns:
        root = api.rig_object(obj, args.model, seed=args.seed, turn=turn)
        try:
            return root, api.read_poses(args.poses, root)
        except api.RigError as exc:
            first = first or exc
            api.remove_rig(root)
    raise first


def _caches_of(blend: Path) -> list[Path]:
    """The caches an output .blend that a job replaces plays from its rigs' bakes: the files its
    Mesh Cache and Mesh Sequence Cache modifiers read that are named after it and after one of
    its rigs and lie next to it (a cache elsewhere, or of another .blend, is left alone).
    Opens the file (the job then opens or imports its input); one that cannot be read has none."""
    try:
        bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False)
    except RuntimeError:
        return []
    folder, prefix = blend.parent.resolve(), f"{safe_name(blend.stem)}_"
    found = []
    for root in (o for o in bpy.data.objects if o.canor.role == "ROOT" and o.canor.rig_id):
        source = root.canor.source
        mod = source.modifiers.get(api.CACHE_MODIFIER) if source is not None else None
        paths = [mod.filepath] if mod is not None and mod.type == "MESH_CACHE" else []
        paths += [m.cache_file.filepath for c in root.children if c.canor.role == "REMESH"
                  for m in c.modifiers if m.type == "MESH_SEQUENCE_CACHE" and m.cache_file is not None]
        for name in paths:
            path = Path(bpy.path.abspath(name))
            if (path.parent.resolve() == folder and path.name.startswith(prefix)
                    and path.stem.endswith(f"_{root.canor.rig_id}") and path.suffix in (".pc2", ".abc")):
                found.append(path)
    return found


@contextlib.contextmanager
def _nothing_left_on_failure(blend: Path, folders: tuple[Path, ...] = ()) -> Iterator[list[Path]]:
    """Run the writing part of a job: if it fails, the files it made (the .blend, and what the
    caller appends: the cache, frame files) are deleted, a .blend it replaced is put back, and
    the ``folders`` it created are removed if they are empty."""
    new_folders = [f for f in folders if not f.exists()]
    had = blend.is_file()
    there = os.path.lexists(blend)  # a dangling link is the user's too
    backup = blend.with_name(f".{blend.name}.canor-previous")
    if had:
        shutil.copy2(blend, backup)  # the original stays in place until the job's own save
    made: list[Path] = []
    try:
        yield made
    except BaseException:
        for path in made:
            with contextlib.suppress(OSError):  # (a folder in a file's place is not ours to remove)
                Path(path).unlink(missing_ok=True)
        if had:
            os.replace(backup, blend)
        elif not there:
            blend.unlink(missing_ok=True)
        for folder in sorted(new_folders, key=lambda f: len(f.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty
        raise
    if had:
        backup.unlink(missing_ok=True)


def main(argv: list[str]) -> int:
    """The ``canor_repose`` command's callback: 0 on success, 1 with a one-line reason."""
    from canor_core import CanorError

    try:
        repose(list(argv))
    except (api.RigError, CanorError) as exc:
        print(f"canor_repose: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a file that cannot be read or written (a full disk, a folder that is a file)
        print(f"canor_repose: error: {exc.filename or 'a file'}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except SystemExit as exc:  # --help (argparse prints it, then exits)
        return exc.code if isinstance(exc.code, int) else 0
    return 0
