"""Real animated mesh sequences: folders of frames, DeformingThings4D .anime files, and
animated GLB / glTF / FBX / .blend files read through Blender's own importers.

A category is a folder; inside it each item is a sequence source:

* a sub-folder of mesh files (OBJ, PLY, STL, OFF, GLB, ...; anything trimesh reads), one
  frame per file in name order, all with the same vertex count;
* a ``.anime`` file (DeformingThings4D);
* an animated ``.glb`` / ``.gltf`` / ``.fbx`` / ``.blend`` file: one sequence per animation
  clip, evaluated through ``bpy``'s depsgraph (so Draco meshes and skinning just work).

The identity of a sequence is the item's name (a file's stem, a folder's name). Bad items
are reported by name and skipped; they never end a long run.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

MESH_SUFFIXES = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf"}
BLENDER_SUFFIXES = {".glb", ".gltf", ".fbx", ".blend"}


class SequenceError(ValueError):
    """A sequence source that cannot be read (named in the message)."""


@dataclass
class MeshSequence:
    """Frames of one animated mesh with constant topology. vertices (T, V, 3), faces (F, 3)."""

    name: str  # e.g. "Fox/Walk"
    identity: str  # e.g. "Fox"
    vertices: np.ndarray
    faces: np.ndarray
    # Each vertex's dominant bone (index into ``label_names``; -1: no weight), read from the
    # file's skin where it has one. For measuring blob sanity only: never a training signal.
    labels: np.ndarray | None = None
    label_names: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return self.vertices.shape[0]

    def frame(self, t: int) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices[t], self.faces, process=False)

    def validate(self) -> MeshSequence:
        v, f = self.vertices, self.faces
        if v.ndim != 3 or v.shape[0] < 1 or v.shape[1] < 4 or v.shape[2] != 3:
            raise SequenceError(f"{self.name}: vertices have shape {v.shape}, expected (frames, >=4, 3)")
        if f.ndim != 2 or f.shape[0] < 1 or f.shape[1] != 3 or f.min() < 0 or f.max() >= v.shape[1]:
            raise SequenceError(f"{self.name}: faces are empty or index past the {v.shape[1]} vertices")
        if not np.all(np.isfinite(v)):
            raise SequenceError(f"{self.name}: vertices contain NaN or infinite values")
        if self.labels is not None and self.labels.shape != (v.shape[1],):
            raise SequenceError(f"{self.name}: {self.labels.shape} part labels for {v.shape[1]} vertices")
        return self

    def keep_frames(self, frame_step: int, max_frames: int | None) -> MeshSequence:
        return MeshSequence(self.name, self.identity, self.vertices[::frame_step][:max_frames], self.faces,
                            self.labels, self.label_names)


# --- DeformingThings4D .anime ---------------------------------------------------------------

def read_anime(path: str | Path) -> MeshSequence:
    """Header int32 (n_frames, n_verts, n_faces); float32 verts (V, 3); int32 faces (F, 3);
    float32 per-frame offsets from the first frame ((T - 1), V, 3)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 12:
        raise SequenceError(f"{path}: too short for an .anime header")
    nf, nv, nt = struct.unpack("<3i", data[:12])
    expected = 12 + 4 * (nv * 3 + nt * 3 + (nf - 1) * nv * 3)
    if nf < 1 or nv < 1 or nt < 1 or len(data) != expected:
        raise SequenceError(f"{path}: header says {nf} frames, {nv} vertices, {nt} faces "
                            f"({expected} bytes) but the file has {len(data)} bytes")
    off = 12
    verts = np.frombuffer(data, "<f4", nv * 3, off).reshape(nv, 3)
    off += nv * 12
    faces = np.frombuffer(data, "<i4", nt * 3, off).reshape(nt, 3).astype(np.int64)
    off += nt * 12
    offsets = np.frombuffer(data, "<f4", (nf - 1) * nv * 3, off).reshape(nf - 1, nv, 3)
    frames = np.concatenate([verts[None], verts[None] + offsets]).astype(np.float32)
    return MeshSequence(path.stem, path.stem, frames, faces).validate()


def write_anime(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    vertices = np.asarray(vertices, np.float32)
    faces = np.asarray(faces, np.int32)
    nf, nv, _ = vertices.shape
    with open(path, "wb") as fh:
        fh.write(struct.pack("<3i", nf, nv, len(faces)))
        fh.write(vertices[0].astype("<f4").tobytes())
        fh.write(faces.astype("<i4").tobytes())
        fh.write((vertices[1:] - vertices[0]).astype("<f4").tobytes())


# --- a folder of frame meshes -------------------------------------------------------------------

def read_frame_folder(folder: str | Path) -> MeshSequence:
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise SequenceError(f"{folder}: no mesh files ({', '.join(sorted(MESH_SUFFIXES))})")
    frames, faces = [], None
    for f in files:
        try:
            mesh = trimesh.load(f, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for unreadable files
            raise SequenceError(f"{f}: unreadable mesh ({exc})") from None
        if faces is None:
            faces = np.asarray(mesh.faces, np.int64)
        elif len(mesh.vertices) != frames[0].shape[0]:
            raise SequenceError(f"{f}: {len(mesh.vertices)} vertices, but {files[0].name} has {frames[0].shape[0]}")
        frames.append(np.asarray(mesh.vertices, np.float32))
    return MeshSequence(folder.name, folder.name, np.stack(frames), faces).validate()


# --- animated files through Blender ------------------------------------------------------------

def read_animated_file(path: str | Path, frame_step: int = 1, max_frames: int | None = None) -> list[MeshSequence]:
    """One sequence per animation clip of a GLB / glTF / FBX / .blend file, through bpy.

    The file is imported into an empty scene; meshes used only to draw bones (pose bones'
    custom shapes, like the glTF importer's "Icosphere") are left out; NLA tracks are muted
    and each action is assigned alone, so clips never blend. Vertices are in world space.
    """
    import bpy  # imported here: only this reader needs Blender

    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: no such file")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    suffix = path.suffix.lower()
    try:
        if suffix in (".glb", ".gltf"):
            bpy.ops.import_scene.gltf(filepath=str(path))
        elif suffix == ".fbx":
            bpy.ops.import_scene.fbx(filepath=str(path))
        elif suffix == ".blend":
            bpy.ops.wm.open_mainfile(filepath=str(path))
        else:
            raise SequenceError(f"{path}: not an animated file Blender reads ({', '.join(sorted(BLENDER_SUFFIXES))})")
    except RuntimeError as exc:
        raise SequenceError(f"{path}: Blender could not import it ({str(exc).strip()[:200]})") from None
    scene = bpy.context.scene
    bone_shapes = {pb.custom_shape.name for o in scene.objects if o.type == "ARMATURE"
                   for pb in o.pose.bones if pb.custom_shape}
    meshes = [o for o in scene.objects if o.type == "MESH" and o.name not in bone_shapes]
    if not meshes:
        raise SequenceError(f"{path}: no mesh besides bone shapes")
    animated = [o for o in scene.objects if o.animation_data is not None]
    for o in animated:
        for track in o.animation_data.nla_tracks:
            track.mute = True
    actions = list(bpy.data.actions)
    if not actions:
        raise SequenceError(f"{path}: no animation clips")

    def triangles() -> np.ndarray:
        depsgraph = bpy.context.evaluated_depsgraph_get()
        out, offset = [], 0
        for o in meshes:
            m = o.evaluated_get(depsgraph).to_mesh()
            m.calc_loop_triangles()
            tri = np.empty(len(m.loop_triangles) * 3, np.int64)
            m.loop_triangles.foreach_get("vertices", tri)
            out.append(tri.reshape(-1, 3) + offset)
            offset += len(m.vertices)
            o.evaluated_get(depsgraph).to_mesh_clear()
        return np.concatenate(out)

    def skin_labels() -> tuple[np.ndarray | None, tuple[str, ...]]:
        """Each vertex's heaviest deforming bone (the glTF and FBX importers name vertex groups
        after the bones), as indices into the names that own a vertex. None when a modifier
        changes a mesh's vertices (labels would not line up) or no bone weighs any vertex."""
        depsgraph = bpy.context.evaluated_depsgraph_get()
        names: dict[str, int] = {}
        out = []
        for o in meshes:
            ev = o.evaluated_get(depsgraph)
            n_evaluated = len(ev.to_mesh().vertices)
            ev.to_mesh_clear()
            if n_evaluated != len(o.data.vertices):
                return None, ()
            bones = {b.name for m in o.modifiers if m.type == "ARMATURE" and m.object
                     for b in m.object.data.bones if b.use_deform}
            groups = [g.name if g.name in bones else None for g in o.vertex_groups]
            labels = np.full(len(o.data.vertices), -1, np.int64)
            for v in o.data.vertices:
                weighted = [(g.weight, groups[g.group]) for g in v.groups if groups[g.group] and g.weight > 0]
                if weighted:
                    labels[v.index] = names.setdefault(max(weighted)[1], len(names))
            out.append(labels)
        if not names:
            return None, ()
        return np.concatenate(out), tuple(names)

    def world_vertices() -> np.ndarray:
        depsgraph = bpy.context.evaluated_depsgraph_get()
        out = []
        for o in meshes:
            ev = o.evaluated_get(depsgraph)
            m = ev.to_mesh()
            co = np.empty(len(m.vertices) * 3, np.float32)
            m.vertices.foreach_get("co", co)
            mw = np.array(ev.matrix_world, np.float64)
            co = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
            out.append(co.astype(np.float32))
            ev.to_mesh_clear()
        return np.concatenate(out)

    sequences = []
    faces = None
    labels, label_names = skin_labels()
    for action in actions:
        for o in animated:
            o.animation_data.action = action
            slots = getattr(action, "slots", None)  # Blender 4.4+: an action drives its slot
            if slots:
                o.animation_data.action_slot = slots[0]
        start, end = (int(round(f)) for f in action.frame_range)
        frames = list(range(start, end + 1, frame_step))[:max_frames]
        verts = []
        for f in frames:
            scene.frame_set(f)
            verts.append(world_vertices())
        if faces is None:
            faces = triangles()
        if len({v.shape for v in verts}) != 1:
            raise SequenceError(f"{path}: clip {action.name} changes vertex count between frames")
        sequences.append(MeshSequence(f"{path.stem}/{action.name}", path.stem, np.stack(verts), faces,
                                      labels, label_names))
    return [s.validate() for s in sequences]


# --- a category folder -----------------------------------------------------------------------

def iter_category(folder: str | Path, frame_step: int = 1, max_frames: int | None = None,
                  log: Callable[[str], None] = print, identities: set[str] | None = None) -> Iterator[MeshSequence]:
    """Every readable sequence of a category folder (of ``identities`` only, when given: item
    names without their suffix); bad items are reported and skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SequenceError(f"{folder}: not a folder")
    for item in sorted(folder.iterdir()):
        if identities is not None and (item.name if item.is_dir() else item.stem) not in identities:
            continue
        try:
            if item.is_dir():
                yield read_frame_folder(item).keep_frames(frame_step, max_frames)
            elif item.suffix.lower() == ".anime":
                yield read_anime(item).keep_frames(frame_step, max_frames)
            elif item.suffix.lower() in BLENDER_SUFFIXES:
                yield from read_animated_file(item, frame_step, max_frames)
        except SequenceError as exc:
            log(f"[data] skipped: {exc}")
